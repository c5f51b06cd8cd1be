//! `CLOCK_MONOTONIC` and the absolute period grid.
//!
//! Waiting is `clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME)` on an absolute grid
//! t0 + k·period: no drift, no spinning (a spinning SCHED_FIFO thread is throttled by the kernel),
//! and a late wake-up skips the slots it missed instead of running them in a burst.

/// `CLOCK_MONOTONIC` now, ns (the clock of every hiprehab timestamp).
#[inline]
pub fn now_ns() -> u64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: valid pointer; CLOCK_MONOTONIC always exists.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// Sleep until the absolute `CLOCK_MONOTONIC` time `t_ns` (retries on EINTR; returns at once if
/// `t_ns` has passed).
#[inline]
pub fn sleep_until_ns(t_ns: u64) {
    let ts = libc::timespec { tv_sec: (t_ns / 1_000_000_000) as libc::time_t, tv_nsec: (t_ns % 1_000_000_000) as libc::c_long };
    loop {
        // SAFETY: valid timespec, null remainder (absolute sleep).
        let r = unsafe { libc::clock_nanosleep(libc::CLOCK_MONOTONIC, libc::TIMER_ABSTIME, &ts, std::ptr::null_mut()) };
        if r != libc::EINTR {
            break;
        }
    }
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
        Self { t0_ns, period_ns, slot: 0 }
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
        Wake { slot, scheduled_ns, woke_ns, missed }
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
        assert_eq!((g.t0_ns(), g.period_ns(), g.next_ns()), (1_000_000, 1_000_000, 1_000_000));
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
