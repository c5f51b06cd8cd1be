//! Shared helpers of the planner's process tests: an isolated iceoryx2 domain, the planner
//! binary, a setpoint collector.

#![allow(dead_code)]

use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use hiprehab_shm::iceoryx2::prelude::*;
use hiprehab_shm::qos::HiSubscriber;
use hiprehab_shm::testing::TestDomain;
use hiprehab_shm::{qos, PoseSetpoint};

/// The workspace root.
pub fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../..")
        .canonicalize()
        .unwrap()
}

/// The shipped daemon configuration.
pub fn config_path() -> PathBuf {
    root().join("config/hiprehab.toml")
}

/// `hiprehab-planner` in `domain` with `--config config/hiprehab.toml` and `args`.
pub fn planner(domain: &TestDomain, args: &[&str]) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_hiprehab-planner"));
    c.envs(domain.env())
        .arg("--config")
        .arg(config_path())
        .args(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    c
}

/// A received setpoint and when it arrived.
#[derive(Debug, Clone, Copy)]
pub struct Received {
    pub sp: PoseSetpoint,
    pub at: Instant,
}

/// Drains `sub` into `out`; returns how many arrived.
pub fn drain(sub: &HiSubscriber<PoseSetpoint>, out: &mut Vec<Received>) -> usize {
    let mut n = 0;
    while let Some(s) = sub.receive().expect("receive") {
        out.push(Received {
            sp: *s.payload(),
            at: Instant::now(),
        });
        n += 1;
    }
    n
}

/// Polls `sub` every 200 µs until `child` has exited (and 100 ms more), or `timeout`.
pub fn collect_until_exit(
    sub: &HiSubscriber<PoseSetpoint>,
    child: &mut Child,
    out: &mut Vec<Received>,
    timeout: Duration,
) -> std::process::ExitStatus {
    let start = Instant::now();
    loop {
        drain(sub, out);
        if let Some(status) = child.try_wait().unwrap() {
            let t = Instant::now();
            while t.elapsed() < Duration::from_millis(100) {
                drain(sub, out);
                std::thread::sleep(Duration::from_micros(200));
            }
            return status;
        }
        if start.elapsed() > timeout {
            let _ = child.kill();
            panic!("planner did not exit within {timeout:?}");
        }
        std::thread::sleep(Duration::from_micros(200));
    }
}

/// Stdout and stderr of an exited child.
pub fn output(child: Child) -> (String, String) {
    let o = child.wait_with_output().unwrap();
    (
        String::from_utf8_lossy(&o.stdout).into_owned(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

/// Node, setpoint service subscriber in `domain`.
pub fn setpoint_subscriber(node: &Node<ipc::Service>) -> HiSubscriber<PoseSetpoint> {
    let svc = qos::open_setpoint_service(node).unwrap();
    qos::subscriber(&svc, None).unwrap()
}

/// Sequence numbers strictly increase, timestamps strictly increase, every sample validates.
pub fn assert_well_formed(rx: &[Received], leg_mask: u8) {
    assert!(!rx.is_empty(), "no setpoint received");
    for w in rx.windows(2) {
        assert!(
            w[1].sp.sequence > w[0].sp.sequence,
            "sequence not increasing: {} then {}",
            w[0].sp.sequence,
            w[1].sp.sequence
        );
        assert!(
            w[1].sp.timestamp_ns > w[0].sp.timestamp_ns,
            "timestamps not increasing"
        );
    }
    for r in rx {
        r.sp.validate().unwrap();
        assert_eq!(r.sp.leg_mask, leg_mask);
        assert_eq!(r.sp._reserved0, [0; 7]);
    }
}
