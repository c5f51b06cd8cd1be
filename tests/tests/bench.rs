//! `hiprehab bench` (clients/cli/src/bench.rs) end to end: one round of cyclictest on the
//! daemon's CPU and priority, then the short demo session, and the report it writes. As root
//! (CI) it measures; as another user it must refuse with the reason (a degraded loop has nothing
//! to compare), never measure a non-real-time loop. Times are not asserted.

use hiprehab_tests::{bin, repo_root};
use std::process::Command;

fn is_root() -> bool {
    // SAFETY: geteuid has no preconditions.
    unsafe { libc::geteuid() == 0 }
}

#[test]
fn one_round_of_cyclictest_then_the_moving_loop_is_reported() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("bench");
    let repo = repo_root();
    let run = Command::new(bin("hiprehab"))
        .current_dir(&repo)
        // Not "under cargo": the demo would build its sibling binaries first (README's `cargo
        // run`), which the test has done already.
        .env_remove("CARGO")
        .env_remove(hiprehab_shm::ENV_PREFIX)
        .env_remove(hiprehab_shm::ENV_ROOT)
        .args(["--config", "config/hiprehab.toml", "bench", "--rounds", "1"])
        .args([
            "--cyclictest-s",
            "2",
            "--session",
            "config/sessions/demo-short.toml",
        ])
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&run.stdout);
    let stderr = String::from_utf8_lossy(&run.stderr);
    if !is_root() {
        assert!(!run.status.success(), "measured without root: {stdout}");
        assert!(stderr.contains("real-time loop"), "{stderr}");
        return;
    }
    assert!(run.status.success(), "stdout {stdout}\nstderr {stderr}");
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("bench.json")).unwrap()).unwrap();
    assert_eq!(json["period_ns"], 1_000_000);
    assert_eq!(json["rounds"].as_array().unwrap().len(), 1);
    let round = &json["rounds"][0];
    // cyclictest: 2 s at 1 ms, loops lost only to stalls.
    let ct = round["cyclictest"]["samples"].as_u64().unwrap();
    assert!((1000..=2001).contains(&ct), "cyclictest wake-ups {ct}");
    // The loop: the Enabled and moving cycles of a ~6 s session (the approach and the rests at
    // the ends do not count; stalls drop cycles).
    let lp = round["hiprehabd"]["samples"].as_u64().unwrap();
    assert!((1500..=8000).contains(&lp), "loop wake-ups {lp}");
    for who in ["cyclictest", "hiprehabd"] {
        let f = &round[who];
        let (p50, p99, max) = (
            f["p50_us"].as_f64().unwrap(),
            f["p99_us"].as_f64().unwrap(),
            f["max_us"].as_f64().unwrap(),
        );
        assert!(0.0 < p50 && p50 <= p99 && p99 <= max, "{who}: {f}");
    }
    assert_eq!(json["pooled"], *round, "one round: pooled = the round");
    let md = std::fs::read_to_string(out.join("bench.md")).unwrap();
    assert!(md.contains("| round 1 hiprehabd |"), "{md}");
    assert!(
        stdout.contains("hiprehabd / cyclictest (pooled)"),
        "{stdout}"
    );
    // The round's raw files are kept: cyclictest's histogram and the demo's log.
    assert!(std::fs::read_to_string(out.join("round1/cyclictest.txt"))
        .unwrap()
        .contains("# Max Latencies"));
    assert!(out.join("round1/demo/logs").is_dir());
}
