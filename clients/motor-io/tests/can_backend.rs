//! The CAN backend's frame-level logic without sockets: a fake [`CanPort`] with the emulator's
//! CANopen drives (`hiprehab_emulator::can_drives`) and plant behind it. Start-up sequence,
//! frames → MotorFeedback, TPDO2 cross-check, heartbeat timeout, EMCY, ENOBUFS, bus-off and
//! error-passive, drive-side guarding recovery, budget and configuration errors, and the clear
//! error of a kernel without CAN.

use std::collections::VecDeque;
use std::time::Duration;

use hiprehab_bus::can::{
    decode, CanFrame, CanMessage, EmcyCode, Emergency, ErrorRegister, NodeId, NodeSet,
};
use hiprehab_bus::DriveMode;
use hiprehab_core::config::Config;
use hiprehab_core::kinematics::Leg;
use hiprehab_emulator::can_drives::CanDrives;
use hiprehab_emulator::inject::{Injector, LinkFaults};
use hiprehab_emulator::rig::{Guarding, MotorFaults, Rig};
use hiprehab_emulator::run::drive_filter_ids;
use hiprehab_motor_io::can::{
    classify_raw, err, master_filter_ids, CanBackend, CanPort, CanSettings, RxFrame, SocketPort,
    TxError,
};
use hiprehab_motor_io::{BackendError, MotorBackend, ValidatedCommand};
use hiprehab_shm::{
    motor_fault, motor_status, now_ns, MotorCommand, MotorDrive, MotorFeedback, LEG_MASK_RIGHT,
};

/// The drives of one bus behind a synchronous fake port.
struct FakeBus {
    rig: Rig,
    inj: Injector,
    drives: CanDrives,
    rx: VecDeque<RxFrame>,
    /// Refuse this many sends with ENOBUFS.
    queue_full: usize,
    /// Frames from these nodes are swallowed (a dead drive).
    mute: Vec<u8>,
    /// Every command the drives received (decoded), newest last.
    commands: Vec<(u8, DriveMode)>,
    node_ids: Vec<NodeId>,
    /// Frames of the master the drives' filters dropped.
    filtered: usize,
}

impl FakeBus {
    fn new(faults: MotorFaults, ids: &[u8]) -> Self {
        let now = now_ns();
        let rig = Rig::from_config(&config(), None, Guarding::Latched, faults, now).unwrap();
        let ids: Vec<NodeId> = ids.iter().map(|&i| NodeId::new(i).unwrap()).collect();
        Self {
            rig,
            inj: Injector::new(LinkFaults::default(), now),
            drives: CanDrives::new(&ids, 0, now),
            rx: VecDeque::new(),
            queue_full: 0,
            mute: Vec::new(),
            commands: Vec::new(),
            node_ids: ids,
            filtered: 0,
        }
    }

    /// The drives' frames to the master, through the master's socket filters.
    fn deliver(&mut self, out: Vec<CanFrame>) {
        let accepted = master_filter_ids(&self.node_ids);
        for f in out {
            let node = (f.id & 0x7F) as u8;
            if !self.mute.contains(&node) && accepted.contains(&f.id) {
                self.rx.push_back(RxFrame::Data(f));
            }
        }
    }
}

impl CanPort for FakeBus {
    fn send(&mut self, frame: &CanFrame) -> Result<(), TxError> {
        if self.queue_full > 0 {
            self.queue_full -= 1;
            return Err(TxError::QueueFull);
        }
        if let Ok(CanMessage::Command(c)) = decode(frame, NodeSet::BOTH_LEGS) {
            // One frame for the leg: slot k is node k + 1's command.
            for (k, m) in c.motors.iter().enumerate() {
                self.commands.push((c.node.get() + k as u8, m.mode));
            }
        }
        // The master's frames to the drives, through the drives' socket filters (as the
        // emulator opens its socket): a frame they would not receive never reaches them.
        if !drive_filter_ids(&self.node_ids).contains(&frame.id) {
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
        // Every frame sent so far has been delivered (send() hands it over at once): the
        // drives' guarding is judged now, as the emulator does after draining its socket.
        self.rig.guard(now);
        self.drives
            .tick(&mut self.rig, &mut self.inj, now, &mut out);
        self.deliver(out);
        Ok(self.rx.pop_front())
    }

    fn raw_fd(&self) -> Option<std::os::fd::RawFd> {
        None
    }
}

/// Drive guarding of the fake drives, ms: far above this machine's stalls (up to ~20 ms), so a
/// descheduled test thread never trips it; the guarding tests wait longer than this on purpose.
const GUARDING_MS: u64 = 100;

fn config() -> Config {
    let mut cfg = Config::default();
    cfg.daemon.feedback_timeout_cycles = 50;
    // The SYNC's answers need 595 µs at 1 Mbit/s in the worst case (check_can_sample_lead).
    cfg.motor_io.sample_lead_us = 600;
    cfg.motor_io.drive_command_timeout_ms = GUARDING_MS as _;
    cfg
}

fn settings() -> CanSettings {
    CanSettings::from_config(&config(), Some("fake0")).unwrap()
}

fn backend(faults: MotorFaults) -> CanBackend<FakeBus> {
    CanBackend::with_ports(settings(), vec![FakeBus::new(faults, &[1, 2, 3])]).unwrap()
}

fn command(cycle: u64, drive: MotorDrive) -> ValidatedCommand {
    let now = now_ns();
    let mut c = MotorCommand::disabled(cycle, now, LEG_MASK_RIGHT);
    c.enable = 1;
    for s in 0..3 {
        c.motors[s] = drive;
    }
    ValidatedCommand::from_command(&c, LEG_MASK_RIGHT, now, 20_000_000).unwrap()
}

struct Step {
    fb: MotorFeedback,
    publish: bool,
    cycle: Option<u64>,
    result: Result<(), BackendError>,
    /// The SYNC went out in this window, ns.
    sync_window: (u64, u64),
}

/// One cycle as motor-io runs it: the command, then (on the sample grid) the SYNC and the read.
fn step(b: &mut CanBackend<FakeBus>, cycle: u64, drive: MotorDrive) -> Step {
    b.write(&command(cycle, drive), now_ns()).unwrap();
    let before = now_ns();
    b.request_sample(before).unwrap();
    let after = now_ns();
    let mut fb = MotorFeedback::for_legs(LEG_MASK_RIGHT);
    let result = b.read(now_ns(), &mut fb);
    Step {
        fb,
        publish: b.publishable(),
        cycle: b.answered_cycle(),
        result,
        sync_window: (before, after),
    }
}

fn run(b: &mut CanBackend<FakeBus>, cycles: std::ops::Range<u64>, drive: MotorDrive) -> Step {
    let mut last = None;
    for c in cycles {
        last = Some(step(b, c, drive));
        std::thread::sleep(Duration::from_micros(900));
    }
    last.unwrap()
}

#[test]
fn start_up_and_feedback_mapping() {
    let mut b = backend(MotorFaults::default());
    let port = b.port_mut(0).unwrap();
    let id = |i| NodeId::new(i).unwrap();
    assert!(
        (1..=3).all(|i| port.drives.state(id(i)) == Some(hiprehab_bus::can::NmtState::Operational))
    );
    // Cycles across a low-byte wrap: 0x1F0..0x2F0.
    let s = run(&mut b, 0x1F0..0x2F0, MotorDrive::voltage(6.0));
    assert!(s.result.is_ok(), "{:?}", s.result);
    assert!(s.publish);
    assert_eq!(s.cycle, Some(0x2EF));
    let m = &s.fb.motors[0];
    assert!(m.angle_rad > 0.02, "{m:?}");
    assert!(m.velocity_rad_s > 0.0);
    assert!(m.fault.is_empty());
    assert_eq!(
        m.status,
        motor_status::ONLINE
            | motor_status::CALIBRATED
            | motor_status::ENABLED
            | motor_status::VOLTAGE_MODE
    );
    // The three motors got the same voltage from one frame and are sampled by one SYNC: the
    // same instant, the same angle.
    assert_eq!(s.fb.motors[0].angle_rad, s.fb.motors[2].angle_rad);
    // The sample time is the SYNC's (send time + its 47 µs on the wire, capped at the first
    // answer's arrival), not the command's.
    let sampled = b.sample_time_ns().unwrap();
    assert!(
        sampled >= s.sync_window.0 && sampled <= s.sync_window.1 + 47_000,
        "{sampled} outside {:?}",
        s.sync_window
    );
    assert_eq!(b.stats().syncs_tx, 0x100);
    // Every frame of the master passed the drives' socket filters.
    assert_eq!(b.port_mut(0).unwrap().filtered, 0);
    // TPDO2 (every 100th drive cycle) carried the supply and agreed with the TPDO1 mapping.
    assert_eq!(s.fb.supply_voltage_v, 24.0);
    assert_eq!(b.stats().tpdo2_mismatch, 0);
    assert_eq!(b.stats().timeouts, 0);
    assert_eq!(s.fb.bus.total(), 0, "{:?}", s.fb.bus);
    // Saturation: 30 V is clamped to the rated 24 V and reported.
    let s = step(&mut b, 0x2F0, MotorDrive::voltage(30.0));
    assert!(s.fb.motors[0].status & motor_status::SATURATED != 0);
}

#[test]
fn a_missing_drive_refuses_the_start() {
    let e = CanBackend::with_ports(
        settings(),
        vec![FakeBus::new(MotorFaults::default(), &[1, 3])],
    )
    .err()
    .expect("node 2 is missing");
    assert!(e.contains("node 2 sent no heartbeat"), "{e}");
}

#[test]
fn heartbeat_loss_faults_the_motor_and_stops_the_leg() {
    let mut b = backend(MotorFaults::default());
    run(&mut b, 1..20, MotorDrive::voltage(3.0));
    b.port_mut(0).unwrap().mute.push(2);
    // Answers of node 2 stop at once (not published), its heartbeat stops: > 250 ms later it is
    // lost (the link timeout of 50 ms trips first).
    let s = run(&mut b, 20..30, MotorDrive::voltage(3.0));
    assert!(!s.publish || s.result.is_err());
    std::thread::sleep(Duration::from_millis(300));
    let s = step(&mut b, 30, MotorDrive::voltage(3.0));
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
    // (The others' drives latched their guarding during the 300 ms without commands.)
    assert!(s.fb.motors[0]
        .fault
        .difference(motor_fault::COMMAND_TIMEOUT)
        .is_empty());
    assert_eq!(s.fb.motors[1].status & motor_status::ONLINE, 0);
    assert!(b.stats().heartbeat_losses >= 1);
    // The whole leg gets mode 0.
    let cmds = &b.port_mut(0).unwrap().commands;
    let last3: Vec<_> = cmds[cmds.len() - 3..].to_vec();
    assert!(
        last3.iter().all(|(_, m)| *m == DriveMode::Disabled),
        "{last3:?}"
    );
}

#[test]
fn emcy_sets_fault_bits_until_cleared() {
    let mut b = backend(MotorFaults {
        overcurrent: Some((0, 0.05)),
        ..Default::default()
    });
    let s = run(&mut b, 1..100, MotorDrive::voltage(3.0));
    assert!(
        s.fb.motors[0].fault.intersects(motor_fault::OVERCURRENT),
        "{:?}",
        s.fb.motors[0]
    );
    assert_eq!(s.fb.motors[0].status & motor_status::ENABLED, 0);
    assert!(b.stats().emcy >= 1);
    // An EMCY of another drive (encoder) → ENCODER; its EMCY 0x0000 clears it.
    let emcy = |code| {
        RxFrame::Data(
            CanMessage::from(Emergency {
                node: NodeId::new(3).unwrap(),
                code,
                error_register: ErrorRegister::GENERIC,
                manufacturer: [0; 5],
            })
            .encode(),
        )
    };
    b.port_mut(0).unwrap().rx.push_back(emcy(EmcyCode::ENCODER));
    let s = step(&mut b, 100, MotorDrive::voltage(0.0));
    assert_eq!(s.fb.motors[2].fault, motor_fault::ENCODER);
    b.port_mut(0)
        .unwrap()
        .rx
        .push_back(emcy(EmcyCode::NO_ERROR));
    let s = step(&mut b, 101, MotorDrive::voltage(0.0));
    assert!(s.fb.motors[2].fault.is_empty());
    // Unknown codes are DRIVER faults; CAN overrun is only counted.
    b.port_mut(0).unwrap().rx.push_back(emcy(EmcyCode(0xFF00)));
    b.port_mut(0)
        .unwrap()
        .rx
        .push_back(emcy(EmcyCode::CAN_OVERRUN));
    let s = step(&mut b, 102, MotorDrive::voltage(0.0));
    assert_eq!(s.fb.motors[2].fault, motor_fault::DRIVER);
    assert_eq!(s.fb.bus.dropped_frames, 1);
}

#[test]
fn enobufs_is_counted_and_the_next_cycle_sends_again() {
    let mut b = backend(MotorFaults::default());
    run(&mut b, 1..10, MotorDrive::voltage(1.0));
    // The command frame refused: the SYNC still samples, and the answers say honestly that the
    // drives still apply cycle 9's command.
    b.port_mut(0).unwrap().queue_full = 1;
    let s = step(&mut b, 10, MotorDrive::voltage(1.0));
    assert_eq!(s.fb.bus.tx_errors, 1);
    assert_eq!(s.fb.bus.dropped_frames, 0);
    assert!(s.publish && s.result.is_ok());
    assert_eq!(s.cycle, Some(9));
    assert_eq!(b.stats().queue_full, 1);
    let s = step(&mut b, 11, MotorDrive::voltage(1.0));
    assert!(s.publish && s.result.is_ok());
    assert_eq!(s.cycle, Some(11));
    // The SYNC refused: no answers within the feedback timeout, three missing, nothing published.
    b.write(&command(12, MotorDrive::voltage(1.0)), now_ns())
        .unwrap();
    b.port_mut(0).unwrap().queue_full = 1;
    b.request_sample(now_ns()).unwrap();
    let mut fb = MotorFeedback::for_legs(LEG_MASK_RIGHT);
    assert!(b.read(now_ns(), &mut fb).is_ok());
    assert!(!b.publishable());
    assert_eq!(fb.bus.tx_errors, 2);
    assert_eq!(fb.bus.dropped_frames, 3);
    let s = step(&mut b, 13, MotorDrive::voltage(1.0));
    assert!(s.publish && s.result.is_ok());
    assert_eq!(s.cycle, Some(13));
}

#[test]
fn the_drives_answer_the_sync_not_the_command() {
    let mut b = backend(MotorFaults::default());
    run(&mut b, 1..10, MotorDrive::voltage(1.0));
    // Commands alone produce no answer: nothing to publish until the SYNC.
    for c in 10..13 {
        b.write(&command(c, MotorDrive::voltage(1.0)), now_ns())
            .unwrap();
    }
    assert!(b.port_mut(0).unwrap().rx.iter().all(|f| !matches!(
        f,
        RxFrame::Data(d) if (0x181..=0x183).contains(&d.id)
    )));
    // The SYNC: one TPDO1 per drive, showing the last command (12) applied.
    b.request_sample(now_ns()).unwrap();
    let mut fb = MotorFeedback::for_legs(LEG_MASK_RIGHT);
    assert!(b.read(now_ns(), &mut fb).is_ok());
    assert!(b.publishable());
    assert_eq!(b.answered_cycle(), Some(12));
    // A second read without a new SYNC has nothing new.
    assert!(b.read(now_ns(), &mut fb).is_ok());
    assert!(!b.publishable());
    // Two SYNCs without a command in between (the watchdog's slow rate): both answered, still 12.
    for _ in 0..2 {
        b.request_sample(now_ns()).unwrap();
        assert!(b.read(now_ns(), &mut fb).is_ok());
        assert!(b.publishable());
        assert_eq!(b.answered_cycle(), Some(12));
    }
    assert_eq!(b.stats().timeouts, 0);
}

#[test]
fn bus_off_and_error_passive_from_error_frames() {
    let mut b = backend(MotorFaults::default());
    run(&mut b, 1..10, MotorDrive::voltage(1.0));
    let error = |class: u32, d1: u8| RxFrame::Error {
        class,
        data: [0, d1, 0, 0, 0, 0, 0, 0],
    };
    b.port_mut(0).unwrap().rx.push_back(error(err::BUSOFF, 0));
    let s = step(&mut b, 10, MotorDrive::voltage(1.0));
    assert_eq!(s.fb.bus.bus_off_count, 1);
    assert!(s.publish);
    assert!(s.fb.motors[..3]
        .iter()
        .all(|m| m.fault.intersects(motor_fault::COMM_TIMEOUT)));
    // Bus-off stops the leg: the next commands are mode 0.
    step(&mut b, 11, MotorDrive::voltage(1.0));
    let cmds = &b.port_mut(0).unwrap().commands;
    assert!(cmds[cmds.len() - 3..]
        .iter()
        .all(|(_, m)| *m == DriveMode::Disabled));
    // Restarted: the fault bits go, the count stays (the daemon latched BusFault).
    b.port_mut(0)
        .unwrap()
        .rx
        .push_back(error(err::RESTARTED, 0));
    let s = step(&mut b, 12, MotorDrive::voltage(1.0));
    assert_eq!(s.fb.bus.bus_off_count, 1);
    assert!(
        s.fb.motors[..3].iter().all(|m| m.fault.is_empty()),
        "{:?}",
        s.fb.motors[0]
    );
    // Error-passive → faults, error-active → clean; an overflow counts a dropped frame.
    b.port_mut(0)
        .unwrap()
        .rx
        .push_back(error(err::CRTL, err::CRTL_TX_PASSIVE));
    let s = step(&mut b, 13, MotorDrive::voltage(1.0));
    assert!(s.fb.motors[..3]
        .iter()
        .all(|m| m.fault.intersects(motor_fault::COMM_TIMEOUT)));
    b.port_mut(0)
        .unwrap()
        .rx
        .push_back(error(err::CRTL, err::CRTL_ACTIVE | err::CRTL_RX_OVERFLOW));
    let s = step(&mut b, 14, MotorDrive::voltage(1.0));
    assert!(s.fb.motors[..3].iter().all(|m| m.fault.is_empty()));
    assert_eq!(s.fb.bus.dropped_frames, 1);
    b.port_mut(0)
        .unwrap()
        .rx
        .push_back(error(err::PROT | err::ACK, 0));
    let s = step(&mut b, 15, MotorDrive::voltage(1.0));
    assert_eq!((s.fb.bus.rx_errors, s.fb.bus.tx_errors), (1, 1));
}

#[test]
fn guarding_fault_is_reset_while_commanded_off() {
    let mut b = backend(MotorFaults::default());
    run(&mut b, 1..10, MotorDrive::voltage(1.0));
    // No command for longer than the drives' guarding: they latch FAULT | COMMAND_TIMEOUT.
    std::thread::sleep(Duration::from_millis(GUARDING_MS + 20));
    let s = step(&mut b, 10, MotorDrive::zeroed());
    assert!(
        s.fb.motors[..3]
            .iter()
            .all(|m| m.fault.intersects(motor_fault::COMMAND_TIMEOUT)),
        "{:?}",
        s.fb.motors[0]
    );
    // Not a motor fault: only COMMAND_TIMEOUT.
    assert!(s.fb.motors[..3]
        .iter()
        .all(|m| m.fault.difference(motor_fault::COMMAND_TIMEOUT).is_empty()));
    // Commanded off at 1 kHz: reset node, boot-up, NMT start, healthy answers again.
    let s = run(&mut b, 11..400, MotorDrive::zeroed());
    assert!(s.result.is_ok(), "{:?}", s.result);
    assert!(
        s.fb.motors[..3].iter().all(|m| m.fault.is_empty()),
        "{:?}",
        s.fb.motors[0]
    );
    assert!(b.stats().recoveries >= 3, "{:?}", b.stats());
    let s = run(&mut b, 400..450, MotorDrive::voltage(2.0));
    assert!(s.fb.motors[0].status & motor_status::ENABLED != 0);
}

#[test]
fn budget_configuration_and_kernel_errors() {
    let mut cfg = config();
    cfg.motor_io.can_bitrate_bps = 500_000;
    let s = CanSettings::from_config(&cfg, Some("vcan0")).unwrap();
    let e = s.check_budget().unwrap_err();
    assert!(
        e.contains("CAN bus vcan0: motor_io.sample_lead_us: sample lead 600 µs is too short")
            && e.contains("1190 µs at 500000 bit/s"),
        "{e}"
    );
    assert!(
        CanBackend::with_ports(s, vec![FakeBus::new(MotorFaults::default(), &[1, 2, 3])]).is_err()
    );
    // The shipped default lead (500 µs, sized for the serial link) is too short for CAN.
    let mut short = config();
    short.motor_io.sample_lead_us = 500;
    let e = CanSettings::from_config(&short, Some("vcan0"))
        .unwrap()
        .check_budget()
        .unwrap_err();
    assert!(e.contains("use a lead of at least 595 µs"), "{e}");
    // One leg per bus: 60.1 % at 1 Mbit/s.
    let loads = settings().check_budget().unwrap();
    assert!((loads[0].load - 0.601).abs() < 1e-9);
    // Two legs: two interfaces, nodes 1–3 and 4–6, slots 0–2 and 3–5.
    let mut two = config();
    two.robot.legs = vec![Leg::Right, Leg::Left];
    two.motor_io.can_ifaces = vec!["vcan0".into(), "vcan1".into()];
    let s = CanSettings::from_config(&two, None).unwrap();
    assert_eq!(s.buses.len(), 2);
    assert_eq!(
        (
            s.buses[1].iface.as_str(),
            s.buses[1].nodes[0].get(),
            s.buses[1].first_slot
        ),
        ("vcan1", 4, 3)
    );
    assert!(CanSettings::from_config(&two, Some("vcan0"))
        .unwrap_err()
        .contains("one bus per leg"));
    two.motor_io.can_ifaces = vec!["vcan0".into()];
    assert!(CanSettings::from_config(&two, None).is_err());
    // This machine's kernel may have no CAN at all: the error says so.
    match SocketPort::open("vcan0", &[NodeId::new(1).unwrap()]) {
        Err(e) if hiprehab_motor_io::can::probe_kernel_can().is_err() => {
            assert!(
                e.contains("this kernel has no CAN (modprobe can-raw / vcan?)"),
                "{e}"
            )
        }
        Err(e) => assert!(e.contains("vcan0"), "{e}"),
        Ok(_) => {}
    }
}

#[test]
fn raw_frames_are_classified() {
    let mut raw: libc::can_frame = unsafe { std::mem::zeroed() };
    raw.can_id = 0x181;
    raw.can_dlc = 8;
    raw.data = [1, 2, 3, 4, 5, 6, 7, 8];
    assert_eq!(
        classify_raw(&raw),
        RxFrame::Data(CanFrame {
            id: 0x181,
            len: 8,
            data: [1, 2, 3, 4, 5, 6, 7, 8]
        })
    );
    raw.can_id = libc::CAN_ERR_FLAG | err::BUSOFF;
    assert!(matches!(classify_raw(&raw), RxFrame::Error { class, .. } if class == err::BUSOFF));
    raw.can_id = libc::CAN_EFF_FLAG | 0x181;
    assert_eq!(classify_raw(&raw), RxFrame::Other);
    raw.can_id = libc::CAN_RTR_FLAG | 0x181;
    assert_eq!(classify_raw(&raw), RxFrame::Other);
}

/// motor-io's own commands — the brake of an E-stop trip, the zero of its watchdog — repeat the
/// daemon's last cycle; the frames are numbered by motor-io, so the drives' replay guard admits
/// them (with the cycle as sequence they were refused and a drive fell back to its guarding
/// stop), the echo still maps to the daemon's cycle, and TPDO2 agrees with the numbering.
#[test]
fn commands_repeating_a_cycle_are_applied_not_refused_as_replays() {
    let mut b = backend(MotorFaults::default());
    run(&mut b, 1..21, MotorDrive::voltage(1.0));
    // The trip: a brake for the cycle just commanded, twice (the trip and the latch's re-brake).
    for _ in 0..2 {
        b.write(&ValidatedCommand::braked(20, LEG_MASK_RIGHT), now_ns())
            .unwrap();
    }
    let bus = b.port_mut(0).unwrap();
    assert_eq!(
        bus.drives.stats().replayed_commands,
        0,
        "a brake was refused as a replay"
    );
    let last: Vec<DriveMode> = bus.commands.iter().rev().take(3).map(|c| c.1).collect();
    assert!(last.iter().all(|m| *m == DriveMode::Brake), "{last:?}");
    b.request_sample(now_ns()).unwrap();
    let mut fb = MotorFeedback::for_legs(LEG_MASK_RIGHT);
    assert!(b.read(now_ns(), &mut fb).is_ok());
    assert_eq!(
        b.answered_cycle(),
        Some(20),
        "the brake's echo maps to the daemon's cycle"
    );
    // Past TPDO2's multiple of 100 with repeated cycles in between: its cross-check holds.
    for c in 21..130 {
        step(&mut b, c, MotorDrive::voltage(0.5));
        if c % 10 == 0 {
            b.write(&ValidatedCommand::braked(c, LEG_MASK_RIGHT), now_ns())
                .unwrap();
        }
        std::thread::sleep(Duration::from_micros(900));
    }
    assert_eq!(b.port_mut(0).unwrap().drives.stats().replayed_commands, 0);
    assert_eq!(b.stats().tpdo2_mismatch, 0);
    assert_eq!(b.answered_cycle(), Some(129));
}
