//! Real-time set-up of the motor-io thread: `mlockall`, CPU pinning, `SCHED_FIFO`.
//!
//! Every step is attempted; what fails is collected as an [`RtProblem`] that names the missing
//! right, so `--rt require` can refuse with that message and `--rt degrade` can print it once.
//! The thread never spins: it blocks on the command event, so `SCHED_FIFO` does not run into the
//! kernel's RT throttling (`sched_rt_runtime_us` 950000 of 1000000).

use core::fmt;

/// What to do when a real-time right is missing.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum RtPolicy {
    /// Refuse to start (production: the robot must not run on a best-effort thread).
    Require,
    /// Print one loud warning to stderr and run without what is missing (development, CI).
    Degrade,
}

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
        /// The error of `pthread_setschedparam`.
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
                 (cpuset/taskset); choose one of them with --cpu"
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

    /// One-line description for the start-up message.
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

/// Touches `STACK_PREFAULT_BYTES` of stack so the pages the loop will use are resident (and,
/// after `mlockall`, locked) before the first cycle.
#[inline(never)]
fn prefault_stack() {
    const STACK_PREFAULT_BYTES: usize = 256 * 1024;
    let mut buf = [0u8; STACK_PREFAULT_BYTES];
    for i in (0..STACK_PREFAULT_BYTES).step_by(4096) {
        buf[i] = 1;
    }
    std::hint::black_box(&mut buf);
}

/// Locks memory, pins the calling thread to `cpu` and makes it `SCHED_FIFO` at `priority`, in
/// that order (pinned before it becomes real-time). Call on the loop thread, after every other
/// thread (the signal handler's) was started, so only this thread is real-time.
pub fn setup_realtime(cpu: usize, priority: u8) -> RtSetup {
    let mut setup = RtSetup::default();

    // SAFETY: plain system call without pointers.
    if unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) } == 0 {
        setup.memory_locked = true;
    } else {
        let errno = std::io::Error::last_os_error().raw_os_error().unwrap_or(0);
        setup.problems.push(RtProblem::MemoryLock {
            errno,
            memlock_limit: soft_limit(libc::RLIMIT_MEMLOCK),
        });
    }
    prefault_stack();

    let allowed: Vec<usize> = core_affinity::get_core_ids()
        .unwrap_or_default()
        .into_iter()
        .map(|c| c.id)
        .collect();
    if allowed.contains(&cpu) && core_affinity::set_for_current(core_affinity::CoreId { id: cpu }) {
        setup.cpu = Some(cpu);
    } else {
        setup.problems.push(RtProblem::Affinity { cpu, allowed });
    }

    use thread_priority::{
        set_thread_priority_and_policy, thread_native_id, RealtimeThreadSchedulePolicy,
        ThreadPriority, ThreadPriorityValue, ThreadSchedulePolicy,
    };
    let result = ThreadPriorityValue::try_from(priority)
        .map_err(|e| e.to_string())
        .and_then(|value| {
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
        });
    match result {
        Ok(()) => setup.fifo_priority = Some(priority),
        Err(error) => setup.problems.push(RtProblem::Scheduler {
            priority,
            error,
            rtprio_limit: soft_limit(libc::RLIMIT_RTPRIO),
        }),
    }
    setup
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
        assert!(m.contains("RLIMIT_MEMLOCK") && m.contains("65536"), "{m}");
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
}
