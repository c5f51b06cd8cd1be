//! Bus-load budgets: does a motor configuration fit in one control cycle?
//!
//! Both checks compare the worst-case traffic of one cycle with what the link
//! carries in one cycle and refuse loads above `max_load` (by default
//! [`DEFAULT_MAX_LOAD`] = 70 %, leaving room for EMCY, NMT, retransmissions
//! and jitter). A bus with two legs is checked as two separate buses.
//!
//! **CAN** (classic 2.0A, 11-bit id): a frame with `s` data bytes has
//! `47 + 8 s` bits without stuffing (SOF, id, RTR, IDE, r0, DLC, data, CRC,
//! CRC delimiter, ACK slot and delimiter, EOF, 3-bit intermission). The
//! `34 + 8 s` bits from SOF to the CRC are subject to stuffing, at worst one
//! stuff bit per 4 bits after the first, so the worst case is
//! `47 + 8 s + ⌊(34 + 8 s − 1) / 4⌋` (Davis et al., "Controller Area Network
//! (CAN) schedulability analysis: refuted, revisited and revised", 2007):
//! 55 bits for DLC 0, 65 for DLC 1, 135 for DLC 8 (111 unstuffed).
//!
//! Per cycle the protocol sends one command frame per three motors (RPDO1,
//! DLC 8: 135 bits), one SYNC (DLC 0: 55 bits) and, per motor, one TPDO1
//! (DLC 8: 135 bits), one TPDO2 (DLC 8) every [`TPDO2_EVERY_N_CYCLES`] cycles
//! and one heartbeat (DLC 1) every [`HEARTBEAT_PERIOD_MS`]: 601 bits per
//! 1 ms cycle for one leg (3 motors), 60.1 % of 1 Mbit/s, within the 70 %
//! limit; two legs need one bus each. The SYNC's answers must moreover reach
//! the master within the sample lead ([`check_can_sample_lead`]).
//!
//! **Serial** (8N1, 10 bits per byte): per cycle one command frame and one
//! sample request out, one feedback frame back (the answer to the request;
//! commands are not answered), each COBS encoded (+1 byte) with a delimiter
//! (+1 byte). All three are added up, so they fit in one cycle even on a
//! half-duplex RS-485 link. The request and its answer must moreover fit in
//! the sample lead ([`check_serial_sample_lead`]).
//!
//! [`TPDO2_EVERY_N_CYCLES`]: crate::can::TPDO2_EVERY_N_CYCLES
//! [`HEARTBEAT_PERIOD_MS`]: crate::can::HEARTBEAT_PERIOD_MS

use core::fmt;

use crate::can::{COMMAND_SLOTS, HEARTBEAT_PERIOD_MS, RPDO1_DLC, SYNC_DLC, TPDO2_EVERY_N_CYCLES};
use crate::fmt_util::{BitRate, Millis, Num, Percent};
use crate::serial::{
    command_body_len, feedback_body_len, sample_body_len, wire_len, SERIAL_MAX_MOTORS,
};

/// Default load limit: 70 % of the link's capacity.
pub const DEFAULT_MAX_LOAD: f64 = 0.70;
/// UART bits per byte with 8N1 framing (start, 8 data, stop).
pub const UART_BITS_PER_BYTE: u32 = 10;
/// Highest classic CAN bit rate.
pub const CAN_MAX_BITRATE_BPS: u32 = 1_000_000;

/// Common UART rates, used to suggest a rate in error messages.
const STANDARD_BAUD: [u32; 14] = [
    9_600, 19_200, 38_400, 57_600, 115_200, 230_400, 460_800, 500_000, 921_600, 1_000_000,
    1_500_000, 2_000_000, 3_000_000, 4_000_000,
];

/// Bits of a classic CAN 2.0A data frame with `dlc` data bytes, before bit
/// stuffing: `47 + 8 · dlc` (DLC above 8 means 8 bytes).
pub const fn classic_frame_bits_unstuffed(dlc: u8) -> u32 {
    let s = if dlc > 8 { 8 } else { dlc as u32 };
    47 + 8 * s
}

/// Worst-case bits of a classic CAN 2.0A data frame with `dlc` data bytes,
/// maximal bit stuffing and the 3-bit intermission included:
/// `47 + 8 · dlc + ⌊(34 + 8 · dlc − 1) / 4⌋` (135 for DLC 8).
pub const fn classic_frame_bits_worst_case(dlc: u8) -> u32 {
    let s = if dlc > 8 { 8 } else { dlc as u32 };
    47 + 8 * s + (34 + 8 * s - 1) / 4
}

/// Load (fraction of capacity, 1.0 = saturated) of sending one frame per
/// entry of `frame_dlcs` every `period_s` on a bus of `bitrate_bps`, worst-case
/// stuffing. `f64::INFINITY` if the capacity is zero or not finite.
pub fn can_bus_load(bitrate_bps: u32, frame_dlcs: &[u8], period_s: f64) -> f64 {
    let bits = frame_dlcs
        .iter()
        .map(|&dlc| u64::from(classic_frame_bits_worst_case(dlc)))
        .fold(0u64, u64::saturating_add);
    let capacity = f64::from(bitrate_bps) * period_s;
    if capacity.is_finite() && capacity > 0.0 {
        bits as f64 / capacity
    } else {
        f64::INFINITY
    }
}

/// A configuration that fits.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BusLoad {
    /// Worst-case traffic of one cycle, bits (fractional: periodic frames
    /// slower than the cycle are averaged over their period).
    pub bits_per_cycle: f64,
    /// What the link carries in one cycle, bits.
    pub capacity_bits_per_cycle: f64,
    /// `bits_per_cycle / capacity_bits_per_cycle`.
    pub load: f64,
}

/// A CAN configuration that does not fit; its `Display` says why and what
/// would.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CanOverBudget {
    /// Motors on the bus.
    pub motors: usize,
    /// Bus bit rate.
    pub bitrate_bps: u32,
    /// Control cycle.
    pub period_s: f64,
    /// Worst-case traffic of one cycle.
    pub bits_per_cycle: f64,
    /// Resulting load.
    pub load: f64,
    /// Limit it exceeds.
    pub max_load: f64,
    /// Most motors one bus carries at this rate and cycle.
    pub max_motors_per_bus: usize,
    /// Shortest cycle at which these motors fit on one bus, if any does.
    pub min_period_s: Option<f64>,
}

/// A serial configuration that does not fit; its `Display` says why and what
/// would.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SerialOverBudget {
    /// Motors on the link.
    pub motors: usize,
    /// Link rate.
    pub baud: u32,
    /// Control cycle.
    pub period_s: f64,
    /// Command frame on the wire, bytes.
    pub command_bytes: usize,
    /// Sample request on the wire, bytes.
    pub request_bytes: usize,
    /// Feedback frame on the wire, bytes.
    pub feedback_bytes: usize,
    /// `(command_bytes + request_bytes + feedback_bytes) · 10`.
    pub bits_per_cycle: f64,
    /// Resulting load.
    pub load: f64,
    /// Limit it exceeds.
    pub max_load: f64,
    /// Lowest rate at which it fits.
    pub min_baud: u64,
    /// Shortest cycle at which it fits at this rate.
    pub min_period_s: f64,
}

/// Why a budget check failed.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum BudgetError {
    /// A parameter is out of range.
    #[error("invalid budget parameter: {reason}")]
    InvalidInput {
        /// What is wrong.
        reason: &'static str,
    },
    /// CAN traffic exceeds the limit.
    #[error("{0}")]
    CanOverBudget(CanOverBudget),
    /// Serial traffic exceeds the limit.
    #[error("{0}")]
    SerialOverBudget(SerialOverBudget),
}

const CAN_DATA_FRAME_BITS: f64 = classic_frame_bits_worst_case(8) as f64;
const CAN_COMMAND_BITS: f64 = classic_frame_bits_worst_case(RPDO1_DLC) as f64;
const CAN_SYNC_BITS: f64 = classic_frame_bits_worst_case(SYNC_DLC) as f64;
const CAN_HEARTBEAT_BITS: f64 = classic_frame_bits_worst_case(1) as f64;
const HEARTBEAT_PERIOD_S: f64 = HEARTBEAT_PERIOD_MS as f64 / 1000.0;

/// Command frames per cycle of a bus with `motors` motors (one per three).
const fn can_command_frames(motors: usize) -> usize {
    motors.div_ceil(COMMAND_SLOTS)
}

/// Bits that occur once per cycle on a bus of `motors` motors: the command
/// frames, the SYNC, every motor's TPDO1 and its averaged TPDO2.
fn can_cycle_bits(motors: usize) -> f64 {
    can_command_frames(motors) as f64 * CAN_COMMAND_BITS
        + CAN_SYNC_BITS
        + motors as f64 * (CAN_DATA_FRAME_BITS + CAN_DATA_FRAME_BITS / TPDO2_EVERY_N_CYCLES as f64)
}

/// Per motor, bits per second that do not depend on the cycle (heartbeat).
const fn can_bits_per_s_per_motor() -> f64 {
    CAN_HEARTBEAT_BITS / HEARTBEAT_PERIOD_S
}

/// Worst-case traffic of one cycle `period_s` on a bus of `motors` motors, bits.
fn can_bits_per_cycle(motors: usize, period_s: f64) -> f64 {
    can_cycle_bits(motors) + motors as f64 * can_bits_per_s_per_motor() * period_s
}

fn validate(period_s: f64, max_load: f64) -> Result<(), BudgetError> {
    if !(period_s.is_finite() && period_s > 0.0) {
        return Err(BudgetError::InvalidInput {
            reason: "period_s must be finite and > 0",
        });
    }
    if !(max_load.is_finite() && max_load > 0.0 && max_load <= 1.0) {
        return Err(BudgetError::InvalidInput {
            reason: "max_load must be in (0, 1]",
        });
    }
    Ok(())
}

/// `x` rounded up to an integer, saturating.
fn ceil_u64(x: f64) -> u64 {
    if x.is_nan() || x <= 0.0 {
        return 0;
    }
    let t = x as u64;
    if (t as f64) < x {
        t.saturating_add(1)
    } else {
        t
    }
}

/// Check one CAN bus carrying `motors` drives at `bitrate_bps` with one
/// command per motor every `period_s`, against `max_load` (use
/// [`DEFAULT_MAX_LOAD`]). Check each bus separately when the motors are split
/// over several buses.
pub fn check_can_budget(
    bitrate_bps: u32,
    motors: usize,
    period_s: f64,
    max_load: f64,
) -> Result<BusLoad, BudgetError> {
    if bitrate_bps == 0 || bitrate_bps > CAN_MAX_BITRATE_BPS {
        return Err(BudgetError::InvalidInput {
            reason: "classic CAN bit rate must be in 1..=1000000 bit/s",
        });
    }
    if !(1..=127).contains(&motors) {
        return Err(BudgetError::InvalidInput {
            reason: "a CAN bus carries 1..=127 motors",
        });
    }
    validate(period_s, max_load)?;
    let bits_per_cycle = can_bits_per_cycle(motors, period_s);
    let capacity = f64::from(bitrate_bps) * period_s;
    let load = bits_per_cycle / capacity;
    if load <= max_load {
        return Ok(BusLoad {
            bits_per_cycle,
            capacity_bits_per_cycle: capacity,
            load,
        });
    }
    // F(n) + n · H · p ≤ L · B · p  ⇔  p ≥ F(n) / (L · B − n · H)
    let denominator =
        max_load * f64::from(bitrate_bps) - motors as f64 * can_bits_per_s_per_motor();
    let min_period_s = (denominator > 0.0).then(|| can_cycle_bits(motors) / denominator);
    let max_motors_per_bus = (1..=127usize)
        .take_while(|&n| can_bits_per_cycle(n, period_s) <= max_load * capacity)
        .last()
        .unwrap_or(0);
    Err(BudgetError::CanOverBudget(CanOverBudget {
        motors,
        bitrate_bps,
        period_s,
        bits_per_cycle,
        load,
        max_load,
        max_motors_per_bus,
        min_period_s,
    }))
}

/// Worst-case time from the start of a SYNC on a bus of `motors` motors at
/// `bitrate_bps` until the last TPDO1 answering it is received, ns: the
/// worst-case response time of the lowest-priority TPDO1 (Tindell's
/// analysis, every bit stuffed): blocked by one lower-priority frame already
/// on the wire (135 bits: a heartbeat, a TPDO2 or a late command), then the
/// SYNC and every motor's TPDO1 (the drives' turnaround not included).
pub fn can_sample_window_ns(bitrate_bps: u32, motors: usize) -> u64 {
    let bits = CAN_DATA_FRAME_BITS + CAN_SYNC_BITS + motors as f64 * CAN_DATA_FRAME_BITS;
    ceil_u64(bits * 1e9 / f64::from(bitrate_bps.max(1)))
}

/// A sample lead too short for the SYNC's answers on a CAN bus; its
/// `Display` says why and what would fit.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error(
    "sample lead {lead_us} µs is too short: after the SYNC, the last of {motors} TPDO1 answers can take {window_us} µs at {bitrate_bps} bit/s (worst case: one 135-bit frame already on the wire, the 55-bit SYNC, {motors} × 135-bit TPDO1, every bit stuffed): use a lead of at least {window_us} µs"
)]
pub struct CanSampleLeadTooShort {
    /// The lead asked for, µs.
    pub lead_us: u32,
    /// [`can_sample_window_ns`], µs (rounded up).
    pub window_us: u64,
    /// Bus bit rate.
    pub bitrate_bps: u32,
    /// Motors on the bus.
    pub motors: usize,
}

/// Check that every answer to the SYNC reaches the master within `lead_us`
/// in the worst case ([`can_sample_window_ns`]): motor-io sends the SYNC
/// `lead_us` before the daemon's wake-up and publishes the answers before it.
/// No further margin: the window already is the bus's worst case.
pub fn check_can_sample_lead(
    bitrate_bps: u32,
    motors: usize,
    lead_us: u32,
) -> Result<(), CanSampleLeadTooShort> {
    let window_ns = can_sample_window_ns(bitrate_bps, motors);
    if u64::from(lead_us) * 1000 >= window_ns {
        return Ok(());
    }
    Err(CanSampleLeadTooShort {
        lead_us,
        window_us: window_ns.div_ceil(1000),
        bitrate_bps,
        motors,
    })
}

/// Check one serial link carrying `motors` (1..=6) at `baud` with one command,
/// one sample request and one feedback frame every `period_s`, against
/// `max_load` (use [`DEFAULT_MAX_LOAD`]).
pub fn check_serial_budget(
    baud: u32,
    motors: usize,
    period_s: f64,
    max_load: f64,
) -> Result<BusLoad, BudgetError> {
    if baud == 0 {
        return Err(BudgetError::InvalidInput {
            reason: "baud must be > 0",
        });
    }
    if !(1..=SERIAL_MAX_MOTORS).contains(&motors) {
        return Err(BudgetError::InvalidInput {
            reason: "a serial link carries 1..=6 motors",
        });
    }
    validate(period_s, max_load)?;
    let command_bytes = wire_len(command_body_len(motors));
    let request_bytes = wire_len(sample_body_len());
    let feedback_bytes = wire_len(feedback_body_len(motors));
    let bits_per_cycle =
        ((command_bytes + request_bytes + feedback_bytes) as u32 * UART_BITS_PER_BYTE) as f64;
    let capacity = f64::from(baud) * period_s;
    let load = bits_per_cycle / capacity;
    if load <= max_load {
        return Ok(BusLoad {
            bits_per_cycle,
            capacity_bits_per_cycle: capacity,
            load,
        });
    }
    Err(BudgetError::SerialOverBudget(SerialOverBudget {
        motors,
        baud,
        period_s,
        command_bytes,
        request_bytes,
        feedback_bytes,
        bits_per_cycle,
        load,
        max_load,
        min_baud: ceil_u64(bits_per_cycle / (max_load * period_s)),
        min_period_s: bits_per_cycle / (max_load * f64::from(baud)),
    }))
}

/// Time on the wire of one sample exchange of a serial link of `motors`
/// motors at `baud`: the sample request out, its feedback frame back, ns
/// (the drive side's turnaround not included).
pub fn serial_sample_exchange_ns(baud: u32, motors: usize) -> u64 {
    let bytes = wire_len(sample_body_len()) + wire_len(feedback_body_len(motors));
    let bits = bytes as u64 * u64::from(UART_BITS_PER_BYTE);
    (bits * 1_000_000_000).div_ceil(u64::from(baud.max(1)))
}

/// A sample lead too short for the link; its `Display` says why and what
/// would fit.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error(
    "sample lead {lead_us} µs is too short: the sample request and its feedback take {exchange_us} µs \
     on the wire at {baud} baud ({motors} motors), which must be at most 70 % of the lead: \
     use a lead of at least {min_lead_us} µs or a faster link"
)]
pub struct SampleLeadTooShort {
    /// The lead asked for, µs.
    pub lead_us: u32,
    /// Wire time of one exchange, µs (rounded up).
    pub exchange_us: u64,
    /// Link rate.
    pub baud: u32,
    /// Motors on the link.
    pub motors: usize,
    /// Shortest lead that fits, µs.
    pub min_lead_us: u64,
}

/// Check that a serial sample exchange ([`serial_sample_exchange_ns`]) fits
/// in `lead_us` with the margin of [`DEFAULT_MAX_LOAD`]: motor-io sends the
/// request `lead_us` before the daemon's wake-up and the answer must be
/// published before it, the rest of the lead being the drive side's
/// turnaround and motor-io's own scheduling.
pub fn check_serial_sample_lead(
    baud: u32,
    motors: usize,
    lead_us: u32,
) -> Result<(), SampleLeadTooShort> {
    let exchange_ns = serial_sample_exchange_ns(baud, motors);
    let min_lead_ns = ceil_u64(exchange_ns as f64 / DEFAULT_MAX_LOAD);
    if u64::from(lead_us) * 1000 >= min_lead_ns {
        return Ok(());
    }
    Err(SampleLeadTooShort {
        lead_us,
        exchange_us: exchange_ns.div_ceil(1000),
        baud,
        motors,
        min_lead_us: min_lead_ns.div_ceil(1000),
    })
}

impl fmt::Display for CanOverBudget {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let heartbeats_per_cycle = self.period_s / HEARTBEAT_PERIOD_S;
        write!(
            f,
            "{} motor{} need{} {} × {} command + {} SYNC + {} × ({} TPDO1 + {}/{} TPDO2 + {} × {} heartbeat) \
             = {} bits per {} cycle = {} of {} (worst-case bit stuffing), limit {}: ",
            self.motors,
            if self.motors == 1 { "" } else { "s" },
            if self.motors == 1 { "s" } else { "" },
            can_command_frames(self.motors),
            CAN_COMMAND_BITS,
            CAN_SYNC_BITS,
            self.motors,
            CAN_DATA_FRAME_BITS,
            CAN_DATA_FRAME_BITS,
            TPDO2_EVERY_N_CYCLES,
            CAN_HEARTBEAT_BITS,
            Num(heartbeats_per_cycle, 4),
            Num(self.bits_per_cycle, 2),
            Millis(self.period_s),
            Percent(self.load),
            BitRate(self.bitrate_bps),
            Percent(self.max_load),
        )?;
        if self.max_motors_per_bus == 0 {
            write!(f, "not even one motor fits on a bus at this cycle")?;
        } else {
            let buses = self.motors.div_ceil(self.max_motors_per_bus);
            write!(
                f,
                "at most {} motor{} fit{} on one bus at this cycle, use {} buses",
                self.max_motors_per_bus,
                if self.max_motors_per_bus == 1 {
                    ""
                } else {
                    "s"
                },
                if self.max_motors_per_bus == 1 {
                    "s"
                } else {
                    ""
                },
                buses,
            )?;
            // The robot's six motors split into two buses of three.
            if self.motors == 6 && buses == 2 {
                write!(f, " (one per leg)")?;
            }
        }
        if let Some(p) = self.min_period_s {
            write!(f, ", or a cycle of at least {}", Millis(p))?;
        }
        Ok(())
    }
}

impl fmt::Display for SerialOverBudget {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{} motor{} need{} {} B command + {} B sample request + {} B feedback = {} B × {} bit (8N1) \
             = {} bits per {} cycle = {} of {} baud, limit {}: use at least {} baud",
            self.motors,
            if self.motors == 1 { "" } else { "s" },
            if self.motors == 1 { "s" } else { "" },
            self.command_bytes,
            self.request_bytes,
            self.feedback_bytes,
            self.command_bytes + self.request_bytes + self.feedback_bytes,
            UART_BITS_PER_BYTE,
            Num(self.bits_per_cycle, 0),
            Millis(self.period_s),
            Percent(self.load),
            self.baud,
            Percent(self.max_load),
            self.min_baud,
        )?;
        if let Some(std) = STANDARD_BAUD
            .iter()
            .find(|&&b| u64::from(b) >= self.min_baud)
        {
            write!(f, " (e.g. {std})")?;
        }
        write!(f, ", or a cycle of at least {}", Millis(self.min_period_s))
    }
}

/// The cyclic traffic of one CiA 402 bus (docs/PROTOCOL.md §9.6), per control cycle, worst-case
/// stuffing: the SYNC (55 bits), one [`LegRpdo`](crate::cia402::LegRpdo) per three drives
/// (DLC 8: 135), per drive one TPDO1 (DLC 8: 135) every SYNC and one TPDO2 (DLC 6: 115) every
/// [`TPDO2_EVERY_N_SYNCS`](crate::cia402::TPDO2_EVERY_N_SYNCS)th, and the heartbeats (DLC 1: 65)
/// of every drive and of the master, each every `heartbeat_period_s`.
pub fn cia402_bits_per_cycle(drives: usize, period_s: f64, heartbeat_period_s: f64) -> f64 {
    use crate::cia402::{LEG_RPDO_DLC, LEG_SLOTS, TPDO1_DLC, TPDO2_DLC, TPDO2_EVERY_N_SYNCS};
    let rpdos = drives.div_ceil(LEG_SLOTS) as f64;
    let hb_per_cycle = if heartbeat_period_s > 0.0 {
        period_s / heartbeat_period_s
    } else {
        f64::INFINITY
    };
    CAN_SYNC_BITS
        + rpdos * f64::from(classic_frame_bits_worst_case(LEG_RPDO_DLC))
        + drives as f64
            * (f64::from(classic_frame_bits_worst_case(TPDO1_DLC))
                + f64::from(classic_frame_bits_worst_case(TPDO2_DLC))
                    / f64::from(TPDO2_EVERY_N_SYNCS))
        + (drives as f64 + 1.0) * CAN_HEARTBEAT_BITS * hb_per_cycle
}

/// A CiA 402 bus over its budget; the `Display` gives the arithmetic.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
#[error(
    "CiA 402 bus of {drives} drives at {bitrate_bps} bit/s, cycle {period_us} µs: {bits_per_cycle:.1} worst-case bits per cycle (SYNC 55 + leg RPDO 135 per 3 drives + {drives} × (TPDO1 135 + TPDO2 115 / 10) + heartbeats) = {load_percent:.1} % of the bus, above the {max_percent:.0} % limit"
)]
pub struct Cia402OverBudget {
    /// Drives on the bus.
    pub drives: usize,
    /// Bit rate.
    pub bitrate_bps: u32,
    /// Cycle, µs.
    pub period_us: f64,
    /// [`cia402_bits_per_cycle`].
    pub bits_per_cycle: f64,
    /// Load, %.
    pub load_percent: f64,
    /// Limit, %.
    pub max_percent: f64,
}

/// Check one CiA 402 bus of `drives` at `bitrate_bps` and cycle `period_s` against `max_load`
/// ([`DEFAULT_MAX_LOAD`]): one leg (3 drives) at 1 kHz and 1 Mbit/s with 100 ms heartbeats is
/// 632.1 bits per cycle, 63.2 %.
pub fn check_cia402_budget(
    bitrate_bps: u32,
    drives: usize,
    period_s: f64,
    heartbeat_period_s: f64,
    max_load: f64,
) -> Result<BusLoad, Cia402OverBudget> {
    let bits_per_cycle = cia402_bits_per_cycle(drives, period_s, heartbeat_period_s);
    let capacity = f64::from(bitrate_bps) * period_s;
    let load = if capacity > 0.0 && capacity.is_finite() {
        bits_per_cycle / capacity
    } else {
        f64::INFINITY
    };
    if load <= max_load && max_load <= 1.0 {
        return Ok(BusLoad {
            bits_per_cycle,
            capacity_bits_per_cycle: capacity,
            load,
        });
    }
    Err(Cia402OverBudget {
        drives,
        bitrate_bps,
        period_us: period_s * 1e6,
        bits_per_cycle,
        load_percent: load * 100.0,
        max_percent: max_load * 100.0,
    })
}
