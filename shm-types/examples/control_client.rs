//! Request-response, client side: one operator command, as the CLI sends it.
//!
//! ```text
//! cargo run -p hiprehab-shm-types --example control_client -- [status|enable|disable|estop|reset|stats|reset_stats] [timeout_ms=500]
//! ```

use std::time::{Duration, Instant};

use hiprehab_shm::codes::join_names;
use hiprehab_shm::iceoryx2::prelude::*;
use hiprehab_shm::*;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let command: ControlCommand = std::env::args()
        .nth(1)
        .as_deref()
        .unwrap_or("status")
        .parse()?;
    let timeout = Duration::from_millis(
        std::env::args()
            .nth(2)
            .map(|s| s.parse())
            .transpose()?
            .unwrap_or(500),
    );

    let config = config_from_env()?;
    let node = create_node::<ipc::Service>(
        "control_client",
        &config,
        SignalHandlingMode::HandleTerminationRequests,
    )?;
    let service = qos::open_control_service(&node)?;
    let client = qos::control_client(&service)?;

    let request_id = now_ns(); // any unique number
    let pending = client.send_copy(ControlRequest::new(request_id, command))?;
    let start = Instant::now();
    loop {
        if let Some(response) = pending.receive()? {
            let r: &ControlResponse = response.payload();
            println!(
                "{command}: {} (error {}) state {} faults {} cycle {} uptime {:.1} s protocol v{}",
                if r.is_accepted() {
                    "accepted"
                } else {
                    "refused"
                },
                error_code::name(r.error_code),
                r.state().map(State::as_str).unwrap_or("?"),
                join_names(r.fault_names()),
                r.cycle,
                r.uptime_ns as f64 * 1e-9,
                r.protocol_version,
            );
            if !r.message().is_empty() {
                println!("  {}", r.message());
            }
            if command == ControlCommand::Stats {
                for (name, s) in [
                    ("wake", &r.wake_latency),
                    ("compute", &r.compute),
                    ("round trip", &r.round_trip),
                ] {
                    println!(
                        "  {name:<10} n={} p50={} p99={} p99.9={} p99.99={} max={} ns",
                        s.count, s.p50_ns, s.p99_ns, s.p999_ns, s.p9999_ns, s.max_ns
                    );
                }
            }
            return Ok(());
        }
        if start.elapsed() > timeout {
            return Err(format!(
                "no answer within {timeout:?} (is hiprehabd running in this domain?)"
            )
            .into());
        }
        std::thread::sleep(Duration::from_millis(1));
    }
}
