//! External planners drive the real daemon: the Python planner (iceoryx2 from PyPI, ctypes
//! mirror of PoseSetpoint) and the hiprehab-planner binary, with tracking checked from telemetry.

use hiprehab_shm::State;
use hiprehab_tests::{p99, repo_root, test_config, Probe, Stack, STALL_SPIKE_BOUND_DEG};
use std::process::Command;
use std::time::{Duration, Instant};

const T: Duration = Duration::from_secs(15);

/// Run `cmd` to completion while watching telemetry; returns (output, p99 of the largest motor
/// |e| in degrees while Enabled, peak |pose ref α| in degrees). A single sample above
/// STALL_SPIKE_BOUND_DEG fails (a machine stall may cause a spike, not a broken loop).
fn drive(p: &mut Probe, mut cmd: Command, timeout: Duration) -> (std::process::Output, f64, f64) {
    let child = cmd.stdout(std::process::Stdio::piped()).stderr(std::process::Stdio::piped()).spawn().expect("spawn planner");
    let start = Instant::now();
    let pid = child.id();
    let handle = std::thread::spawn(move || child.wait_with_output().expect("planner output"));
    let mut errs: Vec<f64> = Vec::new();
    let mut peak: f64 = 0.0;
    while !handle.is_finished() {
        p.poll();
        if p.state() == Some(State::Enabled) {
            let e = p.last.motors[..3].iter().map(|m| m.e_rad.abs().to_degrees()).fold(0.0, f64::max);
            assert!(e < STALL_SPIKE_BOUND_DEG, "tracking spike {e}°");
            errs.push(e);
            peak = peak.max(p.last.legs[0].pose_ref_rad[0].abs().to_degrees());
        }
        if start.elapsed() > timeout {
            let _ = nix::sys::signal::kill(nix::unistd::Pid::from_raw(pid as i32), nix::sys::signal::Signal::SIGKILL);
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    (handle.join().unwrap(), p99(errs), peak)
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
    let (s, mut p) = enabled_stack("py");
    let mut cmd = Command::new(repo_root().join("tests/python_planner.sh"));
    cmd.arg(repo_root().join("clients/python/hiprehab_planner.py"))
        .args(["--config", &s.cfg_path.display().to_string(), "--axis", "x", "--amp-deg", "10", "--freq-hz", "0.5", "--cycles", "2", "--ramp-s", "0.5"]);
    for (k, v) in s.dom.env() {
        cmd.env(k, v);
    }
    let (out, worst, peak) = drive(&mut p, cmd, Duration::from_secs(60));
    assert!(out.status.success(), "python planner failed: {}\n{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(peak > 9.0, "the reference did not follow the Python stream (peak α {peak}°)");
    assert!(worst < 0.5, "tracking error p99 {worst}°");
    p.poll();
    assert_eq!(p.state(), Some(State::Enabled));
    assert_eq!(p.last.counters.rejected_setpoints, 0, "every Python setpoint accepted");
}

#[test]
fn planner_binary_runs_the_short_session() {
    let (s, mut p) = enabled_stack("plan");
    let mut cmd = s.command("hiprehab-planner");
    cmd.args(["--config", &s.cfg_path.display().to_string(), "--session", &repo_root().join("config/sessions/demo-short.toml").display().to_string()]);
    let (out, worst, peak) = drive(&mut p, cmd, Duration::from_secs(60));
    assert!(out.status.success(), "planner failed: {}\n{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(peak > 9.0, "peak α {peak}°");
    assert!(worst < 0.5, "tracking error p99 {worst}°");
    p.poll();
    assert_eq!(p.last.counters.rejected_setpoints, 0);
    // A planner refuses an out-of-range exercise before publishing anything.
    let o = s.command("hiprehab-planner")
        .args(["--config", &s.cfg_path.display().to_string(), "--exercise", "sine:axis=x,amp_deg=50,freq_hz=1,cycles=1", "--no-wait-enabled"])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stderr).contains("alpha") || String::from_utf8_lossy(&o.stderr).contains("α"));
}
