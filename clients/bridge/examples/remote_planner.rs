//! A remote planner over Zenoh (docs/BRIDGE.md §3): the pattern for a planner on another
//! computer, and the far end of `tests/tests/bridge_zenoh.rs`.
//!
//! It connects to a bridge, waits for telemetry, and streams a slow sine about one axis,
//! `amp/2·(1 − cos 2πft)` from the daemon's reference at that moment (so it starts at rest, where
//! the robot is), at `--rate-hz` on an absolute grid (a missed slot is skipped, never caught up),
//! as [`SetpointMsg`]s; after a stall longer than 0.8 × `--hold-s` it waits for the daemon's
//! reference to come to rest and starts the sine again from there (the re-entry rule of
//! docs/SETPOINT_API.md §7, simplified: `hiprehab-planner` re-approaches the paused point). With `--malformed` and `--burst N` it instead sends a set of malformed
//! messages and then N well-formed ones at the reference, back to back (the rate limit's test);
//! with `--listen-only` it sends nothing. At the end it prints one JSON line: what it sent, its
//! own send-period jitter, the telemetry it received (rate, decode errors), whether the
//! setpoint key had a subscriber, and the bridge's stats (`<prefix>/bridge/stats`) before and
//! after.
//!
//! ```text
//! cargo run -p hiprehab-bridge --example remote_planner -- --connect tcp/192.168.1.10:7447 \
//!     --rate-hz 100 --duration-s 4 --amp-deg 5 --freq-hz 0.5
//! ```

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Context, Result};
use clap::Parser;
use hdrhistogram::Histogram;
use hiprehab_bridge::zenoh_link::{Keys, SetpointMsg};
use hiprehab_shm::{PoseSetpoint, Telemetry, LEG_RIGHT};
use zenoh::qos::CongestionControl;
use zenoh::Wait;

/// A remote planner over Zenoh.
#[derive(Parser, Debug)]
struct Args {
    /// The bridge's Zenoh endpoint(s), `tcp/<address>:<port>`.
    #[arg(long, required = true)]
    connect: Vec<String>,
    /// The bridge's `zenoh.key_prefix`.
    #[arg(long, default_value = "hiprehab")]
    prefix: String,
    /// Setpoints per second.
    #[arg(long, default_value_t = 100.0)]
    rate_hz: f64,
    /// How long to stream (or listen), s.
    #[arg(long, default_value_t = 4.0)]
    duration_s: f64,
    /// Sine amplitude (peak to peak), degrees.
    #[arg(long, default_value_t = 5.0)]
    amp_deg: f64,
    /// Sine frequency, Hz.
    #[arg(long, default_value_t = 0.5)]
    freq_hz: f64,
    /// Axis of the sine: 0 α, 1 β, 2 γ.
    #[arg(long, default_value_t = 0)]
    axis: usize,
    /// How long to wait for the first telemetry sample, s.
    #[arg(long, default_value_t = 20.0)]
    wait_s: f64,
    /// Send the malformed messages instead of the sine.
    #[arg(long)]
    malformed: bool,
    /// Send this many well-formed setpoints back to back instead of the sine.
    #[arg(long, default_value_t = 0)]
    burst: u64,
    /// The daemon's `daemon.setpoint_hold_s`: a stall of 0.8 × this ends the stream (re-entry).
    #[arg(long, default_value_t = 0.1)]
    hold_s: f64,
    /// Send nothing; only receive telemetry for `--duration-s`.
    #[arg(long)]
    listen_only: bool,
}

/// A gap between two setpoints above this fraction of the hold may have ended the stream at
/// the daemon (docs/SETPOINT_API.md §7, as `hiprehab-planner`).
const STALL_FRACTION_OF_HOLD: f64 = 0.8;
/// Silence beyond the hold before re-entering, s.
const REENTRY_MARGIN_S: f64 = 0.02;
/// The reference is at rest below this rate, deg/s.
const REST_RATE_DEG_S: f64 = 0.5;

/// Telemetry received, from the subscriber's callback.
#[derive(Default)]
struct Received {
    count: u64,
    decode_errors: u64,
    first: Option<Instant>,
    last_at: Option<Instant>,
    last: Option<Telemetry>,
}

/// The messages `--malformed` sends: each is refused by the bridge's decoder.
fn malformed() -> Vec<String> {
    let leg = r#"{"angle_rad":[0,0,0],"rate_rad_s":[0,0,0]}"#;
    vec![
        format!(r#"{{"leg_mask":1,"legs":[{leg}],"sequence":1,"sent_ns":1,"speed":9}}"#),
        r#"{"leg_mask":1,"legs":[{"angle_rad":[0,0],"rate_rad_s":[0,0,0]}],"sequence":2,"sent_ns":1}"#.into(),
        r#"{"leg_mask":1,"legs":[{"angle_rad":[1e999,0,0],"rate_rad_s":[0,0,0]}],"sequence":3,"sent_ns":1}"#.into(),
        r#"{"leg_mask":1,"legs":[{"angle_rad":["NaN",0,0],"rate_rad_s":[0,0,0]}],"sequence":4,"sent_ns":1}"#.into(),
        format!(r#"{{"leg_mask":3,"legs":[{leg}],"sequence":5,"sent_ns":1}}"#),
        "angle 0.1".into(),
    ]
}

/// After a stall: wait until the daemon's stream is surely stale (its setpoint older than the
/// hold plus a margin, on the daemon's own clock) and its reference at rest; that pose.
fn wait_for_rest(received: &Mutex<Received>, hold_s: f64) -> Result<[f64; 3]> {
    let start = Instant::now();
    loop {
        if let Some(t) = received.lock().expect("lock").last {
            let age_s = t.timestamp_ns.saturating_sub(t.setpoint_timestamp_ns) as f64 * 1e-9;
            let leg = &t.legs[LEG_RIGHT as usize];
            if age_s > hold_s + REENTRY_MARGIN_S
                && leg
                    .pose_ref_rate_rad_s
                    .iter()
                    .all(|v| v.to_degrees().abs() < REST_RATE_DEG_S)
            {
                return Ok(leg.pose_ref_rad);
            }
        }
        if start.elapsed() > Duration::from_secs(5) {
            bail!("the reference did not come to rest within 5 s of a stall");
        }
        std::thread::sleep(Duration::from_millis(5));
    }
}

fn figures(h: &Histogram<u64>) -> serde_json::Value {
    serde_json::json!({
        "count": h.len(),
        "p50": h.value_at_quantile(0.5),
        "p99": h.value_at_quantile(0.99),
        "max": h.max(),
    })
}

async fn bridge_stats(session: &zenoh::Session, keys: &Keys) -> serde_json::Value {
    let Ok(replies) = session
        .get(&keys.stats)
        .timeout(Duration::from_secs(3))
        .await
    else {
        return serde_json::Value::Null;
    };
    while let Ok(reply) = replies.recv_async().await {
        if let Ok(sample) = reply.result() {
            if let Ok(v) = serde_json::from_slice(&sample.payload().to_bytes()) {
                return v;
            }
        }
    }
    serde_json::Value::Null
}

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() -> Result<()> {
    let args = Args::parse();
    if !(args.rate_hz > 0.0 && args.rate_hz <= 10_000.0) {
        bail!("--rate-hz {}: above 0, at most 10000", args.rate_hz);
    }
    let keys = Keys::new(&args.prefix);
    let mut config = zenoh::Config::default();
    for (key, value) in [
        ("mode", "\"peer\"".to_string()),
        ("connect/endpoints", serde_json::to_string(&args.connect)?),
        ("scouting/multicast/enabled", "false".into()),
    ] {
        config
            .insert_json5(key, &value)
            .map_err(|e| anyhow!("zenoh setting {key}: {e}"))?;
    }
    let session = zenoh::open(config)
        .await
        .map_err(|e| anyhow!("opening the Zenoh session: {e}"))?;

    let received = Arc::new(Mutex::new(Received::default()));
    let _telemetry = {
        let received = received.clone();
        session
            .declare_subscriber(&keys.telemetry)
            .callback(move |sample| {
                let at = Instant::now();
                let t = hiprehab_log::record::decode_json(&sample.payload().to_bytes());
                let mut r = received.lock().expect("lock");
                match t {
                    Ok(t) => {
                        r.count += 1;
                        r.first.get_or_insert(at);
                        r.last_at = Some(at);
                        r.last = Some(t);
                    }
                    Err(_) => r.decode_errors += 1,
                }
            })
            .await
            .map_err(|e| anyhow!("subscribing to {}: {e}", keys.telemetry))?
    };
    let publisher = session
        .declare_publisher(keys.setpoint.clone())
        // streaming, a late setpoint is worth less than the next one: dropped under congestion;
        // the malformed and burst messages must all arrive to test the bridge's limits
        .congestion_control(if args.malformed || args.burst > 0 {
            CongestionControl::Block
        } else {
            CongestionControl::Drop
        })
        .express(true)
        .await
        .map_err(|e| anyhow!("declaring {}: {e}", keys.setpoint))?;

    let start = Instant::now();
    let reference = loop {
        if let Some(t) = received.lock().expect("lock").last {
            break t.legs[LEG_RIGHT as usize].pose_ref_rad;
        }
        if start.elapsed().as_secs_f64() > args.wait_s {
            bail!(
                "no telemetry on {} within {} s (is the bridge at {:?} running with \"telemetry\" allowed?)",
                keys.telemetry,
                args.wait_s,
                args.connect
            );
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    };
    // the subscriber declarations arrive with the connection, before the first data
    let setpoint_matched = publisher
        .matching_status()
        .await
        .map_err(|e| anyhow!("matching status: {e}"))?
        .matching();
    let stats_before = bridge_stats(&session, &keys).await;
    let since = {
        let mut r = received.lock().expect("lock");
        r.count = 0;
        r.first = None;
        Instant::now()
    };

    let mut burst_s = 0.0;
    let (sent, skipped, reentries, jitter) = if args.listen_only {
        tokio::time::sleep(Duration::from_secs_f64(args.duration_s)).await;
        (0, 0, 0, Histogram::<u64>::new(3)?)
    } else if args.malformed || args.burst > 0 {
        let mut sent = 0;
        if args.malformed {
            for m in malformed() {
                publisher.put(m).await.map_err(|e| anyhow!("put: {e}"))?;
                sent += 1;
            }
        }
        let sp = PoseSetpoint::new(0, 0).with_leg(LEG_RIGHT, reference, [0.0; 3]);
        let burst_start = Instant::now();
        for seq in 1..=args.burst {
            let m = SetpointMsg::from_pose(&sp, seq, hiprehab_shm::now_ns());
            publisher
                .put(serde_json::to_vec(&m)?)
                .await
                .map_err(|e| anyhow!("put: {e}"))?;
            sent += 1;
        }
        burst_s = burst_start.elapsed().as_secs_f64();
        (sent, 0, 0, Histogram::<u64>::new(3)?)
    } else {
        let a = args.amp_deg.to_radians() / 2.0;
        let (w, axis, period) = (
            2.0 * std::f64::consts::PI * args.freq_hz,
            args.axis.min(2),
            Duration::from_secs_f64(1.0 / args.rate_hz),
        );
        let duration = Duration::from_secs_f64(args.duration_s);
        // a plain thread paces the stream: the async runtime's timers are not that fine
        let hold_s = args.hold_s;
        let received = received.clone();
        std::thread::spawn(move || -> Result<(u64, u64, u64, Histogram<u64>)> {
            let mut jitter = Histogram::<u64>::new_with_bounds(1, 60_000_000_000, 3)?;
            let (t0, mut next, mut prev) = (Instant::now(), Instant::now(), None::<Instant>);
            let (mut seq, mut skipped, mut reentries) = (0u64, 0u64, 0u64);
            let (mut base, mut start) = (reference, Instant::now());
            while t0.elapsed() < duration {
                let now = Instant::now();
                if let Some(p) = prev {
                    let gap = now.duration_since(p);
                    let d = gap.as_nanos() as i128 - period.as_nanos() as i128;
                    jitter.saturating_record(d.unsigned_abs() as u64);
                    if gap.as_secs_f64() > STALL_FRACTION_OF_HOLD * hold_s {
                        // stalled: the daemon's stream may be over, and resuming on the sine
                        // would be refused; start it again from where the reference rests
                        base = wait_for_rest(&received, hold_s)?;
                        (start, next, prev) = (Instant::now(), Instant::now(), None);
                        reentries += 1;
                        continue;
                    }
                }
                prev = Some(now);
                let t = start.elapsed().as_secs_f64();
                let (mut angle, mut rate) = (base, [0.0; 3]);
                angle[axis] += a * (1.0 - (w * t).cos());
                rate[axis] = a * w * (w * t).sin();
                seq += 1;
                let sp = PoseSetpoint::new(0, 0).with_leg(LEG_RIGHT, angle, rate);
                let m = SetpointMsg::from_pose(&sp, seq, hiprehab_shm::now_ns());
                publisher
                    .put(serde_json::to_vec(&m)?)
                    .wait()
                    .map_err(|e| anyhow!("put: {e}"))?;
                next += period;
                let now = Instant::now();
                // late: the missed slots are skipped, never caught up
                while next < now {
                    next += period;
                    skipped += 1;
                }
                std::thread::sleep(next - now);
            }
            Ok((seq, skipped, reentries, jitter))
        })
        .join()
        .map_err(|_| anyhow!("the sending thread panicked"))?
        .context("streaming")?
    };
    // what was sent has arrived and been counted before the stats are asked for
    tokio::time::sleep(Duration::from_millis(300)).await;
    let stats_after = bridge_stats(&session, &keys).await;
    let (count, decode_errors, rate_hz) = {
        let r = received.lock().expect("lock");
        let rate = match (r.first, r.last_at) {
            (Some(a), Some(b)) if r.count > 1 && b > a => {
                (r.count - 1) as f64 / b.duration_since(a).as_secs_f64()
            }
            _ => 0.0,
        };
        (r.count, r.decode_errors, rate)
    };
    let report = serde_json::json!({
        "sent": sent,
        "skipped_slots": skipped,
        "reentries": reentries,
        "burst_s": burst_s,
        "send_period_jitter_ns": figures(&jitter),
        "elapsed_s": since.elapsed().as_secs_f64(),
        "telemetry": { "received": count, "rate_hz": rate_hz, "decode_errors": decode_errors },
        "setpoint_matched": setpoint_matched,
        "stats_before": stats_before,
        "stats_after": stats_after,
    });
    println!("{report}");
    session
        .close()
        .await
        .map_err(|e| anyhow!("closing the session: {e}"))?;
    Ok(())
}
