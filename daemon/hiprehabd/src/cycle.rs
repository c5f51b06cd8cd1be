//! One control cycle, [`Cycle::step`]: **read** (the wake-up; the feedback, setpoints and operator
//! request received since the last cycle, validated) → **check** (every fault cause of the measured
//! state: watchdogs, the drives' faults, supply, bus, I²t, and the warm-started FK of the measured
//! joints with its joint, current, singularity and pose checks) → **update** (the state machine;
//! while Enabled the shaped reference → IK → fuzzy PD + feed-forward per motor → saturate, with
//! their causes: IK, joint range, tracking error) → **write** (the command) → **post** (the
//! telemetry). The causes of a cycle are one accumulator that the supervisor sees once, before the
//! command is written: a cycle's command is judged before it goes out.
//!
//! Pure code over plain data (shm-types structs in, shm-types structs out): no I/O, no clock, no
//! allocation, no lock, no print. The process glue in [`crate::daemon`] moves samples in and out.
//!
//! Invariants:
//! - Not Enabled ⇒ every motor command is 0 V (Disabled) or brake (EStop); controllers are reset
//!   and the reference is re-anchored at the measured pose, so enabling never jumps.
//! - Invalid input (setpoint or feedback) never reaches a motor: it is rejected and counted.
//! - Feedback staleness is counted in cycles the daemon actually ran (a stalled machine does not
//!   produce spurious faults; a dead motor-io does within `feedback_timeout_cycles`).

use crate::setpoint::{SetpointReject, Shaper, ShaperParams};
use crate::supervisor::{Refusal, Supervisor};
use hiprehab_core::config::Config;
use hiprehab_core::controller::{reference_at_sample, FeedForward, MotorController, StepInput};
use hiprehab_core::kinematics::{FkMethod, Leg, Mechanism, Pose};
use hiprehab_core::plant::PlantConfig;
use hiprehab_core::thermal::{self, ThermalParams, ThermalState, ThermalStatus};
use hiprehab_shm::{
    fault, motor_count_for_mask, motor_fault, warning, ControlCommand, Counters, FaultBits,
    MotorCommand, MotorDrive, MotorFaultBits, MotorFeedback, PoseSetpoint, State, Telemetry,
    LEG_LEFT, LEG_RIGHT, MAX_LEGS, MAX_MOTORS,
};

/// Size of the ring of command send times used for the round-trip measurement.
const SENT_RING: usize = 64;

/// Static parameters of the cycle, from the configuration.
#[derive(Debug, Clone)]
pub struct CycleParams {
    /// Control period, s.
    pub period_s: f64,
    /// Legs present, bit `1 << leg`.
    pub leg_mask: u8,
    /// Feedback older than this many executed cycles faults.
    pub feedback_timeout_cycles: u32,
    /// More late cycles in a row than this latch `DeadlineMiss`.
    pub max_late_cycles_in_row: u32,
    /// FK method.
    pub fk_method: FkMethod,
    /// Tracking error limit, rad.
    pub max_tracking_error_rad: f64,
    /// Jacobian condition limit.
    pub max_condition: f64,
    /// Joint range [min, max], rad.
    pub joint_rad: [f64; 2],
    /// Range of motion widened by the pose margin, rad.
    pub rom_margin_rad: [[f64; 2]; 3],
    /// Motor current limit, A.
    pub max_current_a: f64,
    /// Supply range, V.
    pub supply_v: [f64; 2],
}

impl CycleParams {
    /// From a validated configuration.
    pub fn from_config(cfg: &Config) -> Self {
        let l = &cfg.limits;
        let m = l.pose_margin_deg;
        let rom = |r: [f64; 2]| [(r[0] - m).to_radians(), (r[1] + m).to_radians()];
        Self {
            period_s: cfg.robot.period_s,
            leg_mask: cfg.robot.leg_mask(),
            feedback_timeout_cycles: cfg.daemon.feedback_timeout_cycles,
            max_late_cycles_in_row: cfg.daemon.max_late_cycles_in_row,
            fk_method: cfg.robot.fk_method,
            max_tracking_error_rad: l.max_tracking_error_deg.to_radians(),
            max_condition: l.max_condition,
            joint_rad: [l.joint_deg[0].to_radians(), l.joint_deg[1].to_radians()],
            rom_margin_rad: [rom(l.alpha_deg), rom(l.beta_deg), rom(l.gamma_deg)],
            max_current_a: l.max_current_a,
            supply_v: l.supply_v,
        }
    }
}

// The wire's leg indices are the core's (one fact: `Leg::index`).
const _: () =
    assert!(Leg::Right.index() == LEG_RIGHT as usize && Leg::Left.index() == LEG_LEFT as usize);

/// What an operator request did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RequestOutcome {
    /// Executed.
    Accepted,
    /// Refused, with the reason.
    Refused(Refusal),
    /// Refused: no motor feedback seen yet (enable needs to know where the robot is).
    NoFeedback,
    /// Refused: a drive reports `CommandTimeout` (it stopped itself: guarding or motor-io's
    /// watchdog). motor-io recovers it while the daemon commands the motors off; enable again
    /// once the feedback is clean. Carries the OR of the motors' fault bits.
    DrivesNotReady(MotorFaultBits),
    /// Not a state command (handled elsewhere).
    NotApplicable,
}

/// An operator request's outcome and the state right after it (before the cycle's update).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RequestResult {
    /// What the request did.
    pub outcome: RequestOutcome,
    /// State after the request.
    pub state: State,
    /// Latched faults after the request.
    pub faults: FaultBits,
}

/// Everything one cycle is given: its wake-up and what the daemon received since the last one.
#[derive(Debug, Clone, Copy)]
pub struct CycleInputs<'a> {
    /// The grid slot this cycle woke for, ns (CLOCK_MONOTONIC).
    pub scheduled_ns: u64,
    /// When it woke, ns: the cycle's time.
    pub woke_ns: u64,
    /// Grid slots skipped before this one (0: on time).
    pub missed: u64,
    /// The previous cycle ended after this cycle's slot (known only once its telemetry was out,
    /// so counted here).
    pub previous_overran: bool,
    /// motor-io counted alive by the daemon's node monitor.
    pub motor_io_alive: bool,
    /// Feedback samples received since the last cycle, oldest first (the newest valid one is used;
    /// every one is counted).
    pub feedback: &'a [MotorFeedback],
    /// Setpoint samples received since the last cycle, oldest first.
    pub setpoints: &'a [PoseSetpoint],
    /// One operator request (state commands; others are `NotApplicable`).
    pub request: Option<ControlCommand>,
}

/// What one cycle decided.
#[derive(Debug, Clone, Copy)]
pub struct CycleOutputs {
    /// The command to publish.
    pub command: MotorCommand,
    /// The cycle's telemetry; `compute_ns` is filled by [`Cycle::command_sent`].
    pub telemetry: Telemetry,
    /// The result of [`CycleInputs::request`], if there was one.
    pub request: Option<RequestResult>,
    /// Round trip of the newest feedback of this cycle that echoed a command of ours, ns (0: none).
    pub round_trip_ns: u64,
}

/// The control cycle of every configured leg.
pub struct Cycle {
    p: CycleParams,
    mechs: [Option<Mechanism>; MAX_LEGS],
    ctrls: [MotorController; MAX_MOTORS],
    shapers: [Shaper; MAX_LEGS],
    sup: Supervisor,
    counters: Counters,
    // read side
    fb: MotorFeedback,
    have_fb: bool,
    fb_seq: u64,
    cycles_since_fb: u32,
    fb_bad_since_last: bool,
    /// Feedback samples in a row, while enabled, in which a drive reports `COMMAND_TIMEOUT`.
    drive_stopped_samples: u32,
    /// Executed cycles in a row that woke one period or more late.
    late_cycles_in_row: u32,
    /// motor-io's cumulative bus-off count at the last check (0 at start: a bus-off before this
    /// daemon started is latched too).
    bus_off_seen: u32,
    /// The longest such run so far.
    late_cycles_in_row_max: u32,
    setpoint_seq: u64,
    setpoint_ts_ns: u64,
    /// Sequence of the last received setpoint sample, whatever its verdict (0: none yet).
    setpoint_rx_seq: u64,
    /// Setpoints never received: the gaps in the received sequence numbers (a stream numbers +1
    /// per sample; a full subscriber buffer overwrites its oldest sample, iceoryx2 0.10 does not
    /// count that for the subscriber).
    setpoints_missed: u64,
    last_reject: Option<SetpointReject>,
    sent: [(u64, u64); SENT_RING],
    last_rtt_ns: u64,
    // update/post side
    cycle: u64,
    now_ns: u64,
    fk_pose: [Pose; MAX_LEGS],
    fk_iter: [u32; MAX_LEGS],
    fk_cond: [f64; MAX_LEGS],
    refs: [(f64, f64); MAX_MOTORS],
    outs: [hiprehab_core::controller::ControlOutput; MAX_MOTORS],
    /// Model feed-forward per motor slot (reference acceleration by difference, plant model).
    ffs: [FeedForward; MAX_MOTORS],
    /// The leg's gravity model of the feed-forward (`[gravity]`, None = off).
    gravity: Option<hiprehab_core::gravity::LegGravity>,
    // thermal protection (docs/THERMAL.md): one I²t estimator per motor slot, run every cycle in
    // every state, never reset by reset/enable.
    plant: PlantConfig,
    thermal_p: ThermalParams,
    thermal: [ThermalState; MAX_MOTORS],
    thermal_st: [ThermalStatus; MAX_MOTORS],
    i2t_frac_max: [f64; MAX_MOTORS],
    /// `now_ns` of the previous thermal update (0: none yet).
    thermal_last_ns: u64,
    /// Active `warning` bits of this cycle.
    warnings: u32,
    out: CycleOutputs,
}

impl Cycle {
    /// Build from a validated configuration. Allocation happens here, never in the cycle.
    pub fn new(cfg: &Config) -> Self {
        let p = CycleParams::from_config(cfg);
        let mut mechs = [None, None];
        for leg in &cfg.robot.legs {
            mechs[leg.index()] = Some(Mechanism::new(&cfg.geometry, *leg));
        }
        let sp = ShaperParams::from_limits(
            &cfg.limits,
            cfg.limits.setpoint_jump_deg,
            cfg.daemon.setpoint_hold_s,
            cfg.daemon.setpoint_stop_s,
        );
        let ctrl = MotorController::new(cfg.controller, cfg.robot.period_s);
        Self {
            mechs,
            ctrls: std::array::from_fn(|_| ctrl.clone()),
            shapers: [Shaper::new(sp, [0.0; 3]); MAX_LEGS],
            sup: Supervisor::new(),
            counters: Counters::zeroed(),
            fb: MotorFeedback::for_legs(p.leg_mask),
            have_fb: false,
            fb_seq: 0,
            cycles_since_fb: 0,
            fb_bad_since_last: false,
            drive_stopped_samples: 0,
            late_cycles_in_row: 0,
            bus_off_seen: 0,
            late_cycles_in_row_max: 0,
            setpoint_seq: 0,
            setpoint_ts_ns: 0,
            setpoint_rx_seq: 0,
            setpoints_missed: 0,
            last_reject: None,
            sent: [(u64::MAX, 0); SENT_RING],
            last_rtt_ns: 0,
            cycle: 0,
            now_ns: 0,
            fk_pose: [Pose::ZERO; MAX_LEGS],
            fk_iter: [0; MAX_LEGS],
            fk_cond: [0.0; MAX_LEGS],
            refs: [(0.0, 0.0); MAX_MOTORS],
            outs: [Default::default(); MAX_MOTORS],
            ffs: std::array::from_fn(|_| {
                FeedForward::new(
                    cfg.plant,
                    cfg.robot.period_s,
                    cfg.controller.feedforward_acc_cutoff_hz,
                )
            }),
            gravity: cfg.gravity.model(),
            plant: cfg.plant,
            thermal_p: ThermalParams::new(&cfg.thermal, &cfg.plant),
            thermal: [ThermalState::default(); MAX_MOTORS],
            thermal_st: [thermal::status(
                &ThermalState::default(),
                &ThermalParams::new(&cfg.thermal, &cfg.plant),
            ); MAX_MOTORS],
            i2t_frac_max: [0.0; MAX_MOTORS],
            thermal_last_ns: 0,
            warnings: 0,
            out: CycleOutputs {
                command: MotorCommand::default(),
                telemetry: Telemetry::zeroed(),
                request: None,
                round_trip_ns: 0,
            },
            p,
        }
    }

    /// Run one executed cycle (read → check → update → write → post, see the module doc) and
    /// return what it decided. Call once per wake-up of the grid.
    ///
    /// After publishing [`CycleOutputs::command`], call [`Cycle::command_sent`] with the time it
    /// went out: that time is known only after the publish (I/O, the daemon's), and it is the
    /// start of the round trip a later feedback proves and the end of the cycle's compute time.
    pub fn step(&mut self, inp: &CycleInputs) -> &CycleOutputs {
        self.read(inp);
        let feedback_causes = self.check(inp.motor_io_alive);
        let pose_causes = self.check_measured_pose();
        self.update(feedback_causes, pose_causes);
        self.write();
        self.post(inp);
        &self.out
    }

    /// The acknowledgement of [`Cycle::step`]'s command: it was published at `sent_ns`. Records
    /// the send time for the round trip and completes the telemetry's `compute_ns` (wake-up to
    /// publish); returns the telemetry to publish.
    pub fn command_sent(&mut self, sent_ns: u64) -> &Telemetry {
        self.sent[(self.cycle as usize) % SENT_RING] = (self.cycle, sent_ns);
        self.out.telemetry.compute_ns = sent_ns.saturating_sub(self.now_ns);
        &self.out.telemetry
    }

    /// The thermal status of motor slot `slot` after the last update (docs/THERMAL.md).
    pub fn thermal_status(&self, slot: usize) -> Option<ThermalStatus> {
        self.thermal_st.get(slot).copied()
    }

    /// The largest `i2t_frac` of each motor slot so far (for the exit summary).
    pub fn i2t_frac_max(&self) -> [f64; MAX_MOTORS] {
        self.i2t_frac_max
    }

    /// Active [`warning`] bits of the last cycle.
    pub fn warnings(&self) -> u32 {
        self.warnings
    }

    /// Advance every configured motor's I²t estimator to `now_ns` with its latest measured
    /// current (held since the previous cycle; the last known one while the feedback is stale,
    /// which overestimates a motor that motor-io stopped). Returns the fault causes.
    fn update_thermal(&mut self, now_ns: u64) -> FaultBits {
        let dt_s = if self.thermal_last_ns == 0 {
            self.p.period_s
        } else {
            now_ns.saturating_sub(self.thermal_last_ns) as f64 * 1e-9
        };
        self.thermal_last_ns = now_ns;
        let mut causes = FaultBits::empty();
        self.warnings = 0;
        for leg in 0..MAX_LEGS {
            if self.mechs[leg].is_none() {
                continue;
            }
            for j in 0..3 {
                let slot = leg * 3 + j;
                let i_a = if self.have_fb {
                    self.fb.motors[slot].current_a
                } else {
                    0.0
                };
                let st = thermal::step(&mut self.thermal[slot], &self.thermal_p, i_a, dt_s);
                self.thermal_st[slot] = st;
                self.i2t_frac_max[slot] = self.i2t_frac_max[slot].max(st.i2t_frac);
                if st.warn {
                    self.warnings |= warning::THERMAL;
                }
                if st.derate {
                    self.warnings |= warning::THERMAL_DERATE;
                }
                if st.overload {
                    causes |= fault::THERMAL_OVERLOAD;
                }
            }
        }
        causes
    }

    /// Current state.
    pub fn state(&self) -> State {
        self.sup.state()
    }

    /// Latched faults.
    pub fn faults(&self) -> FaultBits {
        self.sup.latched()
    }

    /// Counters.
    pub fn counters(&self) -> Counters {
        let mut c = self.counters;
        c.fault_events = self.sup.fault_events();
        c
    }

    /// Setpoints the daemon never received, from the gaps in the received sequence numbers (a
    /// flood faster than the cycle drains overwrites the oldest of the subscriber's 4 samples):
    /// with `counters.accepted_setpoints` and `rejected_setpoints`, which count received samples
    /// only, the whole stream is accounted for. A lower bound for a stream not numbered +1.
    pub fn setpoints_missed(&self) -> u64 {
        self.setpoints_missed
    }

    /// The last setpoint rejection, for the operator.
    pub fn last_reject(&self) -> Option<SetpointReject> {
        self.last_reject
    }

    /// Leg mask.
    pub fn leg_mask(&self) -> u8 {
        self.p.leg_mask
    }

    /// The longest run of late wake-ups in a row so far (`CycleInputs::missed` > 0).
    pub fn late_cycles_in_row_max(&self) -> u32 {
        self.late_cycles_in_row_max
    }

    // ---------------------------------------------------------------- read

    /// The wake-up, the received samples in order, the operator's request. The feedback is
    /// judged against the previous cycle's number (it answers that cycle's command).
    fn read(&mut self, inp: &CycleInputs) {
        self.late_cycles_in_row = if inp.missed > 0 {
            self.late_cycles_in_row.saturating_add(1)
        } else {
            0
        };
        self.late_cycles_in_row_max = self.late_cycles_in_row_max.max(self.late_cycles_in_row);
        self.counters.deadline_misses += inp.missed;
        self.counters.overruns += u64::from(inp.previous_overran);
        self.out.round_trip_ns = 0;
        for fb in inp.feedback {
            if let Some(rtt_ns) = self.on_feedback(fb) {
                self.out.round_trip_ns = rtt_ns;
            }
        }
        self.cycle += 1;
        self.now_ns = inp.woke_ns;
        self.counters.cycles += 1;
        self.cycles_since_fb = self.cycles_since_fb.saturating_add(1);
        for sp in inp.setpoints {
            let _ = self.on_setpoint(sp, inp.woke_ns);
        }
        self.out.request = inp.request.map(|c| RequestResult {
            outcome: self.request(c),
            state: self.sup.state(),
            faults: self.sup.latched(),
        });
    }

    /// Offer one received feedback sample. Returns the round trip (ns) it proves, if any.
    fn on_feedback(&mut self, fb: &MotorFeedback) -> Option<u64> {
        if fb.validate(self.p.leg_mask).is_err() {
            self.counters.stale_feedback += 1;
            self.fb_bad_since_last = true;
            return None;
        }
        if self.have_fb && fb.sequence <= self.fb_seq && !self.is_motor_io_restart(fb) {
            self.counters.stale_feedback += 1;
            return None;
        }
        self.counters.feedback_received += 1;
        // A drive that stopped itself (guarding, motor-io's watchdog) while we command it: one
        // sample is a transient stop that the next command ended (a serial MCU resumes, and the
        // loop tolerates a stall, e.g. a stalled machine); several in a row mean the drive no
        // longer follows (a CANopen drive latches its guarding fault). See `check`.
        if self.sup.is_enabled()
            && fb
                .any_motor_fault()
                .intersects(motor_fault::COMMAND_TIMEOUT)
        {
            self.drive_stopped_samples = self.drive_stopped_samples.saturating_add(1);
        } else {
            self.drive_stopped_samples = 0;
        }
        self.fb = *fb;
        self.fb_seq = fb.sequence;
        // Fresh = it answers a recent command (or it is motor-io's start-up sample).
        let recent =
            fb.cycle == 0 || fb.cycle + u64::from(self.p.feedback_timeout_cycles) >= self.cycle;
        if recent {
            self.have_fb = true;
            self.cycles_since_fb = 0;
        }
        let slot = self.sent[(fb.cycle as usize) % SENT_RING];
        if slot.0 == fb.cycle && fb.timestamp_ns >= slot.1 {
            self.last_rtt_ns = fb.timestamp_ns - slot.1;
            return Some(self.last_rtt_ns);
        }
        None
    }

    /// A feedback sample whose sequence is not above the last one is a restarted motor-io (its
    /// numbering starts again at 1) when the daemon is not Enabled and the sample is newer than
    /// the last one accepted: `timestamp_ns` is CLOCK_MONOTONIC, shared by every process, so a
    /// new motor-io's samples are later than the old one's, while a replayed or reordered old
    /// sample is not. While Enabled a sequence that does not rise is never accepted: a motor-io
    /// restart then faults (FeedbackStale within `feedback_timeout_cycles`) and is accepted in
    /// Fault, so reset works as soon as the new motor-io's feedback is fresh.
    fn is_motor_io_restart(&self, fb: &MotorFeedback) -> bool {
        !self.sup.is_enabled() && fb.timestamp_ns > self.fb.timestamp_ns
    }

    /// Offer one received setpoint sample at `now_ns`.
    fn on_setpoint(&mut self, sp: &PoseSetpoint, now_ns: u64) -> Result<(), SetpointReject> {
        if self.setpoint_rx_seq != 0 && sp.sequence > self.setpoint_rx_seq {
            self.setpoints_missed = self
                .setpoints_missed
                .saturating_add(sp.sequence - self.setpoint_rx_seq - 1);
        }
        self.setpoint_rx_seq = sp.sequence;
        let r = self.offer_setpoint(sp, now_ns);
        match r {
            Ok(()) => {
                self.counters.accepted_setpoints += 1;
                self.setpoint_seq = sp.sequence;
                self.setpoint_ts_ns = sp.timestamp_ns;
            }
            Err(e) => {
                self.counters.rejected_setpoints += 1;
                self.last_reject = Some(e);
            }
        }
        r
    }

    fn offer_setpoint(&mut self, sp: &PoseSetpoint, now_ns: u64) -> Result<(), SetpointReject> {
        if let Err(e) = sp.validate_for(self.p.leg_mask) {
            return Err(match e {
                hiprehab_shm::ValidationError::NonFinite { .. } => SetpointReject::NonFinite,
                _ => SetpointReject::Structure,
            });
        }
        // Setpoints only count while enabled: a stream received while disabled must not make the
        // robot jump when it is enabled (the reference re-anchors at the measured pose).
        if !self.sup.is_enabled() {
            return Err(SetpointReject::NotEnabled);
        }
        // All legs of the sample are checked before any is taken (atomic update).
        let mut trial = self.shapers;
        for (leg, (shaper, lp)) in trial.iter_mut().zip(&sp.legs).enumerate() {
            if sp.leg_mask & (1 << leg) != 0 {
                shaper.offer(sp.sequence, lp.angle_rad, lp.rate_rad_s, now_ns)?;
            }
        }
        self.shapers = trial;
        Ok(())
    }

    /// Apply an operator request (state commands only).
    fn request(&mut self, cmd: ControlCommand) -> RequestOutcome {
        match cmd {
            ControlCommand::Enable => {
                if !self.have_fb {
                    return RequestOutcome::NoFeedback;
                }
                let drive_faults = self.fb.any_motor_fault();
                if drive_faults.intersects(motor_fault::COMMAND_TIMEOUT) {
                    return RequestOutcome::DrivesNotReady(drive_faults);
                }
                match self.sup.enable() {
                    Ok(()) => {
                        self.drive_stopped_samples = 0;
                        self.anchor_at_measured_pose();
                        RequestOutcome::Accepted
                    }
                    Err(e) => RequestOutcome::Refused(e),
                }
            }
            ControlCommand::Disable => {
                self.sup.disable();
                RequestOutcome::Accepted
            }
            ControlCommand::EStop => {
                self.sup.estop();
                RequestOutcome::Accepted
            }
            ControlCommand::Reset => match self.sup.reset() {
                Ok(()) => RequestOutcome::Accepted,
                Err(e) => RequestOutcome::Refused(e),
            },
            _ => RequestOutcome::NotApplicable,
        }
    }

    fn anchor_at_measured_pose(&mut self) {
        for leg in 0..MAX_LEGS {
            if self.mechs[leg].is_some() {
                self.shapers[leg].reset(self.fk_pose[leg].to_array());
            }
        }
        for c in &mut self.ctrls {
            c.reset();
        }
    }

    // ---------------------------------------------------------------- check

    /// The fault causes of the feedback in use: its watchdogs and what the drives, the supply and
    /// the bus report, and the I²t estimate. With any of them the feedback is not controlled on.
    fn check(&mut self, motor_io_alive: bool) -> FaultBits {
        let mut causes = FaultBits::empty();
        if self.have_fb && self.cycles_since_fb > self.p.feedback_timeout_cycles {
            causes |= fault::FEEDBACK_STALE;
        }
        if !motor_io_alive {
            causes |= fault::MOTOR_IO_DEAD;
        }
        if self.late_cycles_in_row > self.p.max_late_cycles_in_row {
            causes |= fault::DEADLINE_MISS;
        }
        causes |= self.update_thermal(self.now_ns);
        if self.have_fb {
            // COMMAND_TIMEOUT means a drive stopped itself because commands were missing (drive
            // guarding, or motor-io's watchdog), e.g. before this daemon started. While disabled
            // that is expected and motor-io recovers it (enable is refused until it has). While
            // enabled, in more than `feedback_timeout_cycles` feedback samples in a row, a motor
            // no longer follows its command: a latched motor fault.
            let stopped_for_good = self.sup.is_enabled()
                && self.drive_stopped_samples > self.p.feedback_timeout_cycles;
            if !self
                .fb
                .any_motor_fault()
                .difference(motor_fault::COMMAND_TIMEOUT)
                .is_empty()
                || stopped_for_good
            {
                causes |= fault::MOTOR_FAULT;
            }
            if self
                .fb
                .any_motor_fault()
                .intersects(motor_fault::OVERCURRENT)
            {
                causes |= fault::OVERCURRENT;
            }
            if self.fb.supply_voltage_v > 0.0 && (self.fb.supply_voltage_v > self.p.supply_v[1]) {
                causes |= fault::OVERVOLTAGE;
            }
            if self.fb.supply_voltage_v > 0.0 && self.fb.supply_voltage_v < self.p.supply_v[0] {
                causes |= fault::UNDERVOLTAGE;
            }
            // A bus-off since the previous feedback: latched. The cause is the event, not the
            // cumulative count (which never goes down), so a reset is possible once the bus is
            // back; while it is still off, motor-io reports CommTimeout on its motors.
            if self.fb.bus.bus_off_count != self.bus_off_seen {
                causes |= fault::BUS_FAULT;
                self.bus_off_seen = self.fb.bus.bus_off_count;
            }
        }
        if self.fb_bad_since_last {
            // Feedback that fails validation (wrong legs, non-finite values) is a configuration or
            // wire problem: never control on it.
            causes |= fault::CONFIG_MISMATCH;
            self.fb_bad_since_last = false;
        }
        causes
    }

    /// FK of the measured joints (warm-started at the last pose), and the joint range, current,
    /// singularity and pose-range checks of the measured state.
    fn check_measured_pose(&mut self) -> FaultBits {
        let mut causes = FaultBits::empty();
        for leg in 0..MAX_LEGS {
            let Some(mech) = self.mechs[leg] else {
                continue;
            };
            if !self.have_fb {
                continue;
            }
            let m = [
                self.fb.motors[leg * 3].angle_rad,
                self.fb.motors[leg * 3 + 1].angle_rad,
                self.fb.motors[leg * 3 + 2].angle_rad,
            ];
            for (j, th) in m.iter().enumerate() {
                if !(*th >= self.p.joint_rad[0] && *th <= self.p.joint_rad[1]) {
                    causes |= fault::JOINT_LIMIT;
                }
                if self.fb.motors[leg * 3 + j].current_a.abs() > self.p.max_current_a {
                    causes |= fault::OVERCURRENT;
                }
            }
            match mech.fk(&m, &self.fk_pose[leg], self.p.fk_method) {
                Ok(s) => {
                    self.fk_pose[leg] = s.pose;
                    self.fk_iter[leg] = s.iterations;
                    self.fk_cond[leg] = s.condition;
                    if s.condition > self.p.max_condition {
                        causes |= fault::SINGULARITY;
                    }
                    let q = s.pose.to_array();
                    for (&q_k, [lo, hi]) in q.iter().zip(self.p.rom_margin_rad) {
                        if !(q_k >= lo && q_k <= hi) {
                            causes |= fault::POSE_LIMIT;
                        }
                    }
                }
                Err(_) => {
                    // Retry from the initial pose once (e.g. after a motor-io restart) before failing.
                    match mech.fk(&m, &Pose::ZERO, self.p.fk_method) {
                        Ok(s) => {
                            self.fk_pose[leg] = s.pose;
                            self.fk_iter[leg] = s.iterations;
                            self.fk_cond[leg] = s.condition;
                        }
                        Err(_) => causes |= fault::FK_FAILURE,
                    }
                }
            }
        }
        causes
    }

    // ---------------------------------------------------------------- update + write

    /// The reference, the controllers and the state machine. While Enabled on usable feedback
    /// (no `feedback_causes`) the reference and then the controllers run and add their causes to
    /// the accumulator, which the supervisor sees once with the measured pose's (Enabled ⇒ nothing
    /// latched, so any cause faults and the command goes out as zero drive).
    fn update(&mut self, feedback_causes: FaultBits, pose_causes: FaultBits) {
        let mut causes = feedback_causes;
        let mut controlled = false;
        if self.sup.is_enabled() && causes.is_empty() {
            let mut loads_nm = [[0.0f64; 3]; MAX_LEGS];
            causes |= self.reference(&mut loads_nm);
            if causes.is_empty() {
                causes |= self.control(&loads_nm);
                controlled = true;
            }
        }
        self.sup.update(causes | pose_causes);
        match self.sup.state() {
            State::Enabled => {}
            // The controllers ran and a cause latched (their tracking error, the measured pose):
            // the telemetry keeps the errors and the unsaturated output, u as sent (0 V).
            _ if controlled => {
                for o in &mut self.outs {
                    o.u_v = 0.0;
                }
            }
            _ => self.hold_outputs(),
        }
    }

    /// The command: the controllers' outputs while Enabled, brake in EStop, else zero drive.
    fn write(&mut self) {
        let mut cmd = self.zero_command();
        match self.sup.state() {
            State::Enabled => {
                cmd.enable = 1;
                for slot in 0..MAX_MOTORS {
                    if self.mechs[slot / 3].is_some() {
                        cmd.motors[slot] = MotorDrive::voltage(self.outs[slot].u_v);
                    }
                }
            }
            State::EStop => {
                for slot in 0..MAX_MOTORS {
                    if self.mechs[slot / 3].is_some() {
                        cmd.motors[slot] = MotorDrive::brake();
                    }
                }
            }
            State::Disabled | State::Fault => {}
        }
        self.out.command = cmd;
    }

    /// This cycle's command with every configured motor at zero drive (not enabled): what
    /// Disabled and Fault send, and what a cycle that latches a fault before its output sends.
    fn zero_command(&self) -> MotorCommand {
        let mut cmd = MotorCommand::disabled(self.cycle, self.now_ns, self.p.leg_mask);
        cmd.motor_count = motor_count_for_mask(self.p.leg_mask);
        cmd
    }

    fn hold_outputs(&mut self) {
        for c in &mut self.ctrls {
            c.reset();
        }
        for f in &mut self.ffs {
            f.reset();
        }
        self.outs = [Default::default(); MAX_MOTORS];
        for leg in 0..MAX_LEGS {
            if self.mechs[leg].is_some() {
                let pose = self.fk_pose[leg].to_array();
                self.shapers[leg].reset(pose);
                for j in 0..3 {
                    self.refs[leg * 3 + j] = (self.fb.motors[leg * 3 + j].angle_rad, 0.0);
                }
            }
        }
    }

    /// Advance every leg's shaped reference and map it to joint space (IK once per leg): the
    /// joint references in `refs`, the gravity loads at the reference pose in `loads_nm`.
    /// Returns the causes (IK failure, a reference joint out of range).
    fn reference(&mut self, loads_nm: &mut [[f64; 3]; MAX_LEGS]) -> FaultBits {
        let mut causes = FaultBits::empty();
        for leg in 0..MAX_LEGS {
            let Some(mech) = self.mechs[leg] else {
                continue;
            };
            self.shapers[leg].advance(self.p.period_s, self.now_ns);
            let p = self.shapers[leg].pos_rad();
            let pose = Pose::new(p[0], p[1], p[2]);
            let Ok(r) = mech.reference(&pose, &self.shapers[leg].vel_rad_s()) else {
                causes |= fault::IK_FAILURE;
                continue;
            };
            // The leg's gravity at the reference pose, when modelled (a singular pose keeps no
            // load: the feed-forward only helps, the PD still corrects).
            if let Some(g) = &self.gravity {
                loads_nm[leg] = g
                    .joint_loads_with_jacobian_nm(&r.jacobian, &pose)
                    .unwrap_or([0.0; 3]);
            }
            for j in 0..3 {
                let th = r.ik.theta_rad[j];
                if !(th >= self.p.joint_rad[0] && th <= self.p.joint_rad[1]) {
                    causes |= fault::JOINT_LIMIT;
                }
                self.refs[leg * 3 + j] = (th, r.rate_rad_s[j]);
            }
        }
        causes
    }

    /// One controller step per motor on this cycle's feedback, thermally derated. Returns the
    /// tracking error cause: judged on this cycle's feedback before anything goes out.
    fn control(&mut self, loads_nm: &[[f64; 3]; MAX_LEGS]) -> FaultBits {
        let mut causes = FaultBits::empty();
        for leg in 0..MAX_LEGS {
            if self.mechs[leg].is_none() {
                continue;
            }
            for j in 0..3 {
                let slot = leg * 3 + j;
                let (th_ref, rate_ref) = self.refs[slot];
                // The reference at the measurement's sample time (docs/CONTROL.md): the
                // feedback is `age` old at the wake-up.
                let u_ff_v = self.ffs[slot].update(
                    rate_ref,
                    loads_nm[leg][j],
                    self.ctrls[slot].config().feedforward_lead_s,
                );
                let acc = self.ffs[slot].acc_rad_s2();
                let (r_s, v_s) = reference_at_sample(th_ref, rate_ref, acc, self.feedback_age_s());
                let out = self.ctrls[slot].step_at(&StepInput {
                    ref_rad: r_s,
                    ref_vel_rad_s: v_s,
                    meas_rad: self.fb.motors[slot].angle_rad,
                    meas_sample_ns: self.fb.timestamp_ns,
                    ref_acc_rad_s2: acc,
                    u_ff_v,
                });
                // NaN fails it too: the command computed on it never goes out.
                if !(out.e_rad.abs() <= self.p.max_tracking_error_rad) {
                    causes |= fault::TRACKING_ERROR;
                }
                self.outs[slot] = out;
                // Thermal derating: the steady current stays within the allowed current. While
                // the allowed current is the drive's peak, the drive's own limit enforces it
                // within each sample period (a steady-state clamp would only cut its transients).
                let th = self.thermal_st[slot];
                if th.derate {
                    let w = self.fb.motors[slot].velocity_rad_s;
                    self.outs[slot].u_v =
                        thermal::limit_voltage(out.u_v, w, th.current_limit_a, &self.plant).0;
                }
            }
        }
        causes
    }

    /// Age of the feedback in use at this cycle's wake-up, s: wake-up minus the drives' sample
    /// time, clamped to [0, 20 periods] (a clock mismatch or a long-dead feedback never
    /// extrapolates the reference far).
    fn feedback_age_s(&self) -> f64 {
        (self.feedback_age_ns() as f64 * 1e-9).min(20.0 * self.p.period_s)
    }

    /// Wake-up minus the drives' sample time of the feedback in use, ns (0 before any).
    fn feedback_age_ns(&self) -> u64 {
        if self.have_fb {
            self.now_ns.saturating_sub(self.fb.timestamp_ns)
        } else {
            0
        }
    }

    // ---------------------------------------------------------------- post

    /// The cycle's telemetry (`compute_ns` follows in [`Cycle::command_sent`]).
    fn post(&mut self, inp: &CycleInputs) {
        let mut tel = Telemetry::zeroed();
        self.fill_telemetry(&mut tel);
        tel.wake_latency_ns = inp.woke_ns.saturating_sub(inp.scheduled_ns);
        self.out.telemetry = tel;
    }

    fn fill_telemetry(&self, tel: &mut Telemetry) {
        tel.cycle = self.cycle;
        tel.timestamp_ns = self.now_ns;
        tel.setpoint_sequence = self.setpoint_seq;
        tel.setpoint_timestamp_ns = self.setpoint_ts_ns;
        tel.feedback_cycle = self.fb.cycle;
        tel.feedback_timestamp_ns = self.fb.timestamp_ns;
        tel.feedback_age_ns = self.feedback_age_ns();
        tel.round_trip_ns = self.last_rtt_ns;
        tel.supply_voltage_v = self.fb.supply_voltage_v;
        tel.fault_bits = self.sup.latched();
        tel.warning_bits = self.warnings;
        tel.state = self.sup.state().as_u8();
        tel.leg_mask = self.p.leg_mask;
        tel.motor_count = motor_count_for_mask(self.p.leg_mask);
        tel.counters = self.counters();
        tel.bus = self.fb.bus;
        for leg in 0..MAX_LEGS {
            if self.mechs[leg].is_none() {
                continue;
            }
            let lt = &mut tel.legs[leg];
            lt.pose_ref_rad = self.shapers[leg].pos_rad();
            lt.pose_ref_rate_rad_s = self.shapers[leg].vel_rad_s();
            lt.pose_fk_rad = self.fk_pose[leg].to_array();
            lt.jacobian_condition = self.fk_cond[leg];
            lt.fk_iterations = self.fk_iter[leg];
            for j in 0..3 {
                let slot = leg * 3 + j;
                let mt = &mut tel.motors[slot];
                let o = &self.outs[slot];
                let fm = &self.fb.motors[slot];
                mt.ref_rad = self.refs[slot].0;
                mt.ref_vel_rad_s = self.refs[slot].1;
                mt.meas_rad = fm.angle_rad;
                mt.meas_vel_rad_s = fm.velocity_rad_s;
                // Not Enabled: the outputs are held at zero, except in the cycle whose
                // feedback latched a fault, which shows what it computed.
                mt.e_rad = o.e_rad;
                mt.edot_rad_s = o.edot_rad_s;
                mt.kp_v_per_rad = o.kp_v_per_rad;
                mt.kd_v_per_rad_s = o.kd_v_per_rad_s;
                mt.u_v = o.u_v;
                mt.u_unsat_v = o.u_unsat_v;
                mt.u_ff_v = o.u_ff_v;
                mt.i2t_frac = self.thermal_st[slot].i2t_frac;
                mt.current_limit_a = self.thermal_st[slot].current_limit_a;
                mt.current_a = fm.current_a;
                mt.status = fm.status;
                mt.fault = fm.fault;
            }
        }
    }
}
