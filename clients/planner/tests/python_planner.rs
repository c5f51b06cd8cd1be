//! The Python planner (clients/python/hiprehab_planner.py, PyPI iceoryx2) publishes into a Rust
//! subscriber: same type name, layout and QoS, the same trajectory as the Rust library computes,
//! and the single-publisher rule holds across languages. Runs through tests/python_planner.sh
//! (creates target/py-venv on first use: needs python3 with venv and PyPI).

mod common;

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use common::*;
use hiprehab_core::kinematics::Leg;
use hiprehab_planner::{Plan, Session};
use hiprehab_shm::testing::TestDomain;
use hiprehab_shm::LEG_MASK_RIGHT;

fn python_planner(domain: &TestDomain, args: &[&str]) -> Command {
    let mut c = Command::new(root().join("tests/python_planner.sh"));
    c.envs(domain.env())
        .args(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    c
}

#[test]
fn python_planner_publishes_the_same_trajectory_into_a_rust_subscriber() {
    // Prepare the venv first so its duration does not count against the stream.
    let setup = python_planner(&TestDomain::new("pysetup"), &["--setup"])
        .output()
        .unwrap();
    assert!(
        setup.status.success(),
        "venv setup failed: {}",
        String::from_utf8_lossy(&setup.stderr)
    );

    let domain = TestDomain::new("pypub");
    let node = domain.node("test");
    let sub = setpoint_subscriber(&node);
    let mut child = python_planner(
        &domain,
        &[
            "--no-wait-enabled",
            "--axis",
            "y",
            "--amp-deg",
            "10",
            "--freq-hz",
            "1",
            "--cycles",
            "1",
            "--ramp-s",
            "0.5",
            "--rate-hz",
            "250",
        ],
    )
    .spawn()
    .unwrap();
    let mut rx = Vec::new();
    let status = collect_until_exit(&sub, &mut child, &mut rx, Duration::from_secs(120));
    let (out, err) = output(child);
    assert_eq!(status.code(), Some(0), "stdout:\n{out}\nstderr:\n{err}");
    assert_well_formed(&rx, LEG_MASK_RIGHT);
    assert_eq!(rx[0].sp.sequence, 1);
    let last_seq = rx.last().unwrap().sp.sequence;
    assert!(
        out.contains(&format!(
            "completed: {last_seq} setpoints (sequence 1..={last_seq})"
        )),
        "{out}"
    );

    // The Rust library's plan of the same exercise, from the neutral pose.
    let session = Session::from_quick(
        &["sine:axis=y,amp_deg=10,freq_hz=1,cycles=1,ramp_s=0.5".into()],
        Path::new("."),
    )
    .unwrap();
    let plan = Plan::build(&session, &[Leg::Right], Some([[0.0; 3]; 2]));
    let n = (plan.duration_s() * 250.0).round() as u64 + 1;
    assert_eq!(n, 501);
    assert!(
        rx.len() as u64 >= last_seq * 9 / 10 && last_seq >= n * 7 / 10,
        "received {} of {last_seq} (plan {n})",
        rx.len()
    );
    let mut k = 0u64;
    for r in &rx {
        k = k.max(r.sp.sequence - 1);
        let matches = |k: u64| {
            let want = plan.sample((k as f64 / 250.0).min(plan.duration_s()))[0];
            (0..3).all(|j| {
                (r.sp.legs[0].angle_rad[j] - want.pos_rad[j]).abs() < 1e-9
                    && (r.sp.legs[0].rate_rad_s[j] - want.vel_rad_s[j]).abs() < 1e-9
            })
        };
        while !matches(k) {
            k += 1;
            assert!(
                k < n,
                "seq {} ({:?}) is not the plan at any grid time",
                r.sp.sequence,
                r.sp.legs[0]
            );
        }
    }
    assert_eq!(k, n - 1, "ends at the end of the plan");
    let peak = rx
        .iter()
        .map(|r| r.sp.legs[0].angle_rad[1].to_degrees().abs())
        .fold(0.0, f64::max);
    assert!((peak - 10.0).abs() < 0.05, "{peak}");
}

#[test]
fn python_planner_is_refused_while_the_rust_planner_publishes() {
    let setup = python_planner(&TestDomain::new("pysetup2"), &["--setup"])
        .output()
        .unwrap();
    assert!(
        setup.status.success(),
        "venv setup failed: {}",
        String::from_utf8_lossy(&setup.stderr)
    );
    let domain = TestDomain::new("pybusy");
    let node = domain.node("test");
    let sub = setpoint_subscriber(&node);
    let mut rust = planner(
        &domain,
        &[
            "--no-wait-enabled",
            "--rate-hz",
            "200",
            "--exercise",
            "hold:duration_s=30",
        ],
    )
    .spawn()
    .unwrap();
    let start = Instant::now();
    let mut rx = Vec::new();
    while rx.is_empty() {
        drain(&sub, &mut rx);
        assert!(
            start.elapsed() < Duration::from_secs(30),
            "the Rust planner does not stream"
        );
        std::thread::sleep(Duration::from_millis(1));
    }
    let o = python_planner(&domain, &["--no-wait-enabled"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(3), "{err}");
    assert!(
        err.contains("another process already publishes on hiprehab/pose_setpoint"),
        "{err}"
    );
    // SAFETY: plain kill(2) of our own child.
    unsafe { libc::kill(rust.id() as i32, libc::SIGTERM) };
    let status = collect_until_exit(&sub, &mut rust, &mut rx, Duration::from_secs(30));
    assert_eq!(status.code(), Some(143));
}
