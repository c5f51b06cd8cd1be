//! Pacing on an absolute `CLOCK_MONOTONIC` grid (as the daemon does, `daemon/hiprehabd/src/rt.rs`)
//! and SIGINT/SIGTERM as a flag.

use std::sync::atomic::{AtomicI32, Ordering};

pub use hiprehab_shm::monotonic_now_ns as now_ns;

/// Sleep until the absolute `CLOCK_MONOTONIC` time `t_ns` (retries on EINTR).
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
    /// Index of the slot woken for (t0 + slot·period).
    pub slot: u64,
    /// Actual wake-up time, ns.
    pub woke_ns: u64,
    /// Slots skipped because the wake-up came later than one period.
    pub missed: u64,
}

impl Grid {
    /// A grid whose slot 0 is at `t0_ns`.
    pub fn new(t0_ns: u64, period_ns: u64) -> Self {
        assert!(period_ns > 0);
        Self { t0_ns, period_ns, slot: 0 }
    }

    /// Time of slot 0, ns.
    pub fn t0_ns(&self) -> u64 {
        self.t0_ns
    }

    /// Scheduled time of the next slot.
    pub fn next_ns(&self) -> u64 {
        self.t0_ns + self.slot * self.period_ns
    }

    /// Account a wake-up at `woke_ns` for the current slot and move to the next due slot.
    pub fn account(&mut self, woke_ns: u64) -> Wake {
        let late = woke_ns.saturating_sub(self.next_ns());
        let missed = late / self.period_ns;
        let slot = self.slot + missed;
        self.slot = slot + 1;
        Wake { slot, woke_ns, missed }
    }

    /// Sleep until the next slot and account it.
    pub fn wait(&mut self) -> Wake {
        sleep_until_ns(self.next_ns());
        self.account(now_ns())
    }
}

static SIGNAL: AtomicI32 = AtomicI32::new(0);

extern "C" fn on_signal(sig: libc::c_int) {
    // Async-signal-safe: one atomic store.
    SIGNAL.store(sig, Ordering::SeqCst);
}

/// Install SIGINT and SIGTERM handlers that only record the signal ([`take_signal`]).
pub fn install_signal_handlers() -> std::io::Result<()> {
    for sig in [libc::SIGINT, libc::SIGTERM] {
        // SAFETY: a zeroed sigaction with a valid handler and an empty mask; the handler only
        // stores into an atomic.
        let rc = unsafe {
            let mut sa: libc::sigaction = std::mem::zeroed();
            sa.sa_sigaction = on_signal as extern "C" fn(libc::c_int) as usize;
            libc::sigemptyset(&mut sa.sa_mask);
            sa.sa_flags = 0;
            libc::sigaction(sig, &sa, std::ptr::null_mut())
        };
        if rc != 0 {
            return Err(std::io::Error::last_os_error());
        }
    }
    Ok(())
}

/// The signal received since the last call (SIGINT/SIGTERM number), if any.
pub fn take_signal() -> Option<i32> {
    match SIGNAL.swap(0, Ordering::SeqCst) {
        0 => None,
        s => Some(s),
    }
}

/// `SIGINT` / `SIGTERM` / the number.
pub fn signal_name(sig: i32) -> String {
    match sig {
        libc::SIGINT => "SIGINT".into(),
        libc::SIGTERM => "SIGTERM".into(),
        s => format!("signal {s}"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grid_skips_missed_slots_without_burst() {
        let mut g = Grid::new(1_000_000, 1_000_000);
        let w = g.account(1_020_000);
        assert_eq!((w.slot, w.missed), (0, 0));
        assert_eq!(g.next_ns(), 2_000_000);
        let w = g.account(6_500_000);
        assert_eq!((w.slot, w.missed), (5, 4));
        assert_eq!(g.next_ns(), 7_000_000);
    }

    #[test]
    fn sleeping_on_the_grid_advances_time() {
        let start = now_ns();
        let mut g = Grid::new(start + 1_000_000, 1_000_000);
        for _ in 0..20 {
            let w = g.wait();
            assert!(w.woke_ns >= g.t0_ns() + w.slot * 1_000_000);
        }
        assert!(now_ns() - start >= 20_000_000);
    }
}
