//! Pub/sub, publisher side: a sine pose setpoint at 100 Hz, as the planner would send it.
//!
//! ```text
//! cargo run -p hiprehab-shm-types --example publish_setpoint -- [seconds=5] [right|left|both] [amplitude_deg=10] [freq_hz=0.5]
//! ```
//! Joins the domain of `$HIPREHAB_IOX2_PREFIX` / `$HIPREHAB_IOX2_ROOT` (defaults otherwise).
//! Only one setpoint publisher may exist: a second instance fails with
//! `ExceedsMaxSupportedPublishers`.

use std::time::{Duration, Instant};

use hiprehab_shm::iceoryx2::prelude::*;
use hiprehab_shm::*;

const RATE_HZ: f64 = 100.0;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let seconds: f64 = args.first().map(|s| s.parse()).transpose()?.unwrap_or(5.0);
    let leg_mask = match args.get(1).map(String::as_str).unwrap_or("right") {
        "right" => LEG_MASK_RIGHT,
        "left" => LEG_MASK_LEFT,
        "both" => LEG_MASK_BOTH,
        other => return Err(format!("leg must be right, left or both, not {other:?}").into()),
    };
    let amplitude_rad = args
        .get(2)
        .map(|s| s.parse::<f64>())
        .transpose()?
        .unwrap_or(10.0)
        .to_radians();
    let freq_hz: f64 = args.get(3).map(|s| s.parse()).transpose()?.unwrap_or(0.5);

    let config = config_from_env()?;
    let node = create_node::<ipc::Service>(
        "publish_setpoint",
        &config,
        SignalHandlingMode::HandleTerminationRequests,
    )?;
    let service = qos::open_setpoint_service(&node)?;
    let publisher = qos::publisher(&service, &qos::POSE_SETPOINT)?;

    let period = Duration::from_secs_f64(1.0 / RATE_HZ);
    let start = Instant::now();
    let mut next = start;
    let mut sequence = 0u64;
    while start.elapsed().as_secs_f64() < seconds && node.wait(Duration::ZERO).is_ok() {
        let t = start.elapsed().as_secs_f64();
        let w = std::f64::consts::TAU * freq_hz;
        // α follows a sine, β a cosine at half the amplitude, γ stays 0.
        let angle = [
            amplitude_rad * (w * t).sin(),
            0.5 * amplitude_rad * (w * t).cos(),
            0.0,
        ];
        let rate = [
            amplitude_rad * w * (w * t).cos(),
            -0.5 * amplitude_rad * w * (w * t).sin(),
            0.0,
        ];

        sequence += 1;
        let mut setpoint = PoseSetpoint::new(sequence, now_ns());
        for leg in active_legs(leg_mask) {
            setpoint.set_leg(leg, angle, rate);
        }
        debug_assert!(setpoint.validate().is_ok());
        // Zero-copy: write straight into the shared-memory sample.
        let sample = publisher.loan_uninit()?.write_payload(setpoint);
        let receivers = sample.send()?;

        if sequence % RATE_HZ as u64 == 1 {
            println!(
                "seq {sequence:>6}  α {:+7.2}°  β {:+7.2}°  → {receivers} subscriber(s)",
                angle[ALPHA].to_degrees(),
                angle[BETA].to_degrees()
            );
        }
        next += period;
        if let Some(d) = next.checked_duration_since(Instant::now()) {
            std::thread::sleep(d);
        }
    }
    println!("sent {sequence} setpoints");
    Ok(())
}
