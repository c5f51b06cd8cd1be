//! The `can_cia402` backend's frame-level logic without sockets: a fake [`CanPort`] with the
//! emulator's CiA 402 drives (`hiprehab_emulator::cia402`) and plant behind it. Boot (SDO writes,
//! read-backs, rated values), an SDO abort at boot, the power state machine driven by the
//! daemon's command (enable, torque, disable, quick stop), a drive faulting by itself, the
//! operator's fault reset, the automatic reset of a deadline fault, heartbeat loss, the budget;
//! the drives' EDS files checked before the first frame (`motor_io.eds_files`).

use std::cell::RefCell;
use std::collections::VecDeque;
use std::rc::Rc;
use std::time::Duration;

use hiprehab_bus::can::{CanFrame, NodeId};
use hiprehab_bus::cia402::{Controlword, LegRpdo, PowerState, SpeedPredictor};
use hiprehab_core::config::{BackendKind, Config};
use hiprehab_emulator::cia402::{drive_filters, Cia402Drives, Cia402Faults};
use hiprehab_emulator::inject::{Injector, LinkFaults};
use hiprehab_emulator::rig::{Guarding, MotorFaults, Rig};
use hiprehab_motor_io::can::{CanPort, RxFrame, TxError};
use hiprehab_motor_io::can_cia402::{cia402_filter_ids, Cia402Backend, Cia402Settings};
use hiprehab_motor_io::{BackendError, MotorBackend, ValidatedCommand};
use hiprehab_shm::{
    motor_fault, motor_status, now_ns, MotorCommand, MotorDrive, MotorFeedback, LEG_MASK_RIGHT,
};

/// The CiA 402 drives of one bus behind a synchronous fake port.
struct FakeBus {
    rig: Rig,
    inj: Injector,
    drives: Cia402Drives,
    rx: VecDeque<RxFrame>,
    node_ids: Vec<NodeId>,
    /// Heartbeats of these nodes are swallowed.
    mute_heartbeat: Vec<u8>,
    /// Every leg RPDO the master sent, newest last.
    rpdos: Vec<LegRpdo>,
    /// Frames of the master the drives' filters dropped.
    filtered: usize,
    /// Refuse this many sends with ENOBUFS.
    queue_full: usize,
    /// Every frame the master sent, in order (shared: it outlives a refused backend).
    sent: Rc<RefCell<Vec<CanFrame>>>,
}

impl FakeBus {
    fn new(faults: Cia402Faults, ids: &[u8]) -> Self {
        let now = now_ns();
        let rig = Rig::from_config(
            &config(),
            None,
            Guarding::Latched,
            MotorFaults::default(),
            now,
        )
        .unwrap();
        let ids: Vec<NodeId> = ids.iter().map(|&i| NodeId::new(i).unwrap()).collect();
        let drives = Cia402Drives::new(&ids, 0, &rig, faults, now);
        Self {
            rig,
            inj: Injector::new(LinkFaults::default(), now),
            drives,
            rx: VecDeque::new(),
            node_ids: ids,
            mute_heartbeat: Vec::new(),
            rpdos: Vec::new(),
            filtered: 0,
            queue_full: 0,
            sent: Rc::default(),
        }
    }

    fn deliver(&mut self, out: Vec<CanFrame>) {
        let accepted = cia402_filter_ids(&self.node_ids);
        for f in out {
            let node = (f.id & 0x7F) as u8;
            if f.id & 0x780 == 0x700 && self.mute_heartbeat.contains(&node) {
                continue;
            }
            if accepted.contains(&f.id) {
                self.rx.push_back(RxFrame::Data(f));
            }
        }
    }

    fn node(&self, k: usize) -> NodeId {
        self.node_ids[k]
    }
}

impl CanPort for FakeBus {
    fn send(&mut self, frame: &CanFrame) -> Result<(), TxError> {
        if self.queue_full > 0 {
            self.queue_full -= 1;
            return Err(TxError::QueueFull);
        }
        self.sent.borrow_mut().push(*frame);
        if frame.id == 0x200 + u16::from(self.node_ids[0].get()) {
            if let Some(r) = LegRpdo::decode(frame) {
                self.rpdos.push(r);
            }
        }
        let passes = drive_filters(&self.node_ids)
            .iter()
            .any(|&(id, mask)| frame.id & mask == id & mask);
        if !passes {
            self.filtered += 1;
            return Ok(());
        }
        let mut out = Vec::new();
        let now = now_ns();
        self.drives
            .on_frame(&mut self.rig, &mut self.inj, frame, now, &mut out);
        self.deliver(out);
        Ok(())
    }

    fn recv(&mut self) -> Result<Option<RxFrame>, std::io::ErrorKind> {
        let mut out = Vec::new();
        let now = now_ns();
        self.rig.step_to(now);
        self.drives
            .tick(&mut self.rig, &mut self.inj, now, &mut out);
        self.deliver(out);
        Ok(self.rx.pop_front())
    }

    fn raw_fd(&self) -> Option<std::os::fd::RawFd> {
        None
    }
}

/// The drives' RPDO deadline, ms: far above this machine's stalls, so a descheduled test thread
/// never trips it; the deadline test waits longer on purpose.
const DEADLINE_MS: u64 = 100;

fn config() -> Config {
    let mut cfg = Config::default();
    cfg.daemon.feedback_timeout_cycles = 50;
    cfg.motor_io.sample_lead_us = 600;
    cfg.motor_io.drive_command_timeout_ms = DEADLINE_MS as _;
    cfg.motor_io.backend = BackendKind::CanCia402;
    cfg
}

fn settings() -> Cia402Settings {
    Cia402Settings::from_config(&config(), Some("fake0")).unwrap()
}

fn backend(faults: Cia402Faults) -> Cia402Backend<FakeBus> {
    Cia402Backend::with_ports(settings(), vec![FakeBus::new(faults, &[1, 2, 3])])
        .unwrap_or_else(|e| panic!("{e}"))
}

fn command(cycle: u64, drive: Option<MotorDrive>) -> ValidatedCommand {
    let now = now_ns();
    let mut c = MotorCommand::disabled(cycle, now, LEG_MASK_RIGHT);
    if let Some(d) = drive {
        c.enable = 1;
        for s in 0..3 {
            c.motors[s] = d;
        }
    }
    ValidatedCommand::from_command(&c, LEG_MASK_RIGHT, now, 20_000_000).unwrap()
}

struct Step {
    fb: MotorFeedback,
    publish: bool,
    cycle: Option<u64>,
    result: Result<(), BackendError>,
}

fn step_with(b: &mut Cia402Backend<FakeBus>, cmd: &ValidatedCommand) -> Step {
    b.write(cmd, now_ns()).unwrap();
    b.request_sample(now_ns()).unwrap();
    let mut fb = MotorFeedback::for_legs(LEG_MASK_RIGHT);
    let result = b.read(now_ns(), &mut fb);
    Step {
        fb,
        publish: b.publishable(),
        cycle: b.answered_cycle(),
        result,
    }
}

fn run(
    b: &mut Cia402Backend<FakeBus>,
    cycles: std::ops::Range<u64>,
    drive: Option<MotorDrive>,
) -> Step {
    let mut last = None;
    for c in cycles {
        last = Some(step_with(b, &command(c, drive)));
        std::thread::sleep(Duration::from_micros(900));
    }
    last.unwrap()
}

fn last_rpdo(b: &mut Cia402Backend<FakeBus>) -> LegRpdo {
    *b.port_mut(0).unwrap().rpdos.last().unwrap()
}

fn power(b: &mut Cia402Backend<FakeBus>, k: usize) -> Option<PowerState> {
    let port = b.port_mut(0).unwrap();
    let n = port.node(k);
    port.drives.power_state(n)
}

#[test]
fn boot_configures_reads_back_and_starts_every_drive() {
    let mut b = backend(Cia402Faults::default());
    // Each drive's boot was timed, in bus and slot order.
    let boots: Vec<(String, u8, u64)> = b
        .boot_times_ns()
        .map(|(i, n, ns)| (i.to_string(), n, ns))
        .collect();
    assert_eq!(
        boots.iter().map(|x| x.1).collect::<Vec<_>>(),
        [1, 2, 3],
        "{boots:?}"
    );
    assert!(
        boots.iter().all(|x| x.2 > 0 && x.2 < 10_000_000_000),
        "{boots:?}"
    );
    let port = b.port_mut(0).unwrap();
    for k in 0..3 {
        let n = port.node(k);
        assert_eq!(
            port.drives.state(n),
            Some(hiprehab_bus::can::NmtState::Operational)
        );
        assert_eq!(
            port.drives.power_state(n),
            Some(PowerState::SwitchOnDisabled)
        );
    }
    // Per drive: 31 writes, 25 read-backs, 3 rated values read, all answered, none aborted.
    let s = port.drives.cia402_stats();
    assert_eq!(s.sdo_responses, 3 * (31 + 25 + 3), "{s:?}");
    assert_eq!(s.sdo_aborts, 0);
    assert_eq!(port.filtered, 0, "every master frame reached the drives");
    // The scale uses the drive's own rated values (0x6075, 0x6076, 0x6072).
    let drive_scale = port.drives.scale();
    for slot in 0..3 {
        assert_eq!(b.scale(slot), Some(drive_scale));
    }
    // Disabled: the controlword is disable voltage, no torque, the joints stay.
    let s = run(&mut b, 1..20, None);
    assert!(s.result.is_ok(), "{:?}", s.result);
    assert!(s.publish);
    assert_eq!(s.cycle, Some(19));
    assert_eq!(
        last_rpdo(&mut b),
        LegRpdo {
            controlword: Controlword::CMD_DISABLE_VOLTAGE,
            torque_permille: [0; 3]
        }
    );
    assert!(s.fb.motors[0].fault.is_empty(), "{:?}", s.fb.motors[0]);
    assert_eq!(s.fb.motors[0].status & motor_status::ENABLED, 0);
    assert_ne!(s.fb.motors[0].status & motor_status::ONLINE, 0);
    assert_eq!(s.fb.bus.total(), 0, "{:?}", s.fb.bus);
    assert_eq!(b.stats().timeouts, 0);
    assert!(b.stats().heartbeats_tx >= 1);
    assert_eq!(settings().budget_text(), "fake0 63.2 %");
}

#[test]
fn an_sdo_abort_at_boot_refuses_the_start_naming_node_and_object() {
    let e = Cia402Backend::with_ports(
        settings(),
        vec![FakeBus::new(
            Cia402Faults {
                sdo_abort_index: Some(0x1600),
                ..Default::default()
            },
            &[1, 2, 3],
        )],
    )
    .err()
    .expect("0x1600 is refused");
    assert!(e.contains("node 1"), "{e}");
    assert!(e.contains("0x1600:00"), "{e}");
    assert!(e.contains("0x06090030"), "{e}");
    // A drive that is not there: no boot-up message.
    let e = Cia402Backend::with_ports(
        Cia402Settings {
            boot_timeout_ns: 50_000_000,
            ..settings()
        },
        vec![FakeBus::new(Cia402Faults::default(), &[1, 3])],
    )
    .err()
    .expect("node 2 is missing");
    assert!(e.contains("node 2"), "{e}");
    assert!(e.contains("no boot-up message"), "{e}");
}

#[test]
fn enable_torque_then_disable_and_quick_stop() {
    let mut b = backend(Cia402Faults::default());
    run(&mut b, 1..5, None);
    // The daemon enables: shutdown, switch on, enable operation, one per cycle.
    let v = 2.0;
    let mut cws = Vec::new();
    for c in 5..9 {
        step_with(&mut b, &command(c, Some(MotorDrive::voltage(v))));
        cws.push(last_rpdo(&mut b).controlword);
        std::thread::sleep(Duration::from_micros(900));
    }
    assert_eq!(
        cws,
        [
            Controlword::CMD_SHUTDOWN,
            Controlword::CMD_SWITCH_ON,
            Controlword::CMD_ENABLE_OPERATION,
            Controlword::CMD_ENABLE_OPERATION
        ]
    );
    for k in 0..3 {
        assert_eq!(power(&mut b, k), Some(PowerState::OperationEnabled));
    }
    // +V → the target torque the plant's model gives at the speed predicted from the measured
    // one and the torques sent since (PROTOCOL §9.5; the drives answer every SYNC here, so each
    // command sees a new answer). `predicted` mirrors the backend's predictor from the RPDOs on
    // the wire (one SYNC per cycle, the SYNCs numbered by cycle here); it has their whole
    // history after two commands.
    let p = config().plant;
    let scale = b.scale(0).unwrap();
    let mut predicted = SpeedPredictor::new(
        settings().can.period_s,
        p.motor_side_inertia_kg_m2(),
        p.gear_ratio,
    );
    let mut prev_velocity = 0.0;
    let mut s = None;
    for c in 9..200 {
        let st = step_with(&mut b, &command(c, Some(MotorDrive::voltage(v))));
        let w = predicted.joint_velocity_rad_s(Some(c - 1), prev_velocity);
        let current_a = (v - p.ke_v_s_per_rad() * p.gear_ratio * w) / p.resistance_ohm;
        let expected =
            (p.ct_nm_per_a() * current_a * 1e6 / f64::from(scale.rated_torque_mnm)).round();
        let sent = last_rpdo(&mut b);
        predicted.commanded(scale.torque_nm(sent.torque_permille[0]));
        predicted.on_sync(c);
        assert_eq!(sent.controlword, Controlword::CMD_ENABLE_OPERATION);
        assert!(
            c < 11 || (f64::from(sent.torque_permille[0]) - expected).abs() <= 1.0,
            "cycle {c}: {} ‰ sent, {expected} ‰ expected at {w} rad/s ({prev_velocity} measured)",
            sent.torque_permille[0]
        );
        prev_velocity = st.fb.motors[0].velocity_rad_s;
        s = Some(st);
        std::thread::sleep(Duration::from_micros(900));
    }
    let s = s.unwrap();
    assert!(s.result.is_ok(), "{:?}", s.result);
    let m = &s.fb.motors[0];
    assert!(m.angle_rad > 0.005, "{m:?}");
    assert!(m.velocity_rad_s > 0.0, "{m:?}");
    assert!(m.current_a > 0.0, "{m:?}");
    assert!(m.fault.is_empty(), "{m:?}");
    assert_eq!(
        m.status,
        motor_status::ONLINE
            | motor_status::CALIBRATED
            | motor_status::ENABLED
            | motor_status::VOLTAGE_MODE
    );
    // Rated voltage exceeded: clamped and reported.
    let st = step_with(&mut b, &command(200, Some(MotorDrive::voltage(100.0))));
    assert_ne!(st.fb.motors[0].status & motor_status::SATURATED, 0);
    // Disable: disable voltage, the drives report Switch on disabled, no torque.
    let s = run(&mut b, 201..205, None);
    assert_eq!(
        last_rpdo(&mut b),
        LegRpdo {
            controlword: Controlword::CMD_DISABLE_VOLTAGE,
            torque_permille: [0; 3]
        }
    );
    for k in 0..3 {
        assert_eq!(power(&mut b, k), Some(PowerState::SwitchOnDisabled));
    }
    assert_eq!(s.fb.motors[0].status & motor_status::ENABLED, 0);
    assert!(s.fb.motors[0].fault.is_empty(), "disabling is not a fault");
    // Enable again, then the E-stop's brake: quick stop, then Switch on disabled once still.
    run(&mut b, 205..260, Some(MotorDrive::voltage(v)));
    assert_eq!(power(&mut b, 0), Some(PowerState::OperationEnabled));
    let braked = ValidatedCommand::braked(260, LEG_MASK_RIGHT);
    let st = step_with(&mut b, &braked);
    assert_eq!(last_rpdo(&mut b).controlword, Controlword::CMD_QUICK_STOP);
    assert_eq!(last_rpdo(&mut b).torque_permille, [0; 3]);
    assert!(
        st.fb.motors[0].fault.is_empty(),
        "a commanded stop is not a fault"
    );
    let mut stopped = false;
    for _ in 0..2000 {
        step_with(&mut b, &braked);
        if (0..3).all(|k| power(&mut b, k) == Some(PowerState::SwitchOnDisabled)) {
            stopped = true;
            break;
        }
        std::thread::sleep(Duration::from_micros(900));
    }
    assert!(stopped, "{:?}", power(&mut b, 0));
    // Then disable voltage (quick stop is only sent while a drive may still be moving).
    step_with(&mut b, &braked);
    assert_eq!(
        last_rpdo(&mut b).controlword,
        Controlword::CMD_DISABLE_VOLTAGE
    );
}

#[test]
fn a_drive_faulting_by_itself_is_reported_and_only_the_operator_resets_it() {
    let mut b = backend(Cia402Faults {
        emcy: Some((1, 0.2)),
        ..Default::default()
    });
    // 0.2 s after power-up node 2 faults while disabled (EMCY 0x1000). Enable is then refused.
    let mut c = 1;
    while power(&mut b, 1) != Some(PowerState::Fault) && c < 1000 {
        run(&mut b, c..c + 1, None);
        c += 1;
    }
    let s = run(&mut b, c..c + 20, Some(MotorDrive::voltage(1.0)));
    assert_eq!(power(&mut b, 1), Some(PowerState::Fault));
    assert!(
        s.fb.motors[1].fault.intersects(motor_fault::DRIVER),
        "{:?}",
        s.fb.motors[1]
    );
    assert_eq!(
        last_rpdo(&mut b).controlword,
        Controlword::CMD_DISABLE_VOLTAGE,
        "the leg never enables around a faulted drive"
    );
    assert!(b.stats().emcy >= 1);
    // Commanded off for longer than the automatic recovery period: not a watchdog fault, so it
    // stays faulted.
    let c = c + 20;
    let t0 = now_ns();
    let mut k = c;
    while now_ns() - t0 < 1_100_000_000 {
        run(&mut b, k..k + 1, None);
        k += 1;
    }
    let c = k;
    let s = run(&mut b, c + 10..c + 20, None);
    assert_eq!(power(&mut b, 1), Some(PowerState::Fault));
    assert!(s.fb.motors[1].fault.intersects(motor_fault::DRIVER));
    assert_eq!(b.port_mut(0).unwrap().drives.cia402_stats().fault_resets, 0);
    // The operator's reset: one rising edge of bit 7, Switch on disabled, bits cleared.
    b.request_fault_reset();
    let s = run(&mut b, c + 20..c + 30, None);
    assert_eq!(power(&mut b, 1), Some(PowerState::SwitchOnDisabled));
    assert!(s.fb.motors[1].fault.is_empty(), "{:?}", s.fb.motors[1]);
    assert_eq!(b.port_mut(0).unwrap().drives.cia402_stats().fault_resets, 1);
    assert!(b
        .port_mut(0)
        .unwrap()
        .rpdos
        .iter()
        .any(|r| r.controlword == Controlword::CMD_FAULT_RESET));
    // Enabling works again.
    run(&mut b, c + 30..c + 40, Some(MotorDrive::voltage(1.0)));
    assert!((0..3).all(|k| power(&mut b, k) == Some(PowerState::OperationEnabled)));
}

#[test]
fn a_drive_leaving_operation_enabled_is_latched_as_a_fault() {
    let mut b = backend(Cia402Faults {
        emcy: Some((2, 0.5)),
        ..Default::default()
    });
    // Enabled well before 0.5 s after the drives' power-up: then node 3 faults by itself.
    let mut s = run(&mut b, 1..10, Some(MotorDrive::voltage(0.5)));
    assert!((0..3).all(|k| power(&mut b, k) == Some(PowerState::OperationEnabled)));
    for c in 10..2000 {
        s = step_with(&mut b, &command(c, Some(MotorDrive::voltage(0.5))));
        if power(&mut b, 2) == Some(PowerState::Fault) && !s.fb.motors[2].fault.is_empty() {
            break;
        }
        std::thread::sleep(Duration::from_micros(900));
    }
    assert!(
        s.fb.motors[2].fault.intersects(motor_fault::DRIVER),
        "{:?}",
        s.fb.motors[2]
    );
    assert_eq!(b.stats().left_enabled, 1);
    // The leg goes to disable voltage; the others are not latched.
    let s = run(&mut b, 2000..2005, Some(MotorDrive::voltage(0.5)));
    assert_eq!(
        last_rpdo(&mut b).controlword,
        Controlword::CMD_DISABLE_VOLTAGE
    );
    assert!(s.fb.motors[0].fault.is_empty(), "{:?}", s.fb.motors[0]);
    assert!(s.fb.motors[2].fault.intersects(motor_fault::DRIVER));
    // Torque only with enable operation: not in the enabling steps, not in the cycle the drive
    // faulted by itself while the daemon still commanded Enable, not after.
    let rpdos = &b.port_mut(0).unwrap().rpdos;
    assert!(rpdos
        .iter()
        .any(|r| r.controlword == Controlword::CMD_ENABLE_OPERATION
            && r.torque_permille.iter().any(|&t| t != 0)));
    let bad: Vec<_> = rpdos
        .iter()
        .filter(|r| {
            r.controlword != Controlword::CMD_ENABLE_OPERATION && r.torque_permille != [0; 3]
        })
        .collect();
    assert!(
        bad.is_empty(),
        "RPDOs with torque without enable operation: {bad:?}"
    );
}

#[test]
fn a_deadline_fault_while_off_is_reset_by_itself_and_never_enables() {
    let mut b = backend(Cia402Faults::default());
    run(&mut b, 1..5, None);
    // No RPDO for longer than the deadline (0x1400:05): EMCY 0x8250, Fault.
    std::thread::sleep(Duration::from_millis(DEADLINE_MS + 50));
    let mut fb = MotorFeedback::for_legs(LEG_MASK_RIGHT);
    b.request_sample(now_ns()).unwrap();
    let _ = b.read(now_ns(), &mut fb);
    assert_eq!(power(&mut b, 0), Some(PowerState::Fault));
    assert_eq!(
        fb.motors[0].fault,
        motor_fault::COMMAND_TIMEOUT,
        "{:?}",
        fb.motors[0]
    );
    // Commanded off: one fault reset, Switch on disabled, the bit cleared by EMCY 0x0000.
    let s = run(&mut b, 5..15, None);
    assert!((0..3).all(|k| power(&mut b, k) == Some(PowerState::SwitchOnDisabled)));
    assert!(s.fb.motors[0].fault.is_empty(), "{:?}", s.fb.motors[0]);
    assert_eq!(b.stats().fault_resets, 1);
    assert!(b
        .port_mut(0)
        .unwrap()
        .rpdos
        .iter()
        .all(|r| r.controlword != Controlword::CMD_ENABLE_OPERATION));
}

#[test]
fn heartbeat_loss_is_reported_and_stops_the_leg() {
    let mut b = backend(Cia402Faults::default());
    run(&mut b, 1..20, Some(MotorDrive::voltage(1.0)));
    assert_eq!(power(&mut b, 0), Some(PowerState::OperationEnabled));
    b.port_mut(0).unwrap().mute_heartbeat.push(2);
    // > heartbeat_timeout_ms (250 ms) of cycles: node 2 is lost.
    let t0 = now_ns();
    let mut c = 20;
    let mut s = step_with(&mut b, &command(c, Some(MotorDrive::voltage(1.0))));
    while now_ns() - t0 < 400_000_000 {
        c += 1;
        s = step_with(&mut b, &command(c, Some(MotorDrive::voltage(1.0))));
        std::thread::sleep(Duration::from_micros(900));
    }
    assert!(
        matches!(
            s.result,
            Err(BackendError::Timeout {
                missing_slots: 0b010
            })
        ),
        "{:?}",
        s.result
    );
    assert!(s.publish);
    assert!(s.fb.motors[1].fault.intersects(motor_fault::COMM_TIMEOUT));
    assert_eq!(s.fb.motors[1].status & motor_status::ONLINE, 0);
    assert!(s.fb.motors[0].fault.is_empty(), "{:?}", s.fb.motors[0]);
    assert_eq!(b.stats().heartbeat_losses, 1);
    assert_eq!(
        last_rpdo(&mut b),
        LegRpdo {
            controlword: Controlword::CMD_DISABLE_VOLTAGE,
            torque_permille: [0; 3]
        },
        "the whole leg is disabled"
    );
    assert_eq!(power(&mut b, 0), Some(PowerState::SwitchOnDisabled));
}

#[test]
fn a_bus_over_budget_is_refused_with_the_numbers() {
    let mut cfg = config();
    // 632.1 bits per 1 ms cycle at 800 kbit/s: 79.0 % (the sample lead fits at 900 µs).
    cfg.motor_io.can_bitrate_bps = 800_000;
    cfg.motor_io.sample_lead_us = 900;
    let s = Cia402Settings::from_config(&cfg, Some("fake0")).unwrap();
    let e = s.check_budget().expect_err("800 kbit/s is too slow");
    assert!(e.contains("fake0"), "{e}");
    assert!(e.contains("632.1"), "{e}");
    assert!(e.contains("79.0 %"), "{e}");
    assert!(e.contains("70 %"), "{e}");
    let e = Cia402Backend::with_ports(s, vec![FakeBus::new(Cia402Faults::default(), &[1, 2, 3])])
        .err()
        .expect("refused before boot");
    assert!(e.contains("fake0"), "{e}");
    // The master's node id is not a drive's.
    let mut cfg = config();
    cfg.motor_io.node_ids = vec![[1, 2, 127]];
    let e = Cia402Settings::from_config(&cfg, Some("fake0"))
        .err()
        .unwrap();
    assert!(e.contains("127"), "{e}");
}

#[test]
fn the_operators_reset_reaches_the_drives_through_the_engine() {
    use hiprehab_motor_io::{EngineConfig, MotorIo};
    let b = backend(Cia402Faults {
        emcy: Some((0, 0.1)),
        ..Default::default()
    });
    let mut io = MotorIo::new(b, EngineConfig::new(LEG_MASK_RIGHT), now_ns());
    io.startup(now_ns());
    let mut cycle = 1;
    let mut tick = |io: &mut MotorIo<Cia402Backend<FakeBus>>, enable: bool| {
        let now = now_ns();
        let mut c = MotorCommand::disabled(cycle, now - 1_000, LEG_MASK_RIGHT);
        if enable {
            c.enable = 1;
            for s in 0..3 {
                c.motors[s] = MotorDrive::voltage(0.5);
            }
        }
        cycle += 1;
        io.on_command(&c, 1, now);
        let fb = *io.sample(now_ns());
        std::thread::sleep(Duration::from_micros(900));
        fb
    };
    let t0 = now_ns();
    let mut fb = tick(&mut io, false);
    while now_ns() - t0 < 300_000_000 {
        fb = tick(&mut io, false);
    }
    assert!(
        fb.motors[0].fault.intersects(motor_fault::DRIVER),
        "{:?}",
        fb.motors[0]
    );
    // A reset requested while the daemon is enabled waits for a command that enables no leg.
    io.request_estop_release(now_ns());
    for _ in 0..5 {
        fb = tick(&mut io, true);
    }
    assert!(fb.motors[0].fault.intersects(motor_fault::DRIVER));
    assert!(io
        .backend_mut()
        .port_mut(0)
        .unwrap()
        .rpdos
        .iter()
        .all(|r| r.controlword != Controlword::CMD_FAULT_RESET));
    for _ in 0..5 {
        fb = tick(&mut io, false);
    }
    assert!(fb.motors[0].fault.is_empty(), "{:?}", fb.motors[0]);
    assert_eq!(
        power(io.backend_mut(), 0),
        Some(PowerState::SwitchOnDisabled)
    );
    // A request not followed by a disabled command within 1 s is dropped.
    io.request_estop_release(now_ns());
    let t1 = now_ns();
    while now_ns() - t1 < 1_100_000_000 {
        tick(&mut io, true);
    }
    tick(&mut io, false);
    assert_eq!(io.backend().stats().resets_dropped, 1);
    assert_eq!(io.backend().stats().fault_resets, 1);
}

#[test]
fn enobufs_and_bus_off_as_the_can_backend() {
    use hiprehab_motor_io::can::err;
    let mut b = backend(Cia402Faults::default());
    run(&mut b, 1..10, Some(MotorDrive::voltage(0.5)));
    // The RPDO refused: counted, the SYNC still samples, the answers show cycle 9 applied.
    b.port_mut(0).unwrap().queue_full = 1;
    let s = step_with(&mut b, &command(10, Some(MotorDrive::voltage(0.5))));
    assert_eq!(s.fb.bus.tx_errors, 1);
    assert!(s.publish && s.result.is_ok(), "{:?}", s.result);
    assert_eq!(s.cycle, Some(9));
    assert_eq!(b.stats().queue_full, 1);
    let s = step_with(&mut b, &command(11, Some(MotorDrive::voltage(0.5))));
    assert_eq!(s.cycle, Some(11));
    // Bus-off: COMM_TIMEOUT on every motor, counted once, the leg disabled; restarted: clear.
    let error = |class: u32| RxFrame::Error {
        class,
        data: [0; 8],
    };
    b.port_mut(0).unwrap().rx.push_back(error(err::BUSOFF));
    let s = step_with(&mut b, &command(12, Some(MotorDrive::voltage(0.5))));
    assert!(s.publish);
    for m in 0..3 {
        assert!(s.fb.motors[m].fault.intersects(motor_fault::COMM_TIMEOUT));
    }
    assert_eq!(s.fb.bus.bus_off_count, 1);
    let s = step_with(&mut b, &command(13, Some(MotorDrive::voltage(0.5))));
    assert_eq!(
        last_rpdo(&mut b).controlword,
        Controlword::CMD_DISABLE_VOLTAGE
    );
    assert_eq!(s.fb.bus.bus_off_count, 1);
    b.port_mut(0).unwrap().rx.push_back(error(err::RESTARTED));
    let s = run(&mut b, 14..20, Some(MotorDrive::voltage(0.5)));
    assert!(s.fb.motors[0].fault.is_empty(), "{:?}", s.fb.motors[0]);
    assert_eq!(power(&mut b, 0), Some(PowerState::OperationEnabled));
}

/// The EDS of the drive model on the independent `canopen` package (tests/vm/canopen/drive.eds).
fn drive_eds() -> String {
    format!(
        "{}/../../tests/vm/canopen/drive.eds",
        env!("CARGO_MANIFEST_DIR")
    )
}

#[test]
fn with_the_repositorys_drive_eds_every_drive_boots() {
    let mut cfg = config();
    cfg.motor_io.eds_files = vec![[drive_eds(), drive_eds(), drive_eds()]];
    cfg.validate().unwrap();
    let settings = Cia402Settings::from_config(&cfg, Some("fake0")).unwrap();
    assert!(settings.eds[0].iter().all(Option::is_some));
    settings.check_eds().unwrap();
    let mut b = Cia402Backend::with_ports(
        settings,
        vec![FakeBus::new(Cia402Faults::default(), &[1, 2, 3])],
    )
    .unwrap_or_else(|e| panic!("{e}"));
    let s = run(&mut b, 1..5, None);
    assert!(s.result.is_ok(), "{:?}", s.result);
    assert_eq!(s.cycle, Some(4));
}

#[test]
fn a_bad_eds_refuses_the_start_before_any_frame_reaches_a_drive() {
    // Node 2's file does not declare the 16-bit dummy its RPDO mapping needs (the canopen
    // package's silent misbehaviour, docs/PROTOCOL.md §9.9); nodes 1 and 3 are fine.
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("no-dummy.eds");
    let text = std::fs::read_to_string(drive_eds()).unwrap();
    assert!(text.contains("Dummy0003=1\n"));
    std::fs::write(&bad, text.replace("Dummy0003=1\n", "Dummy0003=0\n")).unwrap();
    let bad = bad.to_str().unwrap().to_string();
    let mut cfg = config();
    cfg.motor_io.eds_files = vec![[drive_eds(), bad.clone(), String::new()]];
    cfg.validate().unwrap();
    let settings = Cia402Settings::from_config(&cfg, Some("fake0")).unwrap();
    assert!(settings.eds[0][2].is_none(), "\"\": no file for node 3");
    let port = FakeBus::new(Cia402Faults::default(), &[1, 2, 3]);
    let sent = port.sent.clone();
    let e = Cia402Backend::with_ports(settings, vec![port])
        .err()
        .expect("node 2's EDS is refused");
    assert!(e.contains("CAN fake0: node 2"), "{e}");
    assert!(e.contains(&bad), "{e}");
    assert!(e.contains("0x0003:00"), "{e}");
    assert!(e.contains("mapped into an RPDO by 0x1600:02"), "{e}");
    assert!(e.contains("[DummyUsage] has no Dummy0003=1"), "{e}");
    // Nothing was sent to any drive: no NMT, no SDO request.
    assert_eq!(*sent.borrow(), Vec::<CanFrame>::new());
    // The same backend with node 2's file fixed boots, and sends: the empty list above is the
    // check's doing.
    let mut cfg = config();
    cfg.motor_io.eds_files = vec![[drive_eds(), drive_eds(), String::new()]];
    let port = FakeBus::new(Cia402Faults::default(), &[1, 2, 3]);
    let sent = port.sent.clone();
    Cia402Backend::with_ports(
        Cia402Settings::from_config(&cfg, Some("fake0")).unwrap(),
        vec![port],
    )
    .unwrap_or_else(|e| panic!("{e}"));
    assert!(
        sent.borrow().iter().any(|f| f.id == 0x602),
        "SDO requests to node 2"
    );
}

#[test]
fn an_eds_that_cannot_be_read_or_parsed_is_refused_naming_the_key() {
    let mut cfg = config();
    cfg.motor_io.eds_files = vec![[
        "/nonexistent/drive.eds".into(),
        String::new(),
        String::new(),
    ]];
    let e = Cia402Settings::from_config(&cfg, Some("fake0")).unwrap_err();
    assert!(
        e.contains("motor_io.eds_files: cannot read /nonexistent/drive.eds"),
        "{e}"
    );
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad.eds");
    std::fs::write(&bad, "[6040]\nDataType=0x0006\nAccessType=read\n").unwrap();
    cfg.motor_io.eds_files = vec![[String::new(), bad.to_str().unwrap().into(), String::new()]];
    let e = Cia402Settings::from_config(&cfg, Some("fake0")).unwrap_err();
    assert!(
        e.contains("motor_io.eds_files") && e.contains("[6040] AccessType=read"),
        "{e}"
    );
}

#[test]
fn the_drives_interpolation_period_is_the_control_period() {
    let cfg = config();
    let s = settings();
    for slot in 0..3 {
        let b = s.boot_config(0, slot).expect("the right leg's drives");
        assert_eq!(b.interpolation.ns(), cfg.robot.period_ns(), "slot {slot}");
    }
    // 4 ms: the 0x60C2 writes of the boot sequence say 4 · 10^-3 s
    let mut c = config();
    c.robot.period_s = 0.004;
    let s4 = Cia402Settings::from_config(&c, Some("fake0")).unwrap();
    let w = hiprehab_bus::cia402::boot_writes(&s4.boot_config(0, 0).unwrap()).unwrap();
    let v = |sub: u8| {
        w.iter()
            .find(|x| x.address == hiprehab_bus::canopen::ObjectAddress::new(0x60C2, sub))
            .unwrap()
            .value
    };
    assert_eq!((v(1), v(2) as u8 as i8), (4, -3));
    // a period 0x60C2 cannot hold is refused, naming the setting
    c.robot.period_s = 0.0010005;
    let e = Cia402Settings::from_config(&c, Some("fake0")).unwrap_err();
    assert!(e.contains("robot.period_s") && e.contains("0x60C2"), "{e}");
}
