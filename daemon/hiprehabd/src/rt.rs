//! Real-time plumbing: memory locking, SCHED_FIFO, CPU pinning, the absolute 1 ms grid.
//!
//! Waiting is `clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME)` on an absolute grid
//! t0 + k·period: no drift, no spinning (a spinning SCHED_FIFO thread is throttled by the kernel).

use std::time::Duration;

/// Which real-time right is missing.
#[derive(Debug, thiserror::Error)]
pub enum RtError {
    /// mlockall failed.
    #[error("mlockall(MCL_CURRENT|MCL_FUTURE) failed: {0} (needs CAP_IPC_LOCK or RLIMIT_MEMLOCK=infinity; systemd: LimitMEMLOCK=infinity)")]
    MemLock(nix::Error),
    /// sched_setscheduler failed.
    #[error("SCHED_FIFO priority {priority} refused: {reason} (needs CAP_SYS_NICE or RLIMIT_RTPRIO ≥ {priority}; current RLIMIT_RTPRIO = {rlimit})")]
    Fifo { priority: u8, reason: String, rlimit: String },
    /// Pinning failed.
    #[error("cannot pin the thread to CPU {cpu} (this machine has {available} CPUs)")]
    Affinity { cpu: usize, available: usize },
}

/// Lock all current and future pages in RAM.
pub fn lock_memory() -> Result<(), RtError> {
    use nix::sys::mman::{mlockall, MlockAllFlags};
    mlockall(MlockAllFlags::MCL_CURRENT | MlockAllFlags::MCL_FUTURE).map_err(RtError::MemLock)
}

/// Touch `bytes` of stack so the real-time thread never page-faults on it.
#[inline(never)]
pub fn prefault_stack(bytes: usize) {
    const CHUNK: usize = 16 * 1024;
    fn touch(n: usize) {
        let mut buf = [0u8; CHUNK];
        std::hint::black_box(&mut buf);
        if n > CHUNK {
            touch(n - CHUNK);
        }
    }
    touch(bytes);
}

fn rtprio_limit() -> String {
    match nix::sys::resource::getrlimit(nix::sys::resource::Resource::RLIMIT_RTPRIO) {
        Ok((soft, _)) if soft == nix::sys::resource::RLIM_INFINITY => "unlimited".into(),
        Ok((soft, _)) => soft.to_string(),
        Err(e) => format!("unknown ({e})"),
    }
}

/// Make the calling thread SCHED_FIFO at `priority` (1..=99).
pub fn set_fifo(priority: u8) -> Result<(), RtError> {
    use thread_priority::{
        set_thread_priority_and_policy, thread_native_id, RealtimeThreadSchedulePolicy, ThreadPriority,
        ThreadPriorityValue, ThreadSchedulePolicy,
    };
    let value = ThreadPriorityValue::try_from(priority).map_err(|e| RtError::Fifo {
        priority,
        reason: format!("{e:?}"),
        rlimit: rtprio_limit(),
    })?;
    // For the real-time policies thread-priority passes a Crossplatform value through unchanged
    // (sched_priority = priority), checked against sched_get_priority_min/max.
    set_thread_priority_and_policy(
        thread_native_id(),
        ThreadPriority::Crossplatform(value),
        ThreadSchedulePolicy::Realtime(RealtimeThreadSchedulePolicy::Fifo),
    )
    .map_err(|e| RtError::Fifo { priority, reason: format!("{e:?}"), rlimit: rtprio_limit() })
}

/// Pin the calling thread to `cpu`.
pub fn pin_to_cpu(cpu: usize) -> Result<(), RtError> {
    let ids = core_affinity::get_core_ids().unwrap_or_default();
    let available = ids.len();
    match ids.into_iter().find(|c| c.id == cpu) {
        Some(id) if core_affinity::set_for_current(id) => Ok(()),
        _ => Err(RtError::Affinity { cpu, available }),
    }
}

/// CLOCK_MONOTONIC now, ns.
#[inline]
pub fn now_ns() -> u64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: valid pointer; CLOCK_MONOTONIC always exists.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// Sleep until the absolute CLOCK_MONOTONIC time `t_ns` (retries on EINTR).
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

/// The absolute period grid: cycle k is due at t0 + k·period. A late wake-up skips the missed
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
    /// Scheduled time of this slot, ns.
    pub scheduled_ns: u64,
    /// Actual wake-up time, ns.
    pub woke_ns: u64,
    /// Slots skipped because the wake-up came later than one period (0 normally).
    pub missed: u64,
}

impl Grid {
    /// A grid starting one period after `now_ns`.
    pub fn new(now_ns: u64, period: Duration) -> Self {
        let period_ns = period.as_nanos() as u64;
        Self { t0_ns: now_ns + period_ns, period_ns, slot: 0 }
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
        let scheduled = self.next_ns();
        let late = woke_ns.saturating_sub(scheduled);
        let missed = late / self.period_ns;
        self.slot += 1 + missed;
        Wake { scheduled_ns: scheduled, woke_ns, missed }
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
        let mut g = Grid::new(0, Duration::from_millis(1));
        assert_eq!(g.next_ns(), 1_000_000);
        let w = g.account(1_020_000);
        assert_eq!((w.scheduled_ns, w.missed), (1_000_000, 0));
        assert_eq!(g.next_ns(), 2_000_000);
        // A 4.5 ms stall: 4 slots missed, the next slot is the first one still in the future.
        let w = g.account(6_500_000);
        assert_eq!(w.missed, 4);
        assert_eq!(g.next_ns(), 7_000_000);
        assert!(g.next_ns() > 6_500_000);
    }

    #[test]
    fn sleeping_on_the_grid_advances_time() {
        let mut g = Grid::new(now_ns(), Duration::from_millis(1));
        let start = now_ns();
        for _ in 0..20 {
            let w = g.wait();
            assert!(w.woke_ns >= w.scheduled_ns);
        }
        // Generous sanity bound only: at least 20 periods passed.
        assert!(now_ns() - start >= 19_000_000);
    }
}
