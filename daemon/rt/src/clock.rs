//! `CLOCK_MONOTONIC` and the absolute period grid.
//!
//! Waiting is `clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME)` on an absolute grid
//! t0 + k·period: no drift, no spinning (a spinning SCHED_FIFO thread is throttled by the kernel),
//! and a late wake-up skips the slots it missed instead of running them in a burst.
//!
//! Processes that must share a phase (the daemon and motor-io: motor-io samples the drives
//! `motor_io.sample_lead_us` before the daemon wakes, docs/PROTOCOL.md §7) each build their grid
//! with [`Grid::aligned`]: slot times are `k·period + offset` on `CLOCK_MONOTONIC` itself, so
//! both agree on the phase without exchanging any message.

/// `CLOCK_MONOTONIC` now, ns (the clock of every hiprehab timestamp).
#[inline]
pub fn now_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: valid pointer; CLOCK_MONOTONIC always exists.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// Sleep until the absolute `CLOCK_MONOTONIC` time `t_ns` (retries on EINTR; returns at once if
/// `t_ns` has passed).
#[inline]
pub fn sleep_until_ns(t_ns: u64) {
    let ts = libc::timespec {
        tv_sec: (t_ns / 1_000_000_000) as libc::time_t,
        tv_nsec: (t_ns % 1_000_000_000) as libc::c_long,
    };
    loop {
        // SAFETY: valid timespec, null remainder (absolute sleep).
        let r = unsafe {
            libc::clock_nanosleep(
                libc::CLOCK_MONOTONIC,
                libc::TIMER_ABSTIME,
                &ts,
                std::ptr::null_mut(),
            )
        };
        if r != libc::EINTR {
            break;
        }
    }
}

/// The first time strictly after `after_ns` of the form `k·period_ns + offset_ns` (offset taken
/// modulo the period): the phase both [`Grid::aligned`] users agree on.
pub fn next_aligned_ns(period_ns: u64, offset_ns: u64, after_ns: u64) -> u64 {
    assert!(period_ns > 0, "grid period must be positive");
    let offset_ns = offset_ns % period_ns;
    // k·period + offset > after  ⇔  k > (after − offset) / period
    let k = if after_ns < offset_ns {
        0
    } else {
        (after_ns - offset_ns) / period_ns + 1
    };
    k * period_ns + offset_ns
}

/// The absolute period grid: slot k is due at t0 + k·period. A late wake-up skips the missed
/// slots (counted), it never runs them in a burst.
#[derive(Debug, Clone, Copy)]
pub struct Grid {
    t0_ns: u64,
    period_ns: u64,
    slot: u64,
}

/// One wake-up on the grid.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Wake {
    /// The slot this wake-up serves: the newest slot due at `woke_ns` (the one slept for, plus
    /// `missed`).
    pub slot: u64,
    /// When the wake-up was due: the time of the slot slept for (`woke_ns - scheduled_ns` is
    /// the wake-up latency, missed periods included).
    pub scheduled_ns: u64,
    /// Actual wake-up time, ns.
    pub woke_ns: u64,
    /// Slots skipped because the wake-up came later than one period (0 normally).
    pub missed: u64,
}

impl Grid {
    /// A grid whose slot 0 is at `t0_ns` (for a first wake-up one period from now:
    /// `Grid::new(now_ns() + period_ns, period_ns)`).
    pub fn new(t0_ns: u64, period_ns: u64) -> Self {
        assert!(period_ns > 0, "grid period must be positive");
        Self {
            t0_ns,
            period_ns,
            slot: 0,
        }
    }

    /// A grid on the phase `offset_ns` of `CLOCK_MONOTONIC`: slot times are `k·period_ns +
    /// offset_ns` (k an integer), slot 0 being the first such time strictly after `after_ns`.
    /// Two processes that use the same period see the same slot times, so an offset of
    /// `period_ns - lead_ns` wakes `lead_ns` before the grid of offset 0. `offset_ns` is taken
    /// modulo the period.
    pub fn aligned(period_ns: u64, offset_ns: u64, after_ns: u64) -> Self {
        Self::new(next_aligned_ns(period_ns, offset_ns, after_ns), period_ns)
    }

    /// Time of slot 0, ns.
    pub fn t0_ns(&self) -> u64 {
        self.t0_ns
    }

    /// Period, ns.
    pub fn period_ns(&self) -> u64 {
        self.period_ns
    }

    /// Scheduled time of the next slot.
    pub fn next_ns(&self) -> u64 {
        self.t0_ns + self.slot * self.period_ns
    }

    /// Account a wake-up at `woke_ns` for the current slot and move to the next due slot.
    pub fn account(&mut self, woke_ns: u64) -> Wake {
        let scheduled_ns = self.next_ns();
        let missed = woke_ns.saturating_sub(scheduled_ns) / self.period_ns;
        let slot = self.slot + missed;
        self.slot = slot + 1;
        Wake {
            slot,
            scheduled_ns,
            woke_ns,
            missed,
        }
    }

    /// Sleep until the next slot and account it.
    pub fn wait(&mut self) -> Wake {
        sleep_until_ns(self.next_ns());
        self.account(now_ns())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grid_skips_missed_slots_without_burst() {
        let mut g = Grid::new(1_000_000, 1_000_000);
        assert_eq!(
            (g.t0_ns(), g.period_ns(), g.next_ns()),
            (1_000_000, 1_000_000, 1_000_000)
        );
        let w = g.account(1_020_000);
        assert_eq!((w.slot, w.scheduled_ns, w.missed), (0, 1_000_000, 0));
        assert_eq!(g.next_ns(), 2_000_000);
        // A 4.5 ms stall: 4 slots missed, the next slot is the first one still in the future.
        let w = g.account(6_500_000);
        assert_eq!((w.slot, w.scheduled_ns, w.missed), (5, 2_000_000, 4));
        assert_eq!(g.next_ns(), 7_000_000);
        assert!(g.next_ns() > 6_500_000);
        // Early (or exactly on time): no slot missed.
        let w = g.account(6_900_000);
        assert_eq!((w.slot, w.missed), (6, 0));
    }

    #[test]
    fn aligned_grids_share_the_phase_of_the_clock() {
        const T: u64 = 1_000_000;
        // Strictly after: a time on the grid gives the next slot.
        assert_eq!(next_aligned_ns(T, 0, 5_000_000), 6_000_000);
        assert_eq!(next_aligned_ns(T, 0, 5_000_001), 6_000_000);
        assert_eq!(next_aligned_ns(T, 0, 0), T);
        assert_eq!(next_aligned_ns(T, 300_000, 0), 300_000);
        assert_eq!(next_aligned_ns(T, 300_000, 299_999), 300_000);
        assert_eq!(next_aligned_ns(T, 300_000, 300_000), 1_300_000);
        // The offset is taken modulo the period.
        assert_eq!(next_aligned_ns(T, T + 300_000, 5_400_000), 6_300_000);
        // Two processes starting at different times: the same slot times; a lead of 400 µs
        // (offset T − 400 µs) wakes 400 µs before each slot of the offset-0 grid.
        let lead = 400_000;
        let daemon = Grid::aligned(T, 0, 123_456_789);
        let io = Grid::aligned(T, T - lead, 987_654);
        assert_eq!(daemon.t0_ns() % T, 0);
        assert_eq!((io.t0_ns() + lead) % T, 0);
        let mut d = daemon;
        let mut m = io;
        for k in 0..5 {
            let dw = d.account(d.next_ns());
            // motor-io's slot that precedes the daemon's wake-up by exactly the lead
            while m.next_ns() + lead < dw.scheduled_ns {
                m.account(m.next_ns());
            }
            assert_eq!(m.next_ns() + lead, dw.scheduled_ns, "slot {k}");
        }
        // A huge clock value does not overflow.
        let t = u64::MAX / 2;
        let n = next_aligned_ns(T, 7, t);
        assert!(n > t && n - t <= T && n % T == 7);
    }

    #[test]
    fn sleeping_on_the_grid_advances_time() {
        let start = now_ns();
        let mut g = Grid::new(start + 1_000_000, 1_000_000);
        for _ in 0..20 {
            let w = g.wait();
            assert!(w.woke_ns >= w.scheduled_ns);
            assert!(w.woke_ns >= g.t0_ns() + w.slot * 1_000_000);
        }
        // Generous sanity bound only: at least 20 periods passed.
        assert!(now_ns() - start >= 20_000_000);
    }

    #[test]
    fn sleeping_until_the_past_returns_at_once() {
        let t = now_ns();
        sleep_until_ns(t.saturating_sub(1_000_000_000));
        sleep_until_ns(0);
        assert!(now_ns() - t < 1_000_000_000);
    }
}
