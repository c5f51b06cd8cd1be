//! A minimal external planner that depends only on the protocol crate `hiprehab-shm-types`:
//! what a third-party planner has to do to drive hiprehabd (docs/SETPOINT_API.md).
//!
//! A slow flexion sine, 10°·sin(2π·0.25·t) on α for 3 cycles, about the pose the robot is at,
//! with 2 s minimum-jerk amplitude ramps, at 200 Hz:
//!
//! 1. join the domain of `$HIPREHAB_IOX2_PREFIX` / `$HIPREHAB_IOX2_ROOT` ([`config_from_env`]),
//!    open the services through [`qos`] (identical QoS, or opening fails), create the single
//!    setpoint publisher (a second one is refused);
//! 2. wait (≤ 30 s) until telemetry says `Enabled`;
//! 3. take the daemon's reference `pose_ref_rad` of every leg as the centre (the first setpoint
//!    must be within `limits.setpoint_jump_deg` of it), continue the sequence after
//!    `setpoint_sequence` (the daemon rejects numbers it has already seen);
//! 4. publish on an absolute time grid; SIGINT/SIGTERM (via the node) ramps the amplitude down
//!    smoothly in 1.5 s; leaving `Enabled` stops at once.
//!
//! ```text
//! cargo run -p hiprehab-planner --example external_planner
//! ```

use std::f64::consts::TAU;
use std::time::{Duration, Instant};

use hiprehab_shm::codes::join_names;
use hiprehab_shm::iceoryx2::prelude::*;
use hiprehab_shm::*;

const RATE_HZ: f64 = 200.0;
const AMPLITUDE_DEG: f64 = 10.0;
const FREQUENCY_HZ: f64 = 0.25;
const CYCLES: f64 = 3.0;
const RAMP_S: f64 = 2.0;
const STOP_S: f64 = 1.5;
const WAIT_ENABLED_S: f64 = 30.0;
/// Keep |centre α| + amplitude well inside the default ±35° range of motion.
const MAX_EXCURSION_DEG: f64 = 30.0;

/// s(x) = 10x³ − 15x⁴ + 6x⁵ and its first two derivatives.
fn min_jerk(x: f64) -> (f64, f64, f64) {
    let x = x.clamp(0.0, 1.0);
    (x * x * x * (10.0 - 15.0 * x + 6.0 * x * x), 30.0 * x * x * (1.0 - x) * (1.0 - x), 60.0 * x * (1.0 - 3.0 * x + 2.0 * x * x))
}

/// Amplitude envelope 0 → 1 → 0 with min-jerk ramps: value, d/dt, d²/dt².
fn envelope(t: f64) -> (f64, f64, f64) {
    let body = CYCLES / FREQUENCY_HZ;
    if t <= 0.0 || t >= 2.0 * RAMP_S + body {
        (0.0, 0.0, 0.0)
    } else if t < RAMP_S {
        let (s, ds, dds) = min_jerk(t / RAMP_S);
        (s, ds / RAMP_S, dds / (RAMP_S * RAMP_S))
    } else if t <= RAMP_S + body {
        (1.0, 0.0, 0.0)
    } else {
        let (s, ds, dds) = min_jerk((t - RAMP_S - body) / RAMP_S);
        (1.0 - s, -ds / RAMP_S, -dds / (RAMP_S * RAMP_S))
    }
}

/// Quintic from (e0, e0', e0'') to (0, 0, 0) over `t_stop` s: value and d/dt at `tau`.
fn stop_envelope(e0: (f64, f64, f64), tau: f64, t_stop: f64) -> (f64, f64) {
    let x = (tau / t_stop).clamp(0.0, 1.0);
    let (x2, x3, x4, x5) = (x * x, x * x * x, x.powi(4), x.powi(5));
    let h0 = 1.0 - 10.0 * x3 + 15.0 * x4 - 6.0 * x5;
    let h1 = x - 6.0 * x3 + 8.0 * x4 - 3.0 * x5;
    let h2 = 0.5 * x2 - 1.5 * x3 + 1.5 * x4 - 0.5 * x5;
    let d0 = -30.0 * x2 + 60.0 * x3 - 30.0 * x4;
    let d1 = 1.0 - 18.0 * x2 + 32.0 * x3 - 15.0 * x4;
    let d2 = x - 4.5 * x2 + 6.0 * x3 - 2.5 * x4;
    let (e, de, dde) = e0;
    let v = e * h0 + de * t_stop * h1 + dde * t_stop * t_stop * h2;
    let dv = (e * d0 + de * t_stop * d1 + dde * t_stop * t_stop * d2) / t_stop;
    (v, dv)
}

fn main() {
    if let Err(e) = run() {
        eprintln!("external_planner: error: {e}");
        std::process::exit(1);
    }
}

fn run() -> Result<(), Box<dyn std::error::Error>> {
    let config = config_from_env()?;
    let node = create_node::<ipc::Service>("external_planner", &config, SignalHandlingMode::HandleTerminationRequests)?;
    let telemetry = qos::subscriber(&qos::open_telemetry_service(&node)?, Some(16))?;
    let service = qos::open_setpoint_service(&node)?;
    let publisher = qos::publisher(&service, &qos::POSE_SETPOINT).map_err(|e| format!("{e} (another planner is already publishing setpoints?)"))?;

    // Wait for Enabled.
    let start = Instant::now();
    let mut latest: Option<Telemetry> = None;
    loop {
        while let Some(s) = telemetry.receive()? {
            latest = Some(*s.payload());
        }
        if latest.is_some_and(|t| t.state() == Some(State::Enabled)) {
            break;
        }
        if node.wait(Duration::from_millis(10)).is_err() {
            return Err("interrupted while waiting for Enabled (nothing was published)".into());
        }
        if start.elapsed().as_secs_f64() > WAIT_ENABLED_S {
            let why = latest.map(|t| format!("state {:?}, faults {}", t.state(), join_names(t.fault_names()))).unwrap_or_else(|| "no telemetry".into());
            return Err(format!("hiprehabd not Enabled ({why})").into());
        }
    }
    let tel = latest.expect("seen");
    let leg_mask = tel.leg_mask;
    let mut centre = [[0.0f64; 3]; MAX_LEGS];
    for leg in active_legs(leg_mask) {
        centre[leg as usize] = tel.legs[leg as usize].pose_ref_rad;
        let alpha_deg = centre[leg as usize][ALPHA].to_degrees();
        if alpha_deg.abs() + AMPLITUDE_DEG > MAX_EXCURSION_DEG {
            return Err(format!("leg {leg} is at α = {alpha_deg:.1}°: a ±{AMPLITUDE_DEG}° sine about it would exceed ±{MAX_EXCURSION_DEG}°; move nearer neutral first").into());
        }
    }
    let mut sequence = tel.setpoint_sequence;
    println!("streaming {AMPLITUDE_DEG}° flexion at {FREQUENCY_HZ} Hz, {CYCLES} cycles, {RAMP_S} s ramps, {RATE_HZ} Hz, legs 0x{leg_mask:02x}, from sequence {}", sequence + 1);

    let amplitude = AMPLITUDE_DEG.to_radians();
    let w = TAU * FREQUENCY_HZ;
    let duration = 2.0 * RAMP_S + CYCLES / FREQUENCY_HZ;
    let period = Duration::from_secs_f64(1.0 / RATE_HZ);
    let t0 = Instant::now() + period;
    let mut k: u64 = 0;
    let mut stopping: Option<(f64, (f64, f64, f64))> = None; // (t when the stop began, envelope then)
    loop {
        // Absolute grid: slot k at t0 + k·period; a late wake-up skips slots, never bursts.
        let due = t0 + period.mul_f64(k as f64);
        if let Some(d) = due.checked_duration_since(Instant::now()) {
            std::thread::sleep(d);
        } else {
            k = (Instant::now().duration_since(t0).as_secs_f64() * RATE_HZ) as u64;
        }
        let t = k as f64 / RATE_HZ;
        k += 1;

        while let Some(s) = telemetry.receive()? {
            let t: &Telemetry = s.payload();
            if t.state() != Some(State::Enabled) {
                return Err(format!("hiprehabd left Enabled: state {:?}, faults {}", t.state(), join_names(t.fault_names())).into());
            }
        }
        if stopping.is_none() && node.wait(Duration::ZERO).is_err() {
            println!("termination requested: ramping down over {STOP_S} s");
            stopping = Some((t, envelope(t)));
        }
        let (e, de, finished) = match stopping {
            None => {
                let (e, de, _) = envelope(t);
                (e, de, t >= duration)
            }
            Some((t_stop, e0)) => {
                let (e, de) = stop_envelope(e0, t - t_stop, STOP_S);
                (e, de, t - t_stop >= STOP_S)
            }
        };
        let (s, c) = (w * t).sin_cos();
        let alpha = e * amplitude * s; // offset from the centre
        let alpha_rate = de * amplitude * s + e * amplitude * w * c;

        sequence += 1;
        let mut sp = PoseSetpoint::new(sequence, monotonic_now_ns());
        for leg in active_legs(leg_mask) {
            let c = centre[leg as usize];
            sp.set_leg(leg, [c[ALPHA] + alpha, c[BETA], c[GAMMA]], [alpha_rate, 0.0, 0.0]);
        }
        publisher.loan_uninit()?.write_payload(sp).send()?;
        if finished {
            println!("done: last sequence {sequence}");
            return Ok(());
        }
    }
}
