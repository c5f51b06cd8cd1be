//! The planner as a process: what it publishes, a second planner, SIGINT, a mock daemon that
//! enables and then faults, the check mode and argument errors.

mod common;

use std::path::Path;
use std::time::{Duration, Instant};

use common::*;
use hiprehab_core::kinematics::Leg;
use hiprehab_planner::{Checker, Plan, Session};
use hiprehab_shm::testing::TestDomain;
use hiprehab_shm::{fault, qos, State, Telemetry, LEG_MASK_RIGHT};

const TIMEOUT: Duration = Duration::from_secs(60);

#[test]
fn publishes_exactly_the_checked_plan() {
    let domain = TestDomain::new("plpub");
    let node = domain.node("test");
    let sub = setpoint_subscriber(&node);
    let spec = "sine:axis=x,amp_deg=10,freq_hz=1,cycles=1,ramp_s=0.25";
    let mut child = planner(
        &domain,
        &["--no-wait-enabled", "--rate-hz", "500", "--exercise", spec],
    )
    .spawn()
    .unwrap();
    let mut rx = Vec::new();
    let status = collect_until_exit(&sub, &mut child, &mut rx, TIMEOUT);
    let (out, err) = output(child);
    assert_eq!(status.code(), Some(0), "stdout:\n{out}\nstderr:\n{err}");
    assert!(
        out.contains("WARNING: no telemetry") && out.contains("completed:"),
        "{out}"
    );

    // The same plan, built by the library: no telemetry → from the neutral pose, no approach.
    let session = Session::from_quick(&[spec.into()], Path::new(".")).unwrap();
    let plan = Plan::build(&session, &[Leg::Right], Some([[0.0; 3]; 2]));
    let n = Checker::new(&hiprehab_core::config::Config::default(), 500.0)
        .setpoint_count(plan.duration_s());
    assert_eq!(n, 751); // 1.5 s at 500 Hz, both ends
    assert_well_formed(&rx, LEG_MASK_RIGHT);
    assert_eq!(
        rx.first().unwrap().sp.sequence,
        1,
        "a fresh daemon's sequence starts at 1"
    );
    // Sequence numbers count samples (+1 each); a late wake-up skips grid slots, so sample i is
    // the plan at slot k ≥ i − 1. Every sample must be the plan exactly at one grid time, in order.
    let last_seq = rx.last().unwrap().sp.sequence;
    assert!(
        out.contains(&format!(
            "completed: {last_seq} setpoints (sequence 1..={last_seq})"
        )),
        "the last setpoint is never overwritten: {out}"
    );
    assert!(
        last_seq <= n && last_seq as f64 >= n as f64 * 0.75,
        "{last_seq} of {n} slots (late wake-ups skip slots)"
    );
    assert!(
        rx.len() as u64 >= last_seq * 9 / 10,
        "received only {} of {last_seq}",
        rx.len()
    );
    let mut k = 0u64;
    for r in &rx {
        k = k.max(r.sp.sequence - 1);
        let matches = |k: u64| {
            let want = plan.sample((k as f64 / 500.0).min(plan.duration_s()))[0];
            (0..3).all(|j| {
                (r.sp.legs[0].angle_rad[j] - want.pos_rad[j]).abs() < 1e-12
                    && (r.sp.legs[0].rate_rad_s[j] - want.vel_rad_s[j]).abs() < 1e-12
            })
        };
        while !matches(k) {
            k += 1;
            assert!(
                k < n,
                "seq {} is not the plan at any grid time ≥ its own",
                r.sp.sequence
            );
        }
    }
    assert_eq!(k, n - 1, "the last sample is the plan's end");
    // At rest at the neutral pose at both ends, 10° peak in between.
    let last = rx.last().unwrap().sp.legs[0];
    assert!(
        last.angle_rad
            .iter()
            .chain(&last.rate_rad_s)
            .all(|x| x.abs() < 1e-12),
        "{last:?}"
    );
    let peak = rx
        .iter()
        .map(|r| r.sp.legs[0].angle_rad[0].to_degrees().abs())
        .fold(0.0, f64::max);
    assert!((peak - 10.0).abs() < 0.01, "{peak}");
    // Paced at 500 Hz: 751 samples take about 1.5 s.
    let span =
        (rx.last().unwrap().sp.timestamp_ns - rx.first().unwrap().sp.timestamp_ns) as f64 * 1e-9;
    assert!(span > 1.45 && span < 3.0, "span {span} s");
}

#[test]
fn a_second_planner_is_refused_and_sigint_stops_smoothly() {
    let domain = TestDomain::new("plsig");
    let node = domain.node("test");
    let sub = setpoint_subscriber(&node);
    let spec = "sine:axis=x,amp_deg=20,freq_hz=0.5,cycles=20";
    let mut first = planner(
        &domain,
        &["--no-wait-enabled", "--rate-hz", "500", "--exercise", spec],
    )
    .spawn()
    .unwrap();
    let mut rx = Vec::new();
    let start = Instant::now();
    // Wait until it streams at full amplitude (ramp 1 s, then mid-swing).
    while rx.len() < 700 {
        drain(&sub, &mut rx);
        assert!(start.elapsed() < TIMEOUT, "first planner does not stream");
        std::thread::sleep(Duration::from_micros(200));
    }

    let second = planner(&domain, &["--no-wait-enabled", "--exercise", spec])
        .spawn()
        .unwrap();
    let out2 = second.wait_with_output().unwrap();
    let err2 = String::from_utf8_lossy(&out2.stderr);
    assert_eq!(out2.status.code(), Some(3), "{err2}");
    assert!(
        err2.contains("another process already publishes on hiprehab/pose_setpoint"),
        "{err2}"
    );

    drain(&sub, &mut rx);
    let signalled_ns = hiprehab_shm::now_ns();
    // SAFETY: plain kill(2) of our own child.
    assert_eq!(unsafe { libc::kill(first.id() as i32, libc::SIGINT) }, 0);
    let status = collect_until_exit(&sub, &mut first, &mut rx, TIMEOUT);
    let (out, err) = output(first);
    assert_eq!(status.code(), Some(130), "stdout:\n{out}\nstderr:\n{err}");
    assert!(
        out.contains("SIGINT: stopping smoothly over 0.5 s") && out.contains("stopped:"),
        "{out}"
    );
    assert_well_formed(&rx, LEG_MASK_RIGHT);

    // It came to rest (zero rate) about 0.5 s after the signal, where it was (not at neutral),
    // without a step: between consecutive samples the rate changes at most as fast as the
    // acceleration limit allows over the time between them (+2 ms for publishing jitter).
    let last = rx.last().unwrap().sp;
    assert_eq!(last.legs[0].rate_rad_s, [0.0; 3], "{last:?}");
    assert!(
        last.legs[0].angle_rad[0].abs() > 1e-3,
        "it stops where it is, not at neutral: {last:?}"
    );
    let stop_s = (last.timestamp_ns - signalled_ns) as f64 * 1e-9;
    assert!(
        (0.45..1.5).contains(&stop_s),
        "came to rest {stop_s} s after SIGINT"
    );
    for w in rx.windows(2) {
        let dt_s = (w[1].sp.timestamp_ns - w[0].sp.timestamp_ns) as f64 * 1e-9;
        let dv = (w[1].sp.legs[0].rate_rad_s[0] - w[0].sp.legs[0].rate_rad_s[0])
            .to_degrees()
            .abs();
        assert!(
            dv <= 2500.0 * (dt_s + 0.002),
            "rate step {dv}°/s in {dt_s} s at seq {}",
            w[1].sp.sequence
        );
    }
}

/// A mock daemon: telemetry at 1 kHz, Disabled for 0.4 s then Enabled at α = 5° with 41
/// setpoints already accepted; it echoes received sequences as accepted, then faults.
#[test]
fn waits_for_enabled_continues_the_sequence_and_stops_on_a_fault() {
    let domain = TestDomain::new("plmock");
    let node = domain.node("mockd");
    let sub = setpoint_subscriber(&node);
    let tel_pub = qos::publisher(
        &qos::open_telemetry_service(&node).unwrap(),
        &qos::TELEMETRY,
    )
    .unwrap();
    let mut tel = Telemetry::default();
    tel.legs[0].pose_ref_rad = [5f64.to_radians(), 0.0, 0.0];
    tel.legs[0].pose_fk_rad = [5.01f64.to_radians(), 0.0, 0.0];
    tel.setpoint_sequence = 41;
    tel.counters.rejected_setpoints = 7;
    tel.motors[1].e_rad = 0.5f64.to_radians();

    let mut child = planner(
        &domain,
        &[
            "--wait-enabled-s",
            "10",
            "--exercise",
            "sine:axis=y,amp_deg=5,freq_hz=0.5,cycles=4",
        ],
    )
    .spawn()
    .unwrap();
    let start = Instant::now();
    let mut rx: Vec<Received> = Vec::new();
    let mut enabled_at: Option<Instant> = None;
    let mut faulted = false;
    let status = loop {
        let now = Instant::now();
        let el = start.elapsed().as_secs_f64();
        if el > 0.4 && enabled_at.is_none() {
            enabled_at = Some(now);
            tel.state = State::Enabled.as_u8();
        }
        let n = drain(&sub, &mut rx);
        if n > 0 {
            tel.setpoint_sequence = rx.last().unwrap().sp.sequence;
        }
        // 1 s after streaming began: a tracking-error fault.
        if !faulted
            && rx
                .first()
                .is_some_and(|r| now.duration_since(r.at) > Duration::from_secs(1))
        {
            faulted = true;
            tel.state = State::Fault.as_u8();
            tel.fault_bits = fault::TRACKING_ERROR;
        }
        tel.cycle += 1;
        tel.timestamp_ns = hiprehab_shm::now_ns();
        tel_pub
            .loan_uninit()
            .unwrap()
            .write_payload(tel)
            .send()
            .unwrap();
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        assert!(start.elapsed() < TIMEOUT, "planner did not exit");
        std::thread::sleep(Duration::from_millis(1));
    };
    let (out, err) = output(child);
    assert_eq!(status.code(), Some(5), "stdout:\n{out}\nstderr:\n{err}");
    assert!(
        err.contains("hiprehabd left Enabled")
            && err.contains("state fault")
            && err.contains("TrackingError"),
        "{err}"
    );
    assert!(
        out.contains("right leg at (5.00°, 0.00°, 0.00°)"),
        "the daemon's reference, not FK: {out}"
    );
    assert!(
        out.contains("approach") && out.contains("sequence from 42"),
        "{out}"
    );

    // Nothing before Enable; the stream starts exactly at the daemon's reference, at rest,
    // continuing its sequence.
    let enabled_at = enabled_at.unwrap();
    assert!(
        rx.iter().all(|r| r.at >= enabled_at),
        "setpoints published before Enabled"
    );
    assert_well_formed(&rx, LEG_MASK_RIGHT);
    // The test's subscriber holds 4 samples (the service's QoS): a test thread the machine froze
    // for more than 4 ms loses the oldest ones, which the sequence shows. The planner's own output
    // says where it began ("sequence from 42", above); the first sample seen must then be exact
    // (42) or, after `lost` samples of a min-jerk approach from rest, still at the reference.
    let first = rx[0].sp;
    assert!(first.sequence >= 42, "{first:?}");
    let lost = first.sequence - 42;
    assert!(
        lost <= 20,
        "the first {lost} setpoints not seen: the test thread stalled too long"
    );
    if lost == 0 {
        assert!(
            (first.legs[0].angle_rad[0] - 5f64.to_radians()).abs() < 1e-12,
            "{first:?}"
        );
        assert_eq!(first.legs[0].rate_rad_s, [0.0; 3]);
    } else {
        eprintln!(
            "the test's subscriber lost the first {lost} setpoint(s) (a stalled test thread)"
        );
        assert!(
            (first.legs[0].angle_rad[0] - 5f64.to_radians()).abs() < 0.01f64.to_radians(),
            "{first:?}"
        );
        assert!(
            first.legs[0]
                .rate_rad_s
                .iter()
                .all(|r| r.abs() < 1f64.to_radians()),
            "{first:?}"
        );
    }
    // It stopped streaming promptly after the fault (within ~20 ms at 1 kHz).
    assert!(rx.len() < 1300, "{} setpoints", rx.len());
}

#[test]
fn not_enabled_in_time_exits_4() {
    let domain = TestDomain::new("plwait");
    let child = planner(
        &domain,
        &["--wait-enabled-s", "0.3", "--exercise", "hold:duration_s=1"],
    )
    .spawn()
    .unwrap();
    let o = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(4), "{err}");
    assert!(
        err.contains("not Enabled after 0.3 s") && err.contains("no telemetry"),
        "{err}"
    );
}

#[test]
fn check_mode_summarises_or_refuses_with_time_axis_and_limit() {
    let domain = TestDomain::new("plchk");
    let o = planner(&domain, &["--check", "--json", "--session"])
        .arg(root().join("config/sessions/paper.toml"))
        .output()
        .unwrap();
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["duration_s"], 24.0);
    assert_eq!(v["setpoints"], 24001);
    assert!((v["peak_rate_deg_s"][0]["value"].as_f64().unwrap() - 188.5).abs() < 0.1);
    assert_eq!(v["limits"]["max_rate_deg_s"], 250.0);

    let o = planner(
        &domain,
        &[
            "--check",
            "--exercise",
            "sine:axis=z,amp_deg=33,freq_hz=1.25,cycles=2,ramp_s=3",
        ],
    )
    .output()
    .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("trajectory refused: at t = ")
            && err.contains("γ (z) rate")
            && err.contains("limits.max_rate_deg_s = 250"),
        "{err}"
    );

    // An approach from an assumed start pose is part of the check.
    let o = planner(
        &domain,
        &[
            "--check",
            "--from-deg",
            "20,0,-5",
            "--exercise",
            "hold:duration_s=1",
        ],
    )
    .output()
    .unwrap();
    let out = String::from_utf8_lossy(&o.stdout);
    assert_eq!(o.status.code(), Some(0));
    assert!(out.contains("approach"), "{out}");
    // Nothing is published in check mode: the service was never created.
    assert!(
        domain
            .shm_objects()
            .iter()
            .all(|n| !n.contains("pose_setpoint")),
        "{:?}",
        domain.shm_objects()
    );
}

#[test]
fn invalid_arguments_exit_2_with_the_reason() {
    let domain = TestDomain::new("plarg");
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad.toml");
    std::fs::write(&bad, "[[exercise]]\nkind = \"sine\"\naxis = \"x\"\namplitude_deg = 30\nfrequency_hz = 1\ncycles = -2\n").unwrap();
    for (args, want) in [
        (
            vec!["--rate-hz", "50", "--exercise", "hold:duration_s=1"],
            "--rate-hz 50",
        ),
        (vec!["--exercise", "sine:axis=q"], "axis"),
        (
            vec!["--session", bad.to_str().unwrap()],
            "bad.toml:1: exercise 1 (sine-x): cycles = -2",
        ),
        (
            vec![
                "--check",
                "--from-deg",
                "1,2",
                "--exercise",
                "hold:duration_s=1",
            ],
            "--from-deg",
        ),
    ] {
        let o = planner(&domain, &args).output().unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {err}");
        assert!(err.contains(want), "{args:?}: {err}");
    }
    let o = planner(&domain, &[]).output().unwrap();
    assert_eq!(o.status.code(), Some(2)); // clap: --session or --exercise required
}

/// Runs the planner against a mock daemon publishing telemetry every 1 ms while `step` returns
/// true (it may edit the telemetry given the setpoints received so far). Returns the exit
/// code, stdout, stderr and the setpoints.
fn with_mock_daemon(
    tag: &str,
    args: &[&str],
    mut step: impl FnMut(f64, &mut Telemetry, &[Received]) -> bool,
) -> (Option<i32>, String, String, Vec<Received>) {
    let domain = TestDomain::new(tag);
    let node = domain.node("mockd");
    let sub = setpoint_subscriber(&node);
    let tel_pub = qos::publisher(
        &qos::open_telemetry_service(&node).unwrap(),
        &qos::TELEMETRY,
    )
    .unwrap();
    let mut tel = Telemetry {
        state: State::Enabled.as_u8(),
        ..Telemetry::default()
    };
    let mut child = planner(&domain, args).spawn().unwrap();
    let start = Instant::now();
    let mut rx = Vec::new();
    let status = loop {
        drain(&sub, &mut rx);
        if step(start.elapsed().as_secs_f64(), &mut tel, &rx) {
            tel.cycle += 1;
            tel.timestamp_ns = hiprehab_shm::now_ns();
            tel_pub
                .loan_uninit()
                .unwrap()
                .write_payload(tel)
                .send()
                .unwrap();
        }
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        assert!(start.elapsed() < TIMEOUT, "planner did not exit");
        std::thread::sleep(Duration::from_millis(1));
    };
    let (out, err) = output(child);
    (status.code(), out, err, rx)
}

#[test]
fn a_daemon_that_accepts_nothing_stops_the_planner() {
    // Enabled, but the accepted sequence never moves and every setpoint is counted as rejected.
    let (code, out, err, rx) = with_mock_daemon(
        "plrej",
        &["--exercise", "hold:duration_s=20"],
        |_, tel, rx| {
            tel.counters.rejected_setpoints = rx.len() as u64;
            true
        },
    );
    assert_eq!(code, Some(5), "stdout:\n{out}\nstderr:\n{err}");
    assert!(
        err.contains("not accepting the setpoints")
            && err.contains("last accepted sequence is 0")
            && err.contains("nothing of 3 stream(s) in a row"),
        "{err}"
    );
    // Each rejected stream is re-entered from the reference at rest (a stall would look the
    // same) until MAX_FAILED_ENTRIES in a row failed: well under a second, not the 20 s session.
    assert!(rx.len() < 2000, "{} setpoints", rx.len());
}

#[test]
fn lost_telemetry_stops_the_planner() {
    let (code, out, err, rx) = with_mock_daemon(
        "pllost",
        &["--exercise", "hold:duration_s=20"],
        |t, tel, rx| {
            if let Some(r) = rx.last() {
                tel.setpoint_sequence = r.sp.sequence;
            }
            t < 1.0
        },
    );
    assert_eq!(code, Some(5), "stdout:\n{out}\nstderr:\n{err}");
    assert!(
        err.contains("no telemetry from hiprehabd for 0.5 s"),
        "{err}"
    );
    assert!(rx.len() < 3000, "{} setpoints", rx.len());
}

#[test]
fn no_approach_refuses_when_the_robot_is_elsewhere() {
    let (code, _out, err, rx) = with_mock_daemon(
        "plnoap",
        &[
            "--no-approach",
            "--exercise",
            "sine:axis=x,amp_deg=10,freq_hz=1,cycles=1",
        ],
        |_, tel, _| {
            tel.legs[0].pose_ref_rad = [0.0, 3f64.to_radians(), 0.0];
            true
        },
    );
    assert_eq!(code, Some(2), "{err}");
    assert!(
        err.contains("--no-approach") && err.contains("β (y) differs by -3.00°"),
        "{err}"
    );
    assert!(rx.is_empty());
}
