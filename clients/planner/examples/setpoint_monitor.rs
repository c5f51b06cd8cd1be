//! A Rust subscriber on `hiprehab/pose_setpoint` that prints and checks what any planner (this
//! crate's, the external example, the Python planner) publishes. Depends only on shm-types.
//!
//! ```text
//! cargo run -p hiprehab-planner --example setpoint_monitor -- [--seconds S] [--idle-s S] [--every N] [--json]
//! ```
//!
//! Joins the domain of `$HIPREHAB_IOX2_PREFIX` / `$HIPREHAB_IOX2_ROOT`. Runs until `--seconds`
//! (default 60) pass, or `--idle-s` (default 1) pass without a sample after the first one.
//! Prints every `--every`-th sample (default 100; 0 = none), then one summary line; with
//! `--json` the summary is one JSON object. Exit code 0 if at least one sample arrived and every
//! sample was valid (`PoseSetpoint::validate`), with sequence numbers and timestamps strictly
//! increasing; 1 otherwise.

use std::time::{Duration, Instant};

use hiprehab_shm::iceoryx2::prelude::*;
use hiprehab_shm::*;

struct Args {
    seconds: f64,
    idle_s: f64,
    every: u64,
    json: bool,
}

fn parse_args() -> Result<Args, String> {
    let mut a = Args {
        seconds: 60.0,
        idle_s: 1.0,
        every: 100,
        json: false,
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let mut num = |name: &str| -> Result<f64, String> {
            let v = it.next().ok_or(format!("{name} needs a value"))?;
            v.parse::<f64>()
                .ok()
                .filter(|x| x.is_finite() && *x >= 0.0)
                .ok_or(format!("{name} {v:?}: not a number ≥ 0"))
        };
        match flag.as_str() {
            "--seconds" => a.seconds = num("--seconds")?,
            "--idle-s" => a.idle_s = num("--idle-s")?,
            "--every" => a.every = num("--every")? as u64,
            "--json" => a.json = true,
            other => {
                return Err(format!(
                    "unknown argument {other:?} (--seconds S, --idle-s S, --every N, --json)"
                ))
            }
        }
    }
    Ok(a)
}

fn main() {
    let args = match parse_args() {
        Ok(a) => a,
        Err(e) => {
            eprintln!("setpoint_monitor: {e}");
            std::process::exit(2);
        }
    };
    match monitor(&args) {
        Ok(true) => {}
        Ok(false) => std::process::exit(1),
        Err(e) => {
            eprintln!("setpoint_monitor: error: {e}");
            std::process::exit(1);
        }
    }
}

fn monitor(args: &Args) -> Result<bool, Box<dyn std::error::Error>> {
    let config = config_from_env()?;
    let node = create_node::<ipc::Service>(
        "setpoint_monitor",
        &config,
        SignalHandlingMode::HandleTerminationRequests,
    )?;
    let service = qos::open_setpoint_service(&node)?;
    let subscriber = qos::subscriber(&service, None)?;
    // The caller may start the publisher once this line is printed.
    eprintln!(
        "setpoint_monitor: subscribed to {SERVICE_POSE_SETPOINT} (prefix {:?})",
        config.global.prefix.to_string()
    );

    let start = Instant::now();
    let mut last_rx: Option<Instant> = None;
    let (mut received, mut gaps, mut invalid, mut non_increasing_seq, mut non_increasing_ts) =
        (0u64, 0u64, 0u64, 0u64, 0u64);
    let (mut first_seq, mut last_seq, mut last_ts) = (0u64, 0u64, 0u64);
    let mut leg_masks = 0u8;
    let mut max_abs_deg = [0.0f64; 3];
    let mut max_abs_rate_deg_s = [0.0f64; 3];
    let mut last: Option<PoseSetpoint> = None;
    while start.elapsed().as_secs_f64() < args.seconds && node.wait(Duration::ZERO).is_ok() {
        if let Some(t) = last_rx {
            if t.elapsed().as_secs_f64() > args.idle_s {
                break;
            }
        }
        let mut got = false;
        while let Some(sample) = subscriber.receive()? {
            got = true;
            let sp: PoseSetpoint = *sample.payload();
            received += 1;
            if received == 1 {
                first_seq = sp.sequence;
            } else {
                if sp.sequence <= last_seq {
                    non_increasing_seq += 1;
                } else {
                    gaps += sp.sequence - last_seq - 1;
                }
                if sp.timestamp_ns <= last_ts {
                    non_increasing_ts += 1;
                }
            }
            if sp.validate().is_err() {
                invalid += 1;
            }
            last_seq = sp.sequence;
            last_ts = sp.timestamp_ns;
            leg_masks |= sp.leg_mask;
            for leg in active_legs(sp.leg_mask & LEG_MASK_BOTH) {
                let l = &sp.legs[leg as usize];
                for k in 0..3 {
                    max_abs_deg[k] = max_abs_deg[k].max(l.angle_rad[k].to_degrees().abs());
                    max_abs_rate_deg_s[k] =
                        max_abs_rate_deg_s[k].max(l.rate_rad_s[k].to_degrees().abs());
                }
            }
            if args.every > 0 && (received - 1) % args.every == 0 {
                let mut line = format!(
                    "seq {:>7}  t {:>16} ns  mask 0x{:02x}",
                    sp.sequence, sp.timestamp_ns, sp.leg_mask
                );
                for leg in active_legs(sp.leg_mask & LEG_MASK_BOTH) {
                    let l = &sp.legs[leg as usize];
                    let d = l.angle_rad.map(f64::to_degrees);
                    let r = l.rate_rad_s.map(f64::to_degrees);
                    let name = if leg == LEG_RIGHT { "right" } else { "left" };
                    line.push_str(&format!("  {name} α {:+8.3}° β {:+8.3}° γ {:+8.3}° (rate {:+8.2} {:+8.2} {:+8.2} °/s)", d[0], d[1], d[2], r[0], r[1], r[2]));
                }
                println!("{line}");
            }
            last = Some(sp);
        }
        if got {
            last_rx = Some(Instant::now());
        } else {
            std::thread::sleep(Duration::from_micros(200));
        }
    }
    let ok = received > 0 && invalid == 0 && non_increasing_seq == 0 && non_increasing_ts == 0;
    let last_pose_deg = last.map(|s| {
        let leg = active_legs(s.leg_mask & LEG_MASK_BOTH)
            .next()
            .unwrap_or(LEG_RIGHT);
        s.legs[leg as usize].angle_rad.map(f64::to_degrees)
    });
    let last_rate_deg_s = last.map(|s| {
        let leg = active_legs(s.leg_mask & LEG_MASK_BOTH)
            .next()
            .unwrap_or(LEG_RIGHT);
        s.legs[leg as usize].rate_rad_s.map(f64::to_degrees)
    });
    if args.json {
        let f = |v: [f64; 3]| format!("[{}, {}, {}]", v[0], v[1], v[2]);
        println!(
            "{{\"ok\": {ok}, \"received\": {received}, \"first_sequence\": {first_seq}, \"last_sequence\": {last_seq}, \"gaps\": {gaps}, \"non_increasing_sequence\": {non_increasing_seq}, \"non_increasing_timestamp\": {non_increasing_ts}, \"invalid\": {invalid}, \"leg_mask\": {leg_masks}, \"max_abs_deg\": {}, \"max_abs_rate_deg_s\": {}, \"last_pose_deg\": {}, \"last_rate_deg_s\": {}}}",
            f(max_abs_deg),
            f(max_abs_rate_deg_s),
            last_pose_deg.map(f).unwrap_or_else(|| "null".into()),
            last_rate_deg_s.map(f).unwrap_or_else(|| "null".into()),
        );
    } else {
        println!(
            "summary: {} — received {received}, sequence {first_seq}..={last_seq} ({gaps} lost), non-increasing sequence {non_increasing_seq}, timestamp {non_increasing_ts}, invalid {invalid}, leg mask 0x{leg_masks:02x}, max |α β γ| {:.3}° {:.3}° {:.3}°, max |rate| {:.2} {:.2} {:.2} °/s",
            if ok { "OK" } else { "FAILED" },
            max_abs_deg[0],
            max_abs_deg[1],
            max_abs_deg[2],
            max_abs_rate_deg_s[0],
            max_abs_rate_deg_s[1],
            max_abs_rate_deg_s[2],
        );
    }
    Ok(ok)
}
