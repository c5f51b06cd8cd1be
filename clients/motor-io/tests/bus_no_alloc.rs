//! The bus backends' per-cycle path (write, sample request + read, through the engine) never touches the heap:
//! a counting global allocator that counts only the test thread's allocations, and only outside
//! the emulator code standing in for the drives (its own thread for serial, paused inside the
//! fake CAN port) and the sleep between cycles.

use std::collections::VecDeque;
use std::os::fd::AsRawFd;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use hiprehab_bus::can::{CanFrame, NodeId};
use hiprehab_core::config::Config;
use hiprehab_emulator::can_drives::CanDrives;
use hiprehab_emulator::inject::{Injector, LinkFaults};
use hiprehab_emulator::rig::{Guarding, MotorFaults, Rig};
use hiprehab_motor_io::can::{CanBackend, CanPort, CanSettings, RxFrame, TxError};
use hiprehab_motor_io::serial::{SerialBackend, SerialSettings};
use hiprehab_motor_io::{EngineConfig, MotorBackend, MotorIo};
use hiprehab_rt::alloc_count::{self, set_thread_counting as set_counting, CountingAllocator};
use hiprehab_shm::{now_ns, MotorCommand, MotorDrive, LEG_MASK_RIGHT};

#[global_allocator]
static GLOBAL: CountingAllocator = CountingAllocator;

/// Runs `cycles` cycles on this thread; returns the allocations counted and the feedback that
/// would have been published.
fn drive_loop<B: MotorBackend>(io: &mut MotorIo<B>, cycles: u64) -> (u64, u64) {
    let mut published = 0;
    set_counting(true);
    assert!(
        alloc_count::is_active(),
        "the counting allocator must count this thread"
    );
    let before = alloc_count::thread_allocs();
    for k in 1..=cycles {
        let now = now_ns();
        let mut c = MotorCommand::disabled(k, now - 1_000, LEG_MASK_RIGHT);
        c.enable = 1;
        for s in 0..3 {
            c.motors[s] = MotorDrive::voltage(((k as f64) * 0.01).sin() * 5.0);
        }
        io.on_command(&c, 1, now);
        // The sample of this period, half a period after the command (the loop's grid).
        set_counting(false);
        std::thread::sleep(Duration::from_micros(400));
        set_counting(true);
        let fb = io.sample(now_ns());
        std::hint::black_box(fb.motors[0].angle_rad);
        if io.backend().publishable() {
            published += 1;
        }
        let _ = io.poll(now_ns());
        set_counting(false);
        std::thread::sleep(Duration::from_micros(400));
        set_counting(true);
    }
    let allocs = alloc_count::thread_allocs() - before;
    set_counting(false);
    (allocs, published)
}

#[test]
fn serial_cycle_does_not_allocate() {
    let (master, _slave, path) = hiprehab_emulator::run::open_pty_parts().unwrap();
    let path = path.display().to_string();
    let master = Arc::new(master);
    let stop = Arc::new(AtomicBool::new(false));
    let (m, s) = (Arc::clone(&master), Arc::clone(&stop));
    let emu = std::thread::spawn(move || {
        let start = now_ns();
        let mut rig = Rig::from_config(
            &Config::default(),
            None,
            Guarding::UntilNextCommand,
            MotorFaults::default(),
            start,
        )
        .unwrap();
        let mut inj = Injector::new(LinkFaults::default(), start);
        hiprehab_emulator::run::serve_serial(&mut rig, &mut inj, m.as_raw_fd(), &s, None, start)
            .unwrap()
    });
    let mut cfg = Config::default();
    cfg.motor_io.feedback_timeout_s = 0.0009;
    let settings = SerialSettings::from_config(&cfg, Some(&path), None);
    let backend = SerialBackend::open(settings, now_ns()).unwrap();
    let mut io = MotorIo::new(backend, EngineConfig::new(LEG_MASK_RIGHT), now_ns());
    io.startup(now_ns());
    let (allocs, published) = drive_loop(&mut io, 1000);
    stop.store(true, Ordering::SeqCst);
    emu.join().unwrap();
    assert!(published > 800, "{published}");
    assert_eq!(allocs, 0, "allocations in the serial cycle");
}

/// The drives behind a synchronous fake port; their own (allocating) code runs uncounted.
struct FakeBus {
    rig: Rig,
    inj: Injector,
    drives: CanDrives,
    rx: VecDeque<RxFrame>,
    out: Vec<CanFrame>,
}

impl FakeBus {
    fn deliver(&mut self) {
        for f in self.out.drain(..) {
            self.rx.push_back(RxFrame::Data(f));
        }
    }
}

impl CanPort for FakeBus {
    fn send(&mut self, frame: &CanFrame) -> Result<(), TxError> {
        let was = set_counting(false);
        self.drives
            .on_frame(&mut self.rig, &mut self.inj, frame, now_ns(), &mut self.out);
        self.deliver();
        set_counting(was);
        Ok(())
    }

    fn recv(&mut self) -> Result<Option<RxFrame>, std::io::ErrorKind> {
        let was = set_counting(false);
        let now = now_ns();
        self.rig.step_to(now);
        self.drives
            .tick(&mut self.rig, &mut self.inj, now, &mut self.out);
        self.deliver();
        let f = self.rx.pop_front();
        set_counting(was);
        Ok(f)
    }

    fn raw_fd(&self) -> Option<std::os::fd::RawFd> {
        None
    }
}

#[test]
fn can_cycle_does_not_allocate() {
    let now = now_ns();
    let ids: Vec<NodeId> = [1, 2, 3].iter().map(|&i| NodeId::new(i).unwrap()).collect();
    let fake = FakeBus {
        rig: Rig::from_config(
            &Config::default(),
            None,
            Guarding::Latched,
            MotorFaults::default(),
            now,
        )
        .unwrap(),
        inj: Injector::new(LinkFaults::default(), now),
        drives: CanDrives::new(&ids, 0, now),
        rx: VecDeque::with_capacity(64),
        out: Vec::with_capacity(64),
    };
    let mut cfg = Config::default();
    // The SYNC's answers need 595 µs at 1 Mbit/s in the worst case.
    cfg.motor_io.sample_lead_us = 600;
    let settings = CanSettings::from_config(&cfg, Some("fake0")).unwrap();
    let backend = CanBackend::with_ports(settings, vec![fake]).unwrap();
    let mut io = MotorIo::new(backend, EngineConfig::new(LEG_MASK_RIGHT), now_ns());
    io.startup(now_ns());
    let (allocs, published) = drive_loop(&mut io, 1000);
    assert!(published > 900, "{published}");
    assert_eq!(allocs, 0, "allocations in the CAN cycle");
}

/// The CiA 402 drives behind a synchronous fake port; their own code runs uncounted.
struct Cia402Fake {
    rig: Rig,
    inj: Injector,
    drives: hiprehab_emulator::cia402::Cia402Drives,
    rx: VecDeque<RxFrame>,
    out: Vec<CanFrame>,
}

impl CanPort for Cia402Fake {
    fn send(&mut self, frame: &CanFrame) -> Result<(), TxError> {
        let was = set_counting(false);
        self.drives
            .on_frame(&mut self.rig, &mut self.inj, frame, now_ns(), &mut self.out);
        self.rx.extend(self.out.drain(..).map(RxFrame::Data));
        set_counting(was);
        Ok(())
    }

    fn recv(&mut self) -> Result<Option<RxFrame>, std::io::ErrorKind> {
        let was = set_counting(false);
        let now = now_ns();
        self.rig.step_to(now);
        self.drives
            .tick(&mut self.rig, &mut self.inj, now, &mut self.out);
        self.rx.extend(self.out.drain(..).map(RxFrame::Data));
        let f = self.rx.pop_front();
        set_counting(was);
        Ok(f)
    }

    fn raw_fd(&self) -> Option<std::os::fd::RawFd> {
        None
    }
}

#[test]
fn can_cia402_cycle_does_not_allocate() {
    use hiprehab_motor_io::can_cia402::{Cia402Backend, Cia402Settings};
    let now = now_ns();
    let ids: Vec<NodeId> = [1, 2, 3].iter().map(|&i| NodeId::new(i).unwrap()).collect();
    let mut cfg = Config::default();
    cfg.motor_io.sample_lead_us = 600;
    // The drives' RPDO deadline well above this machine's stalls.
    cfg.motor_io.drive_command_timeout_ms = 100;
    let rig = Rig::from_config(&cfg, None, Guarding::Latched, MotorFaults::default(), now).unwrap();
    let drives =
        hiprehab_emulator::cia402::Cia402Drives::new(&ids, 0, &rig, Default::default(), now);
    let fake = Cia402Fake {
        rig,
        inj: Injector::new(LinkFaults::default(), now),
        drives,
        rx: VecDeque::with_capacity(64),
        out: Vec::with_capacity(64),
    };
    let settings = Cia402Settings::from_config(&cfg, Some("fake0")).unwrap();
    let backend = Cia402Backend::with_ports(settings, vec![fake]).unwrap();
    let mut io = MotorIo::new(backend, EngineConfig::new(LEG_MASK_RIGHT), now_ns());
    io.startup(now_ns());
    let (allocs, published) = drive_loop(&mut io, 1000);
    assert!(published > 900, "{published}");
    assert_eq!(
        io.backend().power_state(0),
        Some(hiprehab_bus::cia402::PowerState::OperationEnabled),
        "the cycle ran enabled (torque path included)"
    );
    assert_eq!(allocs, 0, "allocations in the CAN CiA 402 cycle");
}
