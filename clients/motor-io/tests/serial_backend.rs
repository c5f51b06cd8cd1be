//! The serial backend against the emulator's MCU loop (`hiprehab_emulator::run::serve_serial`)
//! over a real pty pair (`nix::pty::openpty`), in-process: motion, echoed cycles, units, the
//! bounded wait, counted and tolerated garbage / corruption / drops, the link timeout, and the
//! budget refusal.

use std::os::fd::{AsRawFd, OwnedFd};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

use hiprehab_core::config::Config;
use hiprehab_emulator::inject::{Injector, LinkFaults};
use hiprehab_emulator::rig::{Guarding, MotorFaults, Rig};
use hiprehab_motor_io::serial::{SerialBackend, SerialSettings};
use hiprehab_motor_io::{BackendError, MotorBackend, ValidatedCommand};
use hiprehab_shm::{
    motor_fault, motor_status, now_ns, MotorCommand, MotorDrive, MotorFeedback, LEG_MASK_RIGHT,
};

struct Emulator {
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<hiprehab_emulator::run::Summary>>,
    _master: Arc<OwnedFd>,
    _slave: OwnedFd,
    path: String,
}

impl Emulator {
    fn start(link: LinkFaults, motor: MotorFaults) -> Self {
        let (master, _slave, path) = hiprehab_emulator::run::open_pty_parts().unwrap();
        let path = path.display().to_string();
        let master = Arc::new(master);
        let stop = Arc::new(AtomicBool::new(false));
        let (m, s) = (Arc::clone(&master), Arc::clone(&stop));
        let thread = std::thread::spawn(move || {
            let start = now_ns();
            let mut rig = Rig::from_config(
                &Config::default(),
                None,
                Guarding::UntilNextCommand,
                motor,
                start,
            )
            .unwrap();
            let mut inj = Injector::new(link, start);
            hiprehab_emulator::run::serve_serial(&mut rig, &mut inj, m.as_raw_fd(), &s, None, start)
                .unwrap()
        });
        Self {
            stop,
            thread: Some(thread),
            _master: master,
            _slave,
            path,
        }
    }

    fn stop(mut self) -> hiprehab_emulator::run::Summary {
        self.stop.store(true, Ordering::SeqCst);
        self.thread.take().unwrap().join().unwrap()
    }
}

fn settings(path: &str) -> SerialSettings {
    let mut cfg = Config::default();
    cfg.daemon.feedback_timeout_cycles = 50;
    // A test machine is busy: a wider bound than production's 0.5 ms.
    cfg.motor_io.feedback_timeout_s = 0.0009;
    SerialSettings::from_config(&cfg, Some(path), Some(2_000_000))
}

fn command(cycle: u64, volts: f64) -> ValidatedCommand {
    let now = now_ns();
    let mut c = MotorCommand::disabled(cycle, now, LEG_MASK_RIGHT);
    c.enable = 1;
    for s in 0..3 {
        c.motors[s] = MotorDrive::voltage(volts);
    }
    ValidatedCommand::from_command(&c, LEG_MASK_RIGHT, now, 20_000_000).unwrap()
}

/// One exchange: the feedback read, whether it was publishable, the cycle it answers, the read
/// result.
type Exchange = (MotorFeedback, bool, Option<u64>, Result<(), BackendError>);

/// Runs `cycles` exchanges at 1 kHz: a command, half a period later a sample request and its read.
fn exchange(b: &mut SerialBackend, first: u64, cycles: u64, volts: f64) -> Vec<Exchange> {
    let mut out = Vec::new();
    let t0 = now_ns();
    for k in 0..cycles {
        let due = t0 + k * 1_000_000;
        while now_ns() < due {
            std::thread::sleep(Duration::from_micros(100));
        }
        let cmd = command(first + k, volts);
        b.write(&cmd, now_ns()).unwrap();
        // The sample half a period later (the loop's sample grid).
        while now_ns() < due + 500_000 {
            std::thread::sleep(Duration::from_micros(100));
        }
        let requested_ns = now_ns();
        b.request_sample(requested_ns).unwrap();
        let timeouts = b.stats().timeouts;
        let mut fb = MotorFeedback::for_legs(LEG_MASK_RIGHT);
        let r = b.read(now_ns(), &mut fb);
        if b.publishable() && r.is_ok() {
            // Sampled before the read returned; after this request went out if it was answered
            // (a read that timed out still holds the sample of an earlier, late answer).
            let t = b.sample_time_ns().unwrap();
            let answered = b.stats().timeouts == timeouts;
            assert!(
                (!answered || t >= requested_ns) && t <= now_ns(),
                "sample time {t}, request sent at {requested_ns}, answered {answered}"
            );
        }
        out.push((fb, b.publishable(), b.answered_cycle(), r));
    }
    out
}

#[test]
fn tracks_the_emulated_motors_over_a_pty() {
    let emu = Emulator::start(LinkFaults::default(), MotorFaults::default());
    let mut b = SerialBackend::open(settings(&emu.path), now_ns()).unwrap();
    let res = exchange(&mut b, 1, 400, 6.0);
    // Almost every exchange is answered within the bound on an idle machine.
    let published: Vec<_> = res.iter().filter(|r| r.1).collect();
    assert!(
        published.len() > 300,
        "{} of 400 answered in time; {:?}",
        published.len(),
        b.stats()
    );
    // The echoed cycle is the cycle sent (or an older one when late), never a future one.
    for (k, r) in res.iter().enumerate() {
        if let Some(c) = r.2 {
            assert!(c <= 1 + k as u64, "cycle {c} at exchange {k}");
        }
    }
    let (last, _, cycle, r) = res.last().unwrap();
    assert!(r.is_ok(), "{r:?}");
    assert!(cycle.unwrap() >= 390);
    let m = &last.motors[0];
    // 6 V for 0.4 s: the joint moves forwards (positive voltage → positive angle).
    assert!(m.angle_rad > 0.05, "{m:?}");
    assert!(m.velocity_rad_s > 0.1, "{m:?}");
    assert!(m.current_a.abs() < 4.6);
    assert!(m.fault.is_empty());
    assert!(m.status & motor_status::ONLINE != 0 && m.status & motor_status::ENABLED != 0);
    assert!(m.status & motor_status::VOLTAGE_MODE != 0);
    // The angle is the plant's encoder angle (a whole number of counts).
    let counts = m.angle_rad / (std::f64::consts::TAU / 800_000.0);
    assert!((counts - counts.round()).abs() < 1e-6, "{counts}");
    assert_eq!(
        last.bus.crc_errors + last.bus.rx_errors,
        0,
        "{:?}",
        last.bus
    );
    drop(b);
    let s = emu.stop();
    assert!(s.frames_rx >= 400, "{s}");
}

#[test]
fn corruption_and_drops_are_counted_and_tolerated() {
    let emu = Emulator::start(
        LinkFaults {
            drop_rate: 0.05,
            corrupt_rate: 0.05,
            seed: 3,
            ..Default::default()
        },
        MotorFaults::default(),
    );
    let mut b = SerialBackend::open(settings(&emu.path), now_ns()).unwrap();
    let res = exchange(&mut b, 1, 600, 0.0);
    let (last, ..) = res.last().unwrap();
    assert!(
        last.bus.crc_errors + last.bus.rx_errors > 5,
        "{:?}",
        last.bus
    );
    assert!(last.bus.dropped_frames > 20, "{:?}", last.bus);
    // Never an error (the link is alive) and no fault bits.
    assert!(res.iter().all(|r| r.3.is_ok()));
    assert!(res.iter().all(|r| r.0.motors[0].fault.is_empty()));
    // A miss is not published.
    let unpublished = res.iter().filter(|r| !r.1).count() as u32;
    assert!(
        unpublished >= last.bus.dropped_frames / 2,
        "{unpublished} {:?}",
        last.bus
    );
    drop(b);
    let s = emu.stop();
    assert!(s.injected.dropped > 10 && s.injected.corrupted > 10, "{s}");
}

#[test]
fn silent_link_times_out_with_comm_timeout() {
    let emu = Emulator::start(
        LinkFaults {
            silent_after_s: Some(0.2),
            ..Default::default()
        },
        MotorFaults::default(),
    );
    let mut b = SerialBackend::open(settings(&emu.path), now_ns()).unwrap();
    let res = exchange(&mut b, 1, 400, 0.0);
    // Answers, then nothing (not published), then the link timeout (50 ms): Err, published,
    // COMM_TIMEOUT on every motor, the echoed cycle frozen.
    let first_err = res
        .iter()
        .position(|r| r.3.is_err())
        .expect("a link timeout");
    let last_ok = res.iter().rposition(|r| r.1 && r.3.is_ok()).unwrap();
    assert!(first_err > last_ok);
    assert!(
        (first_err - last_ok) >= 45 && (first_err - last_ok) <= 60,
        "{last_ok} {first_err}"
    );
    let (fb, publish, cycle, r) = res.last().unwrap();
    assert!(*publish);
    assert!(
        matches!(
            r,
            Err(BackendError::Timeout {
                missing_slots: 0b111
            })
        ),
        "{r:?}"
    );
    assert_eq!(*cycle, res[last_ok].2);
    assert!(fb.motors[..3]
        .iter()
        .all(|m| m.status & motor_status::ONLINE == 0));
    drop(b);
    emu.stop();
}

#[test]
fn budget_is_checked_before_opening() {
    let e = SerialBackend::open(
        SerialSettings {
            baud: 115_200,
            ..settings("/nonexistent")
        },
        now_ns(),
    )
    .unwrap_err();
    assert!(
        e.contains("does not fit") && e.contains("633.7 % of 115200 baud") && e.contains("1042858"),
        "{e}"
    );
    // The sample request and its answer must fit in the lead: 255 µs at 2 Mbaud → ≥ 365 µs.
    let e = SerialBackend::open(
        SerialSettings {
            sample_lead_us: 300,
            ..settings("/nonexistent")
        },
        now_ns(),
    )
    .unwrap_err();
    assert!(
        e.contains("motor_io.sample_lead_us") && e.contains("at least 365 µs"),
        "{e}"
    );
    let e = SerialBackend::open(settings("/nonexistent/tty"), now_ns()).unwrap_err();
    assert!(e.contains("opening serial device /nonexistent/tty"), "{e}");
    let _ = motor_fault::COMM_TIMEOUT;
}
