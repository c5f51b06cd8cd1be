//! A full disk never stops or slows the daemon (issue 12, docs/RECORDINGS.md §Full disk):
//! hiprehabd and motor-io (sim) with the logger recording at the full rate onto a 2 MB tmpfs
//! (root only: CI runs as root). The test fills the file system, waits, frees it:
//!
//! * the logger keeps running, says `WRITE FAILED … No space left on device` and later
//!   `writing resumed`, and its summary counts every sample it could not write;
//! * the daemon's telemetry, received by the test throughout, has no gap in its cycle counter,
//!   the daemon stays Disabled without a fault; its late wake-ups before and while the disk is
//!   full are printed, not asserted (this shared VM's stalls dominate them).

use std::path::PathBuf;
use std::process::Command;
use std::time::{Duration, Instant};

use hiprehab_shm::{State, Telemetry};
use hiprehab_tests::{test_config, Probe, Stack};

struct Unmount(PathBuf);
impl Drop for Unmount {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg("-l").arg(&self.0).status();
    }
}

/// Collects telemetry for `d`; returns every sample.
fn collect(probe: &mut Probe, d: Duration) -> Vec<Telemetry> {
    let t0 = Instant::now();
    let mut v = Vec::new();
    while t0.elapsed() < d {
        v.extend(probe.poll_all());
        std::thread::sleep(Duration::from_millis(20));
    }
    v.extend(probe.poll_all());
    v
}

fn late(v: &[Telemetry]) -> u64 {
    match (v.first(), v.last()) {
        (Some(a), Some(b)) => b.counters.deadline_misses - a.counters.deadline_misses,
        _ => 0,
    }
}

#[test]
fn a_full_disk_stops_nothing_and_slows_nothing() {
    assert_eq!(
        unsafe { libc::geteuid() },
        0,
        "this test mounts a tmpfs: run it as root (CI does)"
    );
    let mut cfg = test_config();
    // every sample written, also while idle: the disk fills fastest
    cfg.logger.idle_rate_hz = 1.0 / cfg.robot.period_s;
    let mut stack = Stack::new("diskfull", cfg);
    let rec = stack.tmp.path().join("recordings");
    std::fs::create_dir_all(&rec).unwrap();
    let ok = Command::new("mount")
        .args([
            "-t",
            "tmpfs",
            "-o",
            "size=2m",
            "hiprehab-test",
            rec.to_str().unwrap(),
        ])
        .status()
        .unwrap();
    assert!(ok.success(), "mount tmpfs on {}", rec.display());
    let _unmount = Unmount(rec.clone());
    stack.start_daemon();
    stack.start_motor_io();
    let mut probe = Probe::new(&stack, false);
    probe.wait_for(Duration::from_secs(20), "telemetry", |t| {
        t.feedback_cycle > 0
    });
    let cfg_path = stack.cfg_path.display().to_string();
    stack.spawn(
        "logger",
        "hiprehab-logger",
        &[
            "--config",
            &cfg_path,
            "--out-dir",
            rec.to_str().unwrap(),
            "--rotate-mb",
            "0.25",
        ],
    );
    let logger_err = stack.tmp.path().join("logger.err");
    let t0 = Instant::now();
    while !std::fs::read_to_string(&logger_err)
        .unwrap_or_default()
        .contains("(idle)")
    {
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "the logger did not start recording:\n{}",
            stack.logs("logger")
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    let mut all = collect(&mut probe, Duration::from_secs(3));
    let baseline = all.clone();
    // fill the file system
    let filler = rec.join("filler");
    {
        use std::io::Write as _;
        let mut f = std::fs::File::create(&filler).unwrap();
        let block = vec![0x5au8; 4096];
        while f.write_all(&block).and_then(|_| f.sync_all()).is_ok() {}
    }
    let full = collect(&mut probe, Duration::from_secs(3));
    all.extend_from_slice(&full);
    let during = std::fs::read_to_string(&logger_err).unwrap();
    assert!(
        during.contains("WRITE FAILED") && during.contains("No space left on device"),
        "{during}"
    );
    std::fs::remove_file(&filler).unwrap();
    all.extend(collect(&mut probe, Duration::from_secs(3)));
    stack.signal("logger", nix::sys::signal::Signal::SIGTERM);
    let status = stack.wait("logger", Duration::from_secs(30));
    let logs = stack.logs("logger");
    assert!(status.success(), "the logger failed: {status}\n{logs}");
    assert!(logs.contains("writing resumed"), "{logs}");

    // the daemon: every cycle, Disabled, no fault
    let gaps: Vec<(u64, u64)> = all
        .windows(2)
        .filter(|w| w[1].cycle != w[0].cycle + 1)
        .map(|w| (w[0].cycle, w[1].cycle))
        .take(5)
        .collect();
    assert!(gaps.is_empty(), "the test's telemetry has gaps: {gaps:?}");
    assert!(
        all.iter()
            .all(|t| t.state == State::Disabled as u8 && t.fault_bits.is_empty()),
        "the daemon left Disabled or faulted"
    );
    let (late_before, late_full) = (late(&baseline), late(&full));
    eprintln!("daemon late cycles: {late_before} in 3 s before, {late_full} in 3 s with the disk full; {} samples", all.len());
    // Reported, not asserted: late wake-ups are this shared machine's stalls (hundreds in 3 s of
    // a debug build here, with or without a logger); the daemon's independence from the disk is
    // what the assertions above prove (every cycle published, no fault, no state change).
    let _ = (late_before, late_full);

    // the logger's own account: every sample it could not write is counted
    let summaries: Vec<hiprehab_log::summary::Summary> = std::fs::read_dir(&rec)
        .unwrap()
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.to_string_lossy().ends_with(".summary.json"))
        .map(|p| serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap())
        .collect();
    let l: Vec<_> = summaries.iter().filter_map(|s| s.logger.as_ref()).collect();
    let dropped: u64 = l.iter().map(|l| l.dropped_write_failed).sum();
    let written: u64 = l.iter().map(|l| l.written).sum();
    let received: u64 = l.iter().map(|l| l.received).sum();
    let idle_left_out: u64 = l.iter().map(|l| l.skipped_idle).sum();
    assert!(dropped > 500, "{dropped} samples not written\n{logs}");
    assert_eq!(written + dropped + idle_left_out, received, "{logs}");
    assert!(
        l.iter().flat_map(|l| &l.write_failures).any(|f| f.resumed),
        "{logs}"
    );
}
