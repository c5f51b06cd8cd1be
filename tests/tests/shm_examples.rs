//! shm-types' examples run, not only built (as iceoryx2 runs its own): each pattern against its
//! counterpart in one private domain. `mini_daemon` (request-response server, pub/sub, event)
//! runs while `subscribe_telemetry` drains its telemetry, `publish_setpoint` streams a sine to
//! it and `control_client` asks its status; after it ends, `cleanup_dead_nodes` finds nothing
//! alive to remove and the domain is clean. (The planner's examples run against a real stack in
//! tests/sdk.rs.) Needs the examples built: `cargo build --workspace --examples`.

use hiprehab_shm::testing::TestDomain;
use hiprehab_tests::bin_dir;
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

fn example(name: &str) -> std::path::PathBuf {
    let p = bin_dir().join("examples").join(name);
    assert!(
        p.exists(),
        "{} not built: run `cargo build --workspace --examples`",
        p.display()
    );
    p
}

fn command(dom: &TestDomain, name: &str, args: &[&str]) -> Command {
    let mut c = Command::new(example(name));
    c.args(args).stdin(Stdio::null());
    for (k, v) in dom.env() {
        c.env(k, v);
    }
    c
}

fn run(dom: &TestDomain, name: &str, args: &[&str]) -> (Output, String) {
    let out = command(dom, name, args).output().unwrap();
    let text = format!(
        "{name} {args:?}: {}\nstdout:\n{}\nstderr:\n{}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(out.status.success(), "{text}");
    (out, text)
}

fn wait(mut child: Child, what: &str, limit: Duration) -> Output {
    let t0 = Instant::now();
    while child.try_wait().unwrap().is_none() {
        if t0.elapsed() > limit {
            let _ = child.kill();
            panic!("{what} did not end within {limit:?}");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    child.wait_with_output().unwrap()
}

#[test]
fn every_shm_example_runs_against_its_counterpart() {
    let dom = TestDomain::new("examples");
    let daemon = command(&dom, "mini_daemon", &["6"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // The daemon's services exist once its control server answers.
    let t0 = Instant::now();
    loop {
        let out = command(&dom, "control_client", &["status", "200"])
            .output()
            .unwrap();
        if out.status.success() {
            break;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "mini_daemon never answered: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    let subscriber = command(&dom, "subscribe_telemetry", &["3"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let (_, publisher) = run(&dom, "publish_setpoint", &["2", "right", "5", "1"]);
    let (status, status_text) = run(&dom, "control_client", &["status", "500"]);
    let sub = wait(subscriber, "subscribe_telemetry", Duration::from_secs(20));
    let sub_text = format!(
        "{}{}",
        String::from_utf8_lossy(&sub.stdout),
        String::from_utf8_lossy(&sub.stderr)
    );
    assert!(sub.status.success(), "subscribe_telemetry: {sub_text}");
    let d = wait(daemon, "mini_daemon", Duration::from_secs(30));
    let d_text = format!(
        "{}{}",
        String::from_utf8_lossy(&d.stdout),
        String::from_utf8_lossy(&d.stderr)
    );
    assert!(d.status.success(), "mini_daemon: {d_text}");
    // What each printed: the subscriber drained the daemon's telemetry, the publisher streamed
    // at 100 Hz, the daemon ran its loop and answered the status request.
    let number_before = |s: &str, key: &str| -> Option<u64> {
        let head = &s[..s.find(key)?];
        head.split_whitespace().last()?.parse().ok()
    };
    let received = number_before(&sub_text, "telemetry samples");
    assert!(
        received.is_some_and(|n| n > 1000),
        "subscribe_telemetry (3 s of a 1 kHz loop): {sub_text}"
    );
    let sent = number_before(&publisher, "setpoints");
    assert!(
        sent.is_some_and(|n| n >= 150),
        "publish_setpoint (2 s at 100 Hz): {publisher}"
    );
    assert!(
        publisher.contains("→ 1 subscriber(s)"),
        "the setpoints reached no subscriber (mini_daemon's): {publisher}"
    );
    let cycles = d_text
        .split("done after ")
        .nth(1)
        .and_then(|r| r.split_whitespace().next())
        .and_then(|n| n.parse::<u64>().ok());
    assert!(
        cycles.is_some_and(|n| n > 4000),
        "mini_daemon (6 s at 1 kHz): {d_text}"
    );
    assert!(
        String::from_utf8_lossy(&status.stdout).contains("status: accepted"),
        "{status_text}"
    );
    // Nothing alive any more: the clean-up example removes what the processes left (nothing,
    // they ended cleanly) and succeeds.
    run(&dom, "cleanup_dead_nodes", &[]);
    dom.assert_clean();
}
