//! The loop logic without any I/O: command validation, the watchdog, feedback assembly.
//!
//! [`MotorIo`] is driven by the process loop ([`crate::app`]) and by the tests with explicit
//! `CLOCK_MONOTONIC` times, so every rule below is tested without processes or shared memory.
//!
//! * [`MotorIo::startup`]: zero output, one feedback with `cycle = 0` (the initial positions).
//! * [`MotorIo::on_command`]: the newest command of a wake-up, forwarded at once; valid →
//!   applied, invalid or stale → zero output for that cycle, counted in
//!   [`Stats::invalid_commands`] and in the feedback's `bus.rx_errors`. No feedback: the drives
//!   are sampled on the sample grid.
//! * [`MotorIo::sample`]: the sample of one slot of motor-io's grid, `motor_io.sample_lead_us`
//!   before the daemon's wake-up (docs/PROTOCOL.md §7): the backend's sample request, its
//!   answer, one feedback echoing the `cycle` of the last command, stamped with the drives'
//!   sample time ([`MotorBackend::sample_time_ns`]). The loop calls it while
//!   [`MotorIo::sample_due`] (not while the watchdog holds the motors stopped).
//! * [`MotorIo::poll`]: the watchdog. No *valid* command for `command_timeout_ns` → zero output,
//!   [`motor_fault::COMMAND_TIMEOUT`] on every present motor, and a feedback every
//!   `timeout_feedback_period_ns` until a valid command arrives (which clears the bit in its own
//!   feedback). Armed from start-up, so a daemon that starts later still gets the positions.
//! * [`MotorIo::shutdown`]: zero output and a last feedback.
//! * Every command written to the backend — the daemon's, the watchdog's zero — passes motor-io's
//!   own edge limits first ([`crate::edge`]: joint range, voltage, voltage rise), judged on the
//!   latest sample; a sample that finds the applied command pushing a motor out past its range
//!   stops that motor at once. Stopped motors report [`motor_fault::JOINT_LIMIT`].
//! * [`MotorIo::on_foreign_command`]: a sample from a publisher that is not the daemon
//!   ([`crate::source`]): counted, zero output, never applied, and it does not feed the
//!   watchdog (no daemon heartbeat → zero, whatever arrives).
//! * [`MotorIo::trip_estop`]: motor-io's E-stop input: every motor braked at once and latched,
//!   [`motor_fault::ESTOP`] in every feedback; commands are counted and not applied.
//!   [`MotorIo::request_estop_release`] (the operator's reset) releases it only at a *fresh*
//!   command of the daemon that is not enabled, within [`ESTOP_RELEASE_WINDOW_NS`]: a latch
//!   never releases into motion, nor while the daemon is absent or frozen.
//!
//! Nothing here allocates; every method is O(motors).

use hiprehab_core::config::Config;
use hiprehab_shm::{
    active_motor_slots, motor_fault, motor_status, MotorCommand, MotorFeedback, MotorState,
    MAX_MOTORS,
};

use crate::backend::{BackendError, MotorBackend};
use crate::command::{CommandError, Drive, ValidatedCommand};
use crate::edge::{self, EdgeLimits, EdgeOutcome};

/// How long an operator's E-stop release waits for a fresh, not-enabled command of the daemon
/// before it is dropped (counted in [`Stats::estop_releases_refused`]), ns.
pub const ESTOP_RELEASE_WINDOW_NS: u64 = 1_000_000_000;

/// Default command watchdog timeout, ns (20 ms = 20 periods at 1 kHz).
pub const DEFAULT_COMMAND_TIMEOUT_NS: u64 = 20_000_000;
/// Default feedback period while the watchdog holds the motors stopped, ns (10 ms).
pub const DEFAULT_TIMEOUT_FEEDBACK_PERIOD_NS: u64 = 10_000_000;

/// Settings of [`MotorIo`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EngineConfig {
    /// Legs configured (commands for other legs are invalid).
    pub leg_mask: u8,
    /// No valid command for this long → watchdog; also the largest accepted command age, ns.
    pub command_timeout_ns: u64,
    /// Feedback period while the watchdog is active, ns.
    pub timeout_feedback_period_ns: u64,
    /// motor-io's own limits at the hardware edge.
    pub edge: EdgeLimits,
}

impl EngineConfig {
    /// Defaults for `leg_mask`, the edge limits of the default config.
    pub fn new(leg_mask: u8) -> Self {
        Self {
            leg_mask,
            command_timeout_ns: DEFAULT_COMMAND_TIMEOUT_NS,
            timeout_feedback_period_ns: DEFAULT_TIMEOUT_FEEDBACK_PERIOD_NS,
            edge: EdgeLimits::from_config(&Config::default()),
        }
    }
}

/// Counters of one run (printed in the exit summary).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Stats {
    /// Command samples received (all of them, including superseded ones).
    pub commands_received: u64,
    /// Commands applied (valid and fresh).
    pub commands_applied: u64,
    /// Samples replaced by a newer one in the same wake-up (only the newest is used).
    pub commands_superseded: u64,
    /// Commands rejected (invalid or stale), each answered with zero output.
    pub invalid_commands: u64,
    /// Of those, rejected only for their age.
    pub stale_commands: u64,
    /// Watchdog trips (transitions into the timed-out state).
    pub timeouts: u64,
    /// Feedback samples assembled.
    pub feedback_produced: u64,
    /// Backend `write`/`read` errors.
    pub backend_errors: u64,
    /// Commands from a publisher that is not the daemon (never applied).
    pub foreign_commands: u64,
    /// Motor stops at the joint range (per motor and write).
    pub joint_limit_stops: u64,
    /// Voltages clamped to the rated voltage (per motor and write).
    pub voltage_clamps: u64,
    /// Voltage rises limited (per motor and write).
    pub rise_limited: u64,
    /// E-stop trips (motor-io's E-stop input).
    pub estop_trips: u64,
    /// Commands received while the E-stop was latched (not applied).
    pub commands_during_estop: u64,
    /// E-stop releases (operator reset with the daemon alive and not enabled).
    pub estop_releases: u64,
    /// E-stop release requests dropped: no fresh, not-enabled daemon command within
    /// [`ESTOP_RELEASE_WINDOW_NS`].
    pub estop_releases_refused: u64,
    /// The last rejection, for the exit summary.
    pub last_invalid: Option<CommandError>,
    /// The last backend error.
    pub last_backend_error: Option<BackendError>,
}

/// motor-io's loop state around one backend.
#[derive(Debug)]
pub struct MotorIo<B: MotorBackend> {
    backend: B,
    cfg: EngineConfig,
    feedback: MotorFeedback,
    sequence: u64,
    /// Cycle of the latest command answered (0 = none yet).
    last_cycle: u64,
    /// When the last valid command was applied (start-up time before the first).
    last_valid_ns: u64,
    timed_out: bool,
    next_timeout_feedback_ns: u64,
    /// Rejected commands, wrapping, added to the feedback's `bus.rx_errors`.
    rejected_wrapping: u32,
    /// The command last written to the backend (after the edge limits) and when.
    applied: ValidatedCommand,
    applied_ns: u64,
    /// What the edge limits changed in it.
    edge: EdgeOutcome,
    /// E-stop latched.
    estop: bool,
    /// An operator's release request, pending since (ns).
    release_requested_ns: Option<u64>,
    stats: Stats,
}

impl<B: MotorBackend> MotorIo<B> {
    /// Wraps `backend`; the watchdog starts counting at `now_ns`.
    pub fn new(backend: B, cfg: EngineConfig, now_ns: u64) -> Self {
        Self {
            backend,
            cfg,
            feedback: MotorFeedback::for_legs(cfg.leg_mask),
            sequence: 0,
            last_cycle: 0,
            last_valid_ns: now_ns,
            timed_out: false,
            next_timeout_feedback_ns: now_ns,
            rejected_wrapping: 0,
            applied: ValidatedCommand::zero(0, cfg.leg_mask),
            applied_ns: now_ns,
            edge: EdgeOutcome::default(),
            estop: false,
            release_requested_ns: None,
            stats: Stats::default(),
        }
    }

    /// `true` while motor-io's E-stop is latched.
    pub fn is_estopped(&self) -> bool {
        self.estop
    }

    /// The command last written to the backend (after the edge limits and the E-stop).
    pub fn applied(&self) -> &ValidatedCommand {
        &self.applied
    }

    /// motor-io's E-stop input tripped at `now_ns`: every motor braked at once, latched; the
    /// feedback to publish right away (it shows [`motor_fault::ESTOP`]). Tripping again while
    /// latched only re-brakes.
    pub fn trip_estop(&mut self, now_ns: u64) -> &MotorFeedback {
        if !self.estop {
            self.stats.estop_trips += 1;
        }
        self.estop = true;
        self.release_requested_ns = None;
        self.write_limited(
            ValidatedCommand::braked(self.last_cycle, self.cfg.leg_mask),
            now_ns,
        );
        self.produce(self.last_cycle, now_ns)
    }

    /// The operator's reset of the E-stop at `now_ns`: pending until the daemon sends a fresh
    /// command that is not enabled (then released, output zero), dropped after
    /// [`ESTOP_RELEASE_WINDOW_NS`]. Without a latched E-stop it does nothing.
    ///
    /// It is the operator's reset in any case: the backend is told
    /// ([`MotorBackend::operator_reset`]), e.g. to reset latched drive faults at its next
    /// command that is not enabled.
    pub fn request_estop_release(&mut self, now_ns: u64) {
        self.backend.operator_reset(now_ns);
        if self.estop {
            self.release_requested_ns = Some(now_ns);
        }
    }

    /// A sample from a publisher that is not the daemon: counted, zero output, not applied; it
    /// does not feed the watchdog.
    pub fn on_foreign_command(&mut self, cmd: &MotorCommand, received: u64, now_ns: u64) {
        let received = received.max(1);
        self.stats.commands_received += received;
        self.stats.foreign_commands += received;
        self.stats.invalid_commands += received;
        self.stats.last_invalid = Some(CommandError::NotFromDaemon);
        self.rejected_wrapping = self.rejected_wrapping.wrapping_add(received as u32);
        let _ = cmd;
        self.apply_zero(self.last_cycle, now_ns);
    }

    /// The settings.
    pub fn config(&self) -> &EngineConfig {
        &self.cfg
    }

    /// The backend.
    pub fn backend(&self) -> &B {
        &self.backend
    }

    /// The backend, mutable (tests, initial conditions).
    pub fn backend_mut(&mut self) -> &mut B {
        &mut self.backend
    }

    /// The counters.
    pub fn stats(&self) -> &Stats {
        &self.stats
    }

    /// `true` while the watchdog holds the motors stopped.
    pub fn is_timed_out(&self) -> bool {
        self.timed_out
    }

    /// The feedback assembled last.
    pub fn feedback(&self) -> &MotorFeedback {
        &self.feedback
    }

    /// Zero output and the start-up feedback (`cycle = 0`).
    pub fn startup(&mut self, now_ns: u64) -> &MotorFeedback {
        self.apply_zero(0, now_ns);
        self.produce(0, now_ns)
    }

    /// Handles the newest command of a wake-up; `received` is how many samples were drained
    /// (≥ 1; all but the newest count as superseded). The drives are sampled by
    /// [`MotorIo::sample`], not here.
    pub fn on_command(&mut self, cmd: &MotorCommand, received: u64, now_ns: u64) {
        let received = received.max(1);
        self.stats.commands_received += received;
        self.stats.commands_superseded += received - 1;
        match ValidatedCommand::from_command(
            cmd,
            self.cfg.leg_mask,
            now_ns,
            self.cfg.command_timeout_ns,
        ) {
            Ok(valid) => {
                self.last_valid_ns = now_ns;
                self.timed_out = false;
                if self.estop {
                    self.stats.commands_during_estop += 1;
                    if let Some(since) = self.release_requested_ns {
                        if now_ns.saturating_sub(since) > ESTOP_RELEASE_WINDOW_NS {
                            self.release_requested_ns = None;
                            self.stats.estop_releases_refused += 1;
                        } else if !cmd.is_enabled() {
                            // The daemon is alive and not driving: release into zero output.
                            self.estop = false;
                            self.release_requested_ns = None;
                            self.stats.estop_releases += 1;
                        }
                    }
                }
                if self.estop {
                    self.write_limited(
                        ValidatedCommand::braked(cmd.cycle, self.cfg.leg_mask),
                        now_ns,
                    );
                } else {
                    self.stats.commands_applied += 1;
                    self.write_limited(valid, now_ns);
                }
            }
            Err(e) => {
                self.stats.invalid_commands += 1;
                if matches!(e, CommandError::Stale { .. }) {
                    self.stats.stale_commands += 1;
                }
                self.stats.last_invalid = Some(e);
                self.rejected_wrapping = self.rejected_wrapping.wrapping_add(1);
                self.apply_zero(cmd.cycle, now_ns);
            }
        }
        self.last_cycle = cmd.cycle;
    }

    /// `true` while the loop samples on every slot of its grid: a valid command came within the
    /// command timeout (while the watchdog holds the motors stopped, [`MotorIo::poll`] samples
    /// at its slow period instead).
    pub fn sample_due(&self) -> bool {
        !self.timed_out
    }

    /// One sample of the drives at `now_ns` (a slot of the sample grid): the feedback to
    /// publish, echoing the last command's cycle.
    pub fn sample(&mut self, now_ns: u64) -> &MotorFeedback {
        self.produce(self.last_cycle, now_ns)
    }

    /// The watchdog; call after every wake-up (with or without a command). Returns a feedback
    /// to publish when it tripped or its slow period elapsed.
    pub fn poll(&mut self, now_ns: u64) -> Option<&MotorFeedback> {
        if !self.timed_out {
            if now_ns.saturating_sub(self.last_valid_ns) < self.cfg.command_timeout_ns {
                return None;
            }
            self.timed_out = true;
            self.stats.timeouts += 1;
        } else if now_ns < self.next_timeout_feedback_ns {
            return None;
        }
        // Never a burst: the next one is a full period from now.
        self.next_timeout_feedback_ns = now_ns.saturating_add(self.cfg.timeout_feedback_period_ns);
        self.apply_zero(self.last_cycle, now_ns);
        Some(self.produce(self.last_cycle, now_ns))
    }

    /// How long the loop may block before [`MotorIo::poll`] has something to do, ns.
    pub fn wait_budget_ns(&self, now_ns: u64) -> u64 {
        let deadline = if self.timed_out {
            self.next_timeout_feedback_ns
        } else {
            self.last_valid_ns
                .saturating_add(self.cfg.command_timeout_ns)
        };
        deadline.saturating_sub(now_ns)
    }

    /// Zero output and the last feedback (answering the last cycle seen).
    pub fn shutdown(&mut self, now_ns: u64) -> &MotorFeedback {
        self.apply_zero(self.last_cycle, now_ns);
        self.produce(self.last_cycle, now_ns)
    }

    /// Zero output (brake while the E-stop is latched).
    fn apply_zero(&mut self, cycle: u64, now_ns: u64) {
        self.write_limited(ValidatedCommand::zero(cycle, self.cfg.leg_mask), now_ns);
    }

    /// Writes `cmd` to the backend through the edge limits (judged on the latest sample); while
    /// the E-stop is latched every motor is braked instead.
    fn write_limited(&mut self, mut cmd: ValidatedCommand, now_ns: u64) {
        if self.estop {
            cmd = ValidatedCommand::braked(cmd.cycle(), self.cfg.leg_mask);
            self.edge = EdgeOutcome::default();
        } else {
            let dt_ns = now_ns.saturating_sub(self.applied_ns);
            self.edge = self
                .cfg
                .edge
                .apply(&mut cmd, &self.applied, dt_ns, &self.feedback);
            self.count_edge();
        }
        if let Err(e) = self.backend.write(&cmd, now_ns) {
            self.backend_error(e);
        }
        self.applied = cmd;
        self.applied_ns = now_ns;
    }

    fn count_edge(&mut self) {
        let e = self.edge;
        self.stats.joint_limit_stops += u64::from(e.joint_stopped.count_ones());
        self.stats.voltage_clamps += u64::from(e.clamped.count_ones());
        self.stats.rise_limited += u64::from(e.rise_limited.count_ones());
    }

    /// After a sample: a motor the applied command pushes out past its range is stopped now,
    /// not at the next command.
    fn recheck_edge(&mut self, now_ns: u64) {
        if self.estop {
            return;
        }
        let outward =
            active_motor_slots(self.cfg.leg_mask).any(|slot| match self.applied.drive(slot) {
                Drive::Voltage(u) => self
                    .cfg
                    .edge
                    .pushes_outward(self.feedback.motors[slot].angle_rad, u),
                _ => false,
            });
        if outward {
            let mut cmd = self.applied;
            let out = self
                .cfg
                .edge
                .apply(&mut cmd, &self.applied, 0, &self.feedback);
            self.edge.joint_stopped |= out.joint_stopped;
            self.stats.joint_limit_stops += u64::from(out.joint_stopped.count_ones());
            if let Err(e) = self.backend.write(&cmd, now_ns) {
                self.backend_error(e);
            }
            self.applied = cmd;
        }
    }

    fn backend_error(&mut self, e: BackendError) {
        self.stats.backend_errors += 1;
        self.stats.last_backend_error = Some(e);
    }

    /// Has the drives sampled, reads the backend into the feedback buffer and fills the header.
    fn produce(&mut self, cycle: u64, now_ns: u64) -> &MotorFeedback {
        let leg_mask = self.cfg.leg_mask;
        self.feedback = MotorFeedback::for_legs(leg_mask);
        let requested = self.backend.request_sample(now_ns);
        let read = self.backend.read(now_ns, &mut self.feedback);
        // A failed request fails the sample even if `read` found nothing wrong.
        let read = read.and(requested);
        self.recheck_edge(now_ns);
        let sampled_ns = self.backend.sample_time_ns().unwrap_or(now_ns);
        self.sequence += 1;
        self.stats.feedback_produced += 1;
        let fb = &mut self.feedback;
        // The header is the loop's, whatever the backend wrote.
        fb.cycle = cycle;
        fb.sequence = self.sequence;
        fb.timestamp_ns = sampled_ns;
        fb.backend_id = self.backend.backend_id();
        fb.leg_mask = leg_mask;
        fb.motor_count = hiprehab_shm::motor_count_for_mask(leg_mask);
        fb._reserved0 = [0; 2];
        fb.bus._reserved0 = 0;
        fb.bus.rx_errors = fb.bus.rx_errors.wrapping_add(self.rejected_wrapping);
        for slot in 0..MAX_MOTORS {
            if leg_mask & (1 << (slot / hiprehab_shm::MOTORS_PER_LEG)) == 0 {
                fb.motors[slot] = MotorState::zeroed();
            }
        }
        for slot in active_motor_slots(leg_mask) {
            if let Err(e) = &read {
                fb.motors[slot].fault |= e.motor_fault_bits(slot);
            }
            if self.timed_out {
                fb.motors[slot].fault |= motor_fault::COMMAND_TIMEOUT;
            }
            fb.motors[slot].fault |= edge::fault_bits(&self.edge, slot);
            if self.estop {
                fb.motors[slot].fault |= motor_fault::ESTOP;
            }
            if (self.edge.clamped | self.edge.rise_limited) & (1 << slot) != 0 {
                fb.motors[slot].status |= motor_status::SATURATED;
            }
        }
        if let Err(e) = read {
            self.backend_error(e);
        }
        &self.feedback
    }
}
