//! Every service opened through the shared QoS helpers from two nodes, one sample of each type
//! end to end, the single-writer rules, QoS/type mismatches, and dead-node cleanup.
//!
//! Each test runs in its own iceoryx2 domain ([`TestDomain`]: unique prefix + a temporary root
//! directory), so tests run in parallel and never touch a developer's running system; at the
//! end each test checks that its nodes left nothing in /dev/shm.

use std::collections::BTreeSet;
use std::time::{Duration, Instant};

use hiprehab_shm::iceoryx2::port::publisher::PublisherCreateError;
use hiprehab_shm::iceoryx2::prelude::*;
use hiprehab_shm::iceoryx2::service::builder::publish_subscribe::{
    PublishSubscribeOpenError, PublishSubscribeOpenOrCreateError,
};
use hiprehab_shm::iceoryx2::service::port_factory::server::ServerCreateError;
use hiprehab_shm::qos::{self, PubSubQos};
use hiprehab_shm::testing::TestDomain;
use hiprehab_shm::*;

/// Retries `f` until it yields `Some` or 2 s pass.
fn eventually<T>(mut f: impl FnMut() -> Option<T>) -> T {
    let start = Instant::now();
    loop {
        if let Some(v) = f() {
            return v;
        }
        assert!(start.elapsed() < Duration::from_secs(2), "timed out");
        std::thread::sleep(Duration::from_millis(1));
    }
}

fn round_trip<T: core::fmt::Debug + ZeroCopySend + Copy + PartialEq + 'static>(
    a: &Node<ipc::Service>,
    b: &Node<ipc::Service>,
    name: &'static str,
    q: &PubSubQos,
    sample: T,
) {
    let svc_a = qos::open_pubsub::<T, _>(a, name, q).unwrap();
    let svc_b = qos::open_pubsub::<T, _>(b, name, q).unwrap();
    let sub = qos::subscriber(&svc_b, None).unwrap();
    assert_eq!(sub.buffer_size(), q.subscriber_max_buffer_size);
    let publisher = qos::publisher(&svc_a, q).unwrap();
    let loaned = publisher.loan_uninit().unwrap();
    let n = loaned.write_payload(sample).send().unwrap();
    assert_eq!(n, 1, "{name}: delivered to one subscriber");
    let got = eventually(|| sub.receive().unwrap().map(|s| *s.payload()));
    assert_eq!(got, sample, "{name}");
    // exactly one sample, no history duplicates
    assert!(sub.receive().unwrap().is_none());
}

fn sample_setpoint() -> PoseSetpoint {
    PoseSetpoint::new(7, now_ns())
        .with_leg(LEG_RIGHT, [0.1, -0.2, 0.3], [1.0, 2.0, 3.0])
        .with_leg(LEG_LEFT, [-0.1, 0.2, -0.3], [0.0; 3])
}

fn sample_command() -> MotorCommand {
    let mut c = MotorCommand::disabled(42, now_ns(), LEG_MASK_BOTH);
    c.enable = 1;
    for slot in active_motor_slots(LEG_MASK_BOTH) {
        c.motors[slot] = MotorDrive::voltage(slot as f64 - 2.5);
    }
    c.motors[motor_slot(LEG_LEFT, 2)] = MotorDrive::brake();
    c
}

fn sample_feedback() -> MotorFeedback {
    let mut f = MotorFeedback::for_legs(LEG_MASK_RIGHT);
    f.cycle = 42;
    f.sequence = 1;
    f.timestamp_ns = now_ns();
    f.backend_id = backend::EMULATOR;
    f.supply_voltage_v = 24.0;
    f.bus.crc_errors = 3;
    for slot in active_motor_slots(LEG_MASK_RIGHT) {
        f.motors[slot] = MotorState {
            angle_rad: 0.1 * slot as f64,
            velocity_rad_s: -0.5,
            current_a: 1.25,
            status: motor_status::ONLINE | motor_status::ENABLED,
            fault: hiprehab_shm::MotorFaultBits::empty(),
        };
    }
    f
}

fn sample_telemetry() -> Telemetry {
    let mut t = Telemetry {
        cycle: 1000,
        timestamp_ns: now_ns(),
        state: State::Enabled.as_u8(),
        fault_bits: fault::TRACKING_ERROR | fault::SINGULARITY,
        ..Telemetry::default()
    };
    t.counters.deadline_misses = 2;
    t.legs[0].pose_fk_rad = [0.01, 0.02, 0.03];
    t.legs[0].fk_iterations = 4;
    t.motors[2].e_rad = 1e-3;
    t.motors[2].kp_v_per_rad = 120.0;
    t.round_trip_ns = 150_000;
    t
}

#[test]
fn every_service_round_trips_between_two_nodes() {
    let d = TestDomain::new("roundtrip");
    {
        let a = d.node("test_daemon");
        let b = d.node("test_client");

        round_trip(
            &a,
            &b,
            SERVICE_POSE_SETPOINT,
            &qos::POSE_SETPOINT,
            sample_setpoint(),
        );
        round_trip(
            &a,
            &b,
            SERVICE_MOTOR_COMMAND,
            &qos::MOTOR_COMMAND,
            sample_command(),
        );
        round_trip(
            &a,
            &b,
            SERVICE_MOTOR_FEEDBACK,
            &qos::MOTOR_FEEDBACK,
            sample_feedback(),
        );
        round_trip(
            &a,
            &b,
            SERVICE_TELEMETRY,
            &qos::TELEMETRY,
            sample_telemetry(),
        );

        // The named helpers open the very same services (same QoS, same type).
        let _ = qos::open_setpoint_service(&a).unwrap();
        let _ = qos::open_command_service(&b).unwrap();
        let _ = qos::open_feedback_service(&a).unwrap();
        let telemetry = qos::open_telemetry_service(&b).unwrap();
        // A reader that wants less than the logger's buffer gets it.
        assert_eq!(
            qos::subscriber(&telemetry, Some(8)).unwrap().buffer_size(),
            8
        );
        assert_eq!(
            qos::subscriber(&telemetry, Some(100_000))
                .unwrap()
                .buffer_size(),
            512
        );

        // Events: one wake-up per notify, plus the notifier-created event.
        for open in [
            qos::open_command_event,
            qos::open_feedback_event,
            qos::open_telemetry_event,
        ] {
            let ev_a = open(&a).unwrap();
            let ev_b = open(&b).unwrap();
            let listener = qos::listener(&ev_b).unwrap();
            let notifier = qos::notifier(&ev_a).unwrap();
            assert_eq!(notifier.notify().unwrap(), 1);
            let mut ids = BTreeSet::new();
            let start = Instant::now();
            while !ids.contains(&qos::EVENT_ID_SAMPLE) && start.elapsed() < Duration::from_secs(2) {
                listener
                    .timed_wait(
                        |e| {
                            ids.insert(e.id.as_value());
                        },
                        Duration::from_millis(100),
                    )
                    .unwrap();
            }
            assert!(ids.contains(&qos::EVENT_ID_SAMPLE), "events {ids:?}");
            assert!(
                ids.contains(&qos::EVENT_ID_NOTIFIER_CREATED),
                "events {ids:?}"
            );
        }

        // Request-response: CLI → daemon → CLI.
        let control_a = qos::open_control_service(&a).unwrap();
        let control_b = qos::open_control_service(&b).unwrap();
        let server = qos::control_server(&control_a).unwrap();
        let client = qos::control_client(&control_b).unwrap();
        let pending = client
            .send_copy(ControlRequest::new(99, ControlCommand::Stats))
            .unwrap();
        let request = eventually(|| server.receive().unwrap());
        let req = *request.payload();
        assert_eq!(req.validate(), Ok(ControlCommand::Stats));
        let mut resp = ControlResponse::answering(&req);
        resp.accepted = 1;
        resp.state = State::Disabled.as_u8();
        resp.wake_latency = LatencyStats {
            count: 10,
            p50_ns: 1,
            p99_ns: 2,
            p999_ns: 3,
            p9999_ns: 4,
            max_ns: 5,
        };
        assert!(resp.set_message("stats: 10 cycles, α ok"));
        request.send_copy(resp).unwrap();
        let got = eventually(|| pending.receive().unwrap().map(|r| *r.payload()));
        assert_eq!(got, resp);
        assert_eq!(got.request_id, 99);
        assert_eq!(got.message(), "stats: 10 cycles, α ok");
        assert_eq!(got.command(), Some(ControlCommand::Stats));
    }
    d.assert_clean();
}

#[test]
fn a_second_writer_is_refused() {
    let d = TestDomain::new("rogue");
    {
        let a = d.node("test_first");
        let b = d.node("test_rogue");

        let sp_a = qos::open_setpoint_service(&a).unwrap();
        let sp_b = qos::open_setpoint_service(&b).unwrap();
        let _first = qos::publisher(&sp_a, &qos::POSE_SETPOINT).unwrap();
        let rogue = qos::publisher(&sp_b, &qos::POSE_SETPOINT);
        assert!(
            matches!(
                rogue,
                Err(ShmError::Publisher(
                    PublisherCreateError::ExceedsMaxSupportedPublishers
                ))
            ),
            "{rogue:?}"
        );

        let cmd_a = qos::open_command_service(&a).unwrap();
        let cmd_b = qos::open_command_service(&b).unwrap();
        let _first = qos::publisher(&cmd_a, &qos::MOTOR_COMMAND).unwrap();
        assert!(qos::publisher(&cmd_b, &qos::MOTOR_COMMAND).is_err());

        let fb = qos::open_feedback_service(&a).unwrap();
        let _first = qos::publisher(&fb, &qos::MOTOR_FEEDBACK).unwrap();
        assert!(qos::publisher(
            &qos::open_feedback_service(&b).unwrap(),
            &qos::MOTOR_FEEDBACK
        )
        .is_err());

        let tel = qos::open_telemetry_service(&a).unwrap();
        let tel_pub = qos::publisher(&tel, &qos::TELEMETRY).unwrap();
        assert!(
            qos::publisher(&qos::open_telemetry_service(&b).unwrap(), &qos::TELEMETRY).is_err()
        );

        let ctl_a = qos::open_control_service(&a).unwrap();
        let _daemon = qos::control_server(&ctl_a).unwrap();
        let second_daemon = qos::control_server(&qos::open_control_service(&b).unwrap());
        assert!(
            matches!(
                second_daemon,
                Err(ShmError::Server(
                    ServerCreateError::ExceedsMaxSupportedServers
                ))
            ),
            "{second_daemon:?}"
        );

        let ev_a = qos::open_command_event(&a).unwrap();
        let _n = qos::notifier(&ev_a).unwrap();
        assert!(qos::notifier(&qos::open_command_event(&b).unwrap()).is_err());

        // After the first publisher goes away, a new one may take over.
        drop(tel_pub);
        let _second =
            qos::publisher(&qos::open_telemetry_service(&b).unwrap(), &qos::TELEMETRY).unwrap();
    }
    d.assert_clean();
}

#[test]
fn another_qos_or_type_cannot_open_a_service() {
    let d = TestDomain::new("mismatch");
    {
        let a = d.node("test_owner");
        let b = d.node("test_other");
        let _svc = qos::open_setpoint_service(&a).unwrap();

        // A process asking for more publishers than the service allows is refused.
        let greedy = PubSubQos {
            max_publishers: 2,
            ..qos::POSE_SETPOINT
        };
        let err =
            qos::open_pubsub::<PoseSetpoint, _>(&b, SERVICE_POSE_SETPOINT, &greedy).unwrap_err();
        assert!(
            matches!(
                err,
                ShmError::PublishSubscribe {
                    source: PublishSubscribeOpenOrCreateError::PublishSubscribeOpenError(
                        PublishSubscribeOpenError::DoesNotSupportRequestedAmountOfPublishers
                    ),
                    ..
                }
            ),
            "{err:?}"
        );

        // Another overflow behaviour is refused.
        let blocking = PubSubQos {
            enable_safe_overflow: false,
            ..qos::POSE_SETPOINT
        };
        assert!(qos::open_pubsub::<PoseSetpoint, _>(&b, SERVICE_POSE_SETPOINT, &blocking).is_err());

        // Another payload type on the same name (e.g. another protocol version) is refused.
        let err =
            qos::open_pubsub::<MotorCommand, _>(&b, SERVICE_POSE_SETPOINT, &qos::POSE_SETPOINT)
                .unwrap_err();
        assert!(
            matches!(
                err,
                ShmError::PublishSubscribe {
                    source: PublishSubscribeOpenOrCreateError::PublishSubscribeOpenError(
                        PublishSubscribeOpenError::IncompatibleTypes
                    ),
                    ..
                }
            ),
            "{err:?}"
        );
        assert!(err.to_string().contains(SERVICE_POSE_SETPOINT));
    }
    d.assert_clean();
}

/// `err` is a static-config mismatch of `service` in `setting`, with a message naming both.
fn assert_mismatch<T: core::fmt::Debug>(r: Result<T, ShmError>, service: &str, setting: &str) {
    let err = r.expect_err("a pre-created service with other settings must be refused");
    assert!(
        matches!(&err, ShmError::StaticConfigMismatch { service: s, setting: k, .. } if *s == service && *k == setting),
        "{service}/{setting}: {err:?}"
    );
    let text = err.to_string();
    assert!(text.contains(service) && text.contains(setting), "{text}");
}

/// iceoryx2 opens a service whose limits are *at least* the requested ones; a service
/// pre-created by another process with looser settings (a second publisher slot next to the
/// daemon, a history, larger buffers) must be refused by every helper, setting by setting.
#[test]
fn a_pre_created_service_with_other_settings_is_refused() {
    let d = TestDomain::new("precreated");
    {
        let rogue = d.node("rogue");
        let me = d.node("victim");
        // The red-team case: motor_command with two publisher slots.
        let _svc = PubSubQos {
            max_publishers: 2,
            ..qos::MOTOR_COMMAND
        }
        .apply(
            rogue
                .service_builder(&SERVICE_MOTOR_COMMAND.try_into().unwrap())
                .publish_subscribe::<MotorCommand>(),
        )
        .create()
        .unwrap();
        assert_mismatch(
            qos::open_command_service(&me),
            SERVICE_MOTOR_COMMAND,
            "max_publishers",
        );
        drop(_svc);

        // Every other publish-subscribe setting, on each service (a looser value each time).
        type Tweak = fn(&mut PubSubQos);
        let tweaks: [(&str, Tweak); 6] = [
            ("max_subscribers", |q| q.max_subscribers += 1),
            ("max_nodes", |q| q.max_nodes += 1),
            ("history_size", |q| q.history_size += 1),
            ("subscriber_max_buffer_size", |q| {
                q.subscriber_max_buffer_size += 1
            }),
            ("subscriber_max_borrowed_samples", |q| {
                q.subscriber_max_borrowed_samples += 1
            }),
            ("max_publishers", |q| q.max_publishers += 1),
        ];
        for (setting, tweak) in tweaks {
            let mut q = qos::POSE_SETPOINT;
            tweak(&mut q);
            let svc = q
                .apply(
                    rogue
                        .service_builder(&SERVICE_POSE_SETPOINT.try_into().unwrap())
                        .publish_subscribe::<PoseSetpoint>(),
                )
                .create()
                .unwrap();
            assert_mismatch(
                qos::open_setpoint_service(&me),
                SERVICE_POSE_SETPOINT,
                setting,
            );
            drop(svc);
            let mut q = qos::TELEMETRY;
            tweak(&mut q);
            let svc = q
                .apply(
                    rogue
                        .service_builder(&SERVICE_TELEMETRY.try_into().unwrap())
                        .publish_subscribe::<Telemetry>(),
                )
                .create()
                .unwrap();
            assert_mismatch(qos::open_telemetry_service(&me), SERVICE_TELEMETRY, setting);
            drop(svc);
            let mut q = qos::MOTOR_FEEDBACK;
            tweak(&mut q);
            let svc = q
                .apply(
                    rogue
                        .service_builder(&SERVICE_MOTOR_FEEDBACK.try_into().unwrap())
                        .publish_subscribe::<MotorFeedback>(),
                )
                .create()
                .unwrap();
            assert_mismatch(
                qos::open_feedback_service(&me),
                SERVICE_MOTOR_FEEDBACK,
                setting,
            );
            drop(svc);
        }

        // Event services: a second notifier slot next to the daemon's wake-up, and the rest.
        type EventTweak = fn(&mut qos::EventQos);
        let tweaks: [(&str, EventTweak); 4] = [
            ("max_notifiers", |q| q.max_notifiers += 1),
            ("max_listeners", |q| q.max_listeners += 1),
            ("max_nodes", |q| q.max_nodes += 1),
            ("event_id_max_value", |q| q.event_id_max_value += 1),
        ];
        for (setting, tweak) in tweaks {
            let mut q = qos::MOTOR_COMMAND_EVENT;
            tweak(&mut q);
            let svc = q
                .apply(
                    rogue
                        .service_builder(&EVENT_MOTOR_COMMAND.try_into().unwrap())
                        .event(),
                )
                .create()
                .unwrap();
            assert_mismatch(qos::open_command_event(&me), EVENT_MOTOR_COMMAND, setting);
            drop(svc);
        }

        // Request-response: a second server slot (a rogue "daemon" beside the real one), and more.
        type RrTweak = fn(&mut qos::RequestResponseQos);
        let tweaks: [(&str, RrTweak); 4] = [
            ("max_servers", |q| q.max_servers += 1),
            ("max_clients", |q| q.max_clients += 1),
            ("max_active_requests_per_client", |q| {
                q.max_active_requests_per_client += 1
            }),
            ("max_response_buffer_size", |q| {
                q.max_response_buffer_size += 1
            }),
        ];
        for (setting, tweak) in tweaks {
            let mut q = qos::CONTROL;
            tweak(&mut q);
            let svc = q
                .apply(
                    rogue
                        .service_builder(&SERVICE_CONTROL.try_into().unwrap())
                        .request_response::<ControlRequest, ControlResponse>(),
                )
                .create()
                .unwrap();
            assert_mismatch(qos::open_control_service(&me), SERVICE_CONTROL, setting);
            drop(svc);
        }

        // The exact QoS still opens (whoever created it).
        let _a = qos::open_command_service(&rogue).unwrap();
        qos::open_command_service(&me).unwrap();
    }
    d.assert_clean();
}

#[test]
fn domains_are_isolated_by_prefix() {
    let d1 = TestDomain::new("iso1");
    let d2 = TestDomain::new("iso2");
    {
        let a = d1.node("test_d1");
        let b = d2.node("test_d2");
        let s1 = qos::open_setpoint_service(&a).unwrap();
        let s2 = qos::open_setpoint_service(&b).unwrap();
        // Both may have "the" single publisher: they are different services.
        let _p1 = qos::publisher(&s1, &qos::POSE_SETPOINT).unwrap();
        let _p2 = qos::publisher(&s2, &qos::POSE_SETPOINT).unwrap();
    }
    d1.assert_clean();
    d2.assert_clean();
    // Dropping a domain removes even the persistent per-domain segment and the root dir.
    let (p1, root1) = (d1.prefix().to_owned(), d1.root().to_owned());
    assert!(!d1.shm_objects().is_empty());
    drop(d1);
    let left: Vec<_> = std::fs::read_dir("/dev/shm")
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().starts_with(&p1))
        .collect();
    assert!(left.is_empty(), "{left:?}");
    assert!(!root1.exists());
}

const CHILD_ENV: &str = "HIPREHAB_SHM_TEST_CRASHING_CHILD";

/// Not a test on its own: when started by `dead_nodes_are_cleaned_up` (env var set), it opens
/// the setpoint service in the domain given by the environment, takes the single publisher
/// slot and dies without cleaning up.
#[test]
fn crashing_child() {
    if std::env::var_os(CHILD_ENV).is_none() {
        return;
    }
    let config = config_from_env().unwrap();
    let node =
        create_node::<ipc::Service>("test_crasher", &config, SignalHandlingMode::Disabled).unwrap();
    let svc = qos::open_setpoint_service(&node).unwrap();
    let publisher = qos::publisher(&svc, &qos::POSE_SETPOINT).unwrap();
    publisher.send_copy(PoseSetpoint::default()).unwrap();
    println!("CHILD_READY");
    std::process::abort();
}

#[test]
fn dead_nodes_are_cleaned_up() {
    let d = TestDomain::new("dead");
    {
        let survivor = d.node("test_survivor");
        let svc = qos::open_setpoint_service(&survivor).unwrap();

        let out = std::process::Command::new(std::env::current_exe().unwrap())
            .args([
                "--exact",
                "crashing_child",
                "--nocapture",
                "--test-threads=1",
            ])
            .env(CHILD_ENV, "1")
            .envs(d.env())
            .output()
            .unwrap();
        assert!(
            String::from_utf8_lossy(&out.stdout).contains("CHILD_READY"),
            "{out:?}"
        );
        assert!(!out.status.success(), "the child must have crashed");

        // The dead child still holds the only publisher slot ...
        let blocked = qos::publisher(&svc, &qos::POSE_SETPOINT);
        assert!(
            matches!(
                blocked,
                Err(ShmError::Publisher(
                    PublisherCreateError::ExceedsMaxSupportedPublishers
                ))
            ),
            "{blocked:?}"
        );
        // ... until its stale resources are removed.
        let report = cleanup_dead_nodes::<ipc::Service>(d.config()).unwrap();
        assert_eq!(report.cleaned, 1, "{report:?}");
        assert_eq!(report.failed, 0, "{report:?}");
        assert!(report.alive >= 1, "{report:?}");
        let _publisher = qos::publisher(&svc, &qos::POSE_SETPOINT).unwrap();

        // Nothing dead is left.
        let again = cleanup_dead_nodes::<ipc::Service>(d.config()).unwrap();
        assert_eq!(again.cleaned, 0, "{again:?}");
    }
    d.assert_clean();
}

#[test]
fn config_rejects_bad_prefix_and_root() {
    assert!(matches!(
        iceoryx2_config(Some("bad/prefix"), None),
        Err(ShmError::InvalidPrefix(_))
    ));
    assert!(matches!(
        iceoryx2_config(None, Some(std::path::Path::new("relative/dir"))),
        Err(ShmError::InvalidRootPath(_))
    ));
    let c = iceoryx2_config(None, Some(std::path::Path::new("/run/hiprehab"))).unwrap();
    assert_eq!(c.global.prefix.as_bytes(), DEFAULT_PREFIX.as_bytes());
    assert_eq!(c.global.root_path().as_bytes(), b"/run/hiprehab");
    assert!(c
        .global
        .service_dir()
        .as_bytes()
        .starts_with(b"/run/hiprehab/"));
    let long_root = format!("/run/{}", "x".repeat(60));
    assert!(matches!(
        iceoryx2_config(None, Some(std::path::Path::new(&long_root))),
        Err(ShmError::PathTooLong { .. })
    ));
    let default = iceoryx2_config(None, None).unwrap();
    assert_eq!(
        default.global.root_path(),
        Config::default().global.root_path()
    );
}
