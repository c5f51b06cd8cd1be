//! Wire integers ↔ SI values: the one place where the bus's fixed-point
//! fields become volts, amperes and multi-turn encoder counts, for both ends
//! of a link (`motor-io` as master, the emulator as drive).
//!
//! | wire field | type | SI | conversion |
//! |------------|------|----|------------|
//! | `voltage_mv` | i16 | V | `mv / 1000`; V → mV rounds to nearest and saturates at ±32.767 V |
//! | `current_ma` | i16 | A | `ma / 1000`; A → mA rounds to nearest and saturates at ±32.767 A |
//! | `encoder_counts` | i32 | counts (i64) | the wire carries the low 32 bits ([`counts_to_wire`]); [`CountUnwrap`] restores the multi-turn count |
//!
//! Counts ↔ radians is not here: it needs the gear ratio and the encoder
//! resolution, and lives with the plant model (`hiprehab_core::plant::
//! counts_to_joint_rad` / `joint_rad_to_counts`); `motor-io` composes both
//! in its own `units` module.
//!
//! NaN maps to 0 everywhere; nothing here panics.

/// Milliamps or millivolts per unit.
const MILLI: f64 = 1000.0;

/// Round half away from zero and saturate to `i16` (`no_std`: no
/// `f64::round`). NaN → 0.
fn round_saturating_i16(x: f64) -> i16 {
    if x.is_nan() {
        return 0;
    }
    let r = if x >= 0.0 { x + 0.5 } else { x - 0.5 };
    // `as` truncates towards zero and saturates at the i16 bounds.
    r as i16
}

/// Volts → wire millivolts, rounded to nearest, saturated to ±32 767 mV.
/// Returns the value and whether it saturated.
pub fn volts_to_mv(volts: f64) -> (i16, bool) {
    let mv = volts * MILLI;
    let saturated =
        !(mv.is_nan() || (mv >= f64::from(i16::MIN) - 0.5 && mv < f64::from(i16::MAX) + 0.5));
    (round_saturating_i16(mv), saturated)
}

/// Wire millivolts → volts.
pub fn mv_to_volts(mv: i16) -> f64 {
    f64::from(mv) / MILLI
}

/// Amperes → wire milliamps, rounded to nearest, saturated to ±32 767 mA.
pub fn amps_to_ma(amps: f64) -> i16 {
    round_saturating_i16(amps * MILLI)
}

/// Wire milliamps → amperes.
pub fn ma_to_amps(ma: i16) -> f64 {
    f64::from(ma) / MILLI
}

/// The low 32 bits of a multi-turn count, as sent on the wire (wrapping).
pub const fn counts_to_wire(counts: i64) -> i32 {
    counts as i32
}

/// Restores the multi-turn `i64` count from the wrapping `i32` wire value of
/// consecutive samples: each sample is taken as the one nearest to the
/// previous (exact while the encoder moves less than 2³¹ counts between two
/// samples: 2684 joint turns at 800 000 counts per turn). The first sample is
/// taken as is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct CountUnwrap {
    last: Option<i64>,
}

impl CountUnwrap {
    /// An unwrapper that has seen nothing.
    pub const fn new() -> Self {
        Self { last: None }
    }

    /// The multi-turn count of wire value `wire`.
    pub fn unwrap(&mut self, wire: i32) -> i64 {
        let next = match self.last {
            None => i64::from(wire),
            Some(last) => {
                let delta = wire.wrapping_sub(counts_to_wire(last));
                last.wrapping_add(i64::from(delta))
            }
        };
        self.last = Some(next);
        next
    }

    /// The last multi-turn count, `None` before the first sample.
    pub const fn last(&self) -> Option<i64> {
        self.last
    }

    /// Forget the history (e.g. after a drive reset re-referenced its
    /// encoder).
    pub fn reset(&mut self) {
        self.last = None;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn millivolts() {
        assert_eq!(volts_to_mv(1.0), (1000, false));
        assert_eq!(volts_to_mv(-1.0), (-1000, false));
        assert_eq!(volts_to_mv(0.0004), (0, false));
        assert_eq!(volts_to_mv(0.0005), (1, false));
        assert_eq!(volts_to_mv(-0.0005), (-1, false));
        assert_eq!(volts_to_mv(-0.0015), (-2, false));
        assert_eq!(volts_to_mv(24.0), (24_000, false));
        assert_eq!(volts_to_mv(32.767), (32_767, false));
        assert_eq!(volts_to_mv(-32.768), (-32_768, false));
        assert_eq!(volts_to_mv(33.0), (32_767, true));
        assert_eq!(volts_to_mv(-40.0), (-32_768, true));
        assert_eq!(volts_to_mv(f64::INFINITY), (32_767, true));
        assert_eq!(volts_to_mv(f64::NEG_INFINITY), (-32_768, true));
        assert_eq!(volts_to_mv(f64::NAN), (0, false));
        assert_eq!(mv_to_volts(-1500), -1.5);
        assert_eq!(mv_to_volts(i16::MAX), 32.767);
        for mv in [i16::MIN, -12_345, -1, 0, 1, 999, 24_000, i16::MAX] {
            assert_eq!(volts_to_mv(mv_to_volts(mv)), (mv, false));
        }
    }

    #[test]
    fn milliamps() {
        assert_eq!(amps_to_ma(1.5), 1500);
        assert_eq!(amps_to_ma(-0.2), -200);
        assert_eq!(amps_to_ma(0.00049), 0);
        assert_eq!(amps_to_ma(100.0), i16::MAX);
        assert_eq!(amps_to_ma(-100.0), i16::MIN);
        assert_eq!(amps_to_ma(f64::NAN), 0);
        assert_eq!(ma_to_amps(-250), -0.25);
        for ma in [i16::MIN, -4600, 0, 200, 4600, i16::MAX] {
            assert_eq!(amps_to_ma(ma_to_amps(ma)), ma);
        }
    }

    #[test]
    fn counts_unwrap_across_the_i32_wrap() {
        let mut u = CountUnwrap::new();
        assert_eq!(u.last(), None);
        assert_eq!(u.unwrap(100), 100);
        assert_eq!(u.unwrap(-50), -50);
        let big = i64::from(i32::MAX) - 10;
        let mut u = CountUnwrap::new();
        assert_eq!(u.unwrap(counts_to_wire(big)), big);
        // +20 counts crosses the i32 boundary on the wire.
        assert_eq!(u.unwrap(counts_to_wire(big + 20)), big + 20);
        assert_eq!(
            u.unwrap(counts_to_wire(big + 20 + 3_000_000_000)),
            big + 20 + 3_000_000_000 - (1 << 32)
        );
        let mut u = CountUnwrap::new();
        let mut c: i64 = -5;
        u.unwrap(counts_to_wire(c));
        for _ in 0..10_000 {
            c -= 700_000; // far more than one i32 range in total
            assert_eq!(u.unwrap(counts_to_wire(c)), c);
        }
        u.reset();
        assert_eq!(u.unwrap(7), 7);
    }
}
