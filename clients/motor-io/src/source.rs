//! "The daemon is the only source": motor-io applies a [`hiprehab_shm::MotorCommand`] only if
//! its publisher is the daemon, judged by something a rogue process cannot claim by a name.
//!
//! The rule (checked every [`CHECK_PERIOD`] by a thread of its own, never on the loop thread):
//! the `motor_command` service has **exactly one publisher** (its static config is verified to
//! allow exactly one, [`hiprehab_shm::qos`]), and the process of that publisher's node (the pid
//! iceoryx2 encodes in every `UniqueNodeId`) is alive and **runs the daemon's executable**
//! ([`hiprehab_shm::peer`], the daemon's own watch of motor-io uses the same): the
//! kernel's `/proc/<pid>/exe` resolves to the daemon binary motor-io was given (`--daemon-exe`,
//! by default the `hiprehabd` next to motor-io's own executable). A process that merely calls
//! its node "hiprehabd", a planner or a test process with a publisher of its own, or any other
//! program never becomes the source. The loop compares each sample's header publisher id with
//! the authorised one ([`SourceGate::authorised`], a wait-free read of atomics); a sample from
//! any other publisher is counted and answered with zero output and does not feed the watchdog,
//! so with no daemon nothing moves, whatever arrives.
//!
//! What it does not cover (docs/SAFETY.md): a process that can write the domain's shared memory
//! directly can forge any header; that is what the closed domain (files owned by the service
//! user and group) is for.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use hiprehab_shm::iceoryx2::prelude::{
    ipc, CallbackProgression, PortFactory as _, SignalHandlingMode,
};
use hiprehab_shm::peer;
use hiprehab_shm::qos::MotorCommandService;

/// How often the source thread re-checks the publisher (a daemon that appears is authorised
/// within this time; one that goes is de-authorised within it, and its commands stop anyway).
pub const CHECK_PERIOD: Duration = Duration::from_millis(5);

/// iceoryx2 node name of motor-io's source-check thread.
pub const NODE_NAME: &str = "hiprehab-motor-io-source";

/// The authorised publisher id (`UniquePublisherId::value()`, 0 = none), shared between the
/// source thread (writer) and the loop (reader) as a sequence lock over two atomics: the reader
/// never blocks, it retries only while a write is under way (at most every [`CHECK_PERIOD`]).
#[derive(Debug, Default)]
pub struct SourceGate {
    seq: AtomicU64,
    hi: AtomicU64,
    lo: AtomicU64,
}

impl SourceGate {
    /// The publisher id whose samples are applied (0: none, every sample is refused).
    pub fn authorised(&self) -> u128 {
        loop {
            let s1 = self.seq.load(Ordering::Acquire);
            if s1 & 1 == 1 {
                core::hint::spin_loop();
                continue;
            }
            let hi = self.hi.load(Ordering::Acquire);
            let lo = self.lo.load(Ordering::Acquire);
            if self.seq.load(Ordering::Acquire) == s1 {
                return (u128::from(hi) << 64) | u128::from(lo);
            }
        }
    }

    /// Sets the authorised publisher id (only the source thread writes).
    pub fn set(&self, id: u128) {
        if self.authorised() == id {
            return;
        }
        self.seq.fetch_add(1, Ordering::AcqRel);
        self.hi.store((id >> 64) as u64, Ordering::Release);
        self.lo.store(id as u64, Ordering::Release);
        self.seq.fetch_add(1, Ordering::AcqRel);
    }
}

/// What one check found.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Verdict {
    /// No publisher on `motor_command`.
    NoPublisher,
    /// The daemon: its publisher id and pid.
    Daemon {
        /// `UniquePublisherId::value()`.
        publisher_id: u128,
        /// Its process.
        pid: i32,
    },
    /// A publisher whose process is not the daemon (or is gone, or not readable).
    NotDaemon {
        /// `UniquePublisherId::value()`.
        publisher_id: u128,
        /// Its process (`None` if the node id carries none).
        pid: Option<i32>,
        /// What `/proc/<pid>/exe` resolved to, or why it could not be read.
        exe: String,
    },
    /// More than one publisher (only possible on a service created with another QoS, which
    /// motor-io refuses at start; never authorised).
    TooMany(usize),
}

/// One check of `service` against the daemon executable `daemon_exe` (canonical path).
pub fn check(service: &MotorCommandService, daemon_exe: &Path) -> Verdict {
    let mut found = Vec::with_capacity(2);
    service.dynamic_config().list_publishers(|d| {
        found.push((d.publisher_id.value(), d.node_id));
        CallbackProgression::Continue
    });
    match found.as_slice() {
        [] => Verdict::NoPublisher,
        [(publisher_id, node_id)] => match peer::node_runs(node_id, daemon_exe) {
            Ok(pid) => Verdict::Daemon {
                publisher_id: *publisher_id,
                pid,
            },
            Err(not) => Verdict::NotDaemon {
                publisher_id: *publisher_id,
                pid: not.pid(),
                exe: not.exe_text(),
            },
        },
        many => Verdict::TooMany(many.len()),
    }
}

/// The daemon executable whose commands alone are applied: `path`, by default `hiprehabd` next
/// to this process' own executable, canonical.
pub fn daemon_exe(path: Option<&Path>) -> anyhow::Result<PathBuf> {
    peer::sibling_executable(
        path,
        "hiprehabd",
        "the daemon executable (whose commands alone are applied)",
    )
    .map_err(|e| anyhow::anyhow!("{e}: pass --daemon-exe"))
}

/// Starts the source thread: its own node and `motor_command` service handle, a check every
/// [`CHECK_PERIOD`] until `stop`, the verdict published in `gate`. Prints one line whenever the
/// verdict changes (never on the loop thread).
pub fn spawn(
    daemon_exe: PathBuf,
    gate: Arc<SourceGate>,
    stop: Arc<AtomicBool>,
) -> anyhow::Result<std::thread::JoinHandle<()>> {
    let config = hiprehab_shm::config_from_env()?;
    let (ready_tx, ready_rx) = std::sync::mpsc::channel::<Result<(), String>>();
    let handle = std::thread::Builder::new()
        .name("motor-io-source".into())
        .spawn(move || {
            crate::estop_input::block_in_this_thread();
            let opened = hiprehab_shm::create_node::<ipc::Service>(
                NODE_NAME,
                &config,
                SignalHandlingMode::Disabled,
            )
            .and_then(|node| hiprehab_shm::qos::open_command_service(&node).map(|s| (node, s)));
            let (_node, service) = match opened {
                Ok(v) => {
                    let _ = ready_tx.send(Ok(()));
                    v
                }
                Err(e) => {
                    let _ = ready_tx.send(Err(e.to_string()));
                    return;
                }
            };
            let mut last = None;
            while !stop.load(Ordering::SeqCst) {
                let verdict = check(&service, &daemon_exe);
                gate.set(match verdict {
                    Verdict::Daemon { publisher_id, .. } => publisher_id,
                    _ => 0,
                });
                if last.as_ref() != Some(&verdict) {
                    match &verdict {
                        Verdict::Daemon { pid, .. } => eprintln!(
                            "hiprehab-motor-io: commands from the daemon (pid {pid}, {}) are applied",
                            daemon_exe.display()
                        ),
                        Verdict::NotDaemon { pid, exe, .. } => eprintln!(
                            "hiprehab-motor-io: REFUSING motor commands: their publisher (pid {}) runs {exe}, \
                             not the daemon {} (no motor moves on them)",
                            pid.map_or("unknown".into(), |p| p.to_string()),
                            daemon_exe.display()
                        ),
                        Verdict::TooMany(n) => eprintln!(
                            "hiprehab-motor-io: REFUSING motor commands: {n} publishers on a single-publisher service"
                        ),
                        Verdict::NoPublisher if last.is_some() => {
                            eprintln!("hiprehab-motor-io: no motor-command publisher (daemon gone): zero output")
                        }
                        Verdict::NoPublisher => {}
                    }
                    last = Some(verdict);
                }
                std::thread::sleep(CHECK_PERIOD);
            }
            gate.set(0);
        })?;
    match ready_rx.recv() {
        Ok(Ok(())) => Ok(handle),
        Ok(Err(e)) => {
            let _ = handle.join();
            anyhow::bail!("source check: {e}")
        }
        Err(_) => anyhow::bail!("source check thread ended during start-up"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_gate_round_trips_a_128_bit_id() {
        let g = SourceGate::default();
        assert_eq!(g.authorised(), 0);
        let id = (0xdead_beef_u128 << 64) | 0x1234_5678_9abc_def0;
        g.set(id);
        assert_eq!(g.authorised(), id);
        g.set(0);
        assert_eq!(g.authorised(), 0);
    }
}
