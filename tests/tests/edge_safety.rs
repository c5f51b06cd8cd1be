//! Issue #11, the hardware edge (docs/SAFETY.md, part "hardware edge"): a hostile motor-command
//! publisher with the daemon absent moves nothing; a service pre-created with other settings is
//! refused by every process; an E-stop reaches the drives while the daemon is frozen.

use std::time::{Duration, Instant};

use hiprehab_shm::iceoryx2::prelude::*;
use hiprehab_shm::qos::{self, PubSubQos, RequestResponseQos};
use hiprehab_shm::{
    motor_fault, motor_status, ControlRequest, ControlResponse, MotorCommand, MotorDrive,
    MotorFeedback, PoseSetpoint, State, Telemetry, LEG_MASK_RIGHT, SERVICE_CONTROL,
    SERVICE_MOTOR_COMMAND, SERVICE_MOTOR_FEEDBACK, SERVICE_POSE_SETPOINT, SERVICE_TELEMETRY,
};
use hiprehab_tests::{repo_root, test_config, Probe, Stack};

const T: Duration = Duration::from_secs(10);

/// The worst-case time from `hiprehab estop` (the CLI started) to the drives braked (the sample
/// of the drives showing it), with the daemon frozen, that this test accepts. Measured figures
/// (docs/PROTOCOL.md §8) are far below; the bound leaves room for this shared 2-core VM.
const ESTOP_BOUND: Duration = Duration::from_millis(250);

fn feedback_subscriber(
    node: &Node<ipc::Service>,
) -> (qos::MotorFeedbackService, qos::HiSubscriber<MotorFeedback>) {
    let svc = qos::open_feedback_service(node).expect("feedback service");
    let sub = qos::subscriber(&svc, None).expect("feedback subscriber");
    (svc, sub)
}

fn newest(sub: &qos::HiSubscriber<MotorFeedback>) -> Option<MotorFeedback> {
    let mut last = None;
    while let Ok(Some(s)) = sub.receive() {
        last = Some(*s.payload());
    }
    last
}

/// Finding 1: with hiprehabd not running, a process publishing enabled +24 V commands at 1 kHz
/// on `hiprehab/motor_command` drove the motors to ±118°. Now motor-io applies only the daemon's
/// commands (the single publisher whose process runs the daemon executable): nothing moves.
#[test]
fn a_hostile_command_publisher_without_the_daemon_moves_nothing() {
    let mut s = Stack::new("hostile", test_config());
    s.start_motor_io();
    let node = s.dom.node("rogue");
    let (_fsvc, fb) = feedback_subscriber(&node);
    let start = Instant::now();
    let first = loop {
        if let Some(f) = newest(&fb) {
            break f;
        }
        assert!(
            start.elapsed() < T,
            "no feedback from motor-io\n{}",
            s.logs("motor-io")
        );
        std::thread::sleep(Duration::from_millis(5));
    };
    let csvc = qos::open_command_service(&node).expect("command service");
    let publisher =
        qos::publisher(&csvc, &qos::MOTOR_COMMAND).expect("the rogue gets the free publisher slot");
    let mut max_abs_rad: f64 = 0.0;
    let mut applied_voltage = false;
    let t0 = Instant::now();
    let mut cycle = 1;
    while t0.elapsed() < Duration::from_millis(800) {
        let mut c = MotorCommand::disabled(cycle, hiprehab_shm::now_ns(), LEG_MASK_RIGHT);
        c.enable = 1;
        for m in &mut c.motors[..3] {
            *m = MotorDrive::voltage(24.0);
        }
        let _ = publisher.send_copy(c);
        cycle += 1;
        if let Some(f) = newest(&fb) {
            for m in &f.motors[..3] {
                max_abs_rad = max_abs_rad.max((m.angle_rad - first.motors[0].angle_rad).abs());
                applied_voltage |= m.status & motor_status::VOLTAGE_MODE != 0;
            }
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    let logs = s.logs("motor-io");
    assert!(
        max_abs_rad < 0.1f64.to_radians() && !applied_voltage,
        "the rogue's commands moved a motor by {:.2}° (voltage mode seen: {applied_voltage})\n{logs}",
        max_abs_rad.to_degrees()
    );
    assert!(
        logs.contains("REFUSING motor commands"),
        "motor-io says why it refuses\n{logs}"
    );
    drop(publisher);
    let out = s.shutdown();
    let summary = s.stdout("motor-io");
    assert!(out.iter().all(|(_, st)| st.success()), "{out:?}\n{summary}");
    assert!(
        summary.contains("commands not from the daemon (refused)"),
        "{summary}"
    );
    let refused: u64 = summary
        .split(", ")
        .find_map(|p| {
            p.strip_suffix(" commands not from the daemon (refused)")
                .and_then(|n| n.trim().parse().ok())
        })
        .unwrap_or(0);
    assert!(refused > 100, "every rogue sample counted: {summary}");
}

/// Finding 1: with the services pre-created with looser settings (`max_publishers = 2`, a second
/// control server slot) a second publisher got in next to the daemon. Now every process refuses
/// a service whose static config is not exactly hiprehab's, with a clear error, and exits.
#[test]
fn every_process_refuses_a_pre_created_service() {
    let s = Stack::new("precreate", test_config());
    let rogue = s.dom.node("rogue");
    let two = |q: PubSubQos| PubSubQos {
        max_publishers: 2,
        ..q
    };
    let _c = two(qos::MOTOR_COMMAND)
        .apply(
            rogue
                .service_builder(&SERVICE_MOTOR_COMMAND.try_into().unwrap())
                .publish_subscribe::<MotorCommand>(),
        )
        .create()
        .unwrap();
    let _f = two(qos::MOTOR_FEEDBACK)
        .apply(
            rogue
                .service_builder(&SERVICE_MOTOR_FEEDBACK.try_into().unwrap())
                .publish_subscribe::<MotorFeedback>(),
        )
        .create()
        .unwrap();
    let _t = two(qos::TELEMETRY)
        .apply(
            rogue
                .service_builder(&SERVICE_TELEMETRY.try_into().unwrap())
                .publish_subscribe::<Telemetry>(),
        )
        .create()
        .unwrap();
    let _p = two(qos::POSE_SETPOINT)
        .apply(
            rogue
                .service_builder(&SERVICE_POSE_SETPOINT.try_into().unwrap())
                .publish_subscribe::<PoseSetpoint>(),
        )
        .create()
        .unwrap();
    let _r = RequestResponseQos {
        max_servers: 2,
        ..qos::CONTROL
    }
    .apply(
        rogue
            .service_builder(&SERVICE_CONTROL.try_into().unwrap())
            .request_response::<ControlRequest, ControlResponse>(),
    )
    .create()
    .unwrap();
    let cfg = s.cfg_path.display().to_string();
    let out_dir = s.tmp.path().join("rec").display().to_string();
    let mut commands: Vec<(&str, std::process::Command)> = Vec::new();
    for (what, binary, args) in [
        (
            "hiprehabd",
            "hiprehabd",
            vec!["--config", cfg.as_str(), "--rt", "degrade"],
        ),
        (
            "motor-io",
            "hiprehab-motor-io",
            vec![
                "--config",
                cfg.as_str(),
                "--backend",
                "sim",
                "--rt",
                "degrade",
            ],
        ),
        (
            "logger",
            "hiprehab-logger",
            vec!["--config", cfg.as_str(), "--out-dir", out_dir.as_str()],
        ),
        (
            "planner",
            "hiprehab-planner",
            vec![
                "--config",
                cfg.as_str(),
                "--exercise",
                "sine:axis=x,amp_deg=5,freq_hz=0.5,cycles=1",
                "--no-wait-enabled",
            ],
        ),
        ("cli", "hiprehab", vec!["status"]),
    ] {
        let mut cmd = s.command(binary);
        cmd.args(&args);
        commands.push((what, cmd));
    }
    // The Python planner package (clients/python: hiprehab.robot.verify_pubsub) checks the same.
    // (its venv prepared first: created from PyPI on first use, which is not what is timed here)
    let setup = std::process::Command::new(repo_root().join("tests/python_planner.sh"))
        .arg("--setup")
        .status()
        .unwrap();
    assert!(setup.success(), "tests/python_planner.sh --setup failed");
    let mut py = std::process::Command::new(repo_root().join("tests/python_planner.sh"));
    py.arg(repo_root().join("clients/python/hiprehab_planner.py"))
        .args([
            "--config",
            cfg.as_str(),
            "--axis",
            "x",
            "--amp-deg",
            "5",
            "--freq-hz",
            "0.5",
            "--cycles",
            "1",
        ])
        .current_dir(s.tmp.path());
    for (k, v) in s.dom.env() {
        py.env(k, v);
    }
    commands.push(("python planner", py));
    for (what, mut cmd) in commands {
        let mut child = cmd
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        let start = Instant::now();
        let status = loop {
            if let Some(st) = child.try_wait().unwrap() {
                break st;
            }
            if start.elapsed() > T {
                let _ = child.kill();
                panic!("{what} did not refuse the pre-created services within {T:?}");
            }
            std::thread::sleep(Duration::from_millis(20));
        };
        let o = child.wait_with_output().unwrap();
        let stderr = String::from_utf8_lossy(&o.stderr);
        assert!(
            !status.success() && stderr.contains("hiprehab requires exactly"),
            "{what} must refuse with a clear error: {status}\nstderr: {stderr}\nstdout: {}",
            String::from_utf8_lossy(&o.stdout)
        );
        println!(
            "{what}: {}",
            stderr
                .lines()
                .find(|l| l.contains("hiprehab requires exactly"))
                .unwrap_or("")
                .trim()
        );
    }
}

/// Finding 8: an E-stop sent while the daemon was unresponsive for over 2 s was dropped, and with
/// widened watchdogs the daemon then resumed driving by itself. Now `hiprehab estop` reaches
/// motor-io directly (a signal, no node, no daemon): with the daemon frozen (SIGSTOP) every motor
/// is braked within the bound; when the daemon resumes it latches MotorFault (motor-io's EStop bit)
/// and nothing moves until the operator resets.
#[test]
fn a_frozen_daemon_cannot_block_the_estop() {
    let mut s = Stack::new("frozen", test_config());
    s.start_daemon();
    s.start_motor_io();
    let mut p = Probe::new(&s, false);
    p.wait_for(T, "motor feedback in telemetry", |t| {
        t.counters.feedback_received > 10
    });
    let (ok, v) = s.cli_json(&["enable"]);
    assert!(ok, "enable: {v}");
    p.wait_for(T, "Enabled", |t| t.state == State::Enabled as u8);
    let node = s.dom.node("observer");
    let (_fsvc, fb) = feedback_subscriber(&node);

    s.signal("hiprehabd", nix::sys::signal::Signal::SIGSTOP);
    std::thread::sleep(Duration::from_millis(100));
    let _ = newest(&fb);
    let sent_ns = hiprehab_shm::now_ns();
    let cli = s
        .command("hiprehab")
        .arg("estop")
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let braked = loop {
        if let Some(f) = newest(&fb) {
            if f.motors[..3].iter().all(|m| {
                m.fault.intersects(motor_fault::ESTOP) && m.status & motor_status::BRAKE != 0
            }) {
                break f;
            }
        }
        assert!(
            hiprehab_shm::now_ns() - sent_ns < 5_000_000_000,
            "no braked feedback within 5 s of `hiprehab estop` with the daemon frozen\n{}",
            s.logs("motor-io")
        );
        std::thread::sleep(Duration::from_micros(200));
    };
    let took = Duration::from_nanos(braked.timestamp_ns.saturating_sub(sent_ns));
    println!(
        "hiprehab estop → drives braked (sample time) with the daemon frozen: {:.2} ms",
        took.as_secs_f64() * 1e3
    );
    assert!(
        took < ESTOP_BOUND,
        "E-stop took {took:?} (bound {ESTOP_BOUND:?})"
    );
    let o = cli.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(
        o.status.success() && stderr.contains("E-stop socket") && stderr.contains("took the stop"),
        "{}\n{stderr}",
        o.status
    );
    assert!(
        stderr.contains("WARNING: the daemon did not take the E-stop"),
        "the frozen daemon is reported: {stderr}"
    );

    // The daemon resumes and would drive: motor-io keeps braking, the daemon latches MotorFault.
    s.signal("hiprehabd", nix::sys::signal::Signal::SIGCONT);
    p.wait_for(
        T,
        "the daemon latches a fault from motor-io's EStop bit",
        |t| t.state != State::Enabled as u8,
    );
    let until = Instant::now() + Duration::from_millis(300);
    while Instant::now() < until {
        if let Some(f) = newest(&fb) {
            for m in &f.motors[..3] {
                assert!(
                    m.status & motor_status::BRAKE != 0 && m.fault.intersects(motor_fault::ESTOP),
                    "released by itself: {m:?}"
                );
            }
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    // Only the operator's reset releases it, into Disabled.
    let mut reset = s.cli_json(&["reset"]);
    for _ in 0..10 {
        if reset.0 {
            break;
        }
        std::thread::sleep(Duration::from_millis(100));
        reset = s.cli_json(&["reset"]);
    }
    assert!(reset.0, "reset after the E-stop: {}", reset.1);
    p.wait_for(T, "Disabled after reset", |t| {
        t.state == State::Disabled as u8
    });
    let f = {
        std::thread::sleep(Duration::from_millis(50));
        newest(&fb).expect("feedback")
    };
    assert!(
        f.motors[..3]
            .iter()
            .all(|m| !m.fault.intersects(motor_fault::ESTOP)),
        "released: {f:?}"
    );
    drop(p);
    let out = s.shutdown();
    assert!(out.iter().all(|(_, st)| st.success()), "{out:?}");
    let summary = s.stdout("motor-io");
    assert!(summary.contains("E-stop: 1 trips"), "{summary}");
}
