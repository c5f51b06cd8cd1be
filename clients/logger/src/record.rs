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

use std::fmt::Write as _;

use hiprehab_shm::codes::join_names;
use hiprehab_shm::{
    active_legs, active_motor_slots, BusCounters, Counters, FaultBits, LegTelemetry,
    MotorFaultBits, MotorTelemetry, State, Telemetry, MAX_MOTORS, MOTORS_PER_LEG,
};
use serde::{Deserialize, Serialize};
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
pub const LEG_NAMES: [&str; 2] = ["right", "left"];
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

// ---------------------------------------------------------------------------------------------
// JSON
// ---------------------------------------------------------------------------------------------

/// An `f64` that is written as `null` when not finite and read back as NaN.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct F(pub f64);

impl Serialize for F {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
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

/// `[α, β, γ]` as named fields.
#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize)]
pub struct Axes {
    /// α, about X.
    pub alpha: F,
    /// β, about Y.
    pub beta: F,
    /// γ, about Z.
    pub gamma: F,
}

impl From<[f64; 3]> for Axes {
    fn from(v: [f64; 3]) -> Self {
        Axes {
            alpha: F(v[0]),
            beta: F(v[1]),
            gamma: F(v[2]),
        }
    }
}

impl From<Axes> for [f64; 3] {
    fn from(a: Axes) -> Self {
        [a.alpha.0, a.beta.0, a.gamma.0]
    }
}

/// [`LegTelemetry`] in JSON.
#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize)]
pub struct LegJson {
    /// Pose reference, rad.
    pub pose_ref_rad: Axes,
    /// Pose reference rate, rad/s.
    pub pose_ref_rate_rad_s: Axes,
    /// FK pose of the measured motor angles, rad.
    pub pose_fk_rad: Axes,
    /// Jacobian condition number at the FK pose.
    pub jacobian_condition: F,
    /// FK solver iterations.
    pub fk_iterations: u32,
}

impl From<&LegTelemetry> for LegJson {
    fn from(l: &LegTelemetry) -> Self {
        LegJson {
            pose_ref_rad: l.pose_ref_rad.into(),
            pose_ref_rate_rad_s: l.pose_ref_rate_rad_s.into(),
            pose_fk_rad: l.pose_fk_rad.into(),
            jacobian_condition: F(l.jacobian_condition),
            fk_iterations: l.fk_iterations,
        }
    }
}

impl From<&LegJson> for LegTelemetry {
    fn from(l: &LegJson) -> Self {
        LegTelemetry {
            pose_ref_rad: l.pose_ref_rad.into(),
            pose_ref_rate_rad_s: l.pose_ref_rate_rad_s.into(),
            pose_fk_rad: l.pose_fk_rad.into(),
            jacobian_condition: l.jacobian_condition.0,
            fk_iterations: l.fk_iterations,
            _reserved0: 0,
        }
    }
}

/// [`MotorTelemetry`] in JSON.
#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize)]
#[allow(missing_docs)]
pub struct MotorJson {
    pub ref_rad: F,
    pub ref_vel_rad_s: F,
    pub meas_rad: F,
    pub meas_vel_rad_s: F,
    pub e_rad: F,
    pub edot_rad_s: F,
    pub kp_v_per_rad: F,
    pub kd_v_per_rad_s: F,
    pub u_v: F,
    pub u_unsat_v: F,
    pub u_ff_v: F,
    pub i2t_frac: F,
    pub current_limit_a: F,
    pub current_a: F,
    pub status: u32,
    pub fault: u32,
}

impl From<&MotorTelemetry> for MotorJson {
    fn from(m: &MotorTelemetry) -> Self {
        MotorJson {
            ref_rad: F(m.ref_rad),
            ref_vel_rad_s: F(m.ref_vel_rad_s),
            meas_rad: F(m.meas_rad),
            meas_vel_rad_s: F(m.meas_vel_rad_s),
            e_rad: F(m.e_rad),
            edot_rad_s: F(m.edot_rad_s),
            kp_v_per_rad: F(m.kp_v_per_rad),
            kd_v_per_rad_s: F(m.kd_v_per_rad_s),
            u_v: F(m.u_v),
            u_unsat_v: F(m.u_unsat_v),
            u_ff_v: F(m.u_ff_v),
            i2t_frac: F(m.i2t_frac),
            current_limit_a: F(m.current_limit_a),
            current_a: F(m.current_a),
            status: m.status,
            fault: m.fault.bits(),
        }
    }
}

impl From<&MotorJson> for MotorTelemetry {
    fn from(m: &MotorJson) -> Self {
        MotorTelemetry {
            ref_rad: m.ref_rad.0,
            ref_vel_rad_s: m.ref_vel_rad_s.0,
            meas_rad: m.meas_rad.0,
            meas_vel_rad_s: m.meas_vel_rad_s.0,
            e_rad: m.e_rad.0,
            edot_rad_s: m.edot_rad_s.0,
            kp_v_per_rad: m.kp_v_per_rad.0,
            kd_v_per_rad_s: m.kd_v_per_rad_s.0,
            u_v: m.u_v.0,
            u_unsat_v: m.u_unsat_v.0,
            u_ff_v: m.u_ff_v.0,
            i2t_frac: m.i2t_frac.0,
            current_limit_a: m.current_limit_a.0,
            current_a: m.current_a.0,
            status: m.status,
            fault: MotorFaultBits::from_bits_retain(m.fault),
        }
    }
}

/// Legs present in the sample.
#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize)]
#[allow(missing_docs)]
pub struct LegsJson {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub right: Option<LegJson>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub left: Option<LegJson>,
}

/// Motors present in the sample.
#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize)]
#[allow(missing_docs)]
pub struct MotorsJson {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub right1: Option<MotorJson>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub right2: Option<MotorJson>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub right3: Option<MotorJson>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub left1: Option<MotorJson>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub left2: Option<MotorJson>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub left3: Option<MotorJson>,
}

impl MotorsJson {
    fn slot_mut(&mut self, slot: usize) -> &mut Option<MotorJson> {
        match slot {
            0 => &mut self.right1,
            1 => &mut self.right2,
            2 => &mut self.right3,
            3 => &mut self.left1,
            4 => &mut self.left2,
            _ => &mut self.left3,
        }
    }

    fn slots(&self) -> [Option<&MotorJson>; MAX_MOTORS] {
        [
            self.right1.as_ref(),
            self.right2.as_ref(),
            self.right3.as_ref(),
            self.left1.as_ref(),
            self.left2.as_ref(),
            self.left3.as_ref(),
        ]
    }
}

/// [`Counters`] in JSON (same field names).
#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize)]
#[allow(missing_docs)]
pub struct CountersJson {
    pub cycles: u64,
    pub deadline_misses: u64,
    pub overruns: u64,
    pub rejected_setpoints: u64,
    pub stale_feedback: u64,
    pub accepted_setpoints: u64,
    pub feedback_received: u64,
    pub fault_events: u64,
}

/// [`BusCounters`] in JSON (same field names, no padding).
#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize)]
#[allow(missing_docs)]
pub struct BusJson {
    pub rx_errors: u32,
    pub tx_errors: u32,
    pub crc_errors: u32,
    pub dropped_frames: u32,
    pub bus_off_count: u32,
}

/// The whole JSON message of one [`Telemetry`] sample.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[allow(missing_docs)]
pub struct TelemetryJson {
    pub cycle: u64,
    pub timestamp_ns: u64,
    pub state: u8,
    /// Derived from `state` (ignored when reading).
    #[serde(default, skip_deserializing)]
    pub state_name: &'static str,
    pub fault_bits: u32,
    /// Derived from `fault_bits` (ignored when reading).
    #[serde(default, skip_deserializing)]
    pub faults: String,
    pub leg_mask: u8,
    pub motor_count: u8,
    pub setpoint_sequence: u64,
    pub setpoint_timestamp_ns: u64,
    pub feedback_cycle: u64,
    pub feedback_timestamp_ns: u64,
    pub wake_latency_ns: u64,
    pub compute_ns: u64,
    pub round_trip_ns: u64,
    pub feedback_age_ns: u64,
    pub supply_voltage_v: F,
    pub warning_bits: u32,
    pub counters: CountersJson,
    pub bus: BusJson,
    pub legs: LegsJson,
    pub motors: MotorsJson,
}

/// Name of a state code ("enabled"), `"undefined"` for an unknown code.
pub fn state_name(code: u8) -> &'static str {
    State::from_u8(code)
        .map(State::as_str)
        .unwrap_or("undefined")
}

impl From<&Telemetry> for TelemetryJson {
    fn from(t: &Telemetry) -> Self {
        let c = &t.counters;
        let b = &t.bus;
        let mut legs = LegsJson::default();
        for leg in active_legs(t.leg_mask) {
            let j = Some(LegJson::from(&t.legs[leg as usize]));
            if leg == 0 {
                legs.right = j;
            } else {
                legs.left = j;
            }
        }
        let mut motors = MotorsJson::default();
        for slot in active_motor_slots(t.leg_mask) {
            *motors.slot_mut(slot) = Some(MotorJson::from(&t.motors[slot]));
        }
        TelemetryJson {
            cycle: t.cycle,
            timestamp_ns: t.timestamp_ns,
            state: t.state,
            state_name: state_name(t.state),
            fault_bits: t.fault_bits.bits(),
            faults: join_names(t.fault_names()),
            leg_mask: t.leg_mask,
            motor_count: t.motor_count,
            setpoint_sequence: t.setpoint_sequence,
            setpoint_timestamp_ns: t.setpoint_timestamp_ns,
            feedback_cycle: t.feedback_cycle,
            feedback_timestamp_ns: t.feedback_timestamp_ns,
            wake_latency_ns: t.wake_latency_ns,
            compute_ns: t.compute_ns,
            round_trip_ns: t.round_trip_ns,
            feedback_age_ns: t.feedback_age_ns,
            supply_voltage_v: F(t.supply_voltage_v),
            warning_bits: t.warning_bits,
            counters: CountersJson {
                cycles: c.cycles,
                deadline_misses: c.deadline_misses,
                overruns: c.overruns,
                rejected_setpoints: c.rejected_setpoints,
                stale_feedback: c.stale_feedback,
                accepted_setpoints: c.accepted_setpoints,
                feedback_received: c.feedback_received,
                fault_events: c.fault_events,
            },
            bus: BusJson {
                rx_errors: b.rx_errors,
                tx_errors: b.tx_errors,
                crc_errors: b.crc_errors,
                dropped_frames: b.dropped_frames,
                bus_off_count: b.bus_off_count,
            },
            legs,
            motors,
        }
    }
}

impl From<&TelemetryJson> for Telemetry {
    fn from(j: &TelemetryJson) -> Self {
        let mut t = Telemetry::zeroed();
        t.cycle = j.cycle;
        t.timestamp_ns = j.timestamp_ns;
        t.state = j.state;
        t.fault_bits = FaultBits::from_bits_retain(j.fault_bits);
        t.leg_mask = j.leg_mask;
        t.motor_count = j.motor_count;
        t.setpoint_sequence = j.setpoint_sequence;
        t.setpoint_timestamp_ns = j.setpoint_timestamp_ns;
        t.feedback_cycle = j.feedback_cycle;
        t.feedback_timestamp_ns = j.feedback_timestamp_ns;
        t.wake_latency_ns = j.wake_latency_ns;
        t.compute_ns = j.compute_ns;
        t.round_trip_ns = j.round_trip_ns;
        t.feedback_age_ns = j.feedback_age_ns;
        t.supply_voltage_v = j.supply_voltage_v.0;
        t.warning_bits = j.warning_bits;
        let c = &j.counters;
        t.counters = Counters {
            cycles: c.cycles,
            deadline_misses: c.deadline_misses,
            overruns: c.overruns,
            rejected_setpoints: c.rejected_setpoints,
            stale_feedback: c.stale_feedback,
            accepted_setpoints: c.accepted_setpoints,
            feedback_received: c.feedback_received,
            fault_events: c.fault_events,
        };
        let b = &j.bus;
        t.bus = BusCounters {
            rx_errors: b.rx_errors,
            tx_errors: b.tx_errors,
            crc_errors: b.crc_errors,
            dropped_frames: b.dropped_frames,
            bus_off_count: b.bus_off_count,
            _reserved0: 0,
        };
        if let Some(l) = &j.legs.right {
            t.legs[0] = l.into();
        }
        if let Some(l) = &j.legs.left {
            t.legs[1] = l.into();
        }
        for (slot, m) in j.motors.slots().into_iter().enumerate() {
            if let Some(m) = m {
                t.motors[slot] = m.into();
            }
        }
        t
    }
}

/// Appends the JSON message of `t` to `out` (cleared first).
pub fn encode_json(t: &Telemetry, out: &mut Vec<u8>) {
    out.clear();
    serde_json::to_writer(&mut *out, &TelemetryJson::from(t)).expect("serialising to a Vec");
}

/// Decodes a JSON message written by [`encode_json`].
pub fn decode_json(data: &[u8]) -> Result<Telemetry, serde_json::Error> {
    let j: TelemetryJson = serde_json::from_slice(data)?;
    Ok(Telemetry::from(&j))
}

fn num(desc: &str) -> Value {
    json!({"type": ["number", "null"], "description": desc})
}

fn int(desc: &str) -> Value {
    json!({"type": "integer", "minimum": 0, "description": desc})
}

fn object(desc: &str, props: Vec<(&str, Value)>, required: bool) -> Value {
    let names: Vec<&str> = props.iter().map(|(k, _)| *k).collect();
    let mut map = serde_json::Map::new();
    for (k, v) in props {
        map.insert(k.to_owned(), v);
    }
    let mut o = json!({
        "type": "object",
        "description": desc,
        "properties": Value::Object(map),
        "additionalProperties": false,
    });
    if required {
        o["required"] = json!(names);
    }
    o
}

fn axes(desc: &str, unit: &str) -> Value {
    object(
        desc,
        vec![
            ("alpha", num(&format!("α, about X (flexion +), {unit}"))),
            ("beta", num(&format!("β, about Y, {unit}"))),
            ("gamma", num(&format!("γ, about Z, {unit}"))),
        ],
        true,
    )
}

/// The JSON Schema (draft 2020-12) of the telemetry messages, as stored in the MCAP schema
/// record (`encoding = "jsonschema"`).
pub fn telemetry_json_schema() -> Value {
    let leg = object(
        "kinematics of one leg",
        vec![
            ("pose_ref_rad", axes("pose reference in use", "rad")),
            ("pose_ref_rate_rad_s", axes("pose reference rate", "rad/s")),
            (
                "pose_fk_rad",
                axes("forward kinematics of the measured motor angles", "rad"),
            ),
            (
                "jacobian_condition",
                num("Jacobian condition number at the FK pose (1 isotropic)"),
            ),
            ("fk_iterations", int("FK solver iterations this cycle")),
        ],
        true,
    );
    let motor = object(
        "controller state of one motor (joint side, after the gearbox)",
        vec![
            ("ref_rad", num("reference motor angle θ_ref (from IK), rad")),
            ("ref_vel_rad_s", num("reference motor velocity, rad/s")),
            ("meas_rad", num("measured motor angle, rad")),
            ("meas_vel_rad_s", num("measured motor velocity, rad/s")),
            ("e_rad", num("tracking error e = θ_ref − θ_meas, rad")),
            ("edot_rad_s", num("filtered error derivative, rad/s")),
            ("kp_v_per_rad", num("effective proportional gain, V/rad")),
            (
                "kd_v_per_rad_s",
                num("effective derivative gain, V/(rad/s)"),
            ),
            ("u_v", num("commanded voltage after saturation, V")),
            ("u_unsat_v", num("controller output before saturation, V")),
            (
                "u_ff_v",
                num("model feed-forward part of u_unsat_v, V (0 = feed-forward off)"),
            ),
            (
                "i2t_frac",
                num("thermal I²t load of the winding over its trip level (0 cold, 1 trip)"),
            ),
            (
                "current_limit_a",
                num("current the daemon allows this motor now, A"),
            ),
            ("current_a", num("measured current, A")),
            ("status", int("motor_status bits")),
            ("fault", int("motor_fault bits")),
        ],
        true,
    );
    let counters = object(
        "daemon event counters since start or the last ResetStats",
        vec![
            ("cycles", int("control cycles run")),
            (
                "deadline_misses",
                int("periods skipped: the wake-up came one period or more late (never caught up)"),
            ),
            (
                "overruns",
                int("cycles whose work ran past the next period's scheduled wake-up"),
            ),
            ("rejected_setpoints", int("setpoints rejected")),
            (
                "stale_feedback",
                int("feedback samples rejected: invalid, or not newer than the last accepted"),
            ),
            ("accepted_setpoints", int("setpoints accepted")),
            ("feedback_received", int("feedback samples received")),
            ("fault_events", int("transitions into Fault or EStop")),
        ],
        true,
    );
    let bus = object(
        "bus counters from the latest feedback",
        vec![
            ("rx_errors", int("receive errors")),
            ("tx_errors", int("transmit errors")),
            ("crc_errors", int("frames with a bad checksum")),
            ("dropped_frames", int("frames lost")),
            ("bus_off_count", int("bus-off / port reopen count")),
        ],
        true,
    );
    let legs = object(
        "legs present in leg_mask",
        LEG_NAMES.iter().map(|n| (*n, leg.clone())).collect(),
        false,
    );
    let motors = object(
        "motors present (right1..3 = slots 0..2, left1..3 = slots 3..5)",
        MOTOR_NAMES.iter().map(|n| (*n, motor.clone())).collect(),
        false,
    );
    let mut schema = object(
        "hiprehab Telemetry (docs/SHM.md), one message per 1 kHz control cycle; SI units",
        vec![
            ("cycle", int("control cycle number (+1 per executed cycle)")),
            (
                "timestamp_ns",
                int("actual wake-up time, CLOCK_MONOTONIC ns"),
            ),
            (
                "state",
                int("daemon state: 0 disabled, 1 enabled, 2 fault, 3 estop"),
            ),
            (
                "state_name",
                json!({"type": "string", "description": "state as text"}),
            ),
            ("fault_bits", int("latched system fault bits")),
            (
                "faults",
                json!({"type": "string", "description": "fault names joined with |, or none"}),
            ),
            ("leg_mask", int("legs present: 1 right, 2 left")),
            ("motor_count", int("3 × legs present")),
            ("setpoint_sequence", int("PoseSetpoint.sequence in use")),
            (
                "setpoint_timestamp_ns",
                int("PoseSetpoint.timestamp_ns in use"),
            ),
            ("feedback_cycle", int("MotorFeedback.cycle used this cycle")),
            (
                "feedback_timestamp_ns",
                int("MotorFeedback.timestamp_ns used this cycle"),
            ),
            ("wake_latency_ns", int("actual − scheduled wake-up, ns")),
            ("compute_ns", int("wake-up → command published, ns")),
            (
                "round_trip_ns",
                int("command published → feedback received, ns (0 = not yet)"),
            ),
            (
                "feedback_age_ns",
                int("wake-up − sampling time of the feedback used, ns (0 = no feedback yet)"),
            ),
            ("supply_voltage_v", num("supply voltage, V")),
            (
                "warning_bits",
                int("active (not latched) warning bits of this cycle"),
            ),
            ("counters", counters),
            ("bus", bus),
            ("legs", legs),
            ("motors", motors),
        ],
        true,
    );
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

/// Header line (without newline) of the CSV file for samples with `leg_mask`.
pub fn csv_header(leg_mask: u8) -> String {
    let mut h = String::from(
        "cycle,timestamp_ns,state,state_name,fault_bits,faults,leg_mask,motor_count,\
         setpoint_sequence,setpoint_timestamp_ns,feedback_cycle,feedback_timestamp_ns,\
         wake_latency_ns,compute_ns,round_trip_ns,feedback_age_ns,supply_voltage_v,warning_bits,\
         cycles,deadline_misses,overruns,rejected_setpoints,stale_feedback,accepted_setpoints,\
         feedback_received,fault_events,\
         bus_rx_errors,bus_tx_errors,bus_crc_errors,bus_dropped_frames,bus_bus_off_count",
    );
    for leg in active_legs(leg_mask) {
        let l = LEG_NAMES[leg as usize];
        for (kind, unit) in [("ref", "deg"), ("ref_rate", "deg_s"), ("fk", "deg")] {
            for a in AXIS_NAMES {
                write!(h, ",{l}_{a}_{kind}_{unit}").unwrap();
            }
        }
        write!(h, ",{l}_jacobian_condition,{l}_fk_iterations").unwrap();
    }
    for slot in active_motor_slots(leg_mask) {
        let m = MOTOR_NAMES[slot];
        for f in [
            "ref_deg",
            "ref_vel_deg_s",
            "meas_deg",
            "meas_vel_deg_s",
            "e_deg",
            "edot_deg_s",
            "kp_v_per_rad",
            "kd_v_per_rad_s",
            "u_v",
            "u_unsat_v",
            "u_ff_v",
            "i2t_frac",
            "current_limit_a",
            "current_a",
            "status",
            "fault",
        ] {
            write!(h, ",{m}_{f}").unwrap();
        }
    }
    h
}

fn fnum(out: &mut String, v: f64) {
    if v.is_finite() {
        write!(out, ",{v}").unwrap();
    } else {
        out.push_str(",nan");
    }
}

/// Appends the CSV row of `t` (with a trailing newline) for a file whose columns follow
/// `leg_mask` ([`csv_header`]).
pub fn csv_row(t: &Telemetry, leg_mask: u8, out: &mut String) {
    let c = &t.counters;
    let b = &t.bus;
    write!(
        out,
        "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
        t.cycle,
        t.timestamp_ns,
        t.state,
        state_name(t.state),
        t.fault_bits.bits(),
        join_names(t.fault_names()),
        t.leg_mask,
        t.motor_count,
        t.setpoint_sequence,
        t.setpoint_timestamp_ns,
        t.feedback_cycle,
        t.feedback_timestamp_ns,
        t.wake_latency_ns,
        t.compute_ns,
        t.round_trip_ns,
        t.feedback_age_ns
    )
    .unwrap();
    fnum(out, t.supply_voltage_v);
    write!(
        out,
        ",{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
        t.warning_bits,
        c.cycles,
        c.deadline_misses,
        c.overruns,
        c.rejected_setpoints,
        c.stale_feedback,
        c.accepted_setpoints,
        c.feedback_received,
        c.fault_events,
        b.rx_errors,
        b.tx_errors,
        b.crc_errors,
        b.dropped_frames,
        b.bus_off_count
    )
    .unwrap();
    for leg in active_legs(leg_mask) {
        let l = &t.legs[leg as usize];
        for v in l
            .pose_ref_rad
            .iter()
            .chain(&l.pose_ref_rate_rad_s)
            .chain(&l.pose_fk_rad)
        {
            fnum(out, v.to_degrees());
        }
        fnum(out, l.jacobian_condition);
        write!(out, ",{}", l.fk_iterations).unwrap();
    }
    for slot in active_motor_slots(leg_mask) {
        let m = &t.motors[slot];
        for v in [
            m.ref_rad.to_degrees(),
            m.ref_vel_rad_s.to_degrees(),
            m.meas_rad.to_degrees(),
            m.meas_vel_rad_s.to_degrees(),
            m.e_rad.to_degrees(),
            m.edot_rad_s.to_degrees(),
            m.kp_v_per_rad,
            m.kd_v_per_rad_s,
            m.u_v,
            m.u_unsat_v,
            m.u_ff_v,
            m.i2t_frac,
            m.current_limit_a,
            m.current_a,
        ] {
            fnum(out, v);
        }
        write!(out, ",{},{}", m.status, m.fault.bits()).unwrap();
    }
    out.push('\n');
}

/// Parses a CSV file written with [`csv_header`]/[`csv_row`] back into telemetry samples
/// (degrees converted back to rad; derived text columns ignored).
pub fn parse_csv(text: &str) -> anyhow::Result<Vec<Telemetry>> {
    use anyhow::{bail, Context};
    let mut lines = text.lines();
    let header = lines.next().context("empty CSV file")?;
    let cols: Vec<&str> = header.split(',').collect();
    if cols.first() != Some(&"cycle") {
        bail!("not a hiprehab-logger CSV file (first column is not `cycle`)");
    }
    let mut out = Vec::new();
    for (n, line) in lines.enumerate() {
        if line.is_empty() {
            continue;
        }
        let vals: Vec<&str> = line.split(',').collect();
        if vals.len() != cols.len() {
            // a row cut short by a crash: stop there
            if n > 0 {
                break;
            }
            bail!(
                "CSV row {} has {} columns, header {}",
                n + 2,
                vals.len(),
                cols.len()
            );
        }
        let mut t = Telemetry::zeroed();
        for (name, v) in cols.iter().zip(&vals) {
            set_csv_field(&mut t, name, v)
                .with_context(|| format!("CSV row {} column {name}", n + 2))?;
        }
        out.push(t);
    }
    Ok(out)
}

fn set_csv_field(t: &mut Telemetry, name: &str, v: &str) -> anyhow::Result<()> {
    let f = || -> anyhow::Result<f64> {
        Ok(if v == "nan" {
            f64::NAN
        } else {
            v.parse::<f64>()?
        })
    };
    let u = || -> anyhow::Result<u64> { Ok(v.parse::<u64>()?) };
    match name {
        "cycle" => t.cycle = u()?,
        "timestamp_ns" => t.timestamp_ns = u()?,
        "state" => t.state = u()? as u8,
        "fault_bits" => t.fault_bits = FaultBits::from_bits_retain(u()? as u32),
        "leg_mask" => t.leg_mask = u()? as u8,
        "motor_count" => t.motor_count = u()? as u8,
        "setpoint_sequence" => t.setpoint_sequence = u()?,
        "setpoint_timestamp_ns" => t.setpoint_timestamp_ns = u()?,
        "feedback_cycle" => t.feedback_cycle = u()?,
        "feedback_timestamp_ns" => t.feedback_timestamp_ns = u()?,
        "wake_latency_ns" => t.wake_latency_ns = u()?,
        "compute_ns" => t.compute_ns = u()?,
        "round_trip_ns" => t.round_trip_ns = u()?,
        "feedback_age_ns" => t.feedback_age_ns = u()?,
        "supply_voltage_v" => t.supply_voltage_v = f()?,
        "warning_bits" => t.warning_bits = u()? as u32,
        "cycles" => t.counters.cycles = u()?,
        "deadline_misses" => t.counters.deadline_misses = u()?,
        "overruns" => t.counters.overruns = u()?,
        "rejected_setpoints" => t.counters.rejected_setpoints = u()?,
        "stale_feedback" => t.counters.stale_feedback = u()?,
        "accepted_setpoints" => t.counters.accepted_setpoints = u()?,
        "feedback_received" => t.counters.feedback_received = u()?,
        "fault_events" => t.counters.fault_events = u()?,
        "bus_rx_errors" => t.bus.rx_errors = u()? as u32,
        "bus_tx_errors" => t.bus.tx_errors = u()? as u32,
        "bus_crc_errors" => t.bus.crc_errors = u()? as u32,
        "bus_dropped_frames" => t.bus.dropped_frames = u()? as u32,
        "bus_bus_off_count" => t.bus.bus_off_count = u()? as u32,
        "state_name" | "faults" => {}
        _ => {
            if let Some(slot) = MOTOR_NAMES
                .iter()
                .position(|m| name.starts_with(&format!("{m}_")))
            {
                let field = &name[MOTOR_NAMES[slot].len() + 1..];
                let m = &mut t.motors[slot];
                match field {
                    "ref_deg" => m.ref_rad = f()?.to_radians(),
                    "ref_vel_deg_s" => m.ref_vel_rad_s = f()?.to_radians(),
                    "meas_deg" => m.meas_rad = f()?.to_radians(),
                    "meas_vel_deg_s" => m.meas_vel_rad_s = f()?.to_radians(),
                    "e_deg" => m.e_rad = f()?.to_radians(),
                    "edot_deg_s" => m.edot_rad_s = f()?.to_radians(),
                    "kp_v_per_rad" => m.kp_v_per_rad = f()?,
                    "kd_v_per_rad_s" => m.kd_v_per_rad_s = f()?,
                    "u_v" => m.u_v = f()?,
                    "u_unsat_v" => m.u_unsat_v = f()?,
                    "u_ff_v" => m.u_ff_v = f()?,
                    "i2t_frac" => m.i2t_frac = f()?,
                    "current_limit_a" => m.current_limit_a = f()?,
                    "current_a" => m.current_a = f()?,
                    "status" => m.status = u()? as u32,
                    "fault" => m.fault = MotorFaultBits::from_bits_retain(u()? as u32),
                    _ => {}
                }
            } else if let Some(leg) = LEG_NAMES
                .iter()
                .position(|l| name.starts_with(&format!("{l}_")))
            {
                let field = &name[LEG_NAMES[leg].len() + 1..];
                let l = &mut t.legs[leg];
                match field {
                    "jacobian_condition" => l.jacobian_condition = f()?,
                    "fk_iterations" => l.fk_iterations = u()? as u32,
                    _ => {
                        for (i, a) in AXIS_NAMES.iter().enumerate() {
                            if let Some(rest) = field.strip_prefix(&format!("{a}_")) {
                                let x = f()?.to_radians();
                                match rest {
                                    "ref_deg" => l.pose_ref_rad[i] = x,
                                    "ref_rate_deg_s" => l.pose_ref_rate_rad_s[i] = x,
                                    "fk_deg" => l.pose_fk_rad[i] = x,
                                    _ => {}
                                }
                            }
                        }
                    }
                }
            }
        }
    }
    Ok(())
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
}
