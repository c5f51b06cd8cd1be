//! One logged record: a [`Telemetry`] sample as a JSON message (MCAP channel
//! [`TELEMETRY_TOPIC`], schema [`telemetry_json_schema`]) or as a CSV row.
//!
//! # JSON message (MCAP `message_encoding = "json"`, `schema encoding = "jsonschema"`)
//!
//! Every field of `Telemetry` (docs/SHM.md §4) except the `_reserved*` padding, in SI units as on
//! the wire (rad, rad/s, V, A, ns), nested one level per struct so that Foxglove and PlotJuggler
//! list and plot every field by a readable path:
//!
//! ```text
//! cycle, timestamp_ns, state, state_name, fault_bits, faults, leg_mask, motor_count,
//! setpoint_sequence, setpoint_timestamp_ns, feedback_cycle, feedback_timestamp_ns,
//! wake_latency_ns, compute_ns, round_trip_ns, feedback_age_ns, supply_voltage_v, warning_bits,
//! counters.{cycles, deadline_misses, …}, bus.{rx_errors, …},
//! legs.right.pose_ref_rad.{alpha,beta,gamma}, legs.right.pose_ref_rate_rad_s.…,
//! legs.right.pose_fk_rad.…, legs.right.jacobian_condition, legs.right.fk_iterations,
//! motors.right1.{ref_rad, ref_vel_rad_s, meas_rad, meas_vel_rad_s, e_rad, edot_rad_s,
//!                kp_v_per_rad, kd_v_per_rad_s, u_v, u_unsat_v, u_ff_v, i2t_frac,
//!                current_limit_a, current_a, status, fault}, …
//! ```
//!
//! Only the legs in `leg_mask` and their motors (`right1..3` = slots 0..2, `left1..3` = slots
//! 3..5) are present. `state_name` and `faults` (`fault_names` joined with `|`, `"none"`) are
//! derived, for reading; decoding ignores them. Non-finite floats are written as `null` (JSON has
//! no NaN) and read back as NaN.
//!
//! # CSV
//!
//! One row per sample, the same fields flattened with `_` (`right1_e_deg`, `right_alpha_fk_deg`),
//! but angles in degrees and angular rates in deg/s as docs/CONVENTIONS.md asks of CSV files
//! (gains stay V/rad, V/(rad/s)). Columns follow the `leg_mask` of the file's first sample.
//!
//! # One table per level
//!
//! Both formats, the JSON's decoding, the schema and the CSV reader are generated from one table
//! per level of the record (`TOP`, `COUNTERS`, `BUS`, `LEG`, `MOTOR`: name, kind, description):
//! a new Telemetry field is one line in its table. `Kind` says how a field is written (integer,
//! number, angle in degrees in CSV, pose, derived text).

use std::fmt::Write as _;
use std::sync::OnceLock;

use anyhow::{bail, Context};
use hiprehab_shm::codes::join_names;
use hiprehab_shm::{
    active_legs, active_motor_slots, BusCounters, Counters, FaultBits, LegTelemetry,
    MotorFaultBits, MotorTelemetry, State, Telemetry, LEG_MASK_BOTH, MAX_LEGS, MAX_MOTORS,
    MOTORS_PER_LEG,
};
use serde::de::{self, DeserializeSeed, IgnoredAny, MapAccess, Visitor};
use serde::ser::SerializeMap;
use serde::{Deserialize, Serialize, Serializer};
use serde_json::{json, Value};

/// MCAP topic of the telemetry channel.
pub const TELEMETRY_TOPIC: &str = "/hiprehab/telemetry";
/// MCAP schema name of the telemetry channel.
pub const TELEMETRY_SCHEMA_NAME: &str = "hiprehab.v1.Telemetry";
/// MCAP topic of the logger's own events (gaps, restarts).
pub const EVENTS_TOPIC: &str = "/hiprehab/logger/events";
/// MCAP schema name of the events channel.
pub const EVENTS_SCHEMA_NAME: &str = "hiprehab.logger.Event";

/// JSON names of the motor slots (`slot = leg × 3 + joint`).
pub const MOTOR_NAMES: [&str; MAX_MOTORS] =
    ["right1", "right2", "right3", "left1", "left2", "left3"];
/// JSON names of the legs.
pub const LEG_NAMES: [&str; MAX_LEGS] = ["right", "left"];
/// Names of the pose angles `[α, β, γ]`.
pub const AXIS_NAMES: [&str; 3] = ["alpha", "beta", "gamma"];

/// Human name of a motor slot ("right motor 1").
pub fn motor_label(slot: usize) -> String {
    format!(
        "{} motor {}",
        LEG_NAMES[slot / MOTORS_PER_LEG],
        slot % MOTORS_PER_LEG + 1
    )
}

/// Name of a state code ("enabled"), `"undefined"` for an unknown code.
pub fn state_name(code: u8) -> &'static str {
    State::from_u8(code)
        .map(State::as_str)
        .unwrap_or("undefined")
}

// ---------------------------------------------------------------------------------------------
// The schema: one table per level of the record
// ---------------------------------------------------------------------------------------------

/// How a field is recorded. Its JSON key is the field's name; its CSV column is the name with
/// the level's prefix (`bus_`, `right_`, `right1_`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    /// An unsigned integer or a bit set's bits: JSON integer, CSV as is.
    Int,
    /// An `f64` in the unit of its name: JSON number (`null` when not finite), CSV as is (`nan`).
    Num,
    /// An angle (rad) or angular rate (rad/s): JSON as [`Kind::Num`]; CSV in degrees (deg/s), the
    /// column named with `_deg` for `_rad`.
    Deg,
    /// `[α, β, γ]` in rad or rad/s: JSON `{alpha, beta, gamma}`; CSV one column per axis in
    /// degrees, `<axis>_<name without pose_, _deg for _rad>` (`alpha_ref_rate_deg_s`).
    Axes,
    /// Text derived from other fields, for reading: written, ignored when read back.
    Text,
}

/// A field's value.
#[derive(Debug, Clone, PartialEq)]
enum Val {
    Int(u64),
    Num(f64),
    Axes([f64; 3]),
    Text(String),
}

/// One recorded field of the struct `S`: one row of a level's table.
struct Field<S> {
    name: &'static str,
    kind: Kind,
    /// The schema's description.
    desc: &'static str,
    get: fn(&S) -> Val,
    /// Sets the field (a no-op for [`Kind::Text`]); fails on a value of another kind or range.
    set: fn(&mut S, Val) -> anyhow::Result<()>,
}

/// One level of the record (a struct): a JSON object, a group of CSV columns.
struct Level<S: 'static> {
    desc: &'static str,
    fields: &'static [Field<S>],
}

/// Integer fields: plain integers and bit sets.
trait IntField: Sized {
    fn to_u64(&self) -> u64;
    fn from_u64(v: u64) -> Option<Self>;
}

macro_rules! int_field {
    ($($t:ty),*) => {$(
        impl IntField for $t {
            fn to_u64(&self) -> u64 {
                u64::from(*self)
            }
            fn from_u64(v: u64) -> Option<Self> {
                <$t>::try_from(v).ok()
            }
        }
    )*};
}
int_field!(u8, u32, u64);

macro_rules! bits_field {
    ($($t:ty),*) => {$(
        impl IntField for $t {
            fn to_u64(&self) -> u64 {
                u64::from(self.bits())
            }
            fn from_u64(v: u64) -> Option<Self> {
                u32::try_from(v).ok().map(<$t>::from_bits_retain)
            }
        }
    )*};
}
bits_field!(FaultBits, MotorFaultBits);

impl Val {
    fn int<T: IntField>(self) -> anyhow::Result<T> {
        match self {
            Val::Int(v) => T::from_u64(v).with_context(|| format!("{v} is out of range")),
            v => bail!("{v:?} is not an integer"),
        }
    }
    fn num(self) -> anyhow::Result<f64> {
        match self {
            Val::Num(v) => Ok(v),
            v => bail!("{v:?} is not a number"),
        }
    }
    fn axes(self) -> anyhow::Result<[f64; 3]> {
        match self {
            Val::Axes(v) => Ok(v),
            v => bail!("{v:?} is not a pose"),
        }
    }
}

/// One row of a table: `name: Kind, "description";` (`Text(fn(&S) -> String)` for a derived text).
macro_rules! field {
    ($s:ty, $name:ident, Int, $desc:literal) => {
        Field::<$s> {
            name: stringify!($name),
            kind: Kind::Int,
            desc: $desc,
            get: |s| Val::Int(IntField::to_u64(&s.$name)),
            set: |s, v| {
                s.$name = v.int()?;
                Ok(())
            },
        }
    };
    ($s:ty, $name:ident, Axes, $desc:literal) => {
        Field::<$s> {
            name: stringify!($name),
            kind: Kind::Axes,
            desc: $desc,
            get: |s| Val::Axes(s.$name),
            set: |s, v| {
                s.$name = v.axes()?;
                Ok(())
            },
        }
    };
    ($s:ty, $name:ident, Text($text:expr), $desc:literal) => {
        Field::<$s> {
            name: stringify!($name),
            kind: Kind::Text,
            desc: $desc,
            get: |s| {
                let text: fn(&$s) -> String = $text;
                Val::Text(text(s))
            },
            set: |_, _| Ok(()),
        }
    };
    ($s:ty, $name:ident, $kind:ident, $desc:literal) => {
        Field::<$s> {
            name: stringify!($name),
            kind: Kind::$kind,
            desc: $desc,
            get: |s| Val::Num(s.$name),
            set: |s, v| {
                s.$name = v.num()?;
                Ok(())
            },
        }
    };
}

macro_rules! level {
    ($s:ty, $desc:literal, { $($name:ident: $kind:ident $(($text:expr))?, $fdesc:literal;)* }) => {
        Level::<$s> {
            desc: $desc,
            fields: &[$(field!($s, $name, $kind $(($text))?, $fdesc)),*],
        }
    };
}

/// The top level; followed in JSON and CSV by `counters`, `bus`, `legs` and `motors`.
static TOP: Level<Telemetry> = level!(Telemetry,
    "hiprehab Telemetry (docs/SHM.md), one message per 1 kHz control cycle; SI units", {
    cycle: Int, "control cycle number (+1 per executed cycle)";
    timestamp_ns: Int, "actual wake-up time, CLOCK_MONOTONIC ns";
    state: Int, "daemon state: 0 disabled, 1 enabled, 2 fault, 3 estop";
    state_name: Text(|t| state_name(t.state).to_owned()), "state as text";
    fault_bits: Int, "latched system fault bits";
    faults: Text(|t| join_names(t.fault_names())), "fault names joined with |, or none";
    leg_mask: Int, "legs present: 1 right, 2 left";
    motor_count: Int, "3 × legs present";
    setpoint_sequence: Int, "PoseSetpoint.sequence in use";
    setpoint_timestamp_ns: Int, "PoseSetpoint.timestamp_ns in use";
    feedback_cycle: Int, "MotorFeedback.cycle used this cycle";
    feedback_timestamp_ns: Int, "MotorFeedback.timestamp_ns used this cycle";
    wake_latency_ns: Int, "actual − scheduled wake-up, ns";
    compute_ns: Int, "wake-up → command published, ns";
    round_trip_ns: Int, "command published → feedback received, ns (0 = not yet)";
    feedback_age_ns: Int, "wake-up − sampling time of the feedback used, ns (0 = no feedback yet)";
    supply_voltage_v: Num, "supply voltage, V";
    warning_bits: Int, "active (not latched) warning bits of this cycle";
});

/// `counters` (CSV: no prefix). The meanings are those of shm-types' `Counters` doc comments
/// (the test `counter_descriptions_are_shm_types_doc_comments` keeps them equal).
static COUNTERS: Level<Counters> = level!(Counters,
    "daemon event counters since start or the last ResetStats", {
    cycles: Int, "Control cycles run.";
    deadline_misses: Int, "Periods skipped because the wake-up came one period or more late (never caught up).";
    overruns: Int, "Cycles whose work ran past the next period's scheduled wake-up.";
    rejected_setpoints: Int, "Setpoints rejected by validation (NaN/inf, leg mask, range of motion, stale).";
    stale_feedback: Int, "Feedback samples rejected: failing validation (legs, non-finite values) or not newer than the last accepted one (a repeat or a replay; a restarted motor-io starts a new sequence).";
    accepted_setpoints: Int, "Setpoints accepted.";
    feedback_received: Int, "Feedback samples accepted: valid and newer than the last accepted one (received = this + `stale_feedback`).";
    fault_events: Int, "Transitions into `Fault` or `EStop`.";
});

/// `bus` (CSV prefix `bus_`).
static BUS: Level<BusCounters> = level!(BusCounters, "bus counters from the latest feedback", {
    rx_errors: Int, "receive errors";
    tx_errors: Int, "transmit errors";
    crc_errors: Int, "frames with a bad checksum";
    dropped_frames: Int, "frames lost";
    bus_off_count: Int, "bus-off / port reopen count";
});

/// `legs.<leg>` (CSV prefix `<leg>_`), for the legs in `leg_mask`.
static LEG: Level<LegTelemetry> = level!(LegTelemetry, "kinematics of one leg", {
    pose_ref_rad: Axes, "pose reference in use";
    pose_ref_rate_rad_s: Axes, "pose reference rate";
    pose_fk_rad: Axes, "forward kinematics of the measured motor angles";
    jacobian_condition: Num, "Jacobian condition number at the FK pose (1 isotropic)";
    fk_iterations: Int, "FK solver iterations this cycle";
});

/// `motors.<motor>` (CSV prefix `<motor>_`), for the motors of the legs in `leg_mask`.
static MOTOR: Level<MotorTelemetry> = level!(MotorTelemetry,
    "controller state of one motor (joint side, after the gearbox)", {
    ref_rad: Deg, "reference motor angle θ_ref (from IK), rad";
    ref_vel_rad_s: Deg, "reference motor velocity, rad/s";
    meas_rad: Deg, "measured motor angle, rad";
    meas_vel_rad_s: Deg, "measured motor velocity, rad/s";
    e_rad: Deg, "tracking error e = θ_ref − θ_meas, rad";
    edot_rad_s: Deg, "filtered error derivative, rad/s";
    kp_v_per_rad: Num, "effective proportional gain, V/rad";
    kd_v_per_rad_s: Num, "effective derivative gain, V/(rad/s)";
    u_v: Num, "commanded voltage after saturation, V";
    u_unsat_v: Num, "controller output before saturation, V";
    u_ff_v: Num, "model feed-forward part of u_unsat_v, V (0 = feed-forward off)";
    i2t_frac: Num, "thermal I²t load of the winding over its trip level (0 cold, 1 trip)";
    current_limit_a: Num, "current the daemon allows this motor now, A";
    current_a: Num, "measured current, A";
    status: Int, "motor_status bits";
    fault: Int, "motor_fault bits";
});

/// The nested objects of the top level, in order.
const GROUPS: [&str; 4] = ["counters", "bus", "legs", "motors"];
const LEGS_DESC: &str = "legs present in leg_mask";
const MOTORS_DESC: &str = "motors present (right1..3 = slots 0..2, left1..3 = slots 3..5)";

// ---------------------------------------------------------------------------------------------
// JSON
// ---------------------------------------------------------------------------------------------

/// An `f64` that is written as `null` when not finite and read back as NaN.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
struct F(f64);

impl Serialize for F {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        if self.0.is_finite() {
            s.serialize_f64(self.0)
        } else {
            s.serialize_none()
        }
    }
}

impl<'de> Deserialize<'de> for F {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        Ok(F(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN)))
    }
}

/// `[α, β, γ]` as named fields ([`AXIS_NAMES`]).
#[derive(Serialize, Deserialize)]
struct Axes {
    alpha: F,
    beta: F,
    gamma: F,
}

impl Serialize for Val {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        match self {
            Val::Int(v) => s.serialize_u64(*v),
            Val::Num(v) => F(*v).serialize(s),
            Val::Axes([a, b, g]) => Axes {
                alpha: F(*a),
                beta: F(*b),
                gamma: F(*g),
            }
            .serialize(s),
            Val::Text(v) => s.serialize_str(v),
        }
    }
}

/// A struct of `level` as a JSON object.
struct Obj<'a, S: 'static>(&'a Level<S>, &'a S);

impl<S> Obj<'_, S> {
    fn entries<M: SerializeMap>(&self, m: &mut M) -> Result<(), M::Error> {
        for f in self.0.fields {
            m.serialize_entry(f.name, &(f.get)(self.1))?;
        }
        Ok(())
    }
}

impl<S> Serialize for Obj<'_, S> {
    fn serialize<Se: Serializer>(&self, s: Se) -> Result<Se::Ok, Se::Error> {
        let mut m = s.serialize_map(Some(self.0.fields.len()))?;
        self.entries(&mut m)?;
        m.end()
    }
}

/// The present ones of `N` named structs (legs, motors) as a JSON object.
struct Slots<'a, S: 'static, const N: usize> {
    names: &'a [&'a str; N],
    level: &'a Level<S>,
    slots: &'a [S; N],
    present: [bool; N],
}

impl<S, const N: usize> Serialize for Slots<'_, S, N> {
    fn serialize<Se: Serializer>(&self, s: Se) -> Result<Se::Ok, Se::Error> {
        let mut m = s.serialize_map(None)?;
        for i in (0..N).filter(|&i| self.present[i]) {
            m.serialize_entry(self.names[i], &Obj(self.level, &self.slots[i]))?;
        }
        m.end()
    }
}

fn legs_present(leg_mask: u8) -> [bool; MAX_LEGS] {
    std::array::from_fn(|leg| active_legs(leg_mask).any(|l| l as usize == leg))
}

fn motors_present(leg_mask: u8) -> [bool; MAX_MOTORS] {
    std::array::from_fn(|slot| active_motor_slots(leg_mask).any(|s| s == slot))
}

/// The whole JSON message of one [`Telemetry`] sample.
struct Message<'a>(&'a Telemetry);

impl Serialize for Message<'_> {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let t = self.0;
        let mut m = s.serialize_map(None)?;
        Obj(&TOP, t).entries(&mut m)?;
        m.serialize_entry(GROUPS[0], &Obj(&COUNTERS, &t.counters))?;
        m.serialize_entry(GROUPS[1], &Obj(&BUS, &t.bus))?;
        let (legs, motors) = (legs_present(t.leg_mask), motors_present(t.leg_mask));
        let legs = Slots {
            names: &LEG_NAMES,
            level: &LEG,
            slots: &t.legs,
            present: legs,
        };
        m.serialize_entry(GROUPS[2], &legs)?;
        let motors = Slots {
            names: &MOTOR_NAMES,
            level: &MOTOR,
            slots: &t.motors,
            present: motors,
        };
        m.serialize_entry(GROUPS[3], &motors)?;
        m.end()
    }
}

/// A key of a JSON object: its index by `find`, `None` for an unknown key (ignored, as is its
/// value).
struct Key<'a>(&'a dyn Fn(&str) -> Option<usize>);

impl<'de> DeserializeSeed<'de> for Key<'_> {
    type Value = Option<usize>;
    fn deserialize<D: serde::Deserializer<'de>>(self, d: D) -> Result<Self::Value, D::Error> {
        d.deserialize_str(self)
    }
}

impl Visitor<'_> for Key<'_> {
    type Value = Option<usize>;
    fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        f.write_str("a field name")
    }
    fn visit_str<E: de::Error>(self, v: &str) -> Result<Self::Value, E> {
        Ok((self.0)(v))
    }
}

/// Reads the next key of `m`: the index of one of `level`'s fields (`0..n`) or of `extra`
/// (`n..`).
fn next_key<'de, S, A: MapAccess<'de>>(
    m: &mut A,
    level: &Level<S>,
    extra: &[&str],
) -> Result<Option<Option<usize>>, A::Error> {
    let n = level.fields.len();
    let find = |v: &str| {
        let field = level.fields.iter().position(|f| f.name == v);
        field.or_else(|| extra.iter().position(|e| *e == v).map(|i| n + i))
    };
    m.next_key_seed(Key(&find))
}

/// Reads the value of `level`'s field `f` into `s`.
fn read_field<'de, S, A: MapAccess<'de>>(
    m: &mut A,
    f: &Field<S>,
    s: &mut S,
) -> Result<(), A::Error> {
    let v = match f.kind {
        Kind::Int => Val::Int(m.next_value()?),
        Kind::Num | Kind::Deg => Val::Num(m.next_value::<F>()?.0),
        Kind::Axes => {
            let a: Axes = m.next_value()?;
            Val::Axes([a.alpha.0, a.beta.0, a.gamma.0])
        }
        Kind::Text => return m.next_value::<IgnoredAny>().map(drop),
    };
    (f.set)(s, v).map_err(|e| de::Error::custom(format!("{}: {e}", f.name)))
}

/// Fails unless every field of `level` (derived text apart) and every `extra` key was `seen`.
fn check_seen<E: de::Error, S>(
    level: &Level<S>,
    extra: &[&'static str],
    seen: u64,
) -> Result<(), E> {
    let fields = level.fields.iter().map(|f| (f.name, f.kind != Kind::Text));
    let required = fields.chain(extra.iter().map(|e| (*e, true)));
    match required
        .enumerate()
        .find(|(i, (_, req))| *req && seen & 1 << i == 0)
    {
        Some((_, (name, _))) => Err(E::missing_field(name)),
        None => Ok(()),
    }
}

/// Reads a JSON object of `level` into a struct (unknown keys ignored).
struct ObjSeed<'a, S: 'static>(&'a Level<S>, &'a mut S);

impl<'de, S> DeserializeSeed<'de> for ObjSeed<'_, S> {
    type Value = ();
    fn deserialize<D: serde::Deserializer<'de>>(self, d: D) -> Result<(), D::Error> {
        d.deserialize_map(self)
    }
}

impl<'de, S> Visitor<'de> for ObjSeed<'_, S> {
    type Value = ();
    fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        f.write_str(self.0.desc)
    }
    fn visit_map<A: MapAccess<'de>>(self, mut m: A) -> Result<(), A::Error> {
        let mut seen = 0u64;
        while let Some(key) = next_key(&mut m, self.0, &[])? {
            match key {
                Some(i) => {
                    read_field(&mut m, &self.0.fields[i], self.1)?;
                    seen |= 1 << i;
                }
                None => drop(m.next_value::<IgnoredAny>()?),
            }
        }
        check_seen(self.0, &[], seen)
    }
}

/// Reads a JSON object of named structs (legs, motors) into their slots.
struct SlotsSeed<'a, S: 'static, const N: usize> {
    names: &'a [&'a str; N],
    level: &'a Level<S>,
    slots: &'a mut [S; N],
}

impl<'de, S, const N: usize> DeserializeSeed<'de> for SlotsSeed<'_, S, N> {
    type Value = ();
    fn deserialize<D: serde::Deserializer<'de>>(self, d: D) -> Result<(), D::Error> {
        d.deserialize_map(self)
    }
}

impl<'de, S, const N: usize> Visitor<'de> for SlotsSeed<'_, S, N> {
    type Value = ();
    fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        write!(f, "an object of {}", self.names.join(", "))
    }
    fn visit_map<A: MapAccess<'de>>(self, mut m: A) -> Result<(), A::Error> {
        let names = self.names;
        while let Some(key) = m.next_key_seed(Key(&|v| names.iter().position(|n| *n == v)))? {
            match key {
                Some(i) => m.next_value_seed(ObjSeed(self.level, &mut self.slots[i]))?,
                None => drop(m.next_value::<IgnoredAny>()?),
            }
        }
        Ok(())
    }
}

/// Reads a whole message.
struct MessageSeed<'a>(&'a mut Telemetry);

impl<'de> Visitor<'de> for MessageSeed<'_> {
    type Value = ();
    fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        f.write_str(TOP.desc)
    }
    fn visit_map<A: MapAccess<'de>>(self, mut m: A) -> Result<(), A::Error> {
        let t = self.0;
        let n = TOP.fields.len();
        let mut seen = 0u64;
        while let Some(key) = next_key(&mut m, &TOP, &GROUPS)? {
            let Some(i) = key else {
                m.next_value::<IgnoredAny>()?;
                continue;
            };
            seen |= 1 << i;
            match i.checked_sub(n) {
                None => read_field(&mut m, &TOP.fields[i], t)?,
                Some(0) => m.next_value_seed(ObjSeed(&COUNTERS, &mut t.counters))?,
                Some(1) => m.next_value_seed(ObjSeed(&BUS, &mut t.bus))?,
                Some(2) => m.next_value_seed(SlotsSeed {
                    names: &LEG_NAMES,
                    level: &LEG,
                    slots: &mut t.legs,
                })?,
                Some(_) => m.next_value_seed(SlotsSeed {
                    names: &MOTOR_NAMES,
                    level: &MOTOR,
                    slots: &mut t.motors,
                })?,
            }
        }
        check_seen(&TOP, &GROUPS, seen)
    }
}

/// Appends the JSON message of `t` to `out` (cleared first).
pub fn encode_json(t: &Telemetry, out: &mut Vec<u8>) {
    out.clear();
    serde_json::to_writer(&mut *out, &Message(t)).expect("serialising to a Vec");
}

/// Decodes a JSON message written by [`encode_json`].
pub fn decode_json(data: &[u8]) -> Result<Telemetry, serde_json::Error> {
    use serde::Deserializer as _;
    let mut t = Telemetry::zeroed();
    let mut d = serde_json::Deserializer::from_slice(data);
    (&mut d).deserialize_map(MessageSeed(&mut t))?;
    d.end()?;
    Ok(t)
}

fn object(desc: &str, props: Vec<(&str, Value)>, required: bool) -> Value {
    let names: Vec<&str> = props.iter().map(|(k, _)| *k).collect();
    let mut o = json!({
        "type": "object",
        "description": desc,
        "properties": Value::Object(props.into_iter().map(|(k, v)| (k.to_owned(), v)).collect()),
        "additionalProperties": false,
    });
    if required {
        o["required"] = json!(names);
    }
    o
}

/// The unit of a field from its name's suffix (docs/CONVENTIONS.md).
fn unit_of(name: &str) -> &'static str {
    if name.ends_with("_rad_s") {
        "rad/s"
    } else {
        "rad"
    }
}

impl<S> Level<S> {
    /// The JSON Schema of the level's object (every field required), `extra` properties added.
    fn schema(&self, extra: Vec<(&str, Value)>) -> Value {
        let props = self.fields.iter().map(|f| {
            let num = |desc: &str| json!({"type": ["number", "null"], "description": desc});
            let v = match f.kind {
                Kind::Int => json!({"type": "integer", "minimum": 0, "description": f.desc}),
                Kind::Num | Kind::Deg => num(f.desc),
                Kind::Text => json!({"type": "string", "description": f.desc}),
                Kind::Axes => {
                    let unit = unit_of(f.name);
                    let about = ["α, about X (flexion +)", "β, about Y", "γ, about Z"];
                    let axes = AXIS_NAMES.iter().zip(about);
                    let axes = axes.map(|(a, d)| (*a, num(&format!("{d}, {unit}"))));
                    object(f.desc, axes.collect(), true)
                }
            };
            (f.name, v)
        });
        object(self.desc, props.chain(extra).collect(), true)
    }
}

/// The JSON Schema (draft 2020-12) of the telemetry messages, as stored in the MCAP schema
/// record (`encoding = "jsonschema"`).
pub fn telemetry_json_schema() -> Value {
    let leg = LEG.schema(vec![]);
    let motor = MOTOR.schema(vec![]);
    let legs = LEG_NAMES.iter().map(|n| (*n, leg.clone())).collect();
    let motors = MOTOR_NAMES.iter().map(|n| (*n, motor.clone())).collect();
    let mut schema = TOP.schema(vec![
        (GROUPS[0], COUNTERS.schema(vec![])),
        (GROUPS[1], BUS.schema(vec![])),
        (GROUPS[2], object(LEGS_DESC, legs, false)),
        (GROUPS[3], object(MOTORS_DESC, motors, false)),
    ]);
    let obj = schema.as_object_mut().expect("object");
    obj.insert(
        "$schema".into(),
        json!("https://json-schema.org/draft/2020-12/schema"),
    );
    obj.insert("title".into(), json!(TELEMETRY_SCHEMA_NAME));
    schema
}

/// JSON Schema of the logger's events channel ([`EVENTS_TOPIC`]).
pub fn events_json_schema() -> Value {
    json!({
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": EVENTS_SCHEMA_NAME,
        "type": "object",
        "description": "logger events: gap (missing cycles), restart (cycle counter went back), repeat",
        "properties": {
            "kind": {"type": "string", "enum": ["gap", "restart", "repeat"]},
            "first_cycle": {"type": "integer", "description": "first missing (gap) or new (restart) cycle"},
            "last_cycle": {"type": "integer", "description": "last missing cycle (gap)"},
            "count": {"type": "integer", "description": "cycles missing (gap)"},
            "cause": {"type": "string", "description": "queue_overflow (logger disk queue full), not_received (lost before the logger: subscriber buffer overflow or not published), mixed"},
            "timestamp_ns": {"type": "integer", "description": "timestamp of the sample after the event"}
        },
        "required": ["kind", "first_cycle"]
    })
}

// ---------------------------------------------------------------------------------------------
// CSV
// ---------------------------------------------------------------------------------------------

/// Where a CSV column's field lives.
#[derive(Debug, Clone, Copy)]
enum At {
    Top,
    Counters,
    Bus,
    Leg(usize),
    Motor(usize),
}

/// One CSV column: field `field` of the level at `at` (axis `axis` of a [`Kind::Axes`]).
#[derive(Debug)]
struct Column {
    name: String,
    at: At,
    field: usize,
    axis: usize,
}

impl Column {
    fn kind(&self) -> Kind {
        let f = self.field;
        match self.at {
            At::Top => TOP.fields[f].kind,
            At::Counters => COUNTERS.fields[f].kind,
            At::Bus => BUS.fields[f].kind,
            At::Leg(_) => LEG.fields[f].kind,
            At::Motor(_) => MOTOR.fields[f].kind,
        }
    }

    fn get(&self, t: &Telemetry) -> Val {
        let f = self.field;
        match self.at {
            At::Top => (TOP.fields[f].get)(t),
            At::Counters => (COUNTERS.fields[f].get)(&t.counters),
            At::Bus => (BUS.fields[f].get)(&t.bus),
            At::Leg(l) => (LEG.fields[f].get)(&t.legs[l]),
            At::Motor(m) => (MOTOR.fields[f].get)(&t.motors[m]),
        }
    }

    /// Sets the column's value (one axis of a [`Kind::Axes`] field: `Val::Num`).
    fn set(&self, t: &mut Telemetry, v: Val) -> anyhow::Result<()> {
        let v = match (self.get(t), v) {
            (Val::Axes(mut a), Val::Num(x)) => {
                a[self.axis] = x;
                Val::Axes(a)
            }
            (_, v) => v,
        };
        let f = self.field;
        match self.at {
            At::Top => (TOP.fields[f].set)(t, v),
            At::Counters => (COUNTERS.fields[f].set)(&mut t.counters, v),
            At::Bus => (BUS.fields[f].set)(&mut t.bus, v),
            At::Leg(l) => (LEG.fields[f].set)(&mut t.legs[l], v),
            At::Motor(m) => (MOTOR.fields[f].set)(&mut t.motors[m], v),
        }
    }
}

fn push_columns<S>(out: &mut Vec<Column>, level: &Level<S>, prefix: &str, at: At) {
    for (field, f) in level.fields.iter().enumerate() {
        let deg = || f.name.replace("_rad", "_deg");
        match f.kind {
            Kind::Axes => {
                let stem = deg();
                let stem = stem.strip_prefix("pose_").unwrap_or(&stem);
                for (axis, a) in AXIS_NAMES.iter().enumerate() {
                    let name = format!("{prefix}{a}_{stem}");
                    out.push(Column {
                        name,
                        at,
                        field,
                        axis,
                    });
                }
            }
            Kind::Deg => out.push(Column {
                name: format!("{prefix}{}", deg()),
                at,
                field,
                axis: 0,
            }),
            _ => out.push(Column {
                name: format!("{prefix}{}", f.name),
                at,
                field,
                axis: 0,
            }),
        }
    }
}

/// The columns of a file for samples with `leg_mask` (computed once per mask).
fn columns(leg_mask: u8) -> &'static [Column] {
    static COLUMNS: OnceLock<Vec<Vec<Column>>> = OnceLock::new();
    let all = COLUMNS.get_or_init(|| {
        (0..=LEG_MASK_BOTH)
            .map(|mask| {
                let mut c = Vec::new();
                push_columns(&mut c, &TOP, "", At::Top);
                push_columns(&mut c, &COUNTERS, "", At::Counters);
                push_columns(&mut c, &BUS, "bus_", At::Bus);
                for leg in active_legs(mask).map(usize::from) {
                    push_columns(&mut c, &LEG, &format!("{}_", LEG_NAMES[leg]), At::Leg(leg));
                }
                for slot in active_motor_slots(mask) {
                    let prefix = format!("{}_", MOTOR_NAMES[slot]);
                    push_columns(&mut c, &MOTOR, &prefix, At::Motor(slot));
                }
                c
            })
            .collect()
    });
    &all[usize::from(leg_mask & LEG_MASK_BOTH)]
}

/// Header line (without newline) of the CSV file for samples with `leg_mask`.
pub fn csv_header(leg_mask: u8) -> String {
    let names: Vec<&str> = columns(leg_mask).iter().map(|c| c.name.as_str()).collect();
    names.join(",")
}

/// Appends the CSV row of `t` (with a trailing newline) for a file whose columns follow
/// `leg_mask` ([`csv_header`]).
pub fn csv_row(t: &Telemetry, leg_mask: u8, out: &mut String) {
    for (i, c) in columns(leg_mask).iter().enumerate() {
        if i > 0 {
            out.push(',');
        }
        let num = |out: &mut String, v: f64| {
            if v.is_finite() {
                write!(out, "{v}").unwrap();
            } else {
                out.push_str("nan");
            }
        };
        match (c.kind(), c.get(t)) {
            (Kind::Deg, Val::Num(v)) => num(out, v.to_degrees()),
            (_, Val::Num(v)) => num(out, v),
            (_, Val::Axes(a)) => num(out, a[c.axis].to_degrees()),
            (_, Val::Int(v)) => write!(out, "{v}").unwrap(),
            (_, Val::Text(v)) => out.push_str(&v),
        }
    }
    out.push('\n');
}

/// Sets column `c` of `t` from its CSV text `v` (degrees back to rad).
fn set_csv_field(t: &mut Telemetry, c: &Column, v: &str) -> anyhow::Result<()> {
    let num = || -> anyhow::Result<f64> {
        Ok(if v == "nan" {
            f64::NAN
        } else {
            v.parse::<f64>()?
        })
    };
    let v = match c.kind() {
        Kind::Int => Val::Int(v.parse()?),
        Kind::Num => Val::Num(num()?),
        Kind::Deg | Kind::Axes => Val::Num(num()?.to_radians()),
        Kind::Text => return Ok(()),
    };
    c.set(t, v)
}

/// The records of a line-oriented CSV text (one record per line: marks files, trajectories),
/// each with its 1-based line number and its fields, trimmed. Each line is read by the `csv`
/// crate (quoted fields); a UTF-8 BOM, CRLF, blank lines and, with `comment`, lines starting with
/// it are skipped.
pub fn csv_lines(
    text: &str,
    comment: Option<char>,
) -> impl Iterator<Item = (usize, anyhow::Result<Vec<String>>)> + '_ {
    hiprehab_core::csv_text::lines(text, comment)
        .map(|(n, fields)| (n, fields.with_context(|| format!("line {n}"))))
}

/// Parses a CSV file written with [`csv_header`]/[`csv_row`] back into telemetry samples
/// (degrees converted back to rad; derived text and unknown columns ignored). Read by the `csv`
/// crate: a UTF-8 BOM, quoted fields and CRLF line ends are accepted. A last row cut short (a
/// crash while writing) ends the file.
pub fn parse_csv(text: &str) -> anyhow::Result<Vec<Telemetry>> {
    let mut r = csv::ReaderBuilder::new()
        .flexible(true)
        .from_reader(text.as_bytes());
    let header = r.headers().context("CSV header")?.clone();
    if header.is_empty() {
        bail!("empty CSV file");
    }
    if header.get(0) != Some("cycle") {
        bail!("not a hiprehab-logger CSV file (first column is not `cycle`)");
    }
    let all = columns(LEG_MASK_BOTH);
    let cols: Vec<Option<&Column>> = header
        .iter()
        .map(|h| all.iter().find(|c| c.name == h))
        .collect();
    let mut out = Vec::new();
    for (n, rec) in r.records().enumerate() {
        let rec = rec.with_context(|| format!("CSV row {}", n + 2))?;
        let line = rec.position().map_or(n as u64 + 2, |p| p.line());
        if rec.len() != header.len() {
            // a row cut short by a crash: stop there
            if n > 0 {
                break;
            }
            bail!(
                "CSV line {line} has {} columns, header {}",
                rec.len(),
                header.len()
            );
        }
        let mut t = Telemetry::zeroed();
        for (c, v) in cols.iter().zip(rec.iter()) {
            if let Some(c) = c {
                set_csv_field(&mut t, c, v)
                    .with_context(|| format!("CSV line {line} column {}", c.name))?;
            }
        }
        out.push(t);
    }
    Ok(out)
}

#[cfg(test)]
#[allow(clippy::field_reassign_with_default)]
mod tests {
    use super::*;

    pub(crate) fn sample(cycle: u64) -> Telemetry {
        let mut t = Telemetry::default();
        t.cycle = cycle;
        t.timestamp_ns = 1_000_000_000 + cycle * 1_000_000;
        t.state = 1;
        t.fault_bits = hiprehab_shm::fault::ESTOP | FaultBits::from_bits_retain(1 << 31);
        t.wake_latency_ns = 12_345 + cycle;
        t.compute_ns = 4_321;
        t.round_trip_ns = 99_000;
        t.feedback_age_ns = 654_321 + cycle;
        t.warning_bits = 0x5 | 1 << 30;
        t.supply_voltage_v = 24.125;
        t.counters.cycles = cycle;
        t.counters.deadline_misses = 3;
        t.bus.crc_errors = 7;
        t.legs[0].pose_ref_rad = [0.1, -0.2, 0.3 + cycle as f64 * 1e-6];
        t.legs[0].pose_fk_rad = [0.1001, -0.2001, 0.3001];
        t.legs[0].jacobian_condition = f64::NAN;
        t.legs[0].fk_iterations = 3;
        for m in 0..3 {
            let x = &mut t.motors[m];
            x.ref_rad = 0.01 * m as f64 + 1.0 / 3.0;
            x.meas_rad = x.ref_rad - 1e-4;
            x.e_rad = 1e-4;
            x.kp_v_per_rad = 2200.0;
            x.u_v = -3.5;
            x.u_unsat_v = -7.25;
            x.u_ff_v = 1.5 - m as f64 * 0.125;
            x.i2t_frac = 0.375 + m as f64 * 0.0625;
            x.current_limit_a = 4.5 - m as f64 * 0.5;
            x.current_a = 0.25;
            x.status = 0x21;
        }
        t
    }

    #[test]
    fn json_round_trip_is_exact_except_nan() {
        let t = sample(42);
        let mut buf = Vec::new();
        encode_json(&t, &mut buf);
        let back = decode_json(&buf).unwrap();
        assert!(back.legs[0].jacobian_condition.is_nan());
        let mut a = t;
        let mut b = back;
        a.legs[0].jacobian_condition = 0.0;
        b.legs[0].jacobian_condition = 0.0;
        assert_eq!(a, b);
        let v: Value = serde_json::from_slice(&buf).unwrap();
        assert_eq!(v["state_name"], "enabled");
        assert_eq!(v["faults"], "EStop|Unknown");
        assert!(v["motors"].get("left1").is_none());
        assert!(v["legs"]["right"]["jacobian_condition"].is_null());
    }

    /// Every key of every message is declared in the schema (recursively), with a type that
    /// admits the value.
    #[test]
    fn messages_conform_to_the_schema() {
        fn check(v: &Value, s: &Value, path: &str) {
            let ty = &s["type"];
            let admits = |name: &str| {
                ty == name || ty.as_array().is_some_and(|a| a.iter().any(|x| x == name))
            };
            match v {
                Value::Object(map) => {
                    assert!(admits("object"), "{path}: object not allowed");
                    let props = s["properties"]
                        .as_object()
                        .unwrap_or_else(|| panic!("{path}: no properties"));
                    for (k, x) in map {
                        let sub = props
                            .get(k)
                            .unwrap_or_else(|| panic!("{path}.{k} missing in schema"));
                        check(x, sub, &format!("{path}.{k}"));
                    }
                    if let Some(req) = s["required"].as_array() {
                        for r in req {
                            assert!(
                                map.contains_key(r.as_str().unwrap()),
                                "{path}: required {r} missing"
                            );
                        }
                    }
                }
                Value::Number(n) if n.is_u64() => {
                    assert!(admits("integer") || admits("number"), "{path}")
                }
                Value::Number(_) => assert!(admits("number"), "{path}"),
                Value::Null => assert!(admits("null"), "{path}"),
                Value::String(_) => assert!(admits("string"), "{path}"),
                _ => panic!("{path}: unexpected {v}"),
            }
        }
        let schema = telemetry_json_schema();
        let mut t = sample(1);
        t.leg_mask = hiprehab_shm::LEG_MASK_BOTH;
        t.motor_count = 6;
        let mut buf = Vec::new();
        encode_json(&t, &mut buf);
        check(&serde_json::from_slice(&buf).unwrap(), &schema, "");
    }

    #[test]
    fn csv_round_trip() {
        let rows: Vec<Telemetry> = (1..=5).map(sample).collect();
        let mut s = csv_header(1);
        s.push('\n');
        for r in &rows {
            csv_row(r, 1, &mut s);
        }
        let back = parse_csv(&s).unwrap();
        assert_eq!(back.len(), 5);
        for (a, b) in rows.iter().zip(&back) {
            assert_eq!(a.cycle, b.cycle);
            assert_eq!(a.fault_bits, b.fault_bits);
            assert!((a.motors[1].ref_rad - b.motors[1].ref_rad).abs() < 1e-12);
            assert!((a.legs[0].pose_fk_rad[2] - b.legs[0].pose_fk_rad[2]).abs() < 1e-12);
            assert_eq!(a.motors[2].status, b.motors[2].status);
            assert_eq!(a.feedback_age_ns, b.feedback_age_ns);
            assert_eq!(a.warning_bits, b.warning_bits);
            for m in 0..3 {
                let (x, y) = (&a.motors[m], &b.motors[m]);
                assert_eq!(
                    (x.u_unsat_v, x.u_ff_v, x.i2t_frac, x.current_limit_a),
                    (y.u_unsat_v, y.u_ff_v, y.i2t_frac, y.current_limit_a)
                );
            }
        }
        assert_eq!(
            s.lines().next().unwrap().split(',').count(),
            s.lines().nth(1).unwrap().split(',').count()
        );
    }

    /// `path` of every leaf of a JSON value (`motors.right1.ref_rad`), or of a schema's
    /// properties when `schema`.
    fn leaves(v: &Value, path: &str, schema: bool, out: &mut Vec<String>) {
        let map = if schema { v.get("properties") } else { Some(v) };
        match map.and_then(Value::as_object) {
            Some(m) => {
                for (k, x) in m {
                    let p = if path.is_empty() {
                        k.clone()
                    } else {
                        format!("{path}.{k}")
                    };
                    leaves(x, &p, schema, out);
                }
            }
            None => out.push(path.to_owned()),
        }
    }

    /// The CSV column of a JSON leaf, as docs/RECORDINGS.md states the rule: flattened with `_`,
    /// counters without their prefix, angles in degrees, a pose's axis first.
    fn csv_column_of(path: &str) -> String {
        let p: Vec<&str> = path.split('.').collect();
        let deg = |s: &str| s.replace("_rad", "_deg");
        match p[..] {
            [top] => top.to_owned(),
            ["counters", c] => c.to_owned(),
            ["bus", b] => format!("bus_{b}"),
            ["legs", l, pose, axis] => format!("{l}_{axis}_{}", deg(&pose["pose_".len()..])),
            ["legs", l, f] => format!("{l}_{f}"),
            ["motors", m, f] if f.contains("_rad") && !f.contains("_per_rad") => {
                format!("{m}_{}", deg(f))
            }
            ["motors", m, f] => format!("{m}_{f}"),
            _ => panic!("unexpected path {path}"),
        }
    }

    #[test]
    fn csv_header_schema_and_json_keys_are_the_same_fields() {
        let mut t = sample(1);
        t.leg_mask = hiprehab_shm::LEG_MASK_BOTH;
        let mut buf = Vec::new();
        encode_json(&t, &mut buf);
        let (mut json, mut schema) = (Vec::new(), Vec::new());
        leaves(&serde_json::from_slice(&buf).unwrap(), "", false, &mut json);
        leaves(&telemetry_json_schema(), "", true, &mut schema);
        json.sort();
        schema.sort();
        assert_eq!(json, schema);
        let header = csv_header(hiprehab_shm::LEG_MASK_BOTH);
        let mut csv: Vec<&str> = header.split(',').collect();
        let mut from_json: Vec<String> = json.iter().map(|p| csv_column_of(p)).collect();
        csv.sort_unstable();
        from_json.sort();
        assert_eq!(csv, from_json);
        assert_eq!(csv.len(), 31 + 2 * 11 + 6 * 16);
    }

    /// The counters' descriptions in the schema are shm-types' doc comments of `Counters`, word
    /// for word: their meaning is written once (the daemon counts them, messages.rs says how).
    #[test]
    fn counter_descriptions_are_shm_types_doc_comments() {
        let src = include_str!("../../../shm-types/src/messages.rs");
        let body = &src[src.find("pub struct Counters {").unwrap()..];
        let body = &body[..body.find("\n}").unwrap()];
        let mut doc = Vec::new();
        let mut docs = Vec::new();
        for line in body.lines().skip(1).map(str::trim) {
            if let Some(d) = line.strip_prefix("///") {
                doc.push(d.trim());
            } else if let Some(field) = line.strip_prefix("pub ") {
                let name = &field[..field.find(':').unwrap()];
                docs.push((name, doc.join(" ")));
                doc.clear();
            }
        }
        let table: Vec<(&str, String)> = COUNTERS
            .fields
            .iter()
            .map(|f| (f.name, f.desc.to_owned()))
            .collect();
        assert_eq!(table, docs);
    }

    #[test]
    fn csv_with_bom_quoted_header_and_crlf_reads_the_same() {
        let rows: Vec<Telemetry> = (1..=3).map(sample).collect();
        let mut s = csv_header(1);
        s.push('\n');
        for r in &rows {
            csv_row(r, 1, &mut s);
        }
        let plain = parse_csv(&s).unwrap();
        let (header, body) = s.split_once('\n').unwrap();
        let quoted: Vec<String> = header.split(',').map(|c| format!("\"{c}\"")).collect();
        let doctored = format!(
            "\u{feff}{}\r\n{}",
            quoted.join(","),
            body.replace('\n', "\r\n\r\n")
        );
        let back = parse_csv(&doctored).unwrap();
        assert_eq!(format!("{plain:?}"), format!("{back:?}"));
        assert_eq!(back.len(), 3);
        // a last row cut short ends the file; a first one is an error
        let cut = &s[..s.len() - 10];
        assert_eq!(parse_csv(cut).unwrap().len(), 2);
        let first = &s[..s.find('\n').unwrap() + 20];
        assert!(parse_csv(first)
            .unwrap_err()
            .to_string()
            .contains("columns"));
        assert!(parse_csv("").unwrap_err().to_string().contains("empty"));
        assert!(parse_csv("a,b\n1,2\n").is_err());
    }
}
