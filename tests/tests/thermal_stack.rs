//! Thermal protection end to end (docs/THERMAL.md): hiprehabd + `hiprehab-motor-io --backend
//! serial` + `hiprehab-emulator --pty` with motor 2 driven against an end stop.
//!
//! The set-up, and why:
//! - `thermal.winding_time_constant_s = 2 s` for the daemon's estimator *and* the emulator's
//!   winding (one config file for every process), so the run takes seconds, not minutes.
//! - `thermal.trip_rise_frac = 0.9`: the derating ends at the rated current, which by itself
//!   converges to the permitted load x = 1 only asymptotically (the shipped trip level 1 is never
//!   passed by a contained overload: `a_blocked_motor_warns_then_derates_…` in
//!   daemon/hiprehabd/tests/cycle.rs). A trip below 1 makes the sequence warn → derate → trip
//!   happen in finite time. Stricter than shipped, never wider.
//! - a plain PD of the shipped preset's gains (150 V/rad, 8 V·s/rad; fuzzy adaptation off), so
//!   the current that 4.5° against the stop draws (≈ 3.2 A, over the rated 2.3 A) does not
//!   depend on the adaptation, and the error stays below the 5° tracking limit.
//! - `--end-stop 2:0.5`: motor 2's joint cannot pass 0.5°; the test holds pure abduction
//!   β = 5° (θ21 = β, docs/CONVENTIONS.md), so motor 2 pushes 4.5° against the stop.
//!
//! Asserted order: the warning Thermal, then ThermalDerate with `current_limit_a` falling and the
//! measured current within it, then the latched ThermalOverload with every command zero; reset
//! refused while hot, accepted once cooled; the emulator's winding stayed below its insulation
//! limit (the daemon acted first); the journal and both exit summaries report it.

use hiprehab_shm::{fault, fault_names, warning, MotorCommand, State, Telemetry};
use hiprehab_tests::{test_config, Probe, Stack, TrackingJudge, MAX_STALL_RETRIES, PERIOD_NS};
use std::time::{Duration, Instant};

const T: Duration = Duration::from_secs(10);
/// Motor 2 of the right leg: shm slot 1.
const SLOT: usize = 1;

fn names(bits: hiprehab_shm::FaultBits) -> Vec<&'static str> {
    fault_names(bits).collect()
}

fn all_zero(c: &MotorCommand) -> bool {
    c.enable == 0 && c.motors.iter().all(|m| m.voltage_v == 0.0)
}

/// β of the held pose at `t_s` after the start of the ramp: 0 → 5° in 1 s.
fn beta_rad(t_s: f64) -> (f64, f64) {
    let target = 5f64.to_radians();
    if t_s < 1.0 {
        (target * t_s, target)
    } else {
        (target, 0.0)
    }
}

#[test]
fn a_motor_held_against_an_end_stop_warns_derates_then_trips_before_its_winding_overheats() {
    let mut cfg = test_config();
    cfg.thermal.winding_time_constant_s = 2.0;
    cfg.thermal.trip_rise_frac = 0.9;
    cfg.controller.mode = hiprehab_core::controller::ControlMode::Pd;
    cfg.controller.kp0_v_per_rad = 150.0;
    cfg.controller.kd0_v_per_rad_s = 8.0;
    let peak_a = cfg.plant.current_limit_a;
    let rated_a = cfg.plant.rated_current_a;
    let mut s = Stack::new("thermal", cfg);
    let pty = s.start_emulator_pty(&["--end-stop", "2:0.5"]);
    s.start_daemon();
    s.start_motor_io_serial(&pty);
    let mut p = Probe::new(&s, true);
    p.wait_for(T, "serial motor feedback in telemetry", |t| {
        t.counters.feedback_received > 10
    });
    let o = s.cli(&["enable"]);
    assert!(
        o.status.success(),
        "enable refused: {}\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    p.wait_for(T, "Enabled", |t| t.state == State::Enabled as u8);

    let mut retries = 0;
    let mut start = Instant::now();
    let (mut warn_at, mut derate_at, mut trip_at): (Option<u64>, Option<u64>, Option<u64>) =
        (None, None, None);
    let mut prev: Option<Telemetry> = None;
    let mut derated_samples = 0u32;
    let mut limit_at_derate = peak_a;
    let mut peak_current = 0f64;
    let mut judge = TrackingJudge::new(PERIOD_NS, 0.0).detect_only();
    'attempt: while trip_at.is_none() {
        let t_s = start.elapsed().as_secs_f64();
        assert!(
            t_s < 20.0,
            "no ThermalOverload in 20 s; last {:?}",
            p.last.motors[SLOT]
        );
        let (b, rate) = beta_rad(t_s);
        p.send_pose([0.0, b, 0.0], [0.0, rate, 0.0]);
        for t in p.poll_all() {
            judge.observe(&t);
            let m = t.motors[SLOT];
            if !t.fault_bits.is_empty() && !t.fault_bits.intersects(fault::THERMAL_OVERLOAD) {
                // Another fault right after a stall of this machine (FeedbackStale when the
                // feedback came late): as in `Stack::track_sine`, reset, enable and hold again,
                // a bounded number of times. The estimator keeps its state: the next attempt
                // starts warm, and the order is judged again from there.
                assert!(
                    judge.disturbed_at(t.cycle) && retries < MAX_STALL_RETRIES,
                    "cycle {}: faults {:?} instead of ThermalOverload ({}); motor 2 {m:?}\nhiprehabd: {}",
                    t.cycle,
                    names(t.fault_bits),
                    judge.so_far(),
                    s.logs("hiprehabd")
                );
                retries += 1;
                eprintln!("thermal: fault {:?} right after a detected disturbance ({}): reset, enable, hold again", names(t.fault_bits), judge.so_far());
                s.reset_and_enable(&mut p);
                start = Instant::now();
                (warn_at, derate_at, prev, derated_samples, limit_at_derate) =
                    (None, None, None, 0, peak_a);
                judge = TrackingJudge::new(PERIOD_NS, 0.0).detect_only();
                continue 'attempt;
            }
            // After a retry, judge from the end of the ramp: before it the command is below the
            // stall current and the warm winding may still cool.
            let judged = retries == 0 || start.elapsed() > Duration::from_millis(1200);
            if t.fault_bits.is_empty() && !(judged && t.state == State::Enabled as u8) {
                continue;
            }
            if !t.fault_bits.is_empty() {
                assert!(
                    t.fault_bits == fault::THERMAL_OVERLOAD,
                    "cycle {}: faults {:?} (only ThermalOverload expected); motor 2 {m:?}\nhiprehabd: {}",
                    t.cycle,
                    names(t.fault_bits),
                    s.logs("hiprehabd")
                );
                assert_eq!(t.state, State::Fault as u8);
                trip_at = Some(t.cycle);
                assert!(m.i2t_frac >= 1.0, "tripped at i2t_frac {}", m.i2t_frac);
                break;
            }
            peak_current = peak_current.max(m.current_a.abs());
            if t.warning_bits & warning::THERMAL != 0 && warn_at.is_none() {
                warn_at = Some(t.cycle);
            }
            if t.warning_bits & warning::THERMAL_DERATE != 0 {
                if derate_at.is_none() {
                    derate_at = Some(t.cycle);
                    limit_at_derate = m.current_limit_a;
                }
                derated_samples += 1;
                assert!(
                    m.current_limit_a < peak_a && m.current_limit_a >= rated_a,
                    "{m:?}"
                );
                // The measured current (sampled just before this cycle, answering the previous
                // command) stays within the limit the previous command was made with; 0.1 A
                // covers the winding's lag behind a limit falling by ≤ 0.02 A per cycle here.
                if let Some(q) = prev {
                    assert!(
                        m.current_limit_a <= q.motors[SLOT].current_limit_a + 1e-9,
                        "the limit rose while derating: {m:?}"
                    );
                    assert!(
                        m.current_a.abs() <= q.motors[SLOT].current_limit_a + 0.1,
                        "cycle {}: current {} A over the previous limit {} A",
                        t.cycle,
                        m.current_a,
                        q.motors[SLOT].current_limit_a
                    );
                }
            } else {
                assert!(
                    derate_at.is_none(),
                    "cycle {}: derating ended before the trip",
                    t.cycle
                );
            }
            prev = Some(t);
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    let (warn_at, derate_at, trip_at) = (
        warn_at.expect("no Thermal warning"),
        derate_at.expect("no ThermalDerate"),
        trip_at.unwrap(),
    );
    eprintln!("thermal: warning at cycle {warn_at}, derating at {derate_at}, trip at {trip_at}; motor 2 peak current {peak_current:.2} A");
    assert!(
        warn_at <= derate_at && derate_at < trip_at,
        "order: warn {warn_at}, derate {derate_at}, trip {trip_at}"
    );
    assert!(
        peak_current > rated_a,
        "the end stop drew only {peak_current} A"
    );
    assert!(
        derated_samples > 50,
        "derated for {derated_samples} samples only"
    );
    let last_limit = prev.unwrap().motors[SLOT].current_limit_a;
    assert!(
        last_limit < limit_at_derate - 0.5,
        "current_limit_a fell from {limit_at_derate} to {last_limit} A only"
    );

    // Latched: every command zero while the winding cools; reset refused while hot.
    p.take_commands();
    std::thread::sleep(Duration::from_millis(100));
    let cmds = p.take_commands();
    assert!(
        !cmds.is_empty() && cmds.iter().all(all_zero),
        "commands after the trip must be zero"
    );
    let (ok, v) = s.cli_json(&["reset"]);
    assert!(!ok, "reset accepted while hot: {v}");
    assert_eq!(p.state(), Some(State::Fault));
    // Cooling at 0 A from i2t_frac 1 to the reset level 0.5 takes τ·ln 2 = 1.4 s.
    let cooled = Instant::now();
    loop {
        p.send_pose([0.0; 3], [0.0; 3]);
        p.poll();
        if p.last.motors[SLOT].i2t_frac <= s.cfg.thermal.i2t_reset_frac {
            break;
        }
        assert!(
            cooled.elapsed() < T,
            "not cooled: {:?}",
            p.last.motors[SLOT]
        );
        std::thread::sleep(Duration::from_millis(5));
    }
    let (ok, v) = s.cli_json(&["reset"]);
    assert!(ok, "reset refused after cooling: {v}");
    p.wait_for(T, "Disabled", |t| t.state == State::Disabled as u8);
    assert!(
        p.last.motors[SLOT].i2t_frac > 0.3,
        "reset must not reset the estimator: {:?}",
        p.last.motors[SLOT]
    );

    drop(p);
    for (name, st) in s.shutdown() {
        assert!(st.success(), "{name} exited with {st}: {}", s.logs(&name));
    }
    // The daemon's journal names the warning, the derating and the trip.
    let journal = s.logs("hiprehabd");
    for what in [
        "warning on: Thermal",
        "warning on: ThermalDerate",
        "fault latched: ThermalOverload",
    ] {
        assert!(
            journal.contains(what),
            "journal without {what:?}:\n{journal}"
        );
    }
    // Its exit summary: motor 2's largest load reached the trip.
    let summary = format!("{}{}", s.stdout("hiprehabd"), journal);
    let line = summary
        .lines()
        .find(|l| l.starts_with("thermal: largest I²t load"))
        .unwrap_or_else(|| panic!("no thermal line:\n{summary}"));
    let m2: f64 = line
        .split("motor 2 ")
        .nth(1)
        .and_then(|r| r.split(',').next())
        .and_then(|v| v.trim().parse().ok())
        .unwrap_or_else(|| panic!("{line}"));
    assert!(m2 >= 1.0, "{line}");
    // The emulator: its winding model never reached the insulation limit (the daemon acted
    // first) and reported no over-temperature.
    let emu = s.stdout("emulator");
    let line = emu
        .lines()
        .find(|l| l.contains("hottest winding:"))
        .unwrap_or_else(|| panic!("no hottest winding:\n{emu}"));
    let hottest: f64 = line
        .split("motor 2 ")
        .nth(1)
        .and_then(|r| r.split(" °C").next())
        .and_then(|v| v.trim().parse().ok())
        .unwrap_or_else(|| panic!("{line}"));
    eprintln!("emulator: motor 2 winding at most {hottest} °C");
    assert!(hottest > 60.0 && hottest < 155.0, "{line}");
    assert!(line.contains("0 over-temperature trips"), "{line}");
    s.dom.assert_clean();
}
