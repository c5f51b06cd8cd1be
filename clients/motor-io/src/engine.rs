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
//!
//! Nothing here allocates; every method is O(motors).

use hiprehab_shm::{
    active_motor_slots, motor_fault, MotorCommand, MotorFeedback, MotorState, MAX_MOTORS,
};

use crate::backend::{BackendError, MotorBackend};
use crate::command::{CommandError, ValidatedCommand};

/// Default command watchdog timeout, ns (20 ms = 20 periods at 1 kHz).
pub const DEFAULT_COMMAND_TIMEOUT_NS: u64 = 20_000_000;
/// Default feedback period while the watchdog holds the motors stopped, ns (10 ms).
pub const DEFAULT_TIMEOUT_FEEDBACK_PERIOD_NS: u64 = 10_000_000;

/// Settings of [`MotorIo`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EngineConfig {
    /// Legs configured (commands for other legs are invalid).
    pub leg_mask: u8,
    /// No valid command for this long → watchdog; also the largest accepted command age, ns.
    pub command_timeout_ns: u64,
    /// Feedback period while the watchdog is active, ns.
    pub timeout_feedback_period_ns: u64,
}

impl EngineConfig {
    /// Defaults for `leg_mask`.
    pub const fn new(leg_mask: u8) -> Self {
        Self {
            leg_mask,
            command_timeout_ns: DEFAULT_COMMAND_TIMEOUT_NS,
            timeout_feedback_period_ns: DEFAULT_TIMEOUT_FEEDBACK_PERIOD_NS,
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
            stats: Stats::default(),
        }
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
                self.stats.commands_applied += 1;
                self.last_valid_ns = now_ns;
                self.timed_out = false;
                if let Err(e) = self.backend.write(&valid, now_ns) {
                    self.backend_error(e);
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

    fn apply_zero(&mut self, cycle: u64, now_ns: u64) {
        if let Err(e) = self
            .backend
            .write(&ValidatedCommand::zero(cycle, self.cfg.leg_mask), now_ns)
        {
            self.backend_error(e);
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
        }
        if let Err(e) = read {
            self.backend_error(e);
        }
        &self.feedback
    }
}
