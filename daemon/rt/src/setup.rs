//! Real-time set-up of a thread: `mlockall`, CPU pinning, `SCHED_FIFO`, a pre-faulted stack.
//!
//! Each step is a function returning an [`RtProblem`] that names the missing right, so a process
//! can refuse with that message (policy "require") or print it once and run degraded
//! ("degrade"). [`setup_realtime`] runs the steps asked for in the right order and collects what
//! failed; [`apply_realtime`], the one set-up of every process, adds the policy.

use core::fmt;

/// One real-time step that failed, with the right that is missing.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum RtProblem {
    /// `mlockall(MCL_CURRENT | MCL_FUTURE)` failed.
    MemoryLock {
        /// errno.
        errno: i32,
        /// Soft `RLIMIT_MEMLOCK`, bytes (`None` = unlimited).
        memlock_limit: Option<u64>,
    },
    /// Pinning to the CPU failed.
    Affinity {
        /// The CPU asked for.
        cpu: usize,
        /// CPUs this process may run on.
        allowed: Vec<usize>,
    },
    /// `SCHED_FIFO` with the priority was refused.
    Scheduler {
        /// The priority asked for.
        priority: u8,
        /// The error of `pthread_setschedparam` (or the invalid priority).
        error: String,
        /// Soft `RLIMIT_RTPRIO` (`None` = unlimited).
        rtprio_limit: Option<u64>,
    },
}

fn limit_text(limit: Option<u64>) -> String {
    limit.map_or_else(|| "unlimited".to_owned(), |v| v.to_string())
}

impl fmt::Display for RtProblem {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            RtProblem::MemoryLock { errno, memlock_limit } => write!(
                f,
                "mlockall(MCL_CURRENT|MCL_FUTURE) failed ({}): needs CAP_IPC_LOCK or an RLIMIT_MEMLOCK \
                 large enough for the whole process (now {} bytes; `ulimit -l unlimited`, systemd \
                 LimitMEMLOCK=infinity)",
                std::io::Error::from_raw_os_error(*errno),
                limit_text(*memlock_limit)
            ),
            RtProblem::Affinity { cpu, allowed } => write!(
                f,
                "pinning to CPU {cpu} failed: this process may only run on CPUs {allowed:?} \
                 (cpuset/taskset); choose one of them"
            ),
            RtProblem::Scheduler { priority, error, rtprio_limit } => write!(
                f,
                "SCHED_FIFO priority {priority} refused ({error}): needs CAP_SYS_NICE or \
                 RLIMIT_RTPRIO >= {priority} (now {}; `ulimit -r {priority}`, systemd \
                 LimitRTPRIO={priority})",
                limit_text(*rtprio_limit)
            ),
        }
    }
}

impl std::error::Error for RtProblem {}

#[cfg(all(target_os = "linux", target_env = "gnu"))]
type RlimitResource = libc::__rlimit_resource_t;
#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
type RlimitResource = libc::c_int;

fn soft_limit(resource: RlimitResource) -> Option<u64> {
    let mut lim = libc::rlimit {
        rlim_cur: 0,
        rlim_max: 0,
    };
    // SAFETY: `lim` is a valid, writable rlimit.
    let rc = unsafe { libc::getrlimit(resource, &mut lim) };
    if rc != 0 || lim.rlim_cur == libc::RLIM_INFINITY {
        None
    } else {
        Some(lim.rlim_cur)
    }
}

/// Lock all current and future pages of the process in RAM. Call after the shared memory is
/// mapped, so `MCL_CURRENT` locks it too.
pub fn lock_memory() -> Result<(), RtProblem> {
    // SAFETY: plain system call without pointers.
    if unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) } == 0 {
        Ok(())
    } else {
        let errno = std::io::Error::last_os_error().raw_os_error().unwrap_or(0);
        Err(RtProblem::MemoryLock {
            errno,
            memlock_limit: soft_limit(libc::RLIMIT_MEMLOCK),
        })
    }
}

/// Pin the calling thread to `cpu`.
pub fn pin_to_cpu(cpu: usize) -> Result<(), RtProblem> {
    let allowed: Vec<usize> = core_affinity::get_core_ids()
        .unwrap_or_default()
        .into_iter()
        .map(|c| c.id)
        .collect();
    if allowed.contains(&cpu) && core_affinity::set_for_current(core_affinity::CoreId { id: cpu }) {
        Ok(())
    } else {
        Err(RtProblem::Affinity { cpu, allowed })
    }
}

/// Make the calling thread `SCHED_FIFO` at `priority` (1..=99).
pub fn set_fifo(priority: u8) -> Result<(), RtProblem> {
    use thread_priority::{
        set_thread_priority_and_policy, thread_native_id, RealtimeThreadSchedulePolicy,
        ThreadPriority, ThreadPriorityValue, ThreadSchedulePolicy,
    };
    ThreadPriorityValue::try_from(priority)
        .map_err(|e| e.to_string())
        .and_then(|value| {
            // For the real-time policies thread-priority passes a Crossplatform value through
            // unchanged (sched_priority = priority), checked against sched_get_priority_min/max.
            set_thread_priority_and_policy(
                thread_native_id(),
                ThreadPriority::Crossplatform(value),
                ThreadSchedulePolicy::Realtime(RealtimeThreadSchedulePolicy::Fifo),
            )
            .map_err(|e| match e {
                thread_priority::Error::OS(errno) => {
                    std::io::Error::from_raw_os_error(errno).to_string()
                }
                other => other.to_string(),
            })
        })
        .map_err(|error| RtProblem::Scheduler {
            priority,
            error,
            rtprio_limit: soft_limit(libc::RLIMIT_RTPRIO),
        })
}

/// Touch `bytes` of the calling thread's stack, so the pages the loop will use are resident (and,
/// after `mlockall`, locked) before the first cycle. `bytes` must fit the thread's stack.
#[inline(never)]
pub fn prefault_stack(bytes: usize) {
    const CHUNK: usize = 16 * 1024;
    #[inline(never)]
    fn touch(n: usize) {
        let mut buf = [0u8; CHUNK];
        for i in (0..CHUNK).step_by(4096) {
            // SAFETY: in bounds of a local array.
            unsafe { core::ptr::write_volatile(buf.as_mut_ptr().add(i), 1) };
        }
        if n > CHUNK {
            touch(n - CHUNK);
        }
        // After the recursion, so the frame stays alive (no tail call reusing it).
        std::hint::black_box(&mut buf);
    }
    touch(bytes);
}

/// Stack pre-faulted by [`setup_realtime`].
pub const SETUP_STACK_PREFAULT_BYTES: usize = 256 * 1024;

/// What [`setup_realtime`] achieved.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct RtSetup {
    /// All memory locked.
    pub memory_locked: bool,
    /// The CPU the thread is pinned to.
    pub cpu: Option<usize>,
    /// The `SCHED_FIFO` priority in force.
    pub fifo_priority: Option<u8>,
    /// What failed.
    pub problems: Vec<RtProblem>,
}

impl RtSetup {
    /// `true` when every step succeeded.
    pub fn is_complete(&self) -> bool {
        self.problems.is_empty()
    }

    /// One-line description for the start-up message, e.g.
    /// `SCHED_FIFO 70, CPU 0, memory locked` or `SCHED_OTHER, unpinned, memory NOT locked (DEGRADED)`.
    pub fn summary(&self) -> String {
        let sched = self
            .fifo_priority
            .map_or_else(|| "SCHED_OTHER".to_owned(), |p| format!("SCHED_FIFO {p}"));
        let cpu = self
            .cpu
            .map_or_else(|| "unpinned".to_owned(), |c| format!("CPU {c}"));
        let mem = if self.memory_locked {
            "memory locked"
        } else {
            "memory NOT locked"
        };
        let degraded = if self.is_complete() {
            ""
        } else {
            " (DEGRADED)"
        };
        format!("{sched}, {cpu}, {mem}{degraded}")
    }
}

/// Locks memory and pre-faults [`SETUP_STACK_PREFAULT_BYTES`] of stack, pins the calling thread
/// to `cpu` and makes it `SCHED_FIFO` at `priority`, in that order (pinned before it becomes
/// real-time), each step only when asked for: memory and stack with a `priority`, pinning with a
/// `cpu`. Every step asked for is attempted, failures are collected. Call on the loop thread,
/// after every other thread was started (threads inherit the policy) and the shared memory is
/// mapped.
pub fn setup_realtime(cpu: Option<usize>, priority: Option<u8>) -> RtSetup {
    let mut setup = RtSetup::default();
    if priority.is_some() {
        match lock_memory() {
            Ok(()) => setup.memory_locked = true,
            Err(p) => setup.problems.push(p),
        }
        prefault_stack(SETUP_STACK_PREFAULT_BYTES);
    }
    if let Some(cpu) = cpu {
        match pin_to_cpu(cpu) {
            Ok(()) => setup.cpu = Some(cpu),
            Err(p) => setup.problems.push(p),
        }
    }
    if let Some(priority) = priority {
        match set_fifo(priority) {
            Ok(()) => setup.fifo_priority = Some(priority),
            Err(p) => setup.problems.push(p),
        }
    }
    setup
}

/// The one real-time set-up of a process: [`setup_realtime`], then the policy (`require`: the
/// `RtPolicy` of `hiprehab_core::config`, `--rt`). A failed step refuses with `require` (the
/// `Err` names every missing right); without it, one warning on stderr prefixed with `process`,
/// and the process runs degraded.
pub fn apply_realtime(
    process: &str,
    cpu: Option<usize>,
    priority: Option<u8>,
    require: bool,
) -> Result<RtSetup, String> {
    let setup = setup_realtime(cpu, priority);
    if setup.is_complete() {
        return Ok(setup);
    }
    let problems: Vec<String> = setup.problems.iter().map(ToString::to_string).collect();
    let problems = problems.join("; ");
    if require {
        return Err(format!(
            "real-time set-up failed (--rt require): {problems}; grant the missing rights or run with --rt degrade"
        ));
    }
    eprintln!(
        "{process}: WARNING: running DEGRADED, WITHOUT real-time guarantees, NOT FOR USE WITH A PATIENT: {problems}"
    );
    Ok(setup)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn problems_name_the_missing_right() {
        let m = RtProblem::MemoryLock {
            errno: libc::ENOMEM,
            memlock_limit: Some(65536),
        }
        .to_string();
        assert!(
            m.contains("CAP_IPC_LOCK") && m.contains("RLIMIT_MEMLOCK") && m.contains("65536"),
            "{m}"
        );
        let s = RtProblem::Scheduler {
            priority: 70,
            error: "Operation not permitted".into(),
            rtprio_limit: Some(0),
        }
        .to_string();
        assert!(
            s.contains("CAP_SYS_NICE") && s.contains("RLIMIT_RTPRIO") && s.contains("70"),
            "{s}"
        );
        let a = RtProblem::Affinity {
            cpu: 7,
            allowed: vec![0, 1],
        }
        .to_string();
        assert!(a.contains("CPU 7") && a.contains("[0, 1]"), "{a}");
    }

    #[test]
    fn impossible_requests_are_reported_not_panicked() {
        let Err(RtProblem::Affinity { cpu, allowed }) = pin_to_cpu(100_000) else {
            panic!("CPU 100000 accepted")
        };
        assert_eq!(cpu, 100_000);
        assert!(!allowed.is_empty());
        // 0 is no SCHED_FIFO priority, whatever the rights.
        assert!(matches!(
            set_fifo(0),
            Err(RtProblem::Scheduler { priority: 0, .. })
        ));
        let s = RtSetup {
            problems: vec![RtProblem::Affinity { cpu, allowed }],
            ..RtSetup::default()
        };
        assert!(!s.is_complete());
        assert_eq!(
            s.summary(),
            "SCHED_OTHER, unpinned, memory NOT locked (DEGRADED)"
        );
    }

    #[test]
    fn the_policy_refuses_or_degrades_on_a_failed_step() {
        let e = apply_realtime("t", Some(100_000), None, true).unwrap_err();
        assert!(
            e.contains("CPU 100000") && e.contains("--rt degrade"),
            "{e}"
        );
        let s = apply_realtime("t", Some(100_000), None, false).unwrap();
        assert_eq!(s.problems.len(), 1);
        assert_eq!(
            (s.cpu, s.fifo_priority, s.memory_locked),
            (None, None, false)
        );
        let none = apply_realtime("t", None, None, true).unwrap();
        assert!(none.is_complete(), "nothing asked, nothing failed");
    }

    #[test]
    fn prefaulting_the_stack_returns() {
        prefault_stack(256 * 1024);
        prefault_stack(0);
    }
}
