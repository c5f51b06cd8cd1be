//! External planners drive the real daemon: the Python planner (iceoryx2 from PyPI, ctypes
//! mirror of PoseSetpoint) and the hiprehab-planner binary, with tracking checked from telemetry.

use hiprehab_shm::State;
use hiprehab_tests::{repo_root, test_config, Probe, Stack, Tracking, TrackingJudge, PERIOD_NS};
use std::process::Command;
use std::time::{Duration, Instant};

const T: Duration = Duration::from_secs(15);

/// Run `cmd` to completion while judging every telemetry sample (a [`TrackingJudge`]); returns
/// the output, the tracking found and the peak |pose ref α| in degrees while Enabled.
fn drive(
    p: &mut Probe,
    cmd: Command,
    rate_hz: f64,
    timeout: Duration,
) -> (std::process::Output, Tracking, f64) {
    drive_with(p, cmd, rate_hz, timeout, |_, _, _| {})
}

/// [`drive`], calling `each(elapsed, pid, telemetry)` for every telemetry sample.
fn drive_with(
    p: &mut Probe,
    mut cmd: Command,
    rate_hz: f64,
    timeout: Duration,
    mut each: impl FnMut(Duration, i32, &hiprehab_shm::Telemetry),
) -> (std::process::Output, Tracking, f64) {
    let child = cmd
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("spawn planner");
    let start = Instant::now();
    let pid = child.id();
    let handle = std::thread::spawn(move || child.wait_with_output().expect("planner output"));
    let mut judge = TrackingJudge::new(PERIOD_NS, 0.0).setpoint_period_ns((1e9 / rate_hz) as u64);
    let mut peak: f64 = 0.0;
    while !handle.is_finished() {
        for t in p.poll_all() {
            judge.observe(&t);
            each(start.elapsed(), pid as i32, &t);
            if t.state == State::Enabled as u8 {
                peak = peak.max(t.legs[0].pose_ref_rad[0].abs().to_degrees());
            }
        }
        if start.elapsed() > timeout {
            let _ = nix::sys::signal::kill(
                nix::unistd::Pid::from_raw(pid as i32),
                nix::sys::signal::Signal::SIGKILL,
            );
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    (handle.join().unwrap(), judge.finish(), peak)
}

fn enabled_stack(tag: &str) -> (Stack, Probe) {
    let mut s = Stack::new(tag, test_config());
    s.start_daemon();
    s.start_motor_io();
    let mut p = Probe::new(&s, false);
    p.wait_for(T, "feedback", |t| t.counters.feedback_received > 10);
    let (ok, v) = s.cli_json(&["enable"]);
    assert!(ok, "{v}");
    p.wait_for(T, "Enabled", |t| t.state == State::Enabled as u8);
    (s, p)
}

#[test]
fn python_planner_drives_the_daemon_and_the_robot_tracks() {
    hiprehab_tests::retry_while_too_disturbed(
        "python_planner_drives_the_daemon_and_the_robot_tracks",
        || {
            let (s, mut p) = enabled_stack("py");
            let mut cmd = Command::new(repo_root().join("tests/python_planner.sh"));
            cmd.arg(repo_root().join("clients/python/hiprehab_planner.py"))
                .args([
                    "--config",
                    &s.cfg_path.display().to_string(),
                    "--axis",
                    "x",
                    "--amp-deg",
                    "10",
                    "--freq-hz",
                    "0.5",
                    "--cycles",
                    "2",
                    "--ramp-s",
                    "0.5",
                    "--rate-hz",
                    "200",
                ]);
            for (k, v) in s.dom.env() {
                cmd.env(k, v);
            }
            let (out, tr, peak) = drive(&mut p, cmd, 200.0, Duration::from_secs(60));
            assert!(
                out.status.success(),
                "python planner failed: {}\n{}",
                String::from_utf8_lossy(&out.stdout),
                String::from_utf8_lossy(&out.stderr)
            );
            eprintln!("python planner: {tr}");
            assert!(
                peak > 9.0,
                "the reference did not follow the Python stream (peak α {peak}°)"
            );
            assert!(tr.p99_e_deg < 0.5, "tracking error: {tr}");
            p.poll();
            assert_eq!(p.state(), Some(State::Enabled));
            assert_eq!(
                p.last.counters.rejected_setpoints, 0,
                "every Python setpoint accepted"
            );
        },
    );
}

#[test]
fn planner_binary_runs_the_short_session() {
    hiprehab_tests::retry_while_too_disturbed("planner_binary_runs_the_short_session", || {
        let (s, mut p) = enabled_stack("plan");
        let mut cmd = s.command("hiprehab-planner");
        cmd.args([
            "--config",
            &s.cfg_path.display().to_string(),
            "--session",
            &repo_root()
                .join("config/sessions/demo-short.toml")
                .display()
                .to_string(),
        ]);
        let (out, tr, peak) = drive(&mut p, cmd, 1000.0, Duration::from_secs(60));
        assert!(
            out.status.success(),
            "planner failed: {}\n{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
        eprintln!("planner binary: {tr}");
        assert!(peak > 9.0, "peak α {peak}°");
        assert!(tr.p99_e_deg < 0.5, "tracking error: {tr}");
        p.poll();
        assert_eq!(p.last.counters.rejected_setpoints, 0);
        // A planner refuses an out-of-range exercise before publishing anything.
        let o = s
            .command("hiprehab-planner")
            .args([
                "--config",
                &s.cfg_path.display().to_string(),
                "--exercise",
                "sine:axis=x,amp_deg=50,freq_hz=1,cycles=1",
                "--no-wait-enabled",
            ])
            .output()
            .unwrap();
        assert_eq!(
            o.status.code(),
            Some(2),
            "{}",
            String::from_utf8_lossy(&o.stderr)
        );
        assert!(
            String::from_utf8_lossy(&o.stderr).contains("alpha")
                || String::from_utf8_lossy(&o.stderr).contains("α")
        );
    });
}

/// A planner frozen for 0.3 s mid-motion (SIGSTOP/SIGCONT, as a loaded host does to any
/// process): its stream goes stale at the daemon, which brings the leg to rest. The planner must
/// not resume on its trajectory (every setpoint would be refused: the jump from the stopped
/// reference) but re-enter: wait for the reference at rest, re-approach from it, ramp the
/// session's clock up again and finish the session, never sending a setpoint the daemon rejects.
/// The motion after the re-approach is tracked (judged, the re-approach itself left out).
#[test]
fn a_planner_stalled_mid_motion_reapproaches_and_finishes_the_session() {
    hiprehab_tests::retry_while_too_disturbed(
        "a_planner_stalled_mid_motion_reapproaches_and_finishes_the_session",
        || {
            use nix::sys::signal::{kill, Signal};
            use nix::unistd::Pid;
            let (s, mut p) = enabled_stack("plstall");
            let mut cmd = s.command("hiprehab-planner");
            cmd.args([
                "--config",
                &s.cfg_path.display().to_string(),
                "--exercise",
                "sine:axis=x,amp_deg=15,freq_hz=0.5,cycles=3",
            ]);
            // Freeze it once the flexion is well under way (|α ref| > 8°, moving), for 0.3 s.
            let mut stalled: Option<(Duration, u64)> = None;
            let mut peak_after_deg: f64 = 0.0;
            let (out, tr, _) = drive_with(
                &mut p,
                cmd,
                1000.0,
                Duration::from_secs(60),
                |el, pid, t| {
                    let a = t.legs[0].pose_ref_rad[0].to_degrees();
                    let v = t.legs[0].pose_ref_rate_rad_s[0].to_degrees();
                    match stalled {
                        None if el > Duration::from_secs(2) && a.abs() > 8.0 && v.abs() > 10.0 => {
                            kill(Pid::from_raw(pid), Signal::SIGSTOP).unwrap();
                            std::thread::sleep(Duration::from_millis(300));
                            kill(Pid::from_raw(pid), Signal::SIGCONT).unwrap();
                            stalled = Some((el, t.cycle));
                        }
                        // The motion after the re-approach: the sine's full amplitude again.
                        Some((_, c)) if t.cycle > c + 2000 && t.state == State::Enabled as u8 => {
                            peak_after_deg = peak_after_deg.max(a.abs())
                        }
                        _ => {}
                    }
                },
            );
            let (stdout, stderr) = (
                String::from_utf8_lossy(&out.stdout),
                String::from_utf8_lossy(&out.stderr),
            );
            assert!(
                stalled.is_some(),
                "the motion never got under way: {stdout}"
            );
            assert!(
                out.status.success(),
                "a stalled planner must re-approach, not give up: {stdout}\n{stderr}"
            );
            eprintln!("stalled planner: {tr}\n{stdout}");
            assert!(
                stdout.contains("re-approach 1 after") && stdout.contains("re-approaches 1"),
                "{stdout}"
            );
            assert!(peak_after_deg > 14.0, "no full-amplitude motion after the re-approach (peak |α ref| {peak_after_deg:.2}°): {stdout}");
            assert!(tr.reapproaches >= 1, "the judge saw no re-approach: {tr}");
            assert!(tr.p99_e_deg < 0.5, "tracking error: {tr}");
            p.poll();
            assert_eq!(p.state(), Some(State::Enabled));
            assert_eq!(
                p.last.counters.rejected_setpoints, 0,
                "the planner never fights the daemon's validation"
            );
        },
    );
}

/// The Python planner frozen for 0.3 s mid-motion re-enters the same way (docs/SETPOINT_API.md
/// §7): re-approach from the stopped reference, the rest of the exercise, nothing rejected.
#[test]
fn python_planner_stalled_mid_motion_reapproaches_and_finishes() {
    hiprehab_tests::retry_while_too_disturbed(
        "python_planner_stalled_mid_motion_reapproaches_and_finishes",
        || {
            use nix::sys::signal::{kill, Signal};
            use nix::unistd::Pid;
            let (s, mut p) = enabled_stack("pystall");
            let mut cmd = Command::new(repo_root().join("tests/python_planner.sh"));
            cmd.arg(repo_root().join("clients/python/hiprehab_planner.py"))
                .args([
                    "--config",
                    &s.cfg_path.display().to_string(),
                    "--axis",
                    "x",
                    "--amp-deg",
                    "15",
                    "--freq-hz",
                    "0.5",
                    "--cycles",
                    "3",
                    "--ramp-s",
                    "0.5",
                    "--rate-hz",
                    "200",
                ]);
            for (k, v) in s.dom.env() {
                cmd.env(k, v);
            }
            let mut stalled: Option<u64> = None;
            let mut peak_after_deg: f64 = 0.0;
            let (out, tr, _) =
                drive_with(&mut p, cmd, 200.0, Duration::from_secs(90), |el, pid, t| {
                    let (a, v) = (
                        t.legs[0].pose_ref_rad[0].to_degrees(),
                        t.legs[0].pose_ref_rate_rad_s[0].to_degrees(),
                    );
                    match stalled {
                        None if el > Duration::from_secs(1) && a.abs() > 8.0 && v.abs() > 10.0 => {
                            // python_planner.sh execs the interpreter: the child is the planner itself.
                            kill(Pid::from_raw(pid), Signal::SIGSTOP).unwrap();
                            std::thread::sleep(Duration::from_millis(300));
                            kill(Pid::from_raw(pid), Signal::SIGCONT).unwrap();
                            stalled = Some(t.cycle);
                        }
                        Some(c) if t.cycle > c + 2500 && t.state == State::Enabled as u8 => {
                            peak_after_deg = peak_after_deg.max(a.abs())
                        }
                        _ => {}
                    }
                });
            let (stdout, stderr) = (
                String::from_utf8_lossy(&out.stdout),
                String::from_utf8_lossy(&out.stderr),
            );
            assert!(
                stalled.is_some(),
                "the motion never got under way: {stdout}"
            );
            assert!(
                out.status.success(),
                "a stalled Python planner must re-approach: {stdout}\n{stderr}"
            );
            eprintln!("stalled Python planner: {tr}\n{stdout}");
            assert!(
                stdout.contains("re-approach 1 after") && stdout.contains("re-approaches 1"),
                "{stdout}"
            );
            assert!(peak_after_deg > 14.0, "no full-amplitude motion after the re-approach (peak |α ref| {peak_after_deg:.2}°): {stdout}");
            assert!(tr.p99_e_deg < 0.5, "tracking error: {tr}");
            p.poll();
            assert_eq!(
                p.last.counters.rejected_setpoints, 0,
                "the Python planner never fights the daemon's validation"
            );
        },
    );
}
