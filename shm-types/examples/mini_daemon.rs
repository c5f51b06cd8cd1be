//! Request-response server + pub/sub + event, daemon side, in miniature: a 1 kHz loop that
//! takes the newest setpoint, publishes one telemetry sample and a wake-up event per cycle,
//! and answers operator requests. No kinematics or control; a counterpart for the other
//! examples (not the real `hiprehabd`).
//!
//! ```text
//! cargo run -p hiprehab-shm-types --example mini_daemon -- [seconds=30]
//! ```

use std::time::{Duration, Instant};

use hiprehab_shm::iceoryx2::prelude::*;
use hiprehab_shm::*;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let seconds: f64 = std::env::args()
        .nth(1)
        .map(|s| s.parse())
        .transpose()?
        .unwrap_or(30.0);

    let config = config_from_env()?;
    // A predecessor that crashed would still hold the single-writer slots.
    let report = cleanup_dead_nodes::<ipc::Service>(&config)?;
    if report.cleaned > 0 {
        println!("removed stale resources of {} dead node(s)", report.cleaned);
    }
    let node = create_node::<ipc::Service>(
        "mini_daemon",
        &config,
        SignalHandlingMode::HandleTerminationRequests,
    )?;
    let setpoints = qos::subscriber(&qos::open_setpoint_service(&node)?, None)?;
    let telemetry_service = qos::open_telemetry_service(&node)?;
    let telemetry = qos::publisher(&telemetry_service, &qos::TELEMETRY)?;
    let telemetry_event = qos::notifier(&qos::open_telemetry_event(&node)?)?;
    let control = qos::control_server(&qos::open_control_service(&node)?)?;

    let period = Duration::from_millis(1);
    let started = Instant::now();
    let started_ns = now_ns();
    let mut next = started;
    let mut state = State::Disabled;
    let mut t = Telemetry::default();
    println!("mini_daemon running for {seconds} s");
    while started.elapsed().as_secs_f64() < seconds && node.wait(Duration::ZERO).is_ok() {
        let woke_ns = now_ns();
        t.cycle += 1;
        t.counters.cycles += 1;
        t.wake_latency_ns = Instant::now().saturating_duration_since(next).as_nanos() as u64;
        t.timestamp_ns = woke_ns;

        // Newest valid setpoint wins; older buffered ones are only counted.
        while let Some(sample) = setpoints.receive()? {
            let sp: &PoseSetpoint = sample.payload();
            match sp.validate_for(t.leg_mask) {
                Ok(()) => {
                    t.counters.accepted_setpoints += 1;
                    t.setpoint_sequence = sp.sequence;
                    t.setpoint_timestamp_ns = sp.timestamp_ns;
                    for leg in active_legs(sp.leg_mask) {
                        t.legs[leg as usize].pose_ref_rad = sp.legs[leg as usize].angle_rad;
                        t.legs[leg as usize].pose_ref_rate_rad_s = sp.legs[leg as usize].rate_rad_s;
                    }
                }
                Err(_) => t.counters.rejected_setpoints += 1,
            }
        }

        // Operator requests: answer every one, never block.
        while let Some(request) = control.receive()? {
            let mut response = ControlResponse::answering(request.payload());
            match request.payload().validate() {
                Ok(command) => {
                    response.accepted = 1;
                    match command {
                        ControlCommand::Enable if state == State::Disabled => {
                            state = State::Enabled
                        }
                        ControlCommand::Enable => {
                            response.accepted = 0;
                            response.error_code = error_code::INVALID_STATE;
                        }
                        ControlCommand::Disable => state = State::Disabled,
                        ControlCommand::EStop => {
                            state = State::EStop;
                            t.fault_bits |= fault::ESTOP;
                        }
                        ControlCommand::Reset => {
                            state = State::Disabled;
                            t.fault_bits = hiprehab_shm::FaultBits::empty();
                        }
                        ControlCommand::ResetStats => t.counters = Counters::zeroed(),
                        ControlCommand::Status | ControlCommand::Stats => {}
                    }
                    response.set_message(&format!("{command} handled by mini_daemon"));
                }
                Err(e) => {
                    response.error_code = match e {
                        ValidationError::ProtocolMismatch { .. } => error_code::PROTOCOL_MISMATCH,
                        _ => error_code::UNKNOWN_COMMAND,
                    };
                    response.set_message(&e.to_string());
                }
            }
            response.state = state.as_u8();
            response.fault_bits = t.fault_bits;
            response.cycle = t.cycle;
            response.uptime_ns = woke_ns - started_ns;
            response.leg_mask = t.leg_mask;
            response.counters = t.counters;
            request.send_copy(response)?;
        }

        t.state = state.as_u8();
        t.compute_ns = now_ns() - woke_ns;
        telemetry.loan_uninit()?.write_payload(t).send()?;
        telemetry_event.notify()?;

        next += period;
        match next.checked_duration_since(Instant::now()) {
            Some(d) => std::thread::sleep(d),
            None => {
                t.counters.deadline_misses += 1;
                next = Instant::now();
            }
        }
    }
    println!("mini_daemon done after {} cycles", t.cycle);
    Ok(())
}
