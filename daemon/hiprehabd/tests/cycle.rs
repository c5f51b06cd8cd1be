//! The control cycle over plain data, with the core's plant standing in for motor-io: tracking,
//! state transitions, watchdogs, rejected setpoints, and zero heap allocations per cycle.

use hiprehab_core::config::Config;
use hiprehab_core::kinematics::{GeometryConfig, Leg, Mechanism, Pose};
use hiprehab_core::plant::MotorPlant;
use hiprehab_rt::alloc_count::{self, CountingAllocator};
use hiprehab_shm::{
    fault, ControlCommand, MotorCommand, MotorFaultBits, MotorFeedback, MotorMode, PoseSetpoint,
    State, Telemetry,
};
use hiprehabd::cycle::{Cycle, CycleInputs, RequestOutcome};

/// Counts the calling thread's allocations (the test harness allocates concurrently).
#[global_allocator]
static GLOBAL: CountingAllocator = CountingAllocator;

const MS: u64 = 1_000_000;

/// What the daemon drains for one cycle: received samples in order (fixed capacity, no heap).
struct Inbox {
    feedback: [MotorFeedback; 4],
    n_feedback: usize,
    setpoints: [PoseSetpoint; 4],
    n_setpoints: usize,
    /// Grid slots skipped before the next cycle.
    missed: u64,
}

impl Inbox {
    fn new() -> Self {
        Self {
            feedback: [MotorFeedback::default(); 4],
            n_feedback: 0,
            setpoints: [PoseSetpoint::default(); 4],
            n_setpoints: 0,
            missed: 0,
        }
    }

    fn feedback(&mut self, fb: MotorFeedback) {
        self.feedback[self.n_feedback] = fb;
        self.n_feedback += 1;
    }

    fn setpoint(&mut self, sp: PoseSetpoint) {
        self.setpoints[self.n_setpoints] = sp;
        self.n_setpoints += 1;
    }

    /// One cycle at `now_ns` with everything received, as the daemon runs it: `step`, then the
    /// command's publish at `now_ns + 10 µs`. Returns the command, the telemetry, the request's
    /// outcome.
    fn run(
        &mut self,
        cycle: &mut Cycle,
        now_ns: u64,
        motor_io_alive: bool,
        request: Option<ControlCommand>,
    ) -> (MotorCommand, Telemetry, Option<RequestOutcome>) {
        let out = cycle.step(&CycleInputs {
            scheduled_ns: now_ns,
            woke_ns: now_ns,
            missed: self.missed,
            previous_overran: false,
            motor_io_alive,
            feedback: &self.feedback[..self.n_feedback],
            setpoints: &self.setpoints[..self.n_setpoints],
            request,
        });
        let (cmd, outcome) = (out.command, out.request.map(|r| r.outcome));
        let tel = *cycle.command_sent(now_ns + 10_000);
        self.n_feedback = 0;
        self.n_setpoints = 0;
        self.missed = 0;
        (cmd, tel, outcome)
    }
}

/// A simulated motor-io: the core plant per motor, answering each command.
struct Bench {
    cycle: Cycle,
    inbox: Inbox,
    plants: Vec<MotorPlant>,
    fb: MotorFeedback,
    tel: Telemetry,
    k: u64,
    seq: u64,
    motor_io_alive: bool,
    answer: bool,
}

impl Bench {
    fn new(cfg: Config) -> Self {
        let n = cfg.motor_count();
        let mask = hiprehabd::cycle::CycleParams::from_config(&cfg).leg_mask;
        let mut b = Self {
            cycle: Cycle::new(&cfg),
            inbox: Inbox::new(),
            plants: (0..n).map(|_| MotorPlant::new(cfg.plant)).collect(),
            fb: MotorFeedback::for_legs(mask),
            tel: Telemetry::zeroed(),
            k: 0,
            seq: 0,
            motor_io_alive: true,
            answer: true,
        };
        b.publish_feedback(0);
        b
    }

    fn slots(&self) -> impl Iterator<Item = usize> {
        let mask = self.fb.leg_mask;
        (0..6usize).filter(move |s| mask & (1 << (s / 3)) != 0)
    }

    fn publish_feedback(&mut self, cycle: u64) {
        self.seq += 1;
        self.fb.cycle = cycle;
        self.fb.sequence = self.seq;
        self.fb.timestamp_ns = self.k * MS + 200_000 + 1;
        for (i, s) in self.slots().enumerate() {
            self.fb.motors[s].angle_rad = self.plants[i].encoder_joint_angle_rad();
            self.fb.motors[s].velocity_rad_s = self.plants[i].joint_velocity_rad_s();
            self.fb.motors[s].current_a = self.plants[i].current_a();
        }
        self.inbox.feedback(self.fb);
    }

    /// One executed cycle; returns the command.
    fn step(&mut self, setpoint: Option<PoseSetpoint>) -> MotorCommand {
        self.step_with(setpoint, None).0
    }

    /// One executed cycle with an operator request; returns the command and its outcome.
    fn step_with(
        &mut self,
        setpoint: Option<PoseSetpoint>,
        request: Option<ControlCommand>,
    ) -> (MotorCommand, Option<RequestOutcome>) {
        self.k += 1;
        if let Some(sp) = setpoint {
            self.inbox.setpoint(sp);
        }
        let (cmd, tel, outcome) =
            self.inbox
                .run(&mut self.cycle, self.k * MS, self.motor_io_alive, request);
        self.tel = tel;
        for (i, s) in self.slots().enumerate() {
            let u = match MotorMode::from_u8(cmd.motors[s].mode) {
                Some(MotorMode::Voltage) => cmd.motors[s].voltage_v,
                _ => 0.0,
            };
            self.plants[i].step(u, 0.001, 0.0);
        }
        if self.answer {
            self.publish_feedback(self.k);
        }
        (cmd, outcome)
    }

    /// A cycle carrying the operator request `c`; its outcome.
    fn request(&mut self, c: ControlCommand) -> RequestOutcome {
        self.step_with(None, Some(c)).1.unwrap()
    }
}

fn setpoint(seq: u64, t_ns: u64, leg: u8, angle: [f64; 3], rate: [f64; 3]) -> PoseSetpoint {
    PoseSetpoint::new(seq, t_ns).with_leg(leg, angle, rate)
}

fn all_zero(cmd: &MotorCommand) -> bool {
    cmd.enable == 0 && cmd.motors.iter().all(|m| m.voltage_v == 0.0)
}

#[test]
fn starts_disabled_commands_zero_and_ignores_setpoints_until_enabled() {
    let mut b = Bench::new(Config::default());
    for k in 1..500u64 {
        let cmd = b.step(Some(setpoint(k, k * MS, 0, [0.1, 0.0, 0.0], [0.0; 3])));
        assert!(all_zero(&cmd));
        assert_eq!(b.cycle.state(), State::Disabled);
    }
    assert_eq!(b.cycle.counters().accepted_setpoints, 0);
    assert!(b.cycle.counters().rejected_setpoints > 0);
    assert!(b.plants.iter().all(|p| p.joint_angle_rad() == 0.0));
}

#[test]
fn enable_needs_feedback() {
    let cfg = Config::default();
    let mut c = Cycle::new(&cfg);
    let (cmd, _, outcome) = Inbox::new().run(&mut c, MS, true, Some(ControlCommand::Enable));
    assert_eq!(outcome, Some(RequestOutcome::NoFeedback));
    assert!(all_zero(&cmd));
}

fn track_flexion(leg: Leg) -> f64 {
    let mut cfg = Config::default();
    cfg.robot.legs = vec![leg];
    let li = leg.index();
    let mut b = Bench::new(cfg);
    b.step(None);
    assert_eq!(b.request(ControlCommand::Enable), RequestOutcome::Accepted);
    let mech = Mechanism::new(&GeometryConfig::default(), leg);
    let mut worst: f64 = 0.0;
    let amp = 20f64.to_radians();
    for k in 1..=3000u64 {
        let t = k as f64 * 0.001;
        // 20°·sin(2πt/2) ramped in over 0.5 s (a velocity step is not a valid setpoint stream).
        let ramp = (t / 0.5).min(1.0);
        let w = std::f64::consts::PI;
        let a = amp * ramp * (w * t).sin();
        let v = amp * ramp * w * (w * t).cos()
            + if t < 0.5 {
                amp / 0.5 * (w * t).sin()
            } else {
                0.0
            };
        b.step(Some(setpoint(
            k,
            b.k * MS + MS,
            li as u8,
            [a, 0.0, 0.0],
            [v, 0.0, 0.0],
        )));
        assert_eq!(
            b.cycle.state(),
            State::Enabled,
            "faults {:?}",
            hiprehab_shm::fault_names(b.cycle.faults()).collect::<Vec<_>>()
        );
        if t > 1.0 {
            let th = mech.ik(&Pose::new(a, 0.0, 0.0)).unwrap().theta_rad;
            for (j, th_j) in th.iter().enumerate() {
                let m = b.tel.motors[li * 3 + j].meas_rad;
                worst = worst.max((m - th_j).abs());
            }
            let fk = b.tel.legs[li].pose_fk_rad;
            assert!((fk[0] - a).abs().to_degrees() < 1.0);
        }
    }
    worst.to_degrees()
}

#[test]
fn tracks_a_flexion_stream_both_legs() {
    for leg in [Leg::Right, Leg::Left] {
        let worst = track_flexion(leg);
        assert!(worst < 0.5, "{leg:?}: worst joint error {worst}°");
    }
}

#[test]
fn two_legs_in_one_loop() {
    let mut cfg = Config::default();
    cfg.robot.legs = vec![Leg::Right, Leg::Left];
    let mut b = Bench::new(cfg);
    b.step(None);
    assert_eq!(b.request(ControlCommand::Enable), RequestOutcome::Accepted);
    for k in 1..=1500u64 {
        let t = k as f64 * 0.001;
        let a = 5f64.to_radians() * (t / 1.5).min(1.0);
        let sp = PoseSetpoint::new(k, b.k * MS + MS)
            .with_leg(0, [a, 0.0, 0.0], [5f64.to_radians() / 1.5, 0.0, 0.0])
            .with_leg(1, [0.0, a, 0.0], [0.0, 5f64.to_radians() / 1.5, 0.0]);
        let cmd = b.step(Some(sp));
        assert_eq!(cmd.motor_count, 6);
    }
    assert_eq!(b.cycle.state(), State::Enabled);
    assert!(b.tel.legs[0].pose_fk_rad[0].to_degrees() > 4.0);
    assert!(b.tel.legs[1].pose_fk_rad[1].to_degrees() > 4.0);
}

#[test]
fn bad_setpoints_are_rejected_without_motion() {
    let mut b = Bench::new(Config::default());
    b.step(None);
    b.request(ControlCommand::Enable);
    let bad = [
        setpoint(1, 2 * MS, 0, [f64::NAN, 0.0, 0.0], [0.0; 3]),
        setpoint(2, 3 * MS, 0, [50f64.to_radians(), 0.0, 0.0], [0.0; 3]),
        setpoint(3, 4 * MS, 0, [30f64.to_radians(), 0.0, 0.0], [0.0; 3]),
        setpoint(4, 5 * MS, 1, [0.0; 3], [0.0; 3]), // left leg not configured
    ];
    for sp in bad {
        b.step(Some(sp));
    }
    for _ in 0..500 {
        b.step(None);
    }
    assert_eq!(b.cycle.counters().rejected_setpoints, 4);
    assert_eq!(b.cycle.counters().accepted_setpoints, 0);
    assert_eq!(b.cycle.state(), State::Enabled);
    for p in &b.plants {
        assert!(
            p.joint_angle_rad().abs().to_degrees() < 0.01,
            "moved {}",
            p.joint_angle_rad().to_degrees()
        );
    }
}

#[test]
fn stale_feedback_faults_within_the_bound_with_zero_command() {
    let cfg = Config::default();
    let n = cfg.daemon.feedback_timeout_cycles as u64;
    let mut b = Bench::new(cfg);
    b.step(None);
    b.request(ControlCommand::Enable);
    for _ in 0..10 {
        b.step(None);
    }
    b.answer = false;
    let mut faulted_at = None;
    for k in 1..=20u64 {
        let cmd = b.step(None);
        if b.cycle.state() == State::Fault && faulted_at.is_none() {
            faulted_at = Some(k);
        }
        if faulted_at.is_some_and(|f| k > f) {
            assert!(all_zero(&cmd));
        }
    }
    let f = faulted_at.expect("no fault");
    assert!(f <= n + 1, "faulted after {f} cycles, bound {n}");
    assert!(b.cycle.faults().intersects(fault::FEEDBACK_STALE));
    // Reset refused while the cause is active, accepted once feedback returns; never re-enables.
    assert!(matches!(
        b.request(ControlCommand::Reset),
        RequestOutcome::Refused(_)
    ));
    b.answer = true;
    b.step(None);
    b.step(None);
    assert_eq!(b.request(ControlCommand::Reset), RequestOutcome::Accepted);
    let cmd = b.step(None);
    assert_eq!(b.cycle.state(), State::Disabled);
    assert!(all_zero(&cmd));
}

#[test]
fn motor_io_dead_faults_immediately() {
    let mut b = Bench::new(Config::default());
    b.step(None);
    b.request(ControlCommand::Enable);
    b.motor_io_alive = false;
    b.step(None);
    assert_eq!(b.cycle.state(), State::Fault);
    assert!(b.cycle.faults().intersects(fault::MOTOR_IO_DEAD));
}

#[test]
fn estop_brakes_and_latches() {
    let mut b = Bench::new(Config::default());
    b.step(None);
    b.request(ControlCommand::Enable);
    b.request(ControlCommand::EStop);
    let cmd = b.step(None);
    assert_eq!(b.cycle.state(), State::EStop);
    assert!(cmd.motors[..3]
        .iter()
        .all(|m| m.mode == MotorMode::Brake as u8 && m.voltage_v == 0.0));
    assert!(matches!(
        b.request(ControlCommand::Enable),
        RequestOutcome::Refused(_)
    ));
    assert_eq!(b.request(ControlCommand::Reset), RequestOutcome::Accepted);
    b.step(None);
    assert_eq!(b.cycle.state(), State::Disabled);
}

#[test]
fn non_finite_feedback_is_never_used() {
    let mut b = Bench::new(Config::default());
    b.step(None);
    b.request(ControlCommand::Enable);
    let mut bad = b.fb;
    bad.sequence += 100;
    bad.motors[0].angle_rad = f64::NAN;
    b.inbox.feedback(bad);
    let cmd = b.step(None);
    assert_eq!(b.cycle.state(), State::Fault);
    assert!(b.cycle.faults().intersects(fault::CONFIG_MISMATCH));
    assert!(all_zero(&cmd));
}

#[test]
fn the_cycle_does_not_allocate() {
    let mut b = Bench::new(Config::default());
    b.step(None);
    b.request(ControlCommand::Enable);
    for k in 1..200u64 {
        b.step(Some(setpoint(k, b.k * MS + MS, 0, [0.0; 3], [0.0; 3])));
    }
    assert!(
        alloc_count::is_active(),
        "the counting allocator must count this thread"
    );
    let before = alloc_count::thread_allocs();
    for k in 200..3200u64 {
        let t = k as f64 * 0.001;
        let a = 0.05 * (t - 0.2).min(1.0) * (3.0 * t).sin();
        b.step(Some(setpoint(k, b.k * MS + MS, 0, [a, 0.0, 0.0], [0.0; 3])));
        b.inbox.setpoint(setpoint(k, 0, 0, [f64::NAN; 3], [0.0; 3]));
    }
    assert_eq!(
        alloc_count::thread_allocs() - before,
        0,
        "heap allocations in 3000 cycles"
    );
    assert_eq!(b.cycle.state(), State::Enabled);
}

#[test]
fn motor_io_command_timeout_before_we_command_is_not_a_fault_but_a_driver_fault_is() {
    let mut b = Bench::new(Config::default());
    b.fb.motors[0].fault = hiprehab_shm::motor_fault::COMMAND_TIMEOUT;
    for _ in 0..5 {
        b.step(None);
    }
    assert_eq!(b.cycle.state(), State::Disabled);
    b.fb.motors[0].fault = MotorFaultBits::empty();
    b.step(None);
    assert_eq!(b.request(ControlCommand::Enable), RequestOutcome::Accepted);
    b.fb.motors[1].fault = hiprehab_shm::motor_fault::OVERCURRENT;
    b.step(None);
    b.step(None);
    assert_eq!(b.cycle.state(), State::Fault);
    assert!(
        b.cycle.faults().intersects(fault::MOTOR_FAULT)
            && b.cycle.faults().intersects(fault::OVERCURRENT)
    );
}

#[test]
fn enable_is_refused_while_a_drive_reports_command_timeout() {
    let mut b = Bench::new(Config::default());
    b.fb.motors[2].fault = hiprehab_shm::motor_fault::COMMAND_TIMEOUT;
    b.step(None);
    assert_eq!(
        b.request(ControlCommand::Enable),
        RequestOutcome::DrivesNotReady(hiprehab_shm::motor_fault::COMMAND_TIMEOUT)
    );
    let cmd = b.step(None);
    assert_eq!(b.cycle.state(), State::Disabled);
    assert!(all_zero(&cmd));
    // Recovered by motor-io: enable goes through.
    b.fb.motors[2].fault = MotorFaultBits::empty();
    b.step(None);
    assert_eq!(b.request(ControlCommand::Enable), RequestOutcome::Accepted);
}

#[test]
fn a_drive_that_stops_itself_while_enabled_latches_a_motor_fault() {
    // A drive's guarding (or motor-io's watchdog) stopped a motor while we command it: that motor
    // no longer follows, so the daemon must not carry on as if it did.
    let mut b = Bench::new(Config::default());
    b.step(None);
    assert_eq!(b.request(ControlCommand::Enable), RequestOutcome::Accepted);
    for _ in 0..10 {
        b.step(None);
    }
    assert_eq!(b.cycle.state(), State::Enabled);
    // One sample with the bit (a drive that resumed with the next command, e.g. after the
    // machine stalled): tolerated.
    b.fb.motors[1].fault = hiprehab_shm::motor_fault::COMMAND_TIMEOUT;
    b.step(None);
    b.fb.motors[1].fault = MotorFaultBits::empty();
    for _ in 0..10 {
        b.step(None);
    }
    assert_eq!(b.cycle.state(), State::Enabled);
    // A drive that stays stopped: MotorFault after feedback_timeout_cycles samples in a row.
    let n = Config::default().daemon.feedback_timeout_cycles;
    b.fb.motors[1].fault = hiprehab_shm::motor_fault::COMMAND_TIMEOUT;
    for _ in 0..n {
        b.step(None);
    }
    assert_eq!(b.cycle.state(), State::Enabled);
    b.step(None);
    let cmd = b.step(None);
    assert_eq!(b.cycle.state(), State::Fault);
    assert!(b.cycle.faults().intersects(fault::MOTOR_FAULT));
    assert!(all_zero(&cmd));
    // Latched: the bit going away does not re-enable anything; reset then needs the cause gone.
    b.fb.motors[1].fault = MotorFaultBits::empty();
    b.step(None);
    assert_eq!(b.cycle.state(), State::Fault);
    assert_eq!(b.request(ControlCommand::Reset), RequestOutcome::Accepted);
    b.step(None);
    assert_eq!(b.cycle.state(), State::Disabled);
}

#[test]
fn late_wake_ups_in_a_row_latch_deadline_miss_but_one_long_stall_does_not() {
    let max = Config::default().daemon.max_late_cycles_in_row;
    let mut b = Bench::new(Config::default());
    b.step(None);
    assert_eq!(b.request(ControlCommand::Enable), RequestOutcome::Accepted);
    // One stall of 20 periods, then on time: one late cycle, tolerated.
    b.inbox.missed = 20;
    b.step(None);
    for _ in 0..5 {
        b.step(None);
    }
    assert_eq!(b.cycle.state(), State::Enabled);
    // `max` late cycles in a row: still tolerated; one more: DeadlineMiss.
    for _ in 0..max {
        b.inbox.missed = 1;
        b.step(None);
    }
    assert_eq!(b.cycle.state(), State::Enabled);
    b.inbox.missed = 1;
    let cmd = b.step(None);
    assert_eq!(b.cycle.state(), State::Fault);
    assert!(b.cycle.faults().intersects(fault::DEADLINE_MISS));
    assert!(all_zero(&cmd));
    assert_eq!(b.cycle.late_cycles_in_row_max(), max + 1);
    // Reset needs the cause gone: refused while still late, accepted once on time.
    assert_ne!(b.request(ControlCommand::Reset), RequestOutcome::Accepted);
    b.step(None);
    assert_eq!(b.request(ControlCommand::Reset), RequestOutcome::Accepted);
}

#[test]
fn a_bus_off_latches_bus_fault_and_reset_works_once_the_bus_is_back() {
    let mut b = Bench::new(Config::default());
    b.step(None);
    assert_eq!(b.request(ControlCommand::Enable), RequestOutcome::Accepted);
    b.step(None);
    // motor-io counts one bus-off (cumulative counter).
    b.fb.bus.bus_off_count = 1;
    b.step(None);
    let cmd = b.step(None);
    assert_eq!(b.cycle.state(), State::Fault);
    assert!(b.cycle.faults().intersects(fault::BUS_FAULT));
    assert!(all_zero(&cmd));
    // The count stays at 1 (it never goes down): the cause is the event, so reset is possible.
    b.step(None);
    assert_eq!(b.request(ControlCommand::Reset), RequestOutcome::Accepted);
    b.step(None);
    assert_eq!(b.cycle.state(), State::Disabled);
    assert_eq!(b.request(ControlCommand::Enable), RequestOutcome::Accepted);
    b.step(None);
    assert_eq!(b.cycle.state(), State::Enabled);
    // A second bus-off latches again.
    b.fb.bus.bus_off_count = 2;
    b.step(None);
    b.step(None);
    assert_eq!(b.cycle.state(), State::Fault);
}

/// A leg whose three motors are blocked at 0 rad (a mechanical stop): each draws the current of
/// a stalled DC motor under its command, `I⁺ = a·I + (1 − a)·u/R` over the 1 ms period
/// (`a = exp(−T·R/L)`, exact for a constant voltage), clamped to the drive's peak.
struct BlockedLeg {
    cycle: Cycle,
    inbox: Inbox,
    cfg: Config,
    fb: MotorFeedback,
    current_a: [f64; 3],
    k: u64,
}

impl BlockedLeg {
    fn new(cfg: Config) -> Self {
        let mut b = Self {
            cycle: Cycle::new(&cfg),
            inbox: Inbox::new(),
            fb: MotorFeedback::for_legs(1),
            cfg,
            current_a: [0.0; 3],
            k: 0,
        };
        b.answer(0);
        b
    }

    fn answer(&mut self, cycle: u64) {
        self.fb.cycle = cycle;
        self.fb.sequence = cycle + 1;
        self.fb.timestamp_ns = self.k * MS + 200_000 + 1;
        for j in 0..3 {
            self.fb.motors[j].current_a = self.current_a[j];
        }
        self.inbox.feedback(self.fb);
    }

    /// One cycle holding pose `alpha_rad`; returns the command and the telemetry.
    fn step(&mut self, alpha_rad: f64) -> (MotorCommand, Telemetry) {
        let (cmd, tel, _) = self.step_with(alpha_rad, None);
        (cmd, tel)
    }

    /// [`BlockedLeg::step`] with an operator request; its outcome too.
    fn step_with(
        &mut self,
        alpha_rad: f64,
        request: Option<ControlCommand>,
    ) -> (MotorCommand, Telemetry, Option<RequestOutcome>) {
        self.k += 1;
        let now = self.k * MS;
        self.inbox
            .setpoint(setpoint(self.k, now, 0, [alpha_rad, 0.0, 0.0], [0.0; 3]));
        let (cmd, tel, outcome) = self.inbox.run(&mut self.cycle, now, true, request);
        let p = &self.cfg.plant;
        let a = (-0.001 * p.resistance_ohm / p.inductance_h).exp();
        for j in 0..3 {
            let u = if cmd.motors[j].mode == MotorMode::Voltage as u8 {
                cmd.motors[j].voltage_v
            } else {
                0.0
            };
            let i = a * self.current_a[j] + (1.0 - a) * u / p.resistance_ohm;
            self.current_a[j] = i.clamp(-p.current_limit_a, p.current_limit_a);
        }
        self.answer(self.k);
        (cmd, tel, outcome)
    }

    /// A cycle holding pose `alpha_rad` with the operator request `c`; its outcome.
    fn request(&mut self, alpha_rad: f64, c: ControlCommand) -> RequestOutcome {
        self.step_with(alpha_rad, Some(c)).2.unwrap()
    }
}

/// τ and the trip level as given; a plain PD of 2200 V/rad (the paper's comparison law), so that
/// 1° of error saturates the command whatever the controller's tuning.
fn thermal_config(tau_s: f64, trip_rise_frac: f64) -> Config {
    let mut cfg = Config::default();
    cfg.controller.mode = hiprehab_core::controller::ControlMode::Pd;
    cfg.controller.kp0_v_per_rad = 2200.0;
    cfg.thermal.winding_time_constant_s = tau_s;
    cfg.thermal.trip_rise_frac = trip_rise_frac;
    cfg
}

#[test]
fn a_blocked_motor_warns_then_derates_to_the_rated_current_and_never_passes_its_permitted_load() {
    use hiprehab_shm::warning;
    // τ = 1 s, trip at the rated steady rise (the shipped trip level).
    let mut b = BlockedLeg::new(thermal_config(1.0, 1.0));
    b.step(0.0);
    assert_eq!(
        b.request(0.0, ControlCommand::Enable),
        RequestOutcome::Accepted
    );
    let alpha = 1f64.to_radians();
    let r = b.cfg.plant.resistance_ohm;
    let (mut warn_at, mut derate_at) = (None, None);
    let mut last_limit = f64::INFINITY;
    let mut prev_limit = b.cfg.plant.current_limit_a;
    for k in 1..=10_000u64 {
        let (cmd, tel) = b.step(alpha);
        assert_eq!(
            b.cycle.state(),
            State::Enabled,
            "cycle {k}: {:?}",
            hiprehab_shm::fault_names(b.cycle.faults()).collect::<Vec<_>>()
        );
        let m = tel.motors[0];
        if tel.warning_bits & warning::THERMAL != 0 {
            warn_at.get_or_insert(k);
        }
        if tel.warning_bits & warning::THERMAL_DERATE != 0 {
            derate_at.get_or_insert(k);
            // The command keeps the steady current within the allowed one (blocked: no back-EMF) …
            assert!(
                cmd.motors[0].voltage_v.abs() <= r * m.current_limit_a + 1e-9,
                "cycle {k}: {m:?}"
            );
            // … and the allowed current only falls while the load rises.
            assert!(m.current_limit_a <= last_limit + 1e-12);
            last_limit = m.current_limit_a;
        }
        // The measured current answers the previous cycle's command, made with the previous
        // cycle's limit; the winding's current lags it by a = exp(−T·R/L) = 0.26 of one cycle's
        // fall of the limit (≤ 37 A/s at τ = 1 s: 0.01 A).
        assert!(
            m.current_a.abs() <= prev_limit + 0.015,
            "cycle {k}: {m:?}, previous limit {prev_limit}"
        );
        prev_limit = m.current_limit_a;
        assert!(m.i2t_frac < 1.0, "cycle {k}: {m:?}");
    }
    // At the drive's peak (4 × the rated heat) from cold, x = 4(1 − e^(−t/τ)): the warning at
    // 0.7 after τ·ln(4/3.3) = 192 ms, the derating at 0.8 after τ·ln(4/3.2) = 223 ms, 30.8 ms
    // later. The shaped reference takes a few tens of ms to saturate the command: later, never
    // sooner.
    let (warn_at, derate_at) = (warn_at.unwrap(), derate_at.unwrap());
    assert!((192..=250).contains(&warn_at), "warning at cycle {warn_at}");
    assert!(
        (30..=32).contains(&(derate_at - warn_at)),
        "warning at {warn_at}, derating at {derate_at}"
    );
    // Settled at the rated current, just below the permitted load.
    let st = b.cycle.thermal_status(0).unwrap();
    assert!(st.i2t_frac > 0.99 && st.current_limit_a < 2.35, "{st:?}");
    assert!((b.current_a[0].abs() - st.current_limit_a).abs() < 0.01);
    assert!(b.cycle.i2t_frac_max()[0] < 1.0);
}

#[test]
fn a_thermal_trip_latches_zeroes_the_motors_refuses_reset_until_cooled_and_survives_reset() {
    use hiprehab_shm::warning;
    // Trip at 0.9 of the rated rise: the derated rated current (x → 1) passes it.
    let mut b = BlockedLeg::new(thermal_config(1.0, 0.9));
    b.step(0.0);
    assert_eq!(
        b.request(0.0, ControlCommand::Enable),
        RequestOutcome::Accepted
    );
    let alpha = 1f64.to_radians();
    for _ in 0..100 {
        b.step(alpha);
    }
    assert!(alloc_count::is_active());
    let before = alloc_count::thread_allocs();
    let mut tripped_at = None;
    for k in 1..=10_000u64 {
        let (cmd, tel) = b.step(alpha);
        if tel.fault_bits.intersects(fault::THERMAL_OVERLOAD) {
            tripped_at = Some(k);
            assert_eq!(tel.state, State::Fault as u8);
            assert!(
                tel.motors[0].i2t_frac >= 1.0 && tel.warning_bits & warning::THERMAL_DERATE != 0
            );
            break;
        }
        assert!(cmd.enable == 1, "cycle {k}");
    }
    assert!(tripped_at.is_some(), "no trip in 10 s");
    // From now on: zero commands; reset refused while the load is above the reset level (0.5).
    // A reset in every cycle: judged on the previous cycle's causes, whose load is `f`.
    let mut refused = 0;
    let mut cooled_at = None;
    let (cmd, tel) = b.step(alpha);
    assert!(all_zero(&cmd));
    let mut f = tel.motors[0].i2t_frac;
    for k in 1..=5_000u64 {
        let (cmd, tel, outcome) = b.step_with(alpha, Some(ControlCommand::Reset));
        assert!(all_zero(&cmd), "cycle {k}");
        match outcome.unwrap() {
            RequestOutcome::Refused(hiprehabd::supervisor::Refusal::CauseActive) => {
                assert!(f > 0.5, "cycle {k}: refused at {f}");
                refused += 1;
            }
            RequestOutcome::Accepted => {
                assert!(f <= 0.5 + 1e-3, "cycle {k}: accepted at {f}");
                cooled_at = Some(k);
                break;
            }
            o => panic!("cycle {k}: {o:?}"),
        }
        f = tel.motors[0].i2t_frac;
    }
    // Cooling at 0 A from x ≥ 0.9 to 0.45 (= 0.5 × 0.9): τ·ln 2 = 693 ms.
    let cooled_at = cooled_at.expect("reset never accepted");
    assert!(
        refused > 600 && (690..=700).contains(&cooled_at),
        "{refused} refusals, accepted at {cooled_at}"
    );
    assert_eq!(b.cycle.state(), State::Disabled);
    // Reset did not reset the estimator.
    let st = b.cycle.thermal_status(0).unwrap();
    assert!(st.i2t_frac > 0.49 && st.i2t_frac <= 0.5 + 1e-3, "{st:?}");
    assert!(b.cycle.i2t_frac_max()[0] >= 1.0);
    assert_eq!(
        alloc_count::thread_allocs() - before,
        0,
        "heap allocations through warn, derate, trip and reset"
    );
    // It keeps cooling while disabled, and enable works again.
    for _ in 0..100 {
        b.step(0.0);
    }
    assert!(b.cycle.thermal_status(0).unwrap().i2t_frac < st.i2t_frac);
    assert_eq!(
        b.request(0.0, ControlCommand::Enable),
        RequestOutcome::Accepted
    );
}

/// Issue 11, finding 2 (the ROM wall), measured on the simulated limb: a stream valid sample by
/// sample — accelerating at the limit to 250°/s and running into the range-of-motion edge, its
/// rate still pointing outwards there — overshot the 35° edge by 4.9° and latched PoseLimit. The
/// shaper now brakes ahead of the edge at the acceleration limit: the limb (FK of the plants'
/// encoders) stays within the range up to the tracking lag, and the robot stays Enabled.
#[test]
fn a_valid_stream_into_the_range_edge_stops_the_limb_inside_the_range() {
    let cfg = Config::default();
    let l = cfg.limits;
    for (axis, sign) in [(0usize, 1.0), (0, -1.0), (1, 1.0), (2, -1.0)] {
        let mut b = Bench::new(cfg.clone());
        b.step(None);
        assert_eq!(b.request(ControlCommand::Enable), RequestOutcome::Accepted);
        let rom = [l.alpha_deg, l.beta_deg, l.gamma_deg][axis];
        let edge = if sign > 0.0 { rom[1] } else { rom[0] }.to_radians();
        let (v_max, a_max) = (
            l.max_rate_deg_s.to_radians(),
            l.max_accel_deg_s2.to_radians(),
        );
        let (mut x, mut v) = (0.0f64, 0.0f64);
        let mut beyond_deg = f64::NEG_INFINITY;
        for k in 1..=1500u64 {
            if x != edge {
                v = (v + a_max * 0.001).min(v_max);
                x += sign * v * 0.001;
                if sign * (x - edge) >= 0.0 {
                    x = edge;
                }
            }
            let mut angle = [0.0; 3];
            let mut rate = [0.0; 3];
            angle[axis] = x;
            rate[axis] = sign * v;
            b.step(Some(setpoint(k, b.k * MS + MS, 0, angle, rate)));
            assert_eq!(
                b.cycle.state(),
                State::Enabled,
                "axis {axis} towards {}°: faults {:?} at k={k}, limb {:.2}°",
                edge.to_degrees(),
                hiprehab_shm::fault_names(b.cycle.faults()).collect::<Vec<_>>(),
                b.tel.legs[0].pose_fk_rad[axis].to_degrees()
            );
            let r = b.tel.legs[0].pose_ref_rad[axis];
            assert!(
                sign * (r - edge) <= 0.0,
                "reference beyond the edge: {}°",
                r.to_degrees()
            );
            beyond_deg =
                beyond_deg.max(sign * (b.tel.legs[0].pose_fk_rad[axis] - edge).to_degrees());
        }
        eprintln!(
            "axis {axis} towards {:.0}°: limb at most {beyond_deg:.3}° beyond the edge",
            edge.to_degrees()
        );
        assert!(
            beyond_deg < 0.1,
            "axis {axis}: the limb went {beyond_deg:.3}° beyond the edge"
        );
        assert_eq!(
            b.cycle.counters().rejected_setpoints,
            0,
            "the stream was valid"
        );
    }
}

/// Issue 11, finding 7: a restarted motor-io numbers its feedback from 1 again, and the daemon
/// refused it (reset blocked for as long as the old motor-io had run). Now a lower sequence with a
/// newer timestamp is a restart, accepted while not Enabled; while Enabled it is refused (the
/// restart faults), and a replayed old sample (an older timestamp) is refused in every state.
#[test]
fn reset_works_after_a_motor_io_restart_and_replayed_feedback_stays_rejected() {
    let mut b = Bench::new(Config::default());
    b.step(None);
    assert_eq!(b.request(ControlCommand::Enable), RequestOutcome::Accepted);
    for _ in 0..5000 {
        b.step(None);
    }
    let old = b.fb;
    assert!(old.sequence > 5000);
    // A replay of an old sample while Enabled: refused, the state is unchanged.
    let mut replay = old;
    replay.sequence = 10;
    replay.timestamp_ns = 10 * MS;
    let stale_before = b.cycle.counters().stale_feedback;
    b.inbox.feedback(replay);
    b.step(None);
    assert_eq!(b.cycle.counters().stale_feedback, stale_before + 1);
    assert_eq!(b.cycle.state(), State::Enabled);
    // motor-io restarts while Enabled: its samples (from 1, newer timestamps) are refused and the
    // feedback goes stale: Fault, zero command.
    b.seq = 0;
    let n = Config::default().daemon.feedback_timeout_cycles as u64;
    for _ in 0..=n + 1 {
        b.step(None);
    }
    assert_eq!(b.cycle.state(), State::Fault);
    assert!(b.cycle.faults().intersects(fault::FEEDBACK_STALE));
    // In Fault the new motor-io is recognised; reset works within a few cycles.
    let mut reset_after = None;
    for k in 1..=10u64 {
        b.step(None);
        if b.request(ControlCommand::Reset) == RequestOutcome::Accepted {
            reset_after = Some(k);
            break;
        }
    }
    assert!(reset_after.expect("reset refused after a motor-io restart") <= 2);
    b.step(None);
    assert_eq!(b.cycle.state(), State::Disabled);
    // Disabled: a replayed sample of the old motor-io (higher sequence, older timestamp) is
    // refused; so is one of the new motor-io's own past samples.
    let fresh = b.fb;
    let stale_before = b.cycle.counters().stale_feedback;
    let mut replay = fresh;
    replay.sequence = fresh.sequence - 1;
    replay.timestamp_ns = fresh.timestamp_ns - MS;
    b.inbox.feedback(replay);
    b.step(None);
    assert_eq!(b.cycle.counters().stale_feedback, stale_before + 1);
    // And the robot can be enabled on the new motor-io's feedback and track.
    assert_eq!(b.request(ControlCommand::Enable), RequestOutcome::Accepted);
    for k in 1..=100u64 {
        b.step(Some(setpoint(k, b.k * MS + MS, 0, [0.0; 3], [0.0; 3])));
    }
    assert_eq!(b.cycle.state(), State::Enabled);
}

/// Issue 11, finding 10: the rejection counters saw only the ≤ 4 samples of a flood that the
/// subscriber buffer held per cycle. The samples overwritten before the daemon drained them are
/// counted from the sequence gaps, so received (accepted + rejected) + missed = sent.
#[test]
fn setpoints_overwritten_before_the_cycle_drains_them_are_counted() {
    let mut b = Bench::new(Config::default());
    b.step(None);
    assert_eq!(b.request(ControlCommand::Enable), RequestOutcome::Accepted);
    // A flood of 300 invalid samples per cycle (NaN) of which the buffer keeps the newest 4.
    let mut seq = 0u64;
    for _ in 0..100 {
        let now = b.k * MS + MS;
        for s in 0..300u64 {
            seq += 1;
            if s >= 296 {
                b.inbox
                    .setpoint(setpoint(seq, now, 0, [f64::NAN, 0.0, 0.0], [0.0; 3]));
            }
        }
        b.step(None);
    }
    let c = b.cycle.counters();
    assert_eq!(c.rejected_setpoints, 400);
    // Counted from the first received sample (the 296 before it are indistinguishable from a
    // stream that started at 297).
    assert_eq!(
        c.rejected_setpoints + c.accepted_setpoints + b.cycle.setpoints_missed(),
        seq - 296
    );
    assert_eq!(b.cycle.state(), State::Enabled);
}

#[test]
fn a_tracking_error_latches_before_the_command_computed_on_it_goes_out() {
    // Feedback that arrives after a stall with the limb far from the reference (a guest stall
    // under TCG let it drift 16°; the PD then asked for the full rail): the fault latches in that
    // cycle and its command is already Fault's zero drive, not the saturated one.
    let cfg = Config::default();
    let max_rad = cfg.limits.max_tracking_error_deg.to_radians();
    let mut b = Bench::new(cfg);
    b.step(None);
    assert_eq!(b.request(ControlCommand::Enable), RequestOutcome::Accepted);
    for _ in 0..20 {
        b.step(None);
    }
    assert_eq!(b.cycle.state(), State::Enabled);
    let jump_rad = 3.0 * max_rad;
    let mut fb = b.fb;
    b.seq += 1;
    fb.sequence = b.seq;
    fb.timestamp_ns += 1;
    fb.motors[0].angle_rad += jump_rad;
    b.inbox.feedback(fb);
    let cmd = b.step(None);
    assert_eq!(b.cycle.state(), State::Fault);
    assert!(b.cycle.faults().contains(fault::TRACKING_ERROR));
    assert!(
        all_zero(&cmd),
        "the tripping cycle sent {:?}",
        cmd.motors.map(|m| m.voltage_v)
    );
    // The telemetry of that cycle shows the error that tripped it, the command as sent (0 V),
    // and what the controller would have commanded.
    let m = &b.tel.motors[0];
    assert!(m.e_rad.abs() > 2.0 * max_rad, "e {} rad", m.e_rad);
    assert_eq!(m.u_v, 0.0);
    assert!(m.u_unsat_v.abs() > 1.0, "u_unsat {} V", m.u_unsat_v);
    assert!(b.tel.fault_bits.contains(fault::TRACKING_ERROR));
    // Held at zero afterwards, until the operator's reset; reset never enables.
    for _ in 0..5 {
        assert!(all_zero(&b.step(None)));
    }
    assert_eq!(b.request(ControlCommand::Reset), RequestOutcome::Accepted);
    assert!(all_zero(&b.step(None)));
    assert_eq!(b.cycle.state(), State::Disabled);
}
