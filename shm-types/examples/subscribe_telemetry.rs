//! Pub/sub + event, subscriber side: wakes on the telemetry event, drains every telemetry
//! sample, detects gaps and prints a summary ten times a second, as a logger would.
//!
//! ```text
//! cargo run -p hiprehab-shm-types --example subscribe_telemetry -- [seconds=10]
//! ```

use std::time::{Duration, Instant};

use hiprehab_shm::codes::join_names;
use hiprehab_shm::iceoryx2::prelude::*;
use hiprehab_shm::*;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let seconds: f64 = std::env::args()
        .nth(1)
        .map(|s| s.parse())
        .transpose()?
        .unwrap_or(10.0);

    let config = config_from_env()?;
    let node = create_node::<ipc::Service>(
        "subscribe_telemetry",
        &config,
        SignalHandlingMode::HandleTerminationRequests,
    )?;
    let telemetry = qos::open_telemetry_service(&node)?;
    let subscriber = qos::subscriber(&telemetry, None)?; // the full 512-sample logger buffer
    let event = qos::open_telemetry_event(&node)?;
    let listener = qos::listener(&event)?;

    let start = Instant::now();
    let mut last_print = Instant::now();
    let (mut received, mut lost, mut last_cycle) = (0u64, 0u64, None::<u64>);
    while start.elapsed().as_secs_f64() < seconds && node.wait(Duration::ZERO).is_ok() {
        // Block until the daemon notifies (or 100 ms pass), then take everything buffered.
        listener.timed_wait(|_event| {}, Duration::from_millis(100))?;
        while let Some(sample) = subscriber.receive()? {
            let t: &Telemetry = sample.payload();
            if let Some(prev) = last_cycle {
                lost += t.cycle.saturating_sub(prev + 1);
            }
            last_cycle = Some(t.cycle);
            received += 1;

            if last_print.elapsed() >= Duration::from_millis(100) {
                last_print = Instant::now();
                let m = &t.motors[0];
                println!(
                    "cycle {:>8} {:>8} faults {:<20} e0 {:+.4} rad  u0 {:+6.2} V  wake {:>6} ns  rt {:>7} ns",
                    t.cycle,
                    t.state().map(State::as_str).unwrap_or("?"),
                    join_names(t.fault_names()),
                    m.e_rad,
                    m.u_v,
                    t.wake_latency_ns,
                    t.round_trip_ns,
                );
            }
        }
    }
    println!("received {received} telemetry samples, {lost} lost");
    Ok(())
}
