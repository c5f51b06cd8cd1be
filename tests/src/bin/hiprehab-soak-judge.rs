//! The soak's verdict on the faults of one logger run (bench/soak.sh, BENCHMARKS.md §7).
//!
//! ```text
//! hiprehab-soak-judge --config FILE --witness CYCLICTEST_OUT --summary LOGGER_SUMMARY_JSON
//!                     [--expect-fault] [--tsv FILE]
//! ```
//!
//! Every fault the daemon latched in the logger run (the `fault_events` of the logger's JSON
//! summary `<session>.summary.json` whose `new_faults` is not empty; their `t_s` counts from the
//! summary's `t0_ns`, the CLOCK_MONOTONIC wake-up time of the run's first sample) is *explained*
//! only if
//! 1. it is a timing fault: `DeadlineMiss`, `FeedbackStale`, `MotorIoDead`, or `MotorFault` whose
//!    drive reports (`motor_fault_events`) in the second before it are all
//!    `CommandTimeout`/`CommTimeout` (a drive that stopped itself, or did not answer, for want of
//!    a command in time), and
//! 2. the host demonstrably stalled at that moment: the independent witness — cyclictest, one
//!    SCHED_FIFO 99 thread per CPU on an absolute 1-period grid of CLOCK_MONOTONIC, `--spike` at
//!    one period — woke later than one period ([`tracking::is_late_wake`]) in a stall whose
//!    recovery window holds the fault ([`tracking::within_stall_window`]: from the stall's start
//!    to [`tracking::RECOVERY_CYCLES`] periods after the late wake-up; the rule of the stack
//!    tests).
//!
//! Anything else is unexplained: another fault, a fault the logger found already latched (its
//! onset unrecorded), a witness that did not run to its end or at another period, a summary whose
//! event lists were truncated. Each fault is printed with its evidence (stall length, CPU, time
//! relative to the fault) and, with `--tsv`, appended as one line `verdict t_mono_s cycle faults
//! stall_ms cpu stall_end_rel_ms stalls_in_window reason`. Exit 0: no unexplained fault (and, with
//! `--expect-fault`, at least one fault); 1: otherwise; 2: bad input.
//!
//! [`tracking::is_late_wake`]: hiprehab_tests::tracking::is_late_wake
//! [`tracking::within_stall_window`]: hiprehab_tests::tracking::within_stall_window
//! [`tracking::RECOVERY_CYCLES`]: hiprehab_tests::tracking::RECOVERY_CYCLES

use std::io::Write as _;
use std::path::PathBuf;

use hiprehab_shm::{motor_fault, MotorFaultBits};
use hiprehab_tests::tracking::{is_late_wake, within_stall_window, RECOVERY_CYCLES};
use serde_json::Value;

/// The faults a stall of the host can cause on its own (the watchdogs of the daemon's loop).
const TIMING_FAULTS: &[&str] = &["DeadlineMiss", "FeedbackStale", "MotorIoDead"];
/// Drive reports of a stall: stopped for want of a command, or no answer in time.
const TIMING_MOTOR_BITS: MotorFaultBits =
    motor_fault::COMMAND_TIMEOUT.union(motor_fault::COMM_TIMEOUT);
/// How far before a `MotorFault` the drives' reports are looked at, ns (the daemon latches it
/// at the first report; the lookback also covers reports a few cycles earlier).
const MOTOR_REPORT_LOOKBACK_NS: u64 = 1_000_000_000;
/// The logger lists at most this many events of each kind (hiprehab_log::analysis::MAX_LISTED).
const LOGGER_MAX_LISTED: usize = 10_000;

#[derive(Debug, Clone, Copy, PartialEq)]
struct Stall {
    cpu: u32,
    start_ns: u64,
    end_ns: u64,
}

impl Stall {
    fn ms(&self) -> f64 {
        (self.end_ns - self.start_ns) as f64 / 1e6
    }
}

/// What the witness saw.
#[derive(Debug)]
struct Witness {
    /// Wake-ups later than one period.
    stalls: Vec<Stall>,
    /// Threads that reported at the end (one per CPU).
    threads: usize,
    /// Spikes cyclictest counted (`spikes = N`), also those beyond its `--spike-nodes` records.
    spikes_counted: usize,
    /// Spike records printed.
    spikes_listed: usize,
}

/// cyclictest's output (`-q`, printed when it ends): one `T: N (<tid>) P:99 I:<interval µs> C:…
/// Max: …` line per thread (thread N on CPU N with `-S`), then `T: N Spike: <µs>: TS:
/// <CLOCK_MONOTONIC µs of the late wake-up>` per recorded spike and `spikes = N`.
fn parse_witness(text: &str, period_ns: u64) -> Result<Witness, String> {
    let mut stalls = Vec::new();
    let (mut threads, mut listed, mut counted) = (0usize, 0usize, None);
    let nums = |l: &str| -> Vec<u64> {
        l.split(|c: char| !c.is_ascii_digit())
            .filter(|s| !s.is_empty())
            .map(|s| s.parse().unwrap_or(u64::MAX))
            .collect()
    };
    for line in text.lines() {
        let l = line.trim();
        if let Some(rest) = l.strip_prefix("spikes =") {
            counted = Some(
                rest.trim()
                    .parse::<usize>()
                    .map_err(|e| format!("{l:?}: {e}"))?,
            );
        } else if l.starts_with("T:") && l.contains("Spike:") {
            let [cpu, lat_us, ts_us] = nums(l)[..] else {
                return Err(format!("unreadable spike line {l:?}"));
            };
            listed += 1;
            let (lat_ns, end_ns) = (lat_us.saturating_mul(1000), ts_us.saturating_mul(1000));
            if is_late_wake(lat_ns, period_ns) {
                let cpu = u32::try_from(cpu).map_err(|_| format!("unreadable spike line {l:?}"))?;
                stalls.push(Stall {
                    cpu,
                    start_ns: end_ns.saturating_sub(lat_ns),
                    end_ns,
                });
            }
        } else if l.starts_with("T:") && l.contains("Max:") {
            let interval_us = l
                .split_whitespace()
                .find_map(|w| w.strip_prefix("I:"))
                .and_then(|v| v.parse::<u64>().ok())
                .ok_or_else(|| format!("no interval in {l:?}"))?;
            if interval_us * 1000 != period_ns {
                return Err(format!(
                    "the witness ran at {interval_us} µs, not at the control period {} µs (cyclictest -i, -d 0)",
                    period_ns / 1000
                ));
            }
            threads += 1;
        }
    }
    let counted =
        counted.ok_or("no \"spikes =\" line: cyclictest did not run with --spike to its end")?;
    if threads == 0 {
        return Err("no per-thread summary: cyclictest did not run to its end".into());
    }
    Ok(Witness {
        stalls,
        threads,
        spikes_counted: counted,
        spikes_listed: listed,
    })
}

/// The verdict on one fault event.
#[derive(Debug)]
struct Verdict {
    t_ns: u64,
    cycle: u64,
    faults: String,
    /// The longest stall whose window holds the fault.
    best: Option<Stall>,
    in_window: usize,
    /// `None`: explained.
    unexplained: Option<String>,
}

fn field_u64(v: &Value, key: &str, what: &str) -> Result<u64, String> {
    v[key]
        .as_u64()
        .ok_or_else(|| format!("{what} has no integer {key:?}"))
}

fn field_t_ns(v: &Value, t0_ns: u64, what: &str) -> Result<u64, String> {
    let t_s = v["t_s"]
        .as_f64()
        .filter(|t| t.is_finite() && *t >= 0.0)
        .ok_or_else(|| format!("{what} has no t_s ≥ 0"))?;
    Ok(t0_ns + (t_s * 1e9).round() as u64)
}

/// Judges every new fault of a logger summary (the JSON the logger writes) against the witness
/// (`Err`: the witness's output proves nothing, so no fault is explained).
fn judge(
    summary: &Value,
    witness: &Result<Witness, String>,
    period_ns: u64,
) -> Result<Vec<Verdict>, String> {
    let no_stalls = Vec::new();
    let stalls = witness.as_ref().map_or(&no_stalls, |w| &w.stalls);
    let t0_ns = field_u64(summary, "t0_ns", "the summary")?;
    let events = summary["fault_events"]
        .as_array()
        .ok_or("the summary has no fault_events list")?;
    let motor_events = summary["motor_fault_events"]
        .as_array()
        .ok_or("the summary has no motor_fault_events list")?;
    let onsets = field_u64(summary, "motor_fault_onsets", "the summary")?;
    let events_truncated = events.len() >= LOGGER_MAX_LISTED;
    let motor_truncated = onsets as usize > motor_events.len();
    let mut motor = Vec::with_capacity(motor_events.len());
    for m in motor_events {
        let bits = u32::try_from(field_u64(m, "bits", "a motor_fault_event")?)
            .map_err(|_| "motor fault bits beyond u32")?;
        motor.push((
            field_t_ns(m, t0_ns, "a motor_fault_event")?,
            MotorFaultBits::from_bits_retain(bits),
        ));
    }
    let mut out = Vec::new();
    for ev in events {
        let new: Vec<&str> = ev["new_faults"]
            .as_array()
            .ok_or("a fault_event has no new_faults list")?
            .iter()
            .map(|v| v.as_str().ok_or("a new_faults entry is not a name"))
            .collect::<Result<_, _>>()?;
        if new.is_empty() {
            continue; // a state change or a reset: nothing latched
        }
        let t_ns = field_t_ns(ev, t0_ns, "a fault_event")?;
        let cycle = field_u64(ev, "cycle", "a fault_event")?;
        // 1. a timing fault?
        let mut not_timing: Vec<String> = Vec::new();
        for f in &new {
            if TIMING_FAULTS.contains(f) {
                continue;
            }
            if *f == "MotorFault" {
                let reports: Vec<MotorFaultBits> = motor
                    .iter()
                    .filter(|(t, _)| {
                        (t_ns.saturating_sub(MOTOR_REPORT_LOOKBACK_NS)..=t_ns).contains(t)
                    })
                    .map(|(_, b)| *b)
                    .collect();
                if motor_truncated {
                    not_timing.push(format!(
                        "MotorFault, but the summary lists only {} of {onsets} drive reports",
                        motor.len()
                    ));
                } else if reports.is_empty()
                    || reports
                        .iter()
                        .any(|b| b.is_empty() || !b.difference(TIMING_MOTOR_BITS).is_empty())
                {
                    not_timing.push(format!(
                        "MotorFault with drive reports {:?} in the second before it (only CommandTimeout/CommTimeout is a stall's)",
                        reports.iter().map(|b| motor_fault::names(*b).collect::<Vec<_>>().join("|")).collect::<Vec<_>>()
                    ));
                }
            } else {
                not_timing.push(format!("{f} is not a timing fault"));
            }
        }
        // 2. a stall at that moment?
        let window: Vec<&Stall> = stalls
            .iter()
            .filter(|s| within_stall_window(s.start_ns, s.end_ns, t_ns, period_ns))
            .collect();
        let best = window
            .iter()
            .copied()
            .copied()
            .max_by(|a, b| a.ms().total_cmp(&b.ms()));
        let unexplained = if ev["from_state"].is_null() {
            Some("already latched when the logger started: its onset was not recorded".to_owned())
        } else if events_truncated {
            Some(format!(
                "the summary lists only the first {LOGGER_MAX_LISTED} fault events"
            ))
        } else if !not_timing.is_empty() {
            Some(not_timing.join("; "))
        } else if let Err(e) = witness {
            Some(format!("the witness: {e}"))
        } else if best.is_none() {
            Some(format!(
                "no stall > {:.1} ms witnessed from its start to {RECOVERY_CYCLES} periods after its end holds it",
                period_ns as f64 / 1e6
            ))
        } else {
            None
        };
        out.push(Verdict {
            t_ns,
            cycle,
            faults: new.join("|"),
            best,
            in_window: window.len(),
            unexplained,
        });
    }
    Ok(out)
}

struct Args {
    config: PathBuf,
    witness: PathBuf,
    summary: PathBuf,
    expect_fault: bool,
    tsv: Option<PathBuf>,
}

fn parse_args() -> Result<Args, String> {
    let mut it = std::env::args().skip(1);
    let (mut config, mut witness, mut summary, mut expect_fault, mut tsv) =
        (None, None, None, false, None);
    while let Some(a) = it.next() {
        let mut val = || it.next().ok_or_else(|| format!("{a} needs a value"));
        match a.as_str() {
            "--config" => config = Some(PathBuf::from(val()?)),
            "--witness" => witness = Some(PathBuf::from(val()?)),
            "--summary" => summary = Some(PathBuf::from(val()?)),
            "--expect-fault" => expect_fault = true,
            "--tsv" => tsv = Some(PathBuf::from(val()?)),
            "-h" | "--help" => return Err(String::new()),
            _ => return Err(format!("unknown argument {a}")),
        }
    }
    Ok(Args {
        config: config.ok_or("--config is required")?,
        witness: witness.ok_or("--witness is required")?,
        summary: summary.ok_or("--summary is required")?,
        expect_fault,
        tsv,
    })
}

fn main() {
    let args = match parse_args() {
        Ok(a) => a,
        Err(e) => {
            eprintln!(
                "{}usage: hiprehab-soak-judge --config FILE --witness CYCLICTEST_OUT --summary LOGGER_SUMMARY_JSON [--expect-fault] [--tsv FILE]",
                if e.is_empty() { String::new() } else { format!("hiprehab-soak-judge: {e}\n") }
            );
            std::process::exit(2);
        }
    };
    let bad = |what: String| -> ! {
        eprintln!("hiprehab-soak-judge: {what}");
        std::process::exit(2)
    };
    let cfg = hiprehab_core::config::Config::load(&args.config)
        .unwrap_or_else(|e| bad(format!("{}: {e}", args.config.display())));
    let period_ns = cfg.robot.period_ns();
    // a witness that could not run (cyclictest needs SCHED_FIFO) matters only if there is a fault
    let w = std::fs::read_to_string(&args.witness)
        .map_err(|e| e.to_string())
        .and_then(|text| parse_witness(&text, period_ns))
        .map_err(|e| format!("{}: {e}", args.witness.display()));
    let summary: Value = serde_json::from_str(
        &std::fs::read_to_string(&args.summary)
            .unwrap_or_else(|e| bad(format!("{}: {e}", args.summary.display()))),
    )
    .unwrap_or_else(|e| bad(format!("{}: {e}", args.summary.display())));
    let verdicts = judge(&summary, &w, period_ns)
        .unwrap_or_else(|e| bad(format!("{}: {e}", args.summary.display())));

    match &w {
        Ok(w) => println!(
            "judge: witness cyclictest on {} CPU(s): {} stall(s) > {:.1} ms (longest {:.1} ms){}",
            w.threads,
            w.stalls.len(),
            period_ns as f64 / 1e6,
            w.stalls.iter().map(Stall::ms).fold(0.0, f64::max),
            if w.spikes_counted > w.spikes_listed {
                format!(
                    ", {} of {} spikes recorded (--spike-nodes): later stalls unrecorded",
                    w.spikes_listed, w.spikes_counted
                )
            } else {
                String::new()
            }
        ),
        Err(e) => println!("judge: no witness: {e}"),
    }
    let mut tsv_lines = Vec::new();
    let explained = verdicts.iter().filter(|v| v.unexplained.is_none()).count();
    let unexplained = verdicts.len() - explained;
    for v in &verdicts {
        let t_s = v.t_ns as f64 / 1e9;
        let (stall_ms, cpu, rel_ms) = v.best.map_or((0.0, -1i64, 0.0), |s| {
            (
                s.ms(),
                i64::from(s.cpu),
                (s.end_ns as f64 - v.t_ns as f64) / 1e6,
            )
        });
        match &v.unexplained {
            None => println!(
                "judge: explained   {} at CLOCK_MONOTONIC {t_s:.3} s (cycle {}): a {stall_ms:.1} ms stall on CPU {cpu} ended {:.1} ms {} it ({} stall(s) in the window)",
                v.faults,
                v.cycle,
                rel_ms.abs(),
                if rel_ms < 0.0 { "before" } else { "after" },
                v.in_window
            ),
            Some(r) => println!(
                "judge: UNEXPLAINED {} at CLOCK_MONOTONIC {t_s:.3} s (cycle {}): {r}{}",
                v.faults,
                v.cycle,
                v.best.map(|s| format!(" (a {:.1} ms stall on CPU {} ended {rel_ms:+.1} ms from it)", s.ms(), s.cpu)).unwrap_or_default()
            ),
        }
        tsv_lines.push(format!(
            "{}\t{t_s:.6}\t{}\t{}\t{stall_ms:.3}\t{cpu}\t{rel_ms:.3}\t{}\t{}",
            if v.unexplained.is_none() {
                "explained"
            } else {
                "unexplained"
            },
            v.cycle,
            v.faults,
            v.in_window,
            v.unexplained.as_deref().unwrap_or("stall in the window")
        ));
    }
    if verdicts.is_empty() {
        println!("judge: no fault in {}", args.summary.display());
    }
    if args.expect_fault && verdicts.is_empty() {
        println!("judge: UNEXPLAINED: the session failed or the daemon left Enabled, but the telemetry shows no latched fault");
    }
    if let Some(p) = &args.tsv {
        let mut f = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(p)
            .unwrap_or_else(|e| bad(format!("{}: {e}", p.display())));
        for l in &tsv_lines {
            writeln!(f, "{l}").unwrap_or_else(|e| bad(format!("{}: {e}", p.display())));
        }
    }
    let ok = unexplained == 0 && (!args.expect_fault || explained > 0);
    std::process::exit(if ok { 0 } else { 1 });
}

#[cfg(test)]
mod tests {
    use super::*;
    use hiprehab_log::analysis::{Analyzer, AnalyzerConfig};
    use hiprehab_log::summary::Summary;
    use hiprehab_shm::{fault, FaultBits, State, Telemetry};

    const P: u64 = 1_000_000;
    /// cyclictest 2.5's output as the soak runs it (`-m -S -d 0 -p 99 -i 1000 -q --spike=1000`),
    /// stopped with SIGINT: three stalls, one a spike not beyond the period.
    const WITNESS: &str = "# /dev/cpu_dma_latency set to 0us
T: 0 ( 9216) P:99 I:1000 C:   2932 Min:      9 Act:   25 Avg:   25 Max:    8888
T: 1 ( 9217) P:99 I:1000 C:   2931 Min:     10 Act:   24 Avg:   30 Max:    5215

T: 0 Spike:    1750: TS:    281789826
T: 1 Spike:    5215: TS:    282989852
T: 0 Spike:    8888: TS:    282989963
T: 1 Spike:    1000: TS:    283089835
spikes = 4

";

    /// A logger summary as the logger writes it: the logger's own analyser and summary type over
    /// telemetry samples on CLOCK_MONOTONIC, one per period from `t0_ns`, with `faults` latched
    /// from cycle `at` on and the given drive reports (cycle, bits) on motor 0.
    fn summary(
        t0_ns: u64,
        n: u64,
        at: u64,
        faults: FaultBits,
        motor: &[(u64, MotorFaultBits)],
    ) -> Value {
        let mut a = Analyzer::new(AnalyzerConfig::default(), vec![]);
        for c in 0..n {
            let mut t = Telemetry {
                cycle: 1000 + c,
                timestamp_ns: t0_ns + c * P,
                leg_mask: 1,
                motor_count: 3,
                state: if c >= at {
                    State::Fault as u8
                } else {
                    State::Enabled as u8
                },
                fault_bits: if c >= at { faults } else { FaultBits::empty() },
                ..Default::default()
            };
            t.motors[0].fault = motor
                .iter()
                .filter(|(mc, _)| *mc <= c)
                .map(|(_, b)| *b)
                .next_back()
                .unwrap_or(MotorFaultBits::empty());
            a.push(&t);
        }
        let (analysis, _) = a.finish(None);
        serde_json::to_value(Summary {
            logger: None,
            files: vec![],
            analysis,
        })
        .unwrap()
    }

    fn witness() -> Result<Witness, String> {
        parse_witness(WITNESS, P)
    }

    #[test]
    fn the_witness_output_is_read_and_only_late_wakes_are_stalls() {
        let w = witness().unwrap();
        assert_eq!(
            (w.stalls.len(), w.threads, w.spikes_counted, w.spikes_listed),
            (3, 2, 4, 4)
        );
        assert_eq!(
            w.stalls[1],
            Stall {
                cpu: 1,
                start_ns: 282_984_637_000,
                end_ns: 282_989_852_000
            }
        );
        // a witness killed before its end proves nothing
        assert!(parse_witness("T: 1 Spike:    1400: TS:  14721493237\n", P).is_err());
        assert!(parse_witness(&WITNESS.replace("spikes = 4", ""), P).is_err());
        // one at another period does not witness this one's stalls
        assert!(parse_witness(&WITNESS.replace("I:1000", "I:1500"), P)
            .unwrap_err()
            .contains("1500"));
        assert!(parse_witness(WITNESS, 2 * P).is_err());
    }

    #[test]
    fn a_timing_fault_inside_a_stall_window_is_explained() {
        // the 8.9 ms stall on CPU 0 ended at 282.989963 s; the DeadlineMiss latched 3 ms after it
        let t0 = 282_000_000_000;
        let s = summary(t0, 2000, 993, fault::DEADLINE_MISS, &[]);
        assert_eq!(s["t0_ns"].as_u64(), Some(t0), "the logger's t = 0");
        let v = judge(&s, &witness(), P).unwrap();
        assert_eq!(v.len(), 1, "{v:?}");
        assert!(v[0].unexplained.is_none(), "{v:?}");
        assert_eq!(
            (v[0].t_ns, v[0].cycle, v[0].faults.as_str()),
            (t0 + 993 * P, 1993, "DeadlineMiss")
        );
        assert_eq!(v[0].best.unwrap().cpu, 0, "the longest stall in the window");
        assert_eq!(v[0].in_window, 2);
    }

    #[test]
    fn a_timing_fault_outside_every_window_is_unexplained() {
        // 150 ms after the last stall's end: beyond its 100-period recovery window
        let t0 = 283_000_000_000;
        let v = judge(
            &summary(
                t0,
                300,
                140,
                fault::FEEDBACK_STALE | fault::MOTOR_IO_DEAD,
                &[],
            ),
            &witness(),
            P,
        )
        .unwrap();
        assert_eq!(v.len(), 1);
        assert!(
            v[0].unexplained.as_deref().unwrap().contains("no stall"),
            "{v:?}"
        );
        assert_eq!(v[0].faults, "FeedbackStale|MotorIoDead");
    }

    #[test]
    fn only_timing_faults_are_explained_by_a_stall() {
        let t0 = 282_000_000_000;
        let v = judge(
            &summary(
                t0,
                2000,
                993,
                fault::TRACKING_ERROR | fault::DEADLINE_MISS,
                &[],
            ),
            &witness(),
            P,
        )
        .unwrap();
        assert!(
            v[0].unexplained
                .as_deref()
                .unwrap()
                .contains("TrackingError is not a timing fault"),
            "{v:?}"
        );
        // a MotorFault is a stall's only if every drive report before it says so
        let timeout = motor_fault::COMMAND_TIMEOUT;
        let v = judge(
            &summary(t0, 2000, 993, fault::MOTOR_FAULT, &[(990, timeout)]),
            &witness(),
            P,
        )
        .unwrap();
        assert!(v[0].unexplained.is_none(), "{v:?}");
        let v = judge(
            &summary(
                t0,
                2000,
                993,
                fault::MOTOR_FAULT,
                &[(990, timeout | motor_fault::OVERCURRENT)],
            ),
            &witness(),
            P,
        )
        .unwrap();
        assert!(
            v[0].unexplained.as_deref().unwrap().contains("Overcurrent"),
            "{v:?}"
        );
        let v = judge(
            &summary(t0, 2000, 993, fault::MOTOR_FAULT, &[]),
            &witness(),
            P,
        )
        .unwrap();
        assert!(
            v[0].unexplained.is_some(),
            "a MotorFault without a drive report: {v:?}"
        );
    }

    #[test]
    fn a_fault_latched_before_the_logger_started_is_unexplained_and_a_reset_is_no_fault() {
        let t0 = 282_980_000_000;
        let v = judge(
            &summary(t0, 100, 0, fault::DEADLINE_MISS, &[]),
            &witness(),
            P,
        )
        .unwrap();
        assert!(
            v[0].unexplained
                .as_deref()
                .unwrap()
                .contains("already latched"),
            "{v:?}"
        );
        // no fault at all: nothing to judge
        assert!(judge(
            &summary(t0, 100, 200, FaultBits::empty(), &[]),
            &witness(),
            P
        )
        .unwrap()
        .is_empty());
    }

    #[test]
    fn without_a_witness_nothing_is_explained() {
        let s = summary(282_000_000_000, 2000, 993, fault::DEADLINE_MISS, &[]);
        let v = judge(
            &s,
            &Err("cyclictest: Unable to change scheduling policy".into()),
            P,
        )
        .unwrap();
        assert!(
            v[0].unexplained
                .as_deref()
                .unwrap()
                .contains("the witness: cyclictest"),
            "{v:?}"
        );
        // and a run without a fault needs none
        assert!(judge(
            &summary(1, 10, 20, FaultBits::empty(), &[]),
            &Err(String::new()),
            P
        )
        .unwrap()
        .is_empty());
    }

    #[test]
    fn a_summary_without_the_fields_is_bad_input() {
        let mut s = summary(1, 10, 20, FaultBits::empty(), &[]);
        s.as_object_mut().unwrap().remove("t0_ns");
        assert!(judge(&s, &witness(), P).unwrap_err().contains("t0_ns"));
    }
}
