//! Streaming a checked plan to `hiprehabd` as [`PoseSetpoint`]s, supervised by its
//! [`Telemetry`].
//!
//! 1. Open the telemetry subscriber and the setpoint publisher (a second planner is refused
//!    here: the service admits one publisher).
//! 2. Wait until the daemon is `Enabled` and its reference at rest (`--wait-enabled-s`).
//! 3. Read each leg's current pose: the daemon's reference `pose_ref_rad` while Enabled (the
//!    pose it checks the first setpoint against; the FK pose at enable), else `pose_fk_rad`.
//! 4. Build the plan with the approach move from there, check it, refuse on any violation.
//! 5. Publish one setpoint per slot of an absolute `clock_nanosleep(TIMER_ABSTIME)` grid;
//!    sequence numbers continue after the daemon's last accepted one (1 on a fresh daemon).
//! 6. Supervise the stream. When it has gone stale — our own gap between two setpoints above
//!    [`STALL_FRACTION_OF_HOLD`] × `daemon.setpoint_hold_s` (this process stalled), a rejection
//!    counted by the daemon, or its accepted sequence not following ours — stop sending, wait
//!    until the daemon's stream is surely over (hold + [`REENTRY_MARGIN_S`] of silence) and its
//!    reference at rest, then **re-enter**: a new stream from the reference (sequence continued)
//!    along [`Plan::reentry`]: re-approach to where the plan's clock paused, the clock ramped up,
//!    the rest of the session. The session clock is *paused* by the stall: the plan resumes at
//!    the last setpoint sent before it, so no part of the session is skipped; it just ends later.
//!    Re-approaches are counted in the exit summary. [`MAX_FAILED_ENTRIES`] streams in a row of
//!    which the daemon accepted nothing end the run (exit 5).
//! 7. Stop on: the end of the plan (exit 0); SIGINT/SIGTERM → [`StopRamp`] (min-jerk stop along
//!    the path, ≥ 0.5 s) then exit (at once while re-entering: the robot is coming to rest); the
//!    daemon leaving Enabled, telemetry lost, or repeated failure to re-enter → stop at once and
//!    report why (the daemon holds and stops).

use std::io::{IsTerminal, Write};
use std::sync::Arc;

use hiprehab_core::config::Config;
use hiprehab_core::kinematics::Leg;
use hiprehab_shm::codes::join_names;
use hiprehab_shm::iceoryx2::port::publisher::PublisherCreateError;
use hiprehab_shm::iceoryx2::prelude::*;
use hiprehab_shm::qos::{HiPublisher, HiSubscriber};
use hiprehab_shm::{
    active_motor_slots, fault_names, qos, PoseSetpoint, ShmError, State, Telemetry, MAX_LEGS,
};

use crate::check::{Checker, Violation};
use crate::plan::{Plan, SegmentKind, StopRamp};
use crate::session::Session;
use crate::signal;
use hiprehab_rt::{self as rt, Grid};

/// iceoryx2 node name of the planner; [`Streamer::open_named`] appends `:<session name>`, which
/// names the logger's recording of the session (hiprehab_log::sessions, docs/RECORDINGS.md).
pub const NODE_NAME: &str = "hiprehab-planner";
/// Telemetry older than this while streaming means the daemon is gone, s.
pub const TELEMETRY_TIMEOUT_S: f64 = 0.5;
/// Without `--wait-enabled`, how long to look for telemetry before streaming, s.
pub const TELEMETRY_PROBE_S: f64 = 0.3;
/// The daemon's reference counts as at rest below this rate, deg/s.
pub const REST_RATE_DEG_S: f64 = 0.5;
/// Subscriber buffer for telemetry (the daemon publishes at 1 kHz; we drain every slot).
pub const TELEMETRY_BUFFER: usize = 64;
/// A gap between two of our setpoints longer than this fraction of `daemon.setpoint_hold_s` may
/// have ended the stream at the daemon (its cycles see the gap a little longer or shorter than
/// we do): the planner re-enters instead of resuming on the trajectory.
pub const STALL_FRACTION_OF_HOLD: f64 = 0.8;
/// Silence beyond `daemon.setpoint_hold_s` before a re-entry, so the daemon's stream is surely
/// stale when the new one starts (the daemon receives a sample up to a cycle or two late), s.
pub const REENTRY_MARGIN_S: f64 = 0.02;
/// How long past hold + `daemon.setpoint_stop_s` a re-entry waits for the reference to be at
/// rest before giving up, s.
pub const REENTRY_REST_TIMEOUT_S: f64 = 3.0;
/// Streams in a row of which the daemon accepted nothing before the planner gives up (exit 5).
pub const MAX_FAILED_ENTRIES: u32 = 3;

/// A stall being recovered from: silent since, and where the plan's clock paused.
struct Stall {
    silent_since_ns: u64,
    paused_at_s: f64,
}

/// Exit codes of `hiprehab-planner`.
pub mod exit_code {
    /// Session completed.
    pub const OK: i32 = 0;
    /// Runtime failure (iceoryx2, I/O).
    pub const RUNTIME: i32 = 1;
    /// Invalid input, or the trajectory violates a limit (nothing was published).
    pub const REFUSED: i32 = 2;
    /// Another process already publishes setpoints.
    pub const BUSY: i32 = 3;
    /// The daemon did not become Enabled within the wait.
    pub const NOT_ENABLED: i32 = 4;
    /// The daemon left Enabled, stopped publishing telemetry, or did not accept the setpoints.
    pub const DAEMON: i32 = 5;
    /// Stopped by SIGINT (after the smooth stop).
    pub const SIGINT: i32 = 130;
    /// Stopped by SIGTERM (after the smooth stop).
    pub const SIGTERM: i32 = 143;
}

/// Options of one run.
#[derive(Debug, Clone, PartialEq)]
pub struct RunOptions {
    /// Setpoint rate, Hz.
    pub rate_hz: f64,
    /// Wait up to this long for the daemon to be Enabled; `None`: stream at once.
    pub wait_enabled_s: Option<f64>,
    /// Prepend the approach move from the robot's current pose.
    pub approach: bool,
    /// Live `\r` status line (stdout is a terminal); otherwise one line per exercise.
    pub live: bool,
}

impl Default for RunOptions {
    fn default() -> Self {
        Self {
            rate_hz: 1000.0,
            wait_enabled_s: Some(30.0),
            approach: true,
            live: std::io::stdout().is_terminal(),
        }
    }
}

/// Why a run ended without completing the session.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// The plan violates a limit.
    #[error("{0}")]
    Refused(Box<Violation>),
    /// The configuration or the robot's state does not allow the session.
    #[error("{0}")]
    Invalid(String),
    /// Another setpoint publisher exists.
    #[error("another process already publishes on {service} (another hiprehab-planner, an external planner or the CLI; the service admits one publisher) in iceoryx2 domain prefix {prefix:?}, root {root:?}: stop it first")]
    Busy {
        /// Service name.
        service: &'static str,
        /// Domain prefix.
        prefix: String,
        /// Domain root.
        root: String,
    },
    /// Timed out waiting for Enabled.
    #[error("hiprehabd not Enabled after {waited_s} s ({status}); enable it (`hiprehab enable`) or pass a longer --wait-enabled-s")]
    NotEnabled {
        /// Seconds waited.
        waited_s: f64,
        /// Last seen state, or "no telemetry".
        status: String,
    },
    /// The daemon left Enabled.
    #[error("hiprehabd left Enabled at t = {t_s:.3} s ({segment}): state {state}, faults {faults}; streaming stopped (the daemon holds the robot)")]
    LeftEnabled {
        /// Plan time, s.
        t_s: f64,
        /// Segment label.
        segment: String,
        /// New state.
        state: String,
        /// Latched fault names.
        faults: String,
    },
    /// Telemetry stopped.
    #[error("no telemetry from hiprehabd for {TELEMETRY_TIMEOUT_S} s at t = {t_s:.3} s ({segment}): is it still running? streaming stopped")]
    TelemetryLost {
        /// Plan time, s.
        t_s: f64,
        /// Segment label.
        segment: String,
    },
    /// The daemon does not take our setpoints.
    #[error("hiprehabd is not accepting the setpoints at t = {t_s:.3} s ({segment}): its last accepted sequence is {accepted}, ours {sent}, it rejected {rejected} since we started, nothing of {entries} stream(s) in a row, each started at its reference at rest (typical causes: a sequence number not above its last accepted one, a pose or rate outside the limits, a configuration other than the daemon's); streaming stopped")]
    NotAccepted {
        /// Plan time, s.
        t_s: f64,
        /// Segment label.
        segment: String,
        /// Daemon's last accepted sequence.
        accepted: u64,
        /// Our last sequence.
        sent: u64,
        /// Rejections counted by the daemon since our start.
        rejected: u64,
        /// Streams in a row of which nothing was accepted.
        entries: u32,
    },
    /// A re-entry after a stall was impossible.
    #[error("re-entry after a stall failed at t = {t_s:.3} s ({segment}): {reason}; streaming stopped (the daemon holds the robot)")]
    Reentry {
        /// Plan time where the plan's clock paused, s.
        t_s: f64,
        /// Segment label.
        segment: String,
        /// Why.
        reason: String,
    },
    /// iceoryx2 or I/O failure.
    #[error("{0}")]
    Runtime(String),
}

impl From<Violation> for RunError {
    fn from(v: Violation) -> Self {
        RunError::Refused(Box::new(v))
    }
}

impl RunError {
    /// The process exit code for this error.
    pub fn exit_code(&self) -> i32 {
        match self {
            RunError::Refused(_) | RunError::Invalid(_) => exit_code::REFUSED,
            RunError::Busy { .. } => exit_code::BUSY,
            RunError::NotEnabled { .. } => exit_code::NOT_ENABLED,
            RunError::LeftEnabled { .. }
            | RunError::TelemetryLost { .. }
            | RunError::NotAccepted { .. }
            | RunError::Reentry { .. } => exit_code::DAEMON,
            RunError::Runtime(_) => exit_code::RUNTIME,
        }
    }
}

fn rt_err(what: &str) -> impl Fn(ShmError) -> RunError + '_ {
    move |e| RunError::Runtime(format!("{what}: {e}"))
}

/// How a run ended successfully.
#[derive(Debug, Clone, PartialEq)]
pub struct RunReport {
    /// Setpoints published.
    pub setpoints: u64,
    /// First and last sequence number used.
    pub sequences: (u64, u64),
    /// Plan time reached, s.
    pub plan_time_s: f64,
    /// Plan duration, s.
    pub plan_duration_s: f64,
    /// Peak motor tracking error seen in telemetry, deg (`None` without telemetry).
    pub peak_tracking_error_deg: Option<f64>,
    /// Setpoints the daemon rejected while we streamed (`None` without telemetry).
    pub rejected_by_daemon: Option<u64>,
    /// Grid slots missed (late wake-ups).
    pub missed_slots: u64,
    /// Re-entries after a stall (the stream went stale, the robot was brought back onto the
    /// plan; docs/SETPOINT_API.md §7).
    pub reapproaches: u32,
    /// Longest time without an accepted stream before a re-entry, s.
    pub longest_stall_s: f64,
    /// Stopped by this signal (after the smooth stop, or at once on a second signal).
    pub signal: Option<i32>,
}

impl RunReport {
    /// Exit code: 0, or 130/143 when stopped by a signal.
    pub fn exit_code(&self) -> i32 {
        match self.signal {
            None => exit_code::OK,
            Some(s) if s == libc::SIGTERM => exit_code::SIGTERM,
            Some(_) => exit_code::SIGINT,
        }
    }
}

/// The newest telemetry and what happened since the stream started.
struct TelemetryWatch {
    latest: Option<Telemetry>,
    last_rx_ns: u64,
    seen_enabled: bool,
    departed: Option<Telemetry>,
    peak_error_rad: f64,
}

impl TelemetryWatch {
    fn new() -> Self {
        Self {
            latest: None,
            last_rx_ns: 0,
            seen_enabled: false,
            departed: None,
            peak_error_rad: 0.0,
        }
    }

    /// Takes every sample the transport received; returns how many arrived.
    fn drain(&mut self, transport: &dyn Transport) -> Result<usize, RunError> {
        let mut n = 0;
        transport.receive(&mut |t: Telemetry| {
            self.last_rx_ns = rt::now_ns();
            let enabled = t.state == State::Enabled.as_u8();
            if enabled {
                self.seen_enabled = true;
            } else if self.seen_enabled && self.departed.is_none() {
                self.departed = Some(t);
            }
            self.latest = Some(t);
            n += 1;
        })?;
        Ok(n)
    }

    fn tracking_error_rad(&self) -> Option<f64> {
        let t = self.latest.as_ref()?;
        Some(
            active_motor_slots(t.leg_mask)
                .map(|s| t.motors[s].e_rad.abs())
                .fold(0.0, f64::max),
        )
    }
}

fn state_text(t: &Telemetry) -> (String, String) {
    let state = t
        .state()
        .map(|s| s.as_str().to_owned())
        .unwrap_or_else(|| format!("unknown({})", t.state));
    (state, join_names(fault_names(t.fault_bits)))
}

/// How a [`Streamer`] reaches hiprehabd: its telemetry in, our setpoints out. The streamer's
/// checks, pacing and supervision are the same over every transport.
///
/// * [`Iox2Transport`]: iceoryx2 zero-copy samples on this machine (the default);
/// * `remote::ZenohTransport` (the crate's `zenoh` feature): through `hiprehab-bridge` from
///   another computer (docs/BRIDGE.md §3).
pub trait Transport {
    /// Hand every telemetry sample received since the last call to `f`, oldest first. The
    /// sample's `setpoint_sequence` must be comparable with the sequences passed to
    /// [`Transport::send`] (the daemon's own when the setpoints reach it unchanged).
    fn receive(&self, f: &mut dyn FnMut(Telemetry)) -> Result<(), RunError>;
    /// Publish one setpoint (its sequence our numbering, its timestamp this machine's
    /// CLOCK_MONOTONIC now).
    fn send(&self, sp: &PoseSetpoint) -> Result<(), RunError>;
    /// Before anything else of a run: a transport that cannot deliver setpoints refuses here,
    /// before the daemon is waited for.
    fn begin(&self, _out: &mut dyn Write) -> Result<(), RunError> {
        Ok(())
    }
    /// After a run, however it ended: what the transport saw (for example setpoints refused on
    /// the way).
    fn end(&self, _out: &mut dyn Write) {}
}

/// The local transport: iceoryx2 samples in the domain of `$HIPREHAB_IOX2_PREFIX` /
/// `$HIPREHAB_IOX2_ROOT`; the telemetry subscriber and the (single) setpoint publisher.
pub struct Iox2Transport {
    node: Node<ipc::Service>,
    publisher: HiPublisher<PoseSetpoint>,
    telemetry: HiSubscriber<Telemetry>,
}

impl Iox2Transport {
    /// Join the domain as node `node_name`, subscribe to telemetry and create the setpoint
    /// publisher (a second one is refused: [`RunError::Busy`]).
    pub fn open(node_name: &str) -> Result<Self, RunError> {
        let config = hiprehab_shm::config_from_env().map_err(rt_err("iceoryx2 configuration"))?;
        // A crashed planner would otherwise still hold the single publisher slot.
        let _ = hiprehab_shm::cleanup_dead_nodes::<ipc::Service>(&config);
        let node = hiprehab_shm::create_node::<ipc::Service>(
            node_name,
            &config,
            SignalHandlingMode::Disabled,
        )
        .map_err(rt_err("creating the node"))?;
        let tel_service = qos::open_telemetry_service(&node).map_err(rt_err("telemetry"))?;
        let telemetry = qos::subscriber(&tel_service, Some(TELEMETRY_BUFFER))
            .map_err(rt_err("telemetry subscriber"))?;
        let sp_service = qos::open_setpoint_service(&node).map_err(rt_err("setpoint service"))?;
        let publisher = match qos::publisher(&sp_service, &qos::POSE_SETPOINT) {
            Ok(p) => p,
            Err(ShmError::Publisher(PublisherCreateError::ExceedsMaxSupportedPublishers)) => {
                return Err(RunError::Busy {
                    service: hiprehab_shm::SERVICE_POSE_SETPOINT,
                    prefix: config.global.prefix.to_string(),
                    root: config.global.root_path().to_string(),
                })
            }
            Err(e) => return Err(RunError::Runtime(format!("setpoint publisher: {e}"))),
        };
        Ok(Self {
            node,
            publisher,
            telemetry,
        })
    }

    /// The iceoryx2 node.
    pub fn node(&self) -> &Node<ipc::Service> {
        &self.node
    }
}

impl Transport for Iox2Transport {
    fn receive(&self, f: &mut dyn FnMut(Telemetry)) -> Result<(), RunError> {
        loop {
            match self.telemetry.receive() {
                Ok(Some(s)) => f(*s.payload()),
                Ok(None) => return Ok(()),
                Err(e) => return Err(RunError::Runtime(format!("receiving telemetry: {e}"))),
            }
        }
    }

    fn send(&self, sp: &PoseSetpoint) -> Result<(), RunError> {
        let sample = self
            .publisher
            .loan_uninit()
            .map_err(|e| RunError::Runtime(format!("loaning a setpoint sample: {e}")))?;
        sample
            .write_payload(*sp)
            .send()
            .map_err(|e| RunError::Runtime(format!("sending a setpoint: {e}")))?;
        Ok(())
    }
}

/// Everything needed to stream: a [`Transport`] to the daemon.
pub struct Streamer {
    transport: Box<dyn Transport>,
}

impl Streamer {
    /// Join the iceoryx2 domain of `$HIPREHAB_IOX2_PREFIX` / `$HIPREHAB_IOX2_ROOT`, subscribe to
    /// telemetry and create the (single) setpoint publisher ([`Iox2Transport`]).
    pub fn open() -> Result<Self, RunError> {
        Ok(Self::with_transport(Iox2Transport::open(NODE_NAME)?))
    }

    /// [`Streamer::open`] with the node named `hiprehab-planner:<session>` (the session's name
    /// cut to what a node name holds), so the logger names the session's recording after it.
    pub fn open_named(session: &str) -> Result<Self, RunError> {
        let mut name = format!("{NODE_NAME}:{session}");
        let max = hiprehab_shm::iceoryx2::prelude::NodeName::max_len();
        while name.len() > max {
            name.pop();
        }
        Ok(Self::with_transport(Iox2Transport::open(&name)?))
    }

    /// A streamer over `transport`.
    pub fn with_transport(transport: impl Transport + 'static) -> Self {
        Self {
            transport: Box::new(transport),
        }
    }

    fn publish(&self, seq: u64, plan: &Plan, s: &crate::plan::LegSamples) -> Result<(), RunError> {
        let mut sp = PoseSetpoint::new(seq, rt::now_ns());
        for &leg in plan.legs() {
            let li = leg.index();
            sp.set_leg(li as u8, s[li].pos_rad, s[li].vel_rad_s);
        }
        self.transport.send(&sp)
    }

    /// Wait for Enabled (or probe briefly for telemetry), plan from the current pose, check,
    /// stream. `out` receives the progress lines, and at the end the transport's own report
    /// ([`Transport::end`]).
    pub fn run(
        &self,
        cfg: &Config,
        session: &Session,
        opts: &RunOptions,
        out: &mut dyn Write,
    ) -> Result<RunReport, RunError> {
        self.transport.begin(out)?;
        let r = self.stream(cfg, session, opts, out);
        self.transport.end(out);
        r
    }

    fn stream(
        &self,
        cfg: &Config,
        session: &Session,
        opts: &RunOptions,
        out: &mut dyn Write,
    ) -> Result<RunReport, RunError> {
        let checker = Checker::new(cfg, opts.rate_hz);
        let legs = cfg.robot.legs.clone();
        let mut watch = TelemetryWatch::new();
        let w = |out: &mut dyn Write, text: String| {
            let _ = writeln!(out, "{text}");
            let _ = out.flush();
        };

        // --- wait for the daemon ------------------------------------------------------------
        let started = rt::now_ns();
        let mut last_note = 0u64;
        loop {
            watch.drain(self.transport.as_ref())?;
            if let Some(sig) = signal::take_signal() {
                w(
                    out,
                    format!(
                        "{}: stopped before streaming (nothing was published)",
                        signal::signal_name(sig)
                    ),
                );
                return Ok(RunReport {
                    setpoints: 0,
                    sequences: (0, 0),
                    plan_time_s: 0.0,
                    plan_duration_s: 0.0,
                    peak_tracking_error_deg: None,
                    rejected_by_daemon: None,
                    missed_slots: 0,
                    reapproaches: 0,
                    longest_stall_s: 0.0,
                    signal: Some(sig),
                });
            }
            let waited_s = (rt::now_ns() - started) as f64 * 1e-9;
            match opts.wait_enabled_s {
                None => {
                    if watch.latest.is_some() || waited_s >= TELEMETRY_PROBE_S {
                        break;
                    }
                }
                Some(limit_s) => {
                    if let Some(t) = &watch.latest {
                        let at_rest = legs.iter().all(|&l| {
                            t.legs[l.index()]
                                .pose_ref_rate_rad_s
                                .iter()
                                .all(|v| v.to_degrees().abs() < REST_RATE_DEG_S)
                        });
                        if t.state == State::Enabled.as_u8() && at_rest {
                            break;
                        }
                    }
                    if waited_s >= limit_s {
                        let status = match &watch.latest {
                            Some(t) => {
                                let (s, f) = state_text(t);
                                format!("state {s}, faults {f}")
                            }
                            None => {
                                "no telemetry: is hiprehabd running in this iceoryx2 domain?".into()
                            }
                        };
                        return Err(RunError::NotEnabled {
                            waited_s: limit_s,
                            status,
                        });
                    }
                    if rt::now_ns() - last_note > 2_000_000_000 {
                        last_note = rt::now_ns();
                        let status = match &watch.latest {
                            Some(t) => {
                                let (s, f) = state_text(t);
                                format!("state {s}, faults {f}")
                            }
                            None => "no telemetry yet".into(),
                        };
                        w(
                            out,
                            format!(
                                "waiting for hiprehabd to be Enabled ({status}; {:.0} s left)",
                                limit_s - waited_s
                            ),
                        );
                    }
                }
            }
            rt::sleep_until_ns(rt::now_ns() + 2_000_000);
        }

        // --- where the robot is -------------------------------------------------------------
        let plan_mask = Leg::mask_of(&legs);
        let mut current = [[0.0f64; 3]; MAX_LEGS];
        let mut seq0 = 1u64;
        let mut rejected0 = 0u64;
        match &watch.latest {
            Some(t) => {
                if t.leg_mask != plan_mask {
                    return Err(RunError::Invalid(format!(
                        "hiprehabd drives leg mask 0x{:02x} but the configuration's robot.legs gives 0x{plan_mask:02x}: use the daemon's configuration (--config)",
                        t.leg_mask
                    )));
                }
                let enabled = t.state == State::Enabled.as_u8();
                for &l in &legs {
                    let lt = &t.legs[l.index()];
                    current[l.index()] = checker.start_within_rom(if enabled { lt.pose_ref_rad } else { lt.pose_fk_rad });
                }
                // The daemon refuses sequence numbers not newer than the last it accepted.
                seq0 = t.setpoint_sequence + 1;
                rejected0 = t.counters.rejected_setpoints;
            }
            None => w(out, "WARNING: no telemetry from hiprehabd: assuming the robot is at the neutral pose, streaming unsupervised".into()),
        }
        let deg = |p: [f64; 3]| {
            format!(
                "({:.2}°, {:.2}°, {:.2}°)",
                p[0].to_degrees(),
                p[1].to_degrees(),
                p[2].to_degrees()
            )
        };

        // --- plan and check -----------------------------------------------------------------
        let plan = Plan::build(session, &legs, opts.approach.then_some(current));
        if !opts.approach && watch.latest.is_some() {
            let start = plan.sample(0.0);
            let tol = cfg.limits.setpoint_jump_deg * 0.5;
            for &l in &legs {
                let li = l.index();
                for k in 0..3 {
                    let d = (start[li].pos_rad[k] - current[li][k]).to_degrees();
                    if d.abs() > tol {
                        return Err(RunError::Invalid(format!(
                            "--no-approach: the {} leg is at {} but the session starts at {} ({} differs by {d:.2}°, more than {tol:.2}° = half of limits.setpoint_jump_deg): drop --no-approach",
                            l.name(),
                            deg(current[li]),
                            deg(start[li].pos_rad),
                            crate::motion::AXIS_NAMES[k]
                        )));
                    }
                }
            }
        }
        let summary = checker.check(&plan)?;
        for &l in &legs {
            w(
                out,
                format!("{} leg at {}", l.name(), deg(current[l.index()])),
            );
        }
        w(
            out,
            format!(
                "session \"{}\": {:.2} s, {} setpoints at {} Hz, peak rate {:.1}°/s (limit {}), peak accel {:.0}°/s² (limit {}); sequence from {seq0}",
                session.name,
                summary.duration_s,
                summary.setpoints,
                opts.rate_hz,
                summary.peak_rate_deg_s.iter().map(|p| p.value).fold(0.0, f64::max),
                cfg.limits.max_rate_deg_s,
                summary.peak_accel_deg_s2.iter().map(|p| p.value).fold(0.0, f64::max),
                cfg.limits.max_accel_deg_s2
            ),
        );

        // --- stream -------------------------------------------------------------------------
        // After a stall the stream is stale at the daemon and every setpoint on the trajectory
        // would be rejected: stop sending, let the daemon bring its reference to rest, and
        // re-enter with a new stream from there ([`Plan::reentry`], docs/SETPOINT_API.md §7).
        let period_ns = (1e9 / opts.rate_hz).round() as u64;
        let dur = plan.duration_s();
        let mut plan = Arc::new(plan);
        let mut last_slot = checker.setpoint_count(dur) - 1;
        let mut grid = Grid::new(rt::now_ns() + period_ns, period_ns);
        let mut stream_start = grid.t0_ns();
        let mut seq = seq0 - 1;
        let mut stop: Option<(StopRamp, u64, i32)> = None;
        let mut missed = 0u64;
        let mut shown_segment = usize::MAX;
        let mut last_live = 0u64;
        // Our last sequence when the newest telemetry arrived: the daemon's lag is judged on
        // fresh telemetry only (stale telemetry is the timeout's business).
        let mut seq_at_telemetry = seq;
        let hold_s = cfg.daemon.setpoint_hold_s;
        // The current stream: its first sequence, the daemon's rejections when it began.
        let mut stream_seq0 = seq0;
        let mut rejected_seen = rejected0;
        // The last setpoint published: when, and its time in the plan streamed.
        let mut last_sent: Option<(u64, f64)> = None;
        let mut reentering: Option<Stall> = None;
        let mut failed_entries = 0u32;
        let mut reapproaches = 0u32;
        let mut longest_stall_s = 0.0f64;
        let report = |seq: u64,
                      plan_t: f64,
                      plan_dur: f64,
                      watch: &TelemetryWatch,
                      missed: u64,
                      reapproaches: u32,
                      longest_stall_s: f64,
                      signal: Option<i32>| RunReport {
            setpoints: seq + 1 - seq0,
            sequences: (seq0, seq),
            plan_time_s: plan_t,
            plan_duration_s: plan_dur,
            peak_tracking_error_deg: watch.latest.map(|_| watch.peak_error_rad.to_degrees()),
            rejected_by_daemon: watch
                .latest
                .map(|t| t.counters.rejected_setpoints.saturating_sub(rejected0)),
            missed_slots: missed,
            reapproaches,
            longest_stall_s,
            signal,
        };
        let newline = |out: &mut dyn Write| {
            if opts.live {
                let _ = writeln!(out);
            }
        };
        loop {
            let mut wake = grid.wait();
            if reentering.is_none() && seq + 1 == stream_seq0 && wake.slot != 0 {
                // A late first wake-up must not skip the plan's start (the robot's pose):
                // re-anchor the grid there.
                grid = Grid::new(wake.woke_ns, period_ns);
                wake = grid.account(wake.woke_ns);
                stream_start = grid.t0_ns();
            }
            let sent_t = last_sent.map(|(_, t)| t).unwrap_or(0.0);
            let seg_label =
                |plan: &Plan, t: f64| plan.segments()[plan.segment_index_at(t)].label.clone();

            // Supervision.
            if watch.drain(self.transport.as_ref())? > 0 {
                seq_at_telemetry = seq;
            }
            if let Some(t) = &watch.departed {
                let (state, faults) = state_text(t);
                newline(out);
                return Err(RunError::LeftEnabled {
                    t_s: sent_t,
                    segment: seg_label(&plan, sent_t),
                    state,
                    faults,
                });
            }
            if watch.latest.is_some()
                && (rt::now_ns().saturating_sub(watch.last_rx_ns)) as f64 * 1e-9
                    > TELEMETRY_TIMEOUT_S
            {
                newline(out);
                return Err(RunError::TelemetryLost {
                    t_s: sent_t,
                    segment: seg_label(&plan, sent_t),
                });
            }
            if let Some(e) = watch.tracking_error_rad() {
                watch.peak_error_rad = watch.peak_error_rad.max(e);
            }

            // Has the stream gone stale (our own stall), or does the daemon not follow it?
            if let (None, Some(t), Some((sent_ns, sent_t))) =
                (&reentering, &watch.latest, last_sent)
            {
                let gap_s = wake.woke_ns.saturating_sub(sent_ns) as f64 * 1e-9;
                let streamed_s = wake.woke_ns.saturating_sub(stream_start) as f64 * 1e-9;
                let lag = seq_at_telemetry.saturating_sub(t.setpoint_sequence);
                let why = if gap_s > STALL_FRACTION_OF_HOLD * hold_s {
                    Some(format!("no setpoint sent for {:.0} ms (this process stalled; daemon.setpoint_hold_s = {hold_s} s)", gap_s * 1e3))
                } else if t.counters.rejected_setpoints > rejected_seen {
                    Some(format!(
                        "the daemon rejected {} setpoint(s)",
                        t.counters.rejected_setpoints - rejected_seen
                    ))
                } else if streamed_s > hold_s + 0.2
                    && (t.setpoint_sequence < stream_seq0 || lag as f64 > opts.rate_hz * hold_s)
                {
                    Some(format!(
                        "the daemon's last accepted sequence {} lags ours {seq_at_telemetry}",
                        t.setpoint_sequence
                    ))
                } else {
                    None
                };
                if let Some(why) = why {
                    newline(out);
                    if let Some((_, _, sig)) = stop {
                        w(out, format!("{why} during the smooth stop: streaming stopped (the daemon brings the robot to rest and holds)"));
                        return Ok(report(
                            seq,
                            sent_t,
                            plan.duration_s(),
                            &watch,
                            missed,
                            reapproaches,
                            longest_stall_s,
                            Some(sig),
                        ));
                    }
                    // A stream the daemon took nothing of is a failed entry; a few in a row is not
                    // a stall any more.
                    failed_entries = if t.setpoint_sequence < stream_seq0 {
                        failed_entries + 1
                    } else {
                        0
                    };
                    if failed_entries >= MAX_FAILED_ENTRIES {
                        return Err(RunError::NotAccepted {
                            t_s: sent_t,
                            segment: seg_label(&plan, sent_t),
                            accepted: t.setpoint_sequence,
                            sent: seq_at_telemetry,
                            rejected: t.counters.rejected_setpoints.saturating_sub(rejected0),
                            entries: failed_entries,
                        });
                    }
                    w(out, format!("stream stale at t = {sent_t:.3} s ({}): {why}; holding until the daemon's reference is at rest, then re-approaching", seg_label(&plan, sent_t)));
                    reentering = Some(Stall {
                        silent_since_ns: sent_ns,
                        paused_at_s: sent_t,
                    });
                }
            }

            // Signals: first → smooth stop along the path (at once while re-entering: the robot
            // is coming to rest at the daemon), second → stop at once.
            if let Some(sig) = signal::take_signal() {
                if stop.is_some() || reentering.is_some() {
                    newline(out);
                    w(out, format!("{}: streaming stopped at once (the daemon holds the last pose and stops smoothly)", signal::signal_name(sig)));
                    return Ok(report(
                        seq,
                        sent_t,
                        plan.duration_s(),
                        &watch,
                        missed,
                        reapproaches,
                        longest_stall_s,
                        Some(sig),
                    ));
                }
                let plan_t = (wake.slot as f64 / opts.rate_hz).min(plan.duration_s());
                let ramp = StopRamp::choose(&plan, plan_t, checker.accel_limit_rad_s2());
                newline(out);
                w(
                    out,
                    format!(
                        "{}: stopping smoothly over {} s at t = {plan_t:.3} s ({})",
                        signal::signal_name(sig),
                        ramp.duration_s,
                        seg_label(&plan, plan_t)
                    ),
                );
                stop = Some((ramp, wake.slot, sig));
            }

            // Re-entry: silent until the daemon's stream is stale and its reference at rest,
            // then a new stream from that reference back onto the plan.
            if let Some(stall) = &reentering {
                let t = watch.latest.expect("re-entry is supervised");
                let silent_s = wake.woke_ns.saturating_sub(stall.silent_since_ns) as f64 * 1e-9;
                let stale_after_ns =
                    stall.silent_since_ns + ((hold_s + REENTRY_MARGIN_S) * 1e9) as u64;
                let at_rest = legs.iter().all(|&l| {
                    t.legs[l.index()]
                        .pose_ref_rate_rad_s
                        .iter()
                        .all(|v| v.to_degrees().abs() < REST_RATE_DEG_S)
                });
                if !(watch.last_rx_ns > stale_after_ns && at_rest) {
                    if silent_s > hold_s + cfg.daemon.setpoint_stop_s + REENTRY_REST_TIMEOUT_S {
                        newline(out);
                        return Err(RunError::Reentry { t_s: stall.paused_at_s, segment: seg_label(&plan, stall.paused_at_s), reason: format!("the daemon's reference did not come to rest within {silent_s:.1} s") });
                    }
                    continue;
                }
                let mut current = [[0.0f64; 3]; MAX_LEGS];
                for &l in &legs {
                    current[l.index()] = checker.start_within_rom(t.legs[l.index()].pose_ref_rad);
                }
                let re = plan.reentry(stall.paused_at_s, current, checker.accel_limit_rad_s2());
                if let Err(v) = checker.check_until(&re.plan, re.new_motion_s) {
                    newline(out);
                    return Err(RunError::Reentry {
                        t_s: stall.paused_at_s,
                        segment: seg_label(&plan, stall.paused_at_s),
                        reason: v.to_string(),
                    });
                }
                let paused_at_s = stall.paused_at_s;
                reapproaches += 1;
                longest_stall_s = longest_stall_s.max(silent_s);
                let from = legs
                    .iter()
                    .map(|&l| format!("{} leg at {}", l.name(), deg(current[l.index()])))
                    .collect::<Vec<_>>()
                    .join(", ");
                w(out, format!("re-approach {reapproaches} after {:.0} ms without an accepted stream: {from}; back to the session at t = {paused_at_s:.3} s over {:.2} s", silent_s * 1e3, re.new_motion_s));
                plan = Arc::new(re.plan);
                last_slot = checker.setpoint_count(plan.duration_s()) - 1;
                grid = Grid::new(wake.woke_ns, period_ns);
                wake = grid.account(wake.woke_ns);
                stream_start = grid.t0_ns();
                stream_seq0 = seq + 1;
                rejected_seen = t.counters.rejected_setpoints;
                seq_at_telemetry = seq;
                shown_segment = usize::MAX;
                reentering = None;
            }
            missed += wake.missed;
            let dur_now = plan.duration_s();
            let plan_t = (wake.slot as f64 / opts.rate_hz).min(dur_now);

            // The setpoint of this slot.
            let (samples, done, shown_t) = match &stop {
                None => (plan.sample(plan_t), wake.slot >= last_slot, plan_t),
                Some((ramp, slot0, _)) => {
                    let tau = (wake.slot - slot0) as f64 / opts.rate_hz;
                    (
                        ramp.sample(&plan, tau),
                        ramp.done(tau),
                        ramp.warp(tau).0.min(dur_now),
                    )
                }
            };
            seq += 1;
            self.publish(seq, &plan, &samples)?;
            last_sent = Some((rt::now_ns(), shown_t));

            // Progress.
            let seg_now = plan.segment_index_at(shown_t);
            let err_deg = watch.tracking_error_rad().map(f64::to_degrees);
            let err_text = err_deg
                .map(|e| format!("{e:5.2}°"))
                .unwrap_or_else(|| "  n/a".into());
            if opts.live {
                if wake.woke_ns - last_live >= 100_000_000 || done {
                    last_live = wake.woke_ns;
                    let label = &plan.segments()[seg_now].label;
                    let _ = write!(out, "\r{shown_t:7.2} / {dur_now:.2} s  {label:<32.32}  tracking error {err_text}  seq {seq:<9}");
                    let _ = out.flush();
                }
            } else if seg_now != shown_segment && stop.is_none() {
                shown_segment = seg_now;
                let s = &plan.segments()[seg_now];
                if !matches!(s.kind, SegmentKind::Dwell | SegmentKind::Transition) {
                    w(
                        out,
                        format!(
                            "[{:8.3} s] {} ({:.2} s), tracking error {}",
                            s.start_s,
                            s.label,
                            s.duration_s,
                            err_text.trim()
                        ),
                    );
                }
            }
            if done {
                newline(out);
                let r = report(
                    seq,
                    shown_t,
                    dur_now,
                    &watch,
                    missed,
                    reapproaches,
                    longest_stall_s,
                    stop.map(|(_, _, s)| s),
                );
                let err = r
                    .peak_tracking_error_deg
                    .map(|e| format!("{e:.3}° (limit {}°)", cfg.limits.max_tracking_error_deg))
                    .unwrap_or_else(|| "n/a (no telemetry)".into());
                let rej = r
                    .rejected_by_daemon
                    .map(|n| n.to_string())
                    .unwrap_or_else(|| "n/a".into());
                let how = if r.signal.is_some() {
                    "stopped"
                } else {
                    "completed"
                };
                let stalls = if reapproaches > 0 {
                    format!(" (longest stall {:.0} ms)", longest_stall_s * 1e3)
                } else {
                    String::new()
                };
                w(out, format!("{how}: {} setpoints (sequence {}..={}), plan time {:.3} / {dur_now:.3} s, peak tracking error {err}, rejected by the daemon {rej}, missed slots {missed}, re-approaches {reapproaches}{stalls}", r.setpoints, r.sequences.0, r.sequences.1, r.plan_time_s));
                return Ok(r);
            }
        }
    }
}
