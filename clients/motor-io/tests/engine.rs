//! The loop logic with the `sim` backend, on explicit time: motion direction per
//! docs/CONVENTIONS.md, brake/disabled, saturation, the watchdog, invalid commands, two legs.

use hiprehab_core::config::Config;
use hiprehab_core::plant::PlantConfig;
use hiprehab_motor_io::{
    CommandError, Drive, EngineConfig, MotorBackend, MotorIo, SimBackend,
    DEFAULT_COMMAND_TIMEOUT_NS, DEFAULT_TIMEOUT_FEEDBACK_PERIOD_NS,
};
use hiprehab_shm::{
    active_motor_slots, backend, motor_fault, motor_status, MotorCommand, MotorDrive,
    MotorFaultBits, MotorFeedback, LEG_MASK_BOTH, LEG_MASK_LEFT, LEG_MASK_RIGHT, MAX_MOTORS,
};

const T0: u64 = 1_000_000_000;
const MS: u64 = 1_000_000;

/// The engine of these tests: the plant semantics (direction, brake, saturation, pacing, the
/// watchdog) are judged on the free plant, so motor-io's edge limits are opened here — no joint
/// range (the sim has no end stop and these runs travel past ±60°) and a voltage rise of the
/// rated voltage per ms (a step command is applied within one period). The shipped edge limits
/// are tested with their own values in `tests/edge.rs` and `src/edge.rs`.
fn engine(leg_mask: u8) -> MotorIo<SimBackend> {
    let sim = SimBackend::new(leg_mask, PlantConfig::default()).unwrap();
    let mut cfg = EngineConfig::new(leg_mask);
    cfg.edge.joint_min_rad = f64::NEG_INFINITY;
    cfg.edge.joint_max_rad = f64::INFINITY;
    cfg.edge.max_voltage_rise_v_per_ms = cfg.edge.max_voltage_v;
    MotorIo::new(sim, cfg, T0)
}

/// An enabled command for `leg_mask` with `drives[slot]` per present slot, stamped `at - 50 µs`.
fn command(cycle: u64, at: u64, leg_mask: u8, drives: [MotorDrive; MAX_MOTORS]) -> MotorCommand {
    let mut c = MotorCommand::disabled(cycle, at - 50_000, leg_mask);
    c.enable = 1;
    for s in active_motor_slots(leg_mask) {
        c.motors[s] = drives[s];
    }
    c
}

/// `c` forwarded at `now`, then the drives sampled at that instant (the loop samples on its
/// grid; the sim backend steps the plant with the latched command in the sample's read).
fn command_and_sample<'a>(
    io: &'a mut MotorIo<SimBackend>,
    c: &MotorCommand,
    received: u64,
    now: u64,
) -> &'a MotorFeedback {
    io.on_command(c, received, now);
    io.sample(now)
}

fn all(drive: MotorDrive) -> [MotorDrive; MAX_MOTORS] {
    [drive; MAX_MOTORS]
}

/// Runs `cycles` commands 1 ms apart starting at `*now`, returns the last feedback.
fn run(
    io: &mut MotorIo<SimBackend>,
    now: &mut u64,
    first_cycle: u64,
    cycles: u64,
    leg_mask: u8,
    drives: [MotorDrive; MAX_MOTORS],
) -> MotorFeedback {
    let mut fb = *io.feedback();
    for k in 0..cycles {
        *now += MS;
        let c = command(first_cycle + k, *now, leg_mask, drives);
        fb = *command_and_sample(io, &c, 1, *now);
        assert_eq!(
            fb.cycle,
            first_cycle + k,
            "the feedback echoes the command cycle"
        );
        assert!(io.poll(*now).is_none());
    }
    fb
}

#[test]
fn startup_feedback_reports_the_initial_position() {
    let mut io = engine(LEG_MASK_RIGHT);
    let fb = *io.startup(T0);
    assert_eq!(fb.cycle, 0);
    assert_eq!(fb.sequence, 1);
    assert_eq!(fb.timestamp_ns, T0);
    assert_eq!(fb.backend_id, backend::EMULATOR);
    assert_eq!((fb.leg_mask, fb.motor_count), (LEG_MASK_RIGHT, 3));
    assert_eq!(fb.supply_voltage_v, 24.0);
    assert_eq!(fb.bus.total(), 0);
    fb.validate(LEG_MASK_RIGHT).unwrap();
    for s in 0..3 {
        let m = fb.motors[s];
        assert_eq!(
            (m.angle_rad, m.velocity_rad_s, m.current_a, m.fault),
            (0.0, 0.0, 0.0, MotorFaultBits::empty())
        );
        assert_eq!(
            m.status,
            motor_status::ONLINE | motor_status::SIMULATED | motor_status::CALIBRATED
        );
    }
    for s in 3..6 {
        assert_eq!(fb.motors[s], Default::default(), "absent slots stay zero");
    }
}

#[test]
fn positive_voltage_drives_the_joint_positive() {
    let mut io = engine(LEG_MASK_RIGHT);
    io.startup(T0);
    let mut now = T0;
    let mut drives = all(MotorDrive::voltage(0.0));
    drives[0] = MotorDrive::voltage(6.0);
    drives[1] = MotorDrive::voltage(-6.0);
    let fb = run(&mut io, &mut now, 1, 200, LEG_MASK_RIGHT, drives);
    fb.validate(LEG_MASK_RIGHT).unwrap();
    assert_eq!(fb.sequence, 201);
    let (m0, m1, m2) = (fb.motors[0], fb.motors[1], fb.motors[2]);
    // 6 V: ≈ 2.1 rad/s no-load joint speed, mechanical time constant 34 ms → ≈ 0.36 rad in 0.2 s.
    assert!(m0.angle_rad > 0.25 && m0.angle_rad < 0.5, "{m0:?}");
    assert!(m0.velocity_rad_s > 1.5 && m0.current_a > 0.0, "{m0:?}");
    assert!(
        (m1.angle_rad + m0.angle_rad).abs() < 1e-3
            && m1.velocity_rad_s < -1.5
            && m1.current_a < 0.0,
        "{m1:?}"
    );
    assert_eq!(
        m2.angle_rad, 0.0,
        "0 V against the 0.2 A mechanism load: stiction holds"
    );
    let on = motor_status::ONLINE
        | motor_status::SIMULATED
        | motor_status::CALIBRATED
        | motor_status::ENABLED
        | motor_status::VOLTAGE_MODE;
    for m in [m0, m1, m2] {
        assert_eq!(m.status, on, "{m:?}");
        assert!(m.fault.is_empty());
    }
    // The angle is the encoder's: a whole number of counts.
    let p = io.backend().plant(0).unwrap();
    assert_eq!(m0.angle_rad, p.encoder_joint_angle_rad());
    assert!((m0.angle_rad - p.joint_angle_rad()).abs() < 1e-5);
    assert_eq!(io.stats().commands_applied, 200);
}

#[test]
fn brake_disabled_and_enable_zero_do_not_drive() {
    for (what, drive, enable, status) in [
        (
            "brake",
            MotorDrive::brake(),
            1,
            motor_status::ENABLED | motor_status::BRAKE,
        ),
        ("disabled mode", MotorDrive::zeroed(), 1, 0),
        ("enable = 0", MotorDrive::voltage(12.0), 0, 0),
    ] {
        let mut io = engine(LEG_MASK_RIGHT);
        io.startup(T0);
        let mut now = T0;
        let mut fb = *io.feedback();
        for k in 1..=100 {
            now += MS;
            let mut c = command(k, now, LEG_MASK_RIGHT, all(drive));
            c.enable = enable;
            fb = *command_and_sample(&mut io, &c, 1, now);
        }
        for s in 0..3 {
            let m = fb.motors[s];
            assert_eq!(
                (m.angle_rad, m.velocity_rad_s, m.current_a),
                (0.0, 0.0, 0.0),
                "{what}: {m:?}"
            );
            assert_eq!(
                m.status
                    & !(motor_status::ONLINE | motor_status::SIMULATED | motor_status::CALIBRATED),
                status,
                "{what}"
            );
            assert_eq!(
                io.backend().drive(s),
                if what == "brake" {
                    Drive::Brake
                } else {
                    Drive::Off
                },
                "{what}"
            );
        }
    }
}

#[test]
fn brake_stops_a_moving_motor() {
    let mut io = engine(LEG_MASK_RIGHT);
    io.startup(T0);
    let mut now = T0;
    let moving = run(
        &mut io,
        &mut now,
        1,
        200,
        LEG_MASK_RIGHT,
        all(MotorDrive::voltage(12.0)),
    );
    assert!(moving.motors[0].velocity_rad_s > 3.0);
    let stopped = run(
        &mut io,
        &mut now,
        201,
        300,
        LEG_MASK_RIGHT,
        all(MotorDrive::brake()),
    );
    let m = stopped.motors[0];
    assert!(
        m.angle_rad > moving.motors[0].angle_rad,
        "it coasts a little first"
    );
    assert_eq!(m.velocity_rad_s, 0.0, "{m:?}");
    assert!(io.backend().plant(0).unwrap().is_stuck());
}

#[test]
fn voltage_beyond_rated_is_clamped_and_reported() {
    let mut io = engine(LEG_MASK_RIGHT);
    io.startup(T0);
    let mut now = T0;
    let mut drives = all(MotorDrive::voltage(24.0));
    drives[1] = MotorDrive::voltage(1e6);
    let fb = run(&mut io, &mut now, 1, 300, LEG_MASK_RIGHT, drives);
    let (rated, over) = (fb.motors[0], fb.motors[1]);
    assert_eq!(over.angle_rad, rated.angle_rad, "1e6 V behaves as 24 V");
    assert_ne!(over.status & motor_status::SATURATED, 0);
    assert_eq!(
        rated.status & motor_status::SATURATED,
        0,
        "at speed the current limit is not active"
    );
    assert_eq!(
        io.stats().invalid_commands,
        0,
        "a finite voltage is clamped, not rejected"
    );
}

#[test]
fn watchdog_stops_the_motors_and_reports_command_timeout() {
    let mut io = engine(LEG_MASK_RIGHT);
    io.startup(T0);
    let mut now = T0;
    let moving = run(
        &mut io,
        &mut now,
        1,
        200,
        LEG_MASK_RIGHT,
        all(MotorDrive::voltage(12.0)),
    );
    let last_cmd = now;
    assert_eq!(io.wait_budget_ns(now), DEFAULT_COMMAND_TIMEOUT_NS);
    assert!(io.poll(last_cmd + DEFAULT_COMMAND_TIMEOUT_NS - 1).is_none());
    assert_eq!(
        io.wait_budget_ns(last_cmd + 5 * MS),
        DEFAULT_COMMAND_TIMEOUT_NS - 5 * MS
    );

    now = last_cmd + DEFAULT_COMMAND_TIMEOUT_NS;
    let fb = *io.poll(now).expect("the watchdog trips after the timeout");
    assert!(io.is_timed_out());
    assert_eq!(io.stats().timeouts, 1);
    assert_eq!(fb.cycle, 200, "still names the last command seen");
    for s in 0..3 {
        assert_eq!(fb.motors[s].fault, motor_fault::COMMAND_TIMEOUT);
        assert_eq!(fb.motors[s].status & motor_status::ENABLED, 0);
        assert_eq!(io.backend().drive(s), Drive::Off);
    }
    assert_eq!(fb.any_motor_fault(), motor_fault::COMMAND_TIMEOUT);

    // Then a feedback every 10 ms, never a burst, with the motors coasting to a stop at 0 V.
    assert_eq!(io.wait_budget_ns(now), DEFAULT_TIMEOUT_FEEDBACK_PERIOD_NS);
    assert!(io
        .poll(now + DEFAULT_TIMEOUT_FEEDBACK_PERIOD_NS - 1)
        .is_none());
    let mut last = fb;
    for _ in 0..30 {
        now += DEFAULT_TIMEOUT_FEEDBACK_PERIOD_NS;
        last = *io.poll(now).expect("slow feedback while timed out");
        assert_eq!(last.motors[0].fault, motor_fault::COMMAND_TIMEOUT);
    }
    assert_eq!(io.stats().timeouts, 1, "one trip, many feedbacks");
    assert_eq!(
        last.motors[0].velocity_rad_s, 0.0,
        "stopped: {:?}",
        last.motors[0]
    );
    assert!(last.motors[0].angle_rad > moving.motors[0].angle_rad);
    let parked = last.motors[0].angle_rad;
    now += 100 * MS;
    let later = *io.poll(now).unwrap();
    assert_eq!(
        later.motors[0].angle_rad, parked,
        "it never moves on the stale command"
    );

    // A valid command resumes and clears the bit in its own feedback.
    now += MS;
    let fb = *command_and_sample(
        &mut io,
        &command(201, now, LEG_MASK_RIGHT, all(MotorDrive::voltage(3.0))),
        1,
        now,
    );
    assert!(!io.is_timed_out());
    assert_eq!(
        (fb.cycle, fb.any_motor_fault()),
        (201, MotorFaultBits::empty())
    );
    assert_eq!(io.backend().drive(0), Drive::Voltage(3.0));
}

#[test]
fn commands_are_forwarded_at_once_and_samples_echo_the_last_one() {
    let mut io = engine(LEG_MASK_RIGHT);
    io.startup(T0);
    assert!(io.sample_due(), "sampled on the grid from start-up");
    // A command is applied when it arrives and produces no feedback of its own.
    let t_cmd = T0 + MS;
    io.on_command(
        &command(7, t_cmd, LEG_MASK_RIGHT, all(MotorDrive::voltage(12.0))),
        1,
        t_cmd,
    );
    assert_eq!(io.backend().drive(0), Drive::Voltage(12.0));
    assert_eq!(
        io.stats().feedback_produced,
        1,
        "only the start-up feedback"
    );
    // The samples of the next slots (0.5 ms before the daemon's wake-ups) echo it, stamped with
    // their own sample time (the sim samples in the read), the motion under it growing.
    let mut angles = Vec::new();
    for k in 0..3u64 {
        let t = t_cmd + 500_000 + k * MS;
        let fb = *io.sample(t);
        assert_eq!((fb.cycle, fb.timestamp_ns), (7, t));
        assert_eq!(fb.sequence, 2 + k);
        angles.push(fb.motors[0].angle_rad);
    }
    assert!(
        angles[0] > 0.0 && angles[1] > angles[0] && angles[2] > angles[1],
        "{angles:?}"
    );
    // While the watchdog holds the motors stopped the grid does not sample (poll does, slowly).
    assert!(io.poll(t_cmd + DEFAULT_COMMAND_TIMEOUT_NS).is_some());
    assert!(!io.sample_due());
    let t = t_cmd + DEFAULT_COMMAND_TIMEOUT_NS + MS;
    io.on_command(
        &command(8, t, LEG_MASK_RIGHT, all(MotorDrive::voltage(1.0))),
        1,
        t,
    );
    assert!(io.sample_due(), "a valid command resumes the sampling");
    assert_eq!(io.sample(t + 500_000).cycle, 8);
}

#[test]
fn watchdog_is_armed_from_startup() {
    let mut io = engine(LEG_MASK_RIGHT);
    io.startup(T0);
    assert_eq!(io.wait_budget_ns(T0), DEFAULT_COMMAND_TIMEOUT_NS);
    assert!(io.poll(T0 + 10 * MS).is_none());
    let fb = io.poll(T0 + DEFAULT_COMMAND_TIMEOUT_NS).unwrap();
    assert_eq!(
        (fb.cycle, fb.any_motor_fault()),
        (0, motor_fault::COMMAND_TIMEOUT)
    );
}

#[test]
fn invalid_commands_give_zero_output_and_are_counted() {
    let mut io = engine(LEG_MASK_RIGHT);
    io.startup(T0);
    let mut now = T0;
    run(
        &mut io,
        &mut now,
        1,
        50,
        LEG_MASK_RIGHT,
        all(MotorDrive::voltage(12.0)),
    );
    let good = |cycle, at| command(cycle, at, LEG_MASK_RIGHT, all(MotorDrive::voltage(12.0)));
    type Spoil = Box<dyn Fn(&mut MotorCommand, u64)>;
    let mut bad: Vec<(&str, Spoil)> = vec![
        (
            "NaN voltage",
            Box::new(|c, _| c.motors[1].voltage_v = f64::NAN),
        ),
        (
            "infinite voltage",
            Box::new(|c, _| c.motors[2].voltage_v = f64::NEG_INFINITY),
        ),
        ("undefined mode", Box::new(|c, _| c.motors[0].mode = 7)),
        (
            "leg mask of another robot",
            Box::new(|c, _| {
                c.leg_mask = LEG_MASK_BOTH;
                c.motor_count = 6;
            }),
        ),
        ("motor count", Box::new(|c, _| c.motor_count = 2)),
        ("enable flag", Box::new(|c, _| c.enable = 3)),
        ("no timestamp", Box::new(|c, _| c.timestamp_ns = 0)),
        (
            "future timestamp",
            Box::new(|c, at| c.timestamp_ns = at + MS),
        ),
        (
            "stale",
            Box::new(|c, at| c.timestamp_ns = at - DEFAULT_COMMAND_TIMEOUT_NS - 1),
        ),
    ];
    for (i, (what, spoil)) in bad.drain(..).enumerate() {
        now += MS;
        let cycle = 100 + i as u64;
        let mut c = good(cycle, now);
        spoil(&mut c, now);
        let fb = *command_and_sample(&mut io, &c, 1, now);
        assert_eq!(fb.cycle, cycle, "{what}: answered");
        assert_eq!(
            fb.bus.rx_errors,
            i as u32 + 1,
            "{what}: visible as rx_errors"
        );
        assert_eq!(io.stats().invalid_commands, i as u64 + 1, "{what}");
        for s in 0..3 {
            assert_eq!(io.backend().drive(s), Drive::Off, "{what}: zero output");
            assert_eq!(fb.motors[s].status & motor_status::ENABLED, 0, "{what}");
        }
        // the next valid command is applied again
        now += MS;
        io.on_command(&good(cycle + 1000, now), 1, now);
        assert_eq!(io.backend().drive(0), Drive::Voltage(12.0), "{what}");
    }
    assert_eq!(io.stats().stale_commands, 1);
    assert!(matches!(
        io.stats().last_invalid,
        Some(CommandError::Stale { .. })
    ));
}

#[test]
fn a_stream_of_invalid_commands_trips_the_watchdog() {
    let mut io = engine(LEG_MASK_RIGHT);
    io.startup(T0);
    let mut now = T0;
    run(
        &mut io,
        &mut now,
        1,
        10,
        LEG_MASK_RIGHT,
        all(MotorDrive::voltage(12.0)),
    );
    let mut tripped = None;
    for k in 0..40u64 {
        now += MS;
        let mut c = command(100 + k, now, LEG_MASK_RIGHT, all(MotorDrive::voltage(12.0)));
        c.motors[0].voltage_v = f64::NAN;
        let fb = *command_and_sample(&mut io, &c, 1, now);
        assert_eq!(io.backend().drive(0), Drive::Off);
        if tripped.is_some() {
            assert_eq!(
                fb.any_motor_fault(),
                motor_fault::COMMAND_TIMEOUT,
                "stays timed out"
            );
        }
        if let Some(p) = io.poll(now) {
            assert_eq!(p.any_motor_fault(), motor_fault::COMMAND_TIMEOUT);
            tripped.get_or_insert(k + 1);
        }
    }
    assert_eq!(io.stats().timeouts, 1);
    assert_eq!(tripped, Some(20), "only valid commands feed the watchdog");
}

#[test]
fn superseded_samples_are_counted_and_only_the_newest_applies() {
    let mut io = engine(LEG_MASK_RIGHT);
    io.startup(T0);
    let now = T0 + MS;
    let fb = *command_and_sample(
        &mut io,
        &command(5, now, LEG_MASK_RIGHT, all(MotorDrive::voltage(1.0))),
        3,
        now,
    );
    assert_eq!(fb.cycle, 5);
    let s = io.stats();
    assert_eq!(
        (
            s.commands_received,
            s.commands_superseded,
            s.commands_applied
        ),
        (3, 2, 1)
    );
}

#[test]
fn two_legs_give_six_motors_and_one_leg_only_its_slots() {
    let cfg = Config::from_toml_str("[robot]\nlegs = [\"right\", \"left\"]\n", "two legs").unwrap();
    let sim = SimBackend::from_config(&cfg).unwrap();
    assert_eq!(sim.leg_mask(), LEG_MASK_BOTH);
    let mut io = MotorIo::new(sim, EngineConfig::new(LEG_MASK_BOTH), T0);
    let fb = *io.startup(T0);
    assert_eq!((fb.leg_mask, fb.motor_count), (LEG_MASK_BOTH, 6));
    let mut now = T0;
    let mut drives = all(MotorDrive::voltage(6.0));
    drives[4] = MotorDrive::voltage(-6.0);
    let fb = run(&mut io, &mut now, 1, 100, LEG_MASK_BOTH, drives);
    fb.validate(LEG_MASK_BOTH).unwrap();
    for s in 0..6 {
        let m = fb.motors[s];
        assert_ne!(m.status & motor_status::ONLINE, 0, "slot {s}");
        if s == 4 {
            assert!(m.angle_rad < -0.05, "slot {s}: {m:?}");
        } else {
            assert!(m.angle_rad > 0.05, "slot {s}: {m:?}");
        }
    }
    // A one-leg command is invalid for a two-leg motor-io.
    now += MS;
    let fb = *command_and_sample(
        &mut io,
        &command(101, now, LEG_MASK_RIGHT, all(MotorDrive::voltage(6.0))),
        1,
        now,
    );
    assert_eq!(fb.bus.rx_errors, 1);

    // Left leg only: slots 3..6.
    let mut io = MotorIo::new(
        SimBackend::new(LEG_MASK_LEFT, PlantConfig::default()).unwrap(),
        EngineConfig::new(LEG_MASK_LEFT),
        T0,
    );
    io.startup(T0);
    let mut now = T0;
    let fb = run(
        &mut io,
        &mut now,
        1,
        50,
        LEG_MASK_LEFT,
        all(MotorDrive::voltage(6.0)),
    );
    assert_eq!((fb.leg_mask, fb.motor_count), (LEG_MASK_LEFT, 3));
    for s in 0..3 {
        assert_eq!(fb.motors[s], Default::default());
        assert!(fb.motors[s + 3].angle_rad > 0.0);
    }
}

#[test]
fn the_plant_is_paced_by_the_elapsed_time_and_the_step_is_clamped() {
    // The same voltage over 100 × 1 ms and 50 × 2 ms lands at (nearly) the same place.
    let place = |step: u64, n: u64| {
        let mut io = engine(LEG_MASK_RIGHT);
        io.startup(T0);
        let mut now = T0;
        let mut fb = *io.feedback();
        for k in 1..=n {
            now += step;
            fb = *command_and_sample(
                &mut io,
                &command(k, now, LEG_MASK_RIGHT, all(MotorDrive::voltage(12.0))),
                1,
                now,
            );
        }
        fb.motors[0].angle_rad
    };
    let (a, b) = (place(MS, 100), place(2 * MS, 50));
    assert!(a > 0.1 && (a - b).abs() < 1e-4, "{a} vs {b}");

    // A 1 s gap integrates only the 10 ms maximum step.
    let mut io = engine(LEG_MASK_RIGHT);
    io.startup(T0);
    let now = T0 + 1_000 * MS;
    command_and_sample(
        &mut io,
        &command(1, now, LEG_MASK_RIGHT, all(MotorDrive::voltage(24.0))),
        1,
        now,
    );
    assert_eq!(io.backend().clamped_steps(), 1);
    assert_eq!(io.backend().lost_time_ns(), 990 * MS);
}

#[test]
fn shutdown_turns_everything_off_and_reports_once_more() {
    let mut io = engine(LEG_MASK_RIGHT);
    io.startup(T0);
    let mut now = T0;
    run(
        &mut io,
        &mut now,
        1,
        20,
        LEG_MASK_RIGHT,
        all(MotorDrive::voltage(12.0)),
    );
    let fb = *io.shutdown(now + MS);
    assert_eq!(fb.cycle, 20);
    assert_eq!(fb.sequence, 22);
    for s in 0..3 {
        assert_eq!(io.backend().drive(s), Drive::Off);
        assert_eq!(fb.motors[s].status & motor_status::ENABLED, 0);
    }
    assert_eq!(io.backend().name(), "sim");
}
