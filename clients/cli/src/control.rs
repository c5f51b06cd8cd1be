//! Operator commands over iceoryx2 request-response: status, enable, disable, estop, reset, stats.

use anyhow::{bail, Context, Result};
use hiprehab_shm::iceoryx2::prelude::*;
use hiprehab_shm::{qos, ControlCommand, ControlRequest, ControlResponse, LatencyStats, State};
use serde_json::json;
use std::time::{Duration, Instant};

/// Send one request to the daemon and wait up to `timeout` for its answer.
pub fn request(command: ControlCommand, timeout: Duration) -> Result<ControlResponse> {
    let iox = hiprehab_shm::config_from_env()?;
    let name = format!("hiprehab-cli-{}", std::process::id());
    let node = hiprehab_shm::create_node::<ipc::Service>(&name, &iox, SignalHandlingMode::Disabled)?;
    let service = qos::open_control_service(&node).context("opening the control service")?;
    if service.dynamic_config().number_of_servers() == 0 {
        bail!("hiprehabd is not running (no control server on {}; iceoryx2 prefix {:?})",
            hiprehab_shm::SERVICE_CONTROL, std::env::var(hiprehab_shm::ENV_PREFIX).unwrap_or_default());
    }
    let client = qos::control_client(&service)?;
    let id = std::process::id() as u64 ^ (hiprehab_shm::monotonic_now_ns() << 20);
    let pending = client
        .send_copy(ControlRequest::new(id, command))
        .map_err(|e| anyhow::anyhow!("sending the request: {e:?}"))?;
    let start = Instant::now();
    loop {
        if let Some(r) = pending.receive().map_err(|e| anyhow::anyhow!("receiving the answer: {e:?}"))? {
            let resp = *r.payload();
            if resp.request_id == id {
                return Ok(resp);
            }
        }
        if start.elapsed() > timeout {
            bail!("hiprehabd did not answer within {} ms", timeout.as_millis());
        }
        std::thread::sleep(Duration::from_millis(1));
    }
}

fn stats_json(s: &LatencyStats) -> serde_json::Value {
    json!({"count": s.count, "p50_ns": s.p50_ns, "p99_ns": s.p99_ns, "p999_ns": s.p999_ns, "p9999_ns": s.p9999_ns, "max_ns": s.max_ns})
}

/// Run an operator command and print the answer. Refusals exit non-zero.
pub fn run(command: ControlCommand, as_json: bool) -> Result<()> {
    let r = request(command, Duration::from_secs(2))?;
    let state = State::from_u8(r.state).map(|s| s.as_str()).unwrap_or("unknown");
    let faults: Vec<&str> = r.fault_names().collect();
    let c = &r.counters;
    if as_json {
        let mut v = json!({
            "command": command.as_str(),
            "accepted": r.is_accepted(),
            "error_code": r.error_code,
            "error": hiprehab_shm::error_code::name(r.error_code),
            "message": r.message(),
            "state": state,
            "faults": faults,
            "fault_bits": r.fault_bits,
            "cycle": r.cycle,
            "uptime_s": r.uptime_ns as f64 * 1e-9,
            "protocol_version": r.protocol_version,
            "counters": {
                "cycles": c.cycles, "deadline_misses": c.deadline_misses, "overruns": c.overruns,
                "rejected_setpoints": c.rejected_setpoints, "accepted_setpoints": c.accepted_setpoints,
                "stale_feedback": c.stale_feedback, "feedback_received": c.feedback_received,
                "fault_events": c.fault_events,
            },
        });
        if command == ControlCommand::Stats {
            v["wake_latency"] = stats_json(&r.wake_latency);
            v["compute"] = stats_json(&r.compute);
            v["round_trip"] = stats_json(&r.round_trip);
        }
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        let verdict = if r.is_accepted() { "ok" } else { "REFUSED" };
        println!("{} {verdict}: state {state}, faults: {}", command.as_str(), if faults.is_empty() { "none".into() } else { faults.join(", ") });
        if !r.message().is_empty() {
            println!("  {}", r.message());
        }
        println!(
            "  cycle {}  uptime {:.1} s  deadline misses {}  overruns {}  setpoints accepted {} rejected {}  feedback {} (stale/bad {})  fault events {}",
            r.cycle, r.uptime_ns as f64 * 1e-9, c.deadline_misses, c.overruns, c.accepted_setpoints, c.rejected_setpoints,
            c.feedback_received, c.stale_feedback, c.fault_events
        );
        if command == ControlCommand::Stats {
            println!("  {:<11} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9}", "µs", "count", "p50", "p99", "p99.9", "p99.99", "max");
            for (n, s) in [("wake", r.wake_latency), ("compute", r.compute), ("round trip", r.round_trip)] {
                let us = |x: u64| x as f64 / 1000.0;
                println!("  {:<11} {:>9} {:>9.1} {:>9.1} {:>9.1} {:>9.1} {:>9.1}", n, s.count, us(s.p50_ns), us(s.p99_ns), us(s.p999_ns), us(s.p9999_ns), us(s.max_ns));
            }
        }
    }
    if !r.is_accepted() {
        bail!("{} refused: {}", command.as_str(), r.message());
    }
    Ok(())
}
