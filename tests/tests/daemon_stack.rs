//! hiprehabd + hiprehab-motor-io (sim backend) as real processes, driven through the CLI and
//! in-test iceoryx2 ports (issue: the 1 kHz daemon).

use hiprehab_shm::{fault, qos, State};
use hiprehab_tests::{test_config, Probe, Stack};
use nix::sys::signal::Signal;
use std::time::{Duration, Instant};

const T: Duration = Duration::from_secs(10);

fn start(tag: &str) -> (Stack, Probe) {
    let mut s = Stack::new(tag, test_config());
    s.start_daemon();
    s.start_motor_io();
    let mut p = Probe::new(&s, true);
    p.wait_for(T, "motor feedback in telemetry", |t| {
        t.counters.feedback_received > 10
    });
    (s, p)
}

fn all_zero(c: &hiprehab_shm::MotorCommand) -> bool {
    c.enable == 0 && c.motors.iter().all(|m| m.voltage_v == 0.0)
}

#[test]
fn enable_track_disable_and_clean_shutdown() {
    hiprehab_tests::retry_while_too_disturbed("enable_track_disable_and_clean_shutdown", || {
        let (mut s, mut p) = start("track");
        let (ok, v) = s.cli_json(&["status"]);
        assert!(ok, "{v}");
        assert_eq!(v["state"], "disabled");
        // Nothing moves before enable, whatever arrives.
        p.send_pose([0.05, 0.0, 0.0], [0.0; 3]);
        std::thread::sleep(Duration::from_millis(200));
        assert!(p.take_commands().iter().all(all_zero));
        let (ok, v) = s.cli_json(&["enable"]);
        assert!(ok, "enable refused: {v}");
        p.wait_for(T, "Enabled", |t| t.state == State::Enabled as u8);
        let tr = s.track_sine(&mut p, 0, 10.0, 0.5, Duration::from_secs(4), 1.0);
        eprintln!("sim tracking: {tr}");
        assert_eq!(
            p.state(),
            Some(State::Enabled),
            "faults {:?}",
            hiprehab_shm::fault_names(p.last.fault_bits).collect::<Vec<_>>()
        );
        assert!(tr.p99_e_deg < 0.5, "tracking error: {tr}");
        assert!(tr.p99_fk_deg < 0.5, "FK vs reference: {tr}");
        // Not by saturating: no limit cycle in the command (issue 10).
        tr.assert_no_limit_cycle();
        // Real motion happened.
        assert!(p.last.motors[0].meas_rad.abs() > 0.0 || p.last.motors[0].ref_rad != 0.0);
        let (ok, _) = s.cli_json(&["disable"]);
        assert!(ok);
        p.wait_for(T, "Disabled", |t| t.state == State::Disabled as u8);
        p.take_commands();
        std::thread::sleep(Duration::from_millis(100));
        let after = p.take_commands();
        assert!(
            !after.is_empty() && after.iter().all(all_zero),
            "commands after disable must be zero"
        );
        let (ok, v) = s.cli_json(&["stats"]);
        assert!(ok);
        assert!(v["round_trip"]["count"].as_u64().unwrap() > 1000, "{v}");
        assert!(v["wake_latency"]["p50_ns"].as_u64().unwrap() > 0);
        // Clean shutdown: both exit 0 and leave nothing behind in the domain.
        drop(p);
        for (name, st) in s.shutdown() {
            assert!(st.success(), "{name} exited with {st}: {}", s.logs(&name));
        }
        s.dom.assert_clean();
    });
}

#[test]
fn killed_motor_io_faults_with_zero_command_and_restart_does_not_move() {
    let (mut s, mut p) = start("kill");
    assert!(s.cli_json(&["enable"]).0);
    p.wait_for(T, "Enabled", |t| t.state == State::Enabled as u8);
    for _ in 0..300 {
        p.send_pose([0.0; 3], [0.0; 3]);
        std::thread::sleep(Duration::from_millis(1));
    }
    p.poll();
    let last_fresh_cycle = p.last.cycle;
    s.signal("motor-io", Signal::SIGKILL);
    s.wait("motor-io", T);
    let t = p.wait_for(T, "Fault after SIGKILL", |t| t.state == State::Fault as u8);
    let bound = s.cfg.daemon.feedback_timeout_cycles as u64;
    assert!(
        t.fault_bits
            .intersects(fault::FEEDBACK_STALE | fault::MOTOR_IO_DEAD),
        "{:?}",
        hiprehab_shm::fault_names(t.fault_bits).collect::<Vec<_>>()
    );
    // Within the watchdog bound, counted in executed cycles (plus the poll granularity).
    assert!(
        t.cycle <= last_fresh_cycle + bound + 20,
        "fault at cycle {} after last fresh {}",
        t.cycle,
        last_fresh_cycle
    );
    p.take_commands();
    std::thread::sleep(Duration::from_millis(100));
    let cmds = p.take_commands();
    assert!(
        !cmds.is_empty() && cmds.iter().all(all_zero),
        "zero command in Fault"
    );
    // Restart motor-io: still Fault, reset goes to Disabled, nothing moves until enable.
    s.start_motor_io();
    p.wait_for(T, "fresh feedback again", |t| {
        t.feedback_cycle + 5 >= t.cycle && t.feedback_cycle > 0
    });
    std::thread::sleep(Duration::from_millis(200));
    p.poll();
    assert_eq!(p.state(), Some(State::Fault));
    let (ok, v) = s.cli_json(&["reset"]);
    assert!(ok, "reset refused: {v}");
    p.wait_for(T, "Disabled after reset", |t| {
        t.state == State::Disabled as u8
    });
    p.take_commands();
    std::thread::sleep(Duration::from_millis(300));
    let cmds = p.take_commands();
    assert!(
        cmds.iter().all(all_zero),
        "no motion after restart until enable"
    );
    p.poll();
    assert_eq!(p.state(), Some(State::Disabled));
}

#[test]
fn bad_setpoints_are_rejected_without_motion() {
    let (s, mut p) = start("badsp");
    assert!(s.cli_json(&["enable"]).0);
    p.wait_for(T, "Enabled", |t| t.state == State::Enabled as u8);
    for _ in 0..100 {
        p.send_pose([0.0; 3], [0.0; 3]);
        std::thread::sleep(Duration::from_millis(1));
    }
    p.poll();
    let before = p.last.counters.rejected_setpoints;
    let angle0 = p.last.motors[0].meas_rad;
    p.send_pose([f64::NAN, 0.0, 0.0], [0.0; 3]);
    std::thread::sleep(Duration::from_millis(5));
    p.send_pose([60f64.to_radians(), 0.0, 0.0], [0.0; 3]);
    std::thread::sleep(Duration::from_millis(5));
    p.send_pose([30f64.to_radians(), 0.0, 0.0], [0.0; 3]); // a 30° jump inside the range
    std::thread::sleep(Duration::from_millis(5));
    let t = p.wait_for(T, "3 rejections", |t| {
        t.counters.rejected_setpoints >= before + 3
    });
    assert_eq!(t.counters.rejected_setpoints, before + 3);
    std::thread::sleep(Duration::from_millis(300));
    p.poll();
    assert_eq!(p.state(), Some(State::Enabled));
    for m in &p.last.motors[..3] {
        assert!(
            (m.meas_rad - angle0).abs().to_degrees() < 0.2,
            "moved to {}°",
            m.meas_rad.to_degrees()
        );
        assert!(m.ref_rad.abs().to_degrees() < 0.2);
    }
}

#[test]
fn second_setpoint_publisher_is_refused() {
    let (s, p) = start("rogue");
    let node = s.dom.node("rogue-planner");
    let svc = qos::open_setpoint_service(&node).expect("open");
    let second = qos::publisher(&svc, &qos::POSE_SETPOINT);
    assert!(
        second.is_err(),
        "a second setpoint publisher must be refused"
    );
    // The command service is the daemon's: a rogue command publisher is refused too.
    let csvc = qos::open_command_service(&node).expect("open");
    assert!(qos::publisher(&csvc, &qos::MOTOR_COMMAND).is_err());
    drop(p);
}

#[test]
fn enable_refused_without_motor_io_and_a_second_daemon_is_refused() {
    let mut s = Stack::new("nomio", test_config());
    s.start_daemon();
    let mut p = Probe::new(&s, false);
    p.wait_for(T, "telemetry", |t| t.cycle > 50);
    let (ok, v) = s.cli_json(&["enable"]);
    assert!(!ok, "{v}");
    assert_eq!(v["accepted"], false);
    assert!(
        v["message"].as_str().unwrap().contains("no motor feedback"),
        "{v}"
    );
    // A second daemon in the same domain cannot take the command publisher.
    let cfg = s.cfg_path.display().to_string();
    let o = s
        .command("hiprehabd")
        .args(["--config", &cfg, "--rt", "degrade", "--duration-s", "2"])
        .output()
        .unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("publisher"), "{err}");
    let start = Instant::now();
    while start.elapsed() < Duration::from_millis(200) {
        p.poll();
    }
    assert_eq!(p.state(), Some(State::Disabled));
}

#[test]
fn steady_state_real_time_thread_does_no_system_allocation() {
    let mut s = Stack::new("alloc", test_config());
    s.start_motor_io();
    let cfg = s.cfg_path.display().to_string();
    let o = s
        .command("hiprehabd")
        .args([
            "--config",
            &cfg,
            "--rt",
            "degrade",
            "--duration-s",
            "4",
            "--json",
        ])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).expect("json summary");
    assert!(v["rt_steady_cycles"].as_u64().unwrap() > 1000, "{v}");
    assert_eq!(v["rt_system_allocs_steady"], 0, "{v}");
    assert_eq!(v["rt_pool_fallbacks"], 0, "{v}");
    // Pool allocations balance (nothing leaks per cycle): at most a couple of samples in flight.
    assert!(v["rt_pool_balance_steady"].as_u64().unwrap() <= 4, "{v}");
    assert!(
        v["round_trip"]["count"].as_u64().unwrap() > 1000,
        "motor-io answered: {v}"
    );
}

/// The number just before `suffix` in `text` (panics naming the suffix if it is missing).
fn number_before(text: &str, suffix: &str) -> u64 {
    let head = &text[..text
        .find(suffix)
        .unwrap_or_else(|| panic!("{suffix:?} missing in {text:?}"))];
    head.rsplit(|c: char| !c.is_ascii_digit())
        .next()
        .unwrap()
        .parse()
        .unwrap_or_else(|e| panic!("number before {suffix:?} in {text:?}: {e}"))
}

#[test]
fn steady_state_motor_io_loop_does_no_system_allocation() {
    // motor-io's loop thread is served by the TLSF pool (hiprehab_rt::RtAllocator), so iceoryx2's
    // per-sample bookkeeping costs no system allocation; its exit summary reports both counts.
    let (mut s, mut p) = start("mioalloc");
    assert!(s.cli_json(&["enable"]).0);
    p.wait_for(T, "Enabled", |t| t.state == State::Enabled as u8);
    let tr = s.track_sine(&mut p, 0, 5.0, 0.5, Duration::from_secs(2), 1.0);
    assert!(tr.p99_e_deg < 0.5, "tracking error: {tr}");
    assert!(s.cli_json(&["disable"]).0);
    p.wait_for(T, "Disabled", |t| t.state == State::Disabled as u8);
    s.signal("motor-io", Signal::SIGTERM);
    let st = s.wait("motor-io", T);
    assert!(
        st.success(),
        "motor-io exited with {st}: {}",
        s.logs("motor-io")
    );
    let out = s.stdout("motor-io");
    let summary = out
        .lines()
        .find(|l| l.contains("stopped after"))
        .unwrap_or_else(|| panic!("no summary: {out}"));
    eprintln!("{summary}");
    let published = number_before(summary, " feedback published");
    let system = number_before(summary, " system allocations in the loop");
    let pool = number_before(summary, " from the TLSF pool");
    assert!(
        published > 1000,
        "motor-io answered the daemon's cycles: {summary}"
    );
    assert_eq!(
        system, 0,
        "system allocations on motor-io's loop thread: {summary}"
    );
    // Not vacuous: the loop's iceoryx2 allocations were seen, and served by the pool.
    assert!(
        pool >= published - 2,
        "{pool} pool allocations for {published} feedback samples: {summary}"
    );
}

/// The harness's own stream stalls for 0.3 s mid-motion (a test hook sleeping in the streaming
/// loop, as a loaded host freezes a test thread): the stream goes stale at the daemon, which
/// brings the leg to rest. The harness must re-approach, not resume on its trajectory (which the
/// daemon would reject from then on), and the motion after the re-approach is tracked; the
/// judge counts the re-approach and leaves its window out.
#[test]
fn the_harness_stream_reapproaches_after_a_stall_and_tracks_again() {
    hiprehab_tests::retry_while_too_disturbed(
        "the_harness_stream_reapproaches_after_a_stall_and_tracks_again",
        || {
            let (s, mut p) = start("hstall");
            let (ok, v) = s.cli_json(&["enable"]);
            assert!(ok, "enable refused: {v}");
            p.wait_for(T, "Enabled", |t| t.state == State::Enabled as u8);
            let rejected0 = p.last.counters.rejected_setpoints;
            let mut judge = hiprehab_tests::TrackingJudge::new(hiprehab_tests::PERIOD_NS, 1.0);
            let mut stalled_at: Option<u64> = None;
            let mut peak_after_deg: f64 = 0.0;
            hiprehab_tests::drive_sine(&mut p, 0, 15.0, 0.5, Duration::from_secs(8), |t| {
                judge.observe(t);
                let (a, v) = (
                    t.legs[0].pose_ref_rad[0].to_degrees(),
                    t.legs[0].pose_ref_rate_rad_s[0].to_degrees(),
                );
                match stalled_at {
                    None if t.cycle > 2000 && a.abs() > 8.0 && v.abs() > 10.0 => {
                        std::thread::sleep(Duration::from_millis(300));
                        stalled_at = Some(t.cycle);
                    }
                    Some(c) if t.cycle > c + 2500 && t.state == State::Enabled as u8 => {
                        peak_after_deg = peak_after_deg.max(a.abs())
                    }
                    _ => {}
                }
            });
            let tr = judge.finish();
            eprintln!("harness after a stall: {tr}");
            assert!(stalled_at.is_some(), "the motion never got under way");
            assert_eq!(
                p.state(),
                Some(State::Enabled),
                "faults {:?}",
                hiprehab_shm::fault_names(p.last.fault_bits).collect::<Vec<_>>()
            );
            assert!(tr.reapproaches >= 1, "no re-approach seen: {tr}");
            assert!(peak_after_deg > 14.0, "no full-amplitude motion after the re-approach (peak |α ref| {peak_after_deg:.2}°): {tr}");
            assert!(tr.p99_e_deg < 0.5, "tracking error: {tr}");
            assert_eq!(
                p.last.counters.rejected_setpoints, rejected0,
                "the harness never fights the daemon's validation"
            );
        },
    );
}
