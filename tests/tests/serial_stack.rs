//! hiprehabd + `hiprehab-motor-io --backend serial` + `hiprehab-emulator --pty` as real
//! processes on this host: the whole stack over a real (pseudo-terminal) serial link, with the
//! emulator playing the MCU and the motors (the core's plant, with the leg's gravity load).
//!
//! Tracking through the link, then one test per injected fault: the daemon reacts as specified
//! and never drives the motors on bad data (every command after a fault is zero). Last, the link
//! hangs up (the emulator killed) and comes back (restarted): motor-io reopens the port by
//! itself, the robot stays in Fault until the operator resets and enables.

use hiprehab_shm::{fault, fault_names, motor_fault, motor_status, MotorCommand, State, Telemetry};
use hiprehab_tests::{
    drive_sine, test_config, Probe, Stack, TrackingJudge, MAX_STALL_RETRIES, PERIOD_NS,
};
use std::time::{Duration, Instant};

const T: Duration = Duration::from_secs(10);

fn start(tag: &str, emulator_args: &[&str]) -> (Stack, Probe) {
    let mut s = Stack::new(tag, test_config());
    let pty = s.start_emulator_pty(emulator_args);
    s.start_daemon();
    s.start_motor_io_serial(&pty);
    let mut p = Probe::new(&s, true);
    p.wait_for(T, "serial motor feedback in telemetry", |t| {
        t.counters.feedback_received > 10
    });
    (s, p)
}

fn enable(s: &Stack, p: &mut Probe) {
    let mut o = s.cli(&["enable", "--json"]);
    // On this 2-core machine, with five stacks at once, the CLI has been seen once to find the
    // control service without its server for a moment: retry that case only, a few times.
    for _ in 0..5 {
        if o.status.success() || !String::from_utf8_lossy(&o.stderr).contains("is not running") {
            break;
        }
        std::thread::sleep(Duration::from_millis(200));
        o = s.cli(&["enable", "--json"]);
    }
    assert!(
        o.status.success(),
        "enable refused: {} {}\nhiprehabd: {}\nmotor-io: {}\nemulator: {}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr),
        s.logs("hiprehabd"),
        s.logs("motor-io"),
        s.logs("emulator")
    );
    p.wait_for(T, "Enabled", |t| t.state == State::Enabled as u8);
}

fn all_zero(c: &MotorCommand) -> bool {
    c.enable == 0 && c.motors.iter().all(|m| m.voltage_v == 0.0)
}

fn names(bits: hiprehab_shm::FaultBits) -> Vec<&'static str> {
    fault_names(bits).collect()
}

/// Holds the initial pose (setpoints at 1 kHz) until `pred` or `timeout`; returns the telemetry
/// that satisfied it and the last cycle whose feedback was fresh before it.
fn hold_until(
    p: &mut Probe,
    timeout: Duration,
    what: &str,
    pred: impl Fn(&Telemetry) -> bool,
) -> (Telemetry, u64) {
    let start = Instant::now();
    let mut last_fresh_cycle = 0;
    let mut last_fb_cycle = 0;
    loop {
        p.send_pose([0.0; 3], [0.0; 3]);
        p.poll();
        let t = p.last;
        if pred(&t) {
            return (t, last_fresh_cycle);
        }
        if t.feedback_cycle != last_fb_cycle {
            last_fb_cycle = t.feedback_cycle;
            last_fresh_cycle = t.cycle;
        }
        assert!(
            start.elapsed() < timeout,
            "timeout waiting for {what}: state {:?} faults {:?}",
            t.state(),
            names(t.fault_bits)
        );
        std::thread::sleep(Duration::from_millis(1));
    }
}

/// Median and 99th percentile of `Telemetry.feedback_age_ns` over the next `n` telemetry samples
/// (at most 10 s), nearest rank.
fn feedback_age_ns(p: &mut Probe, n: usize) -> (u64, u64) {
    let start = Instant::now();
    let mut ages = Vec::with_capacity(n);
    while ages.len() < n && start.elapsed() < Duration::from_secs(10) {
        p.send_pose([0.0; 3], [0.0; 3]);
        ages.extend(
            p.poll_all()
                .iter()
                .map(|t| t.feedback_age_ns)
                .filter(|&a| a > 0),
        );
        std::thread::sleep(Duration::from_millis(1));
    }
    assert!(
        ages.len() >= n / 2,
        "only {} telemetry samples with a feedback age",
        ages.len()
    );
    ages.sort_unstable();
    let rank = |q: f64| ages[((q * ages.len() as f64).ceil() as usize).clamp(1, ages.len()) - 1];
    (rank(0.5), rank(0.99))
}

/// After a fault: every command the daemon sends is zero, and the state stays Fault.
fn assert_zero_commands(p: &mut Probe) {
    p.take_commands();
    std::thread::sleep(Duration::from_millis(150));
    let cmds = p.take_commands();
    assert!(
        !cmds.is_empty() && cmds.iter().all(all_zero),
        "commands after the fault must be zero"
    );
    p.poll();
    assert_eq!(p.state(), Some(State::Fault));
}

#[test]
fn tracks_a_flexion_sine_over_the_serial_link() {
    hiprehab_tests::retry_while_too_disturbed("tracks_a_flexion_sine_over_the_serial_link", || {
        let (mut s, mut p) = start("ser-track", &["--gravity"]);
        // Nothing moves before enable.
        p.take_commands();
        std::thread::sleep(Duration::from_millis(100));
        assert!(p.take_commands().iter().all(all_zero));
        enable(&s, &mut p);
        let tr = s.track_sine(&mut p, 0, 10.0, 0.5, Duration::from_secs(4), 1.0);
        eprintln!("serial tracking: {tr}");
        assert_eq!(
            p.state(),
            Some(State::Enabled),
            "faults {:?}",
            names(p.last.fault_bits)
        );
        assert!(tr.p99_e_deg < 1.0, "tracking error: {tr}");
        assert!(tr.p99_fk_deg < 1.0, "FK vs reference: {tr}");
        // Not by saturating: no limit cycle in the command (issue 10).
        tr.assert_no_limit_cycle();
        // Real motion happened: both flexion motors drew current while moving (a motor that never
        // moved draws none) and follow the reference. (The stream ends at a zero crossing of the
        // sine, so the last sample's angle alone says nothing.)
        let m = p.last.motors;
        for j in [0, 2] {
            assert!(
                tr.command[j].rms_current_a > 0.05,
                "motor {} did not move: {tr}",
                j + 1
            );
            assert!((m[j].meas_rad - m[j].ref_rad).abs() < 0.01, "{:?}", m[j]);
        }
        let (ok, v) = s.cli_json(&["stats"]);
        assert!(ok);
        assert!(v["round_trip"]["count"].as_u64().unwrap() > 2000, "{v}");
        // The round trip through motor-io, the pty and the emulator stays well inside the cycle.
        eprintln!("round trip: {}", v["round_trip"]);
        assert!(
            v["round_trip"]["p50_ns"].as_u64().unwrap() < 1_000_000,
            "{v}"
        );
        // Fresh feedback (PROTOCOL.md §7): the daemon computes on a sample the MCU took
        // motor_io.sample_lead_us before its wake-up, not on one a period old (answering the command
        // of the previous cycle, that was ≈ 0.93 ms).
        let lead_ns = u64::from(test_config().motor_io.sample_lead_us) * 1000;
        let (p50, p99) = feedback_age_ns(&mut p, 1000);
        eprintln!(
            "feedback age over the serial link: p50 {:.1} µs, p99 {:.1} µs (lead {} µs)",
            p50 as f64 / 1e3,
            p99 as f64 / 1e3,
            lead_ns / 1000
        );
        assert!(
            p50 < lead_ns + 300_000 && p50 < PERIOD_NS * 9 / 10,
            "feedback age p50 {p50} ns, lead {lead_ns} ns"
        );
        assert!(p50 > lead_ns / 2, "sampled near the lead before the wake-up, not just before it: p50 {p50} ns, lead {lead_ns} ns");
        assert!(s.cli_json(&["disable"]).0);
        p.wait_for(T, "Disabled", |t| t.state == State::Disabled as u8);
        drop(p);
        for (name, st) in s.shutdown() {
            assert!(st.success(), "{name} exited with {st}: {}", s.logs(&name));
        }
        let emu = s.stdout("emulator");
        assert!(
            emu.contains("hiprehab-emulator: pty /dev/pts/") && emu.contains("stopped after"),
            "{emu}"
        );
        assert!(
            s.stdout("motor-io").contains("serial"),
            "{}",
            s.stdout("motor-io")
        );
        s.dom.assert_clean();
    });
}

#[test]
fn dropped_and_corrupted_frames_are_counted_and_tolerated() {
    hiprehab_tests::retry_while_too_disturbed(
        "dropped_and_corrupted_frames_are_counted_and_tolerated",
        || {
            let (s, mut p) = start(
                "ser-lossy",
                &[
                    "--drop-rate",
                    "0.01",
                    "--corrupt-rate",
                    "0.01",
                    "--seed",
                    "7",
                ],
            );
            enable(&s, &mut p);
            let tr = s.track_sine(&mut p, 0, 10.0, 0.5, Duration::from_secs(4), 1.0);
            p.poll();
            let t = p.last;
            assert_eq!(
                p.state(),
                Some(State::Enabled),
                "faults {:?}",
                names(t.fault_bits)
            );
            eprintln!("lossy link: {tr}; bus {:?}", t.bus);
            assert!(
                tr.p99_e_deg < 1.5,
                "tracking error with 2 % bad frames: {tr}"
            );
            // Every lost frame breaks the judged series (a late-feedback disturbance): the spectrum is
            // judged on the clean link's test; here the command's rail share and current.
            tr.assert_command_within_rating();
            assert!(t.bus.dropped_frames > 10, "dropped {:?}", t.bus);
            assert!(
                t.bus.crc_errors + t.bus.rx_errors > 5,
                "corrupted {:?}",
                t.bus
            );
        },
    );
}

#[test]
fn silent_drive_faults_within_the_watchdog_bound_with_zero_command() {
    let (s, mut p) = start("ser-silent", &["--silent-after", "4"]);
    enable(&s, &mut p);
    let (t, last_fresh) = hold_until(&mut p, T, "Fault after the drive went silent", |t| {
        t.state == State::Fault as u8
    });
    assert!(
        t.fault_bits
            .intersects(fault::FEEDBACK_STALE | fault::MOTOR_FAULT),
        "{:?}",
        names(t.fault_bits)
    );
    let bound = u64::from(s.cfg.daemon.feedback_timeout_cycles);
    eprintln!(
        "silent drive: fault {:?} at cycle {} (last fresh {last_fresh}, bound {bound})",
        names(t.fault_bits),
        t.cycle
    );
    assert!(
        t.cycle <= last_fresh + bound + 20,
        "fault at cycle {} after last fresh {}",
        t.cycle,
        last_fresh
    );
    assert_zero_commands(&mut p);
}

#[test]
fn stuck_encoder_trips_the_tracking_error_fault_with_zero_command() {
    let (s, mut p) = start("ser-stuck", &["--stuck-encoder", "1:3", "--gravity"]);
    enable(&s, &mut p);
    let start = Instant::now();
    let mut retries = 0;
    loop {
        // Track a sine; the frozen encoder of motor 1 makes its error grow until the limit.
        let mut judge = TrackingJudge::new(PERIOD_NS, 0.0).detect_only();
        while p.state() != Some(State::Fault) {
            assert!(
                start.elapsed() < Duration::from_secs(20),
                "no fault: {:?}",
                names(p.last.fault_bits)
            );
            drive_sine(&mut p, 0, 10.0, 0.5, Duration::from_millis(500), |t| {
                judge.observe(t)
            });
        }
        let t = p.last;
        if t.fault_bits.intersects(fault::TRACKING_ERROR) {
            break;
        }
        // Another fault right after a stall of this machine (e.g. FeedbackStale before the encoder
        // froze): as in `Stack::track_sine`, reset, enable and go on, a bounded number of times.
        assert!(
            judge.disturbed_at(t.cycle) && retries < MAX_STALL_RETRIES,
            "fault {:?} instead of TrackingError ({}): {}",
            names(t.fault_bits),
            if judge.disturbed_at(t.cycle) {
                "after a detected disturbance, retries exhausted"
            } else {
                "no disturbance detected before it"
            },
            judge.so_far()
        );
        retries += 1;
        eprintln!("stuck encoder: fault {:?} right after a detected disturbance ({}): reset, enable, go on", names(t.fault_bits), judge.so_far());
        s.reset_and_enable(&mut p);
    }
    assert_zero_commands(&mut p);
}

#[test]
fn overcurrent_faults_with_zero_command() {
    let (s, mut p) = start("ser-ocp", &["--overcurrent-after", "4"]);
    enable(&s, &mut p);
    // Waits for the bit, not for Fault: a stall of this machine may latch FeedbackStale first.
    let (t, _) = hold_until(&mut p, T, "OverCurrent latched", |t| {
        t.fault_bits.intersects(fault::OVERCURRENT)
    });
    assert_eq!(t.state(), Some(State::Fault));
    assert!(
        t.fault_bits.intersects(fault::MOTOR_FAULT),
        "{:?}",
        names(t.fault_bits)
    );
    assert!(
        t.fault_bits.intersects(fault::OVERCURRENT),
        "{:?}",
        names(t.fault_bits)
    );
    assert!(t.motors[0]
        .fault
        .intersects(hiprehab_shm::motor_fault::OVERCURRENT));
    assert_zero_commands(&mut p);
    // The daemon's journal says when and why the robot stopped.
    let journal = s.logs("hiprehabd");
    assert!(
        journal.contains("state enabled → fault; fault latched:"),
        "no fault transition in the journal:\n{journal}"
    );
    let line = journal
        .lines()
        .find(|l| l.contains("fault latched:") && l.contains("Overcurrent"))
        .unwrap_or_else(|| panic!("no Overcurrent latch in the journal:\n{journal}"));
    assert!(
        line.contains("MotorFault") && line.contains("drives report: Overcurrent"),
        "{line}"
    );
}

/// Points `link` at `target` atomically, as udev does for a `/dev/serial/by-id` name.
fn relink(link: &std::path::Path, target: &str) {
    let tmp = link.with_extension("new");
    let _ = std::fs::remove_file(&tmp);
    std::os::unix::fs::symlink(target, &tmp).unwrap();
    std::fs::rename(&tmp, link).unwrap();
}

/// The number just before `what` in `text` (`"… 3 reopened …"` → 3).
fn count_before(text: &str, what: &str) -> u64 {
    let i = text
        .find(what)
        .unwrap_or_else(|| panic!("{what:?} not in {text}"));
    text[..i]
        .rsplit(' ')
        .next()
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no number before {what:?} in {text}"))
}

#[test]
fn link_hang_up_faults_then_reconnects_without_moving_until_reset_and_enable() {
    let mut s = Stack::new("ser-replug", test_config());
    let pty = s.start_emulator_pty(&[]);
    // motor-io opens a stable name, as it would /dev/serial/by-id/… for a USB adapter: the
    // emulator's pty changes with every start (its --pty-link file holds the path as text).
    let dev = s.tmp.path().join("ttyMCU");
    relink(&dev, &pty);
    s.start_daemon();
    s.start_motor_io_serial(dev.to_str().unwrap());
    let mut p = Probe::new(&s, true);
    p.wait_for(T, "serial motor feedback in telemetry", |t| {
        t.counters.feedback_received > 10
    });
    enable(&s, &mut p);
    // One full period (ends at the initial pose).
    let tr = s.track_sine(&mut p, 0, 10.0, 0.5, Duration::from_secs(2), 0.5);
    assert_eq!(
        p.state(),
        Some(State::Enabled),
        "faults {:?}",
        names(p.last.fault_bits)
    );
    assert!(
        tr.p99_e_deg < 1.0,
        "tracking error before the hang-up: {tr}"
    );

    // Unplugged: the name goes and the far end dies without a word.
    std::fs::remove_file(&dev).unwrap();
    s.signal("emulator", nix::sys::signal::Signal::SIGKILL);
    s.wait("emulator", T);
    let (t, _) = hold_until(&mut p, T, "Fault after the link hung up", |t| {
        t.state == State::Fault as u8
    });
    assert!(
        t.fault_bits
            .intersects(fault::MOTOR_FAULT | fault::FEEDBACK_STALE),
        "{:?}",
        names(t.fault_bits)
    );
    let t = p.wait_for(T, "COMM_TIMEOUT on every motor, offline", |t| {
        t.motors[..3].iter().all(|m| {
            m.fault.intersects(motor_fault::COMM_TIMEOUT) && m.status & motor_status::ONLINE == 0
        })
    });
    eprintln!(
        "hang-up: faults {:?}, motor faults {:#x}",
        names(t.fault_bits),
        t.motors[0].fault
    );
    assert_zero_commands(&mut p);
    // Reset is refused while the link is down.
    let (ok, v) = s.cli_json(&["reset"]);
    assert!(!ok, "reset accepted with the link down: {v}");

    // Plugged in again, after more than one reopen period: a new emulator (a new pty, its plant
    // at the initial pose), the same name.
    std::thread::sleep(Duration::from_millis(800));
    let pty2 = s.start_emulator_pty(&[]);
    relink(&dev, &pty2);
    let t = p.wait_for(T, "fresh feedback over the reopened link", |t| {
        t.feedback_cycle + 5 >= t.cycle
            && t.motors[..3]
                .iter()
                .all(|m| m.fault.is_empty() && m.status & motor_status::ONLINE != 0)
    });
    eprintln!(
        "reconnected: pty {pty} → {pty2}, state {:?}, latched {:?}",
        t.state(),
        names(t.fault_bits)
    );
    // The robot does not move on its own: still Fault, zero commands, while feedback flows.
    let fb_before = p.last.counters.feedback_received;
    assert_zero_commands(&mut p);
    std::thread::sleep(Duration::from_millis(500));
    let cmds = p.take_commands();
    assert!(
        !cmds.is_empty() && cmds.iter().all(all_zero),
        "commands after the reconnect must be zero"
    );
    assert_eq!(p.state(), Some(State::Fault));
    // The operator's enable in Fault: refused, the answer printed once (stdout), not repeated
    // on stderr.
    let o = s.cli(&["enable"]);
    let (out, err) = (
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr),
    );
    assert!(
        !o.status.success() && out.contains("enable REFUSED: state fault"),
        "stdout: {out}\nstderr: {err}"
    );
    assert!(
        !err.to_lowercase().contains("refused"),
        "the refusal repeated on stderr: {err}"
    );
    assert!(
        p.last.counters.feedback_received > fb_before + 300,
        "feedback stopped: {:?}",
        p.last.counters
    );

    // Operator: reset (now accepted), enable; tracking resumes.
    let (ok, v) = s.cli_json(&["reset"]);
    assert!(
        ok,
        "reset refused after the reconnect: {v}\nhiprehabd: {}",
        s.logs("hiprehabd")
    );
    p.wait_for(T, "Disabled after reset", |t| {
        t.state == State::Disabled as u8
    });
    enable(&s, &mut p);
    let tr = s.track_sine(&mut p, 0, 10.0, 0.5, Duration::from_secs(2), 0.5);
    assert_eq!(
        p.state(),
        Some(State::Enabled),
        "faults {:?}",
        names(p.last.fault_bits)
    );
    assert!(
        tr.p99_e_deg < 1.0,
        "tracking error after the reconnect: {tr}"
    );
    assert!(s.cli_json(&["disable"]).0);
    p.wait_for(T, "Disabled", |t| t.state == State::Disabled as u8);
    drop(p);
    // motor-io first: stopping the emulator first would be another hang-up.
    s.signal("motor-io", nix::sys::signal::Signal::SIGTERM);
    let st = s.wait("motor-io", T);
    assert!(
        st.success(),
        "motor-io exited with {st}: {}",
        s.logs("motor-io")
    );
    for (name, st) in s.shutdown() {
        assert!(st.success(), "{name} exited with {st}: {}", s.logs(&name));
    }
    let out = s.stdout("motor-io");
    eprintln!("{out}");
    assert_eq!(count_before(&out, " hang-ups"), 1, "{out}");
    assert_eq!(count_before(&out, " reopened"), 1, "{out}");
    // At least one attempt found no device (the name was gone for longer than the reopen
    // period), at most one per 500 ms while the link was down (a few seconds at most).
    let attempts = count_before(&out, " reopen attempts");
    assert!((2..=20).contains(&attempts), "{out}");
    assert!(out.contains("last reopen failure: Io(NotFound)"), "{out}");
    assert!(!out.contains("port closed at exit"), "{out}");
    // The reopen ran on the loop thread from the TLSF pool: still no system allocation there.
    assert_eq!(
        count_before(&out, " system allocations in the loop"),
        0,
        "{out}"
    );
}
