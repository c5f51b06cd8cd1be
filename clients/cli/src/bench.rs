//! `hiprehab bench`: the 1 kHz loop's wake-up latency against cyclictest's, interleaved on the
//! same CPU, priority and period, with the loop Enabled and moving.
//!
//! Each round runs cyclictest alone (`-m -p <daemon.priority> -a <daemon.cpu> -i <period>`, the
//! floor) and then `hiprehab demo` (the whole stack on the emulator, the session moving the
//! robot); the daemon's figures are its telemetry's `wake_latency_ns` of the cycles that were
//! Enabled with a moving reference, read back from the demo's MCAP log. Rounds alternate so a
//! host whose noise changes from minute to minute (this one's does) affects both alike; the
//! pooled figures and their ratios (loop / cyclictest) go to `bench.json` and `bench.md`.
//! Nothing here asserts a time: the command reports, BENCHMARKS.md quotes it.

use anyhow::{bail, Context, Result};
use hdrhistogram::Histogram;
use hiprehab_core::config::Config;
use hiprehab_log::plot::{parse_cyclictest, CyclictestHist};
use hiprehab_shm::{State, Telemetry};
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

/// What `hiprehab bench` runs.
#[derive(Debug, Clone)]
pub struct BenchOptions {
    /// The config every process of the demo reads (its `[daemon]` cpu/priority and the period
    /// are cyclictest's too).
    pub config: PathBuf,
    /// The planner session of each loop round (`None`: the demo's built-in one).
    pub session: Option<PathBuf>,
    /// Rounds (each: cyclictest, then the loop).
    pub rounds: u32,
    /// cyclictest's duration per round, s.
    pub cyclictest_s: u32,
    /// Output directory.
    pub out: PathBuf,
    /// The demo's motor side (`serial` or `sim`).
    pub backend: String,
}

/// A wake-up latency distribution's figures, µs.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Figures {
    /// Wake-ups measured.
    pub samples: u64,
    /// Percentiles and maximum, µs.
    pub p50_us: f64,
    pub p99_us: f64,
    pub p999_us: f64,
    pub max_us: f64,
    /// Wake-ups one period or more late.
    pub late: u64,
}

impl Figures {
    fn of(h: &Histogram<u64>, period_ns: u64) -> Self {
        let us = |ns: u64| ns as f64 / 1e3;
        Self {
            samples: h.len(),
            p50_us: us(h.value_at_quantile(0.5)),
            p99_us: us(h.value_at_quantile(0.99)),
            p999_us: us(h.value_at_quantile(0.999)),
            max_us: us(h.max()),
            late: h.count_between(period_ns, u64::MAX),
        }
    }

    /// Late wake-ups per 10 000.
    pub fn late_per_10k(&self) -> f64 {
        if self.samples == 0 {
            0.0
        } else {
            self.late as f64 * 1e4 / self.samples as f64
        }
    }
}

/// One round's, or the pooled, comparison.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Comparison {
    /// cyclictest's wake-ups.
    pub cyclictest: Figures,
    /// The daemon's wake-ups, Enabled and moving.
    pub hiprehabd: Figures,
    /// hiprehabd / cyclictest, per figure (p50, p99, p99.9, max, late per 10 000).
    pub ratio: [f64; 5],
}

impl Comparison {
    fn new(ct: &Histogram<u64>, loop_h: &Histogram<u64>, period_ns: u64) -> Self {
        let (c, d) = (Figures::of(ct, period_ns), Figures::of(loop_h, period_ns));
        let r = |a: f64, b: f64| if b > 0.0 { a / b } else { f64::NAN };
        Self {
            cyclictest: c,
            hiprehabd: d,
            ratio: [
                r(d.p50_us, c.p50_us),
                r(d.p99_us, c.p99_us),
                r(d.p999_us, c.p999_us),
                r(d.max_us, c.max_us),
                r(d.late_per_10k(), c.late_per_10k()),
            ],
        }
    }
}

/// `bench.json`.
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    /// The CPU, priority and period both ran at.
    pub cpu: usize,
    pub priority: u8,
    pub period_ns: u64,
    /// Per round, in order.
    pub rounds: Vec<Comparison>,
    /// Every round pooled.
    pub pooled: Comparison,
}

fn histogram() -> Histogram<u64> {
    Histogram::new_with_bounds(1, 60_000_000_000, 3).expect("valid bounds")
}

/// A cycle that counts for the loop's figures: Enabled, with a moving reference on a configured
/// leg (the daemon's work is then the whole path: IK, the controllers, FK, the checks).
pub fn enabled_and_moving(t: &Telemetry) -> bool {
    t.state == State::Enabled as u8
        && t.legs.iter().enumerate().any(|(leg, l)| {
            t.leg_mask & (1 << leg) != 0 && l.pose_ref_rate_rad_s.iter().any(|r| r.abs() > 1e-4)
        })
}

/// The loop's wake-up latencies of `samples` (the Enabled and moving cycles), ns.
pub fn loop_histogram<'a>(samples: impl IntoIterator<Item = &'a Telemetry>) -> Histogram<u64> {
    let mut h = histogram();
    for t in samples.into_iter().filter(|t| enabled_and_moving(t)) {
        h.saturating_record(t.wake_latency_ns.max(1));
    }
    h
}

/// cyclictest's histogram in ns, refusing one that measured nothing.
fn cyclictest_histogram(c: &CyclictestHist) -> Result<Histogram<u64>> {
    if c.samples() == 0 {
        bail!("cyclictest measured no wake-up");
    }
    Ok(c.to_histogram())
}

fn cyclictest(opts: &BenchOptions, cfg: &Config, out: &Path) -> Result<Histogram<u64>> {
    let period_us = (cfg.robot.period_ns() / 1000).max(1);
    let args = [
        "-m".to_string(),
        "-p".into(),
        cfg.daemon.priority.to_string(),
        "-a".into(),
        cfg.daemon.cpu.to_string(),
        "-i".into(),
        period_us.to_string(),
        "-D".into(),
        opts.cyclictest_s.to_string(),
        "-q".into(),
        "-h".into(),
        "20000".into(),
    ];
    let run = Command::new("cyclictest")
        .args(&args)
        .stdin(Stdio::null())
        .output()
        .context("cannot run cyclictest (apt install rt-tests)")?;
    std::fs::write(out, &run.stdout).with_context(|| format!("writing {}", out.display()))?;
    if !run.status.success() {
        bail!(
            "cyclictest {} failed ({}): {}",
            args.join(" "),
            run.status,
            String::from_utf8_lossy(&run.stderr).trim()
        );
    }
    let text = String::from_utf8_lossy(&run.stdout);
    cyclictest_histogram(&parse_cyclictest(&text)?)
}

fn demo(opts: &BenchOptions, out: &Path) -> Result<Histogram<u64>> {
    let log = out.with_extension("log");
    let file = std::fs::File::create(&log).with_context(|| format!("{}", log.display()))?;
    let status = Command::new(std::env::current_exe().context("the hiprehab executable")?)
        .arg("--config")
        .arg(&opts.config)
        .arg("demo")
        .args(
            opts.session
                .iter()
                .flat_map(|s| [std::ffi::OsStr::new("--session"), s.as_os_str()]),
        )
        .arg("--out")
        .arg(out)
        .arg("--backend")
        .arg(&opts.backend)
        .stdin(Stdio::null())
        .stdout(file.try_clone()?)
        .stderr(file)
        .status()
        .context("cannot start hiprehab demo")?;
    let text = std::fs::read_to_string(&log).unwrap_or_default();
    if !status.success() {
        bail!(
            "hiprehab demo failed ({status}); its output, {}:\n{text}",
            log.display()
        );
    }
    let mut parts: Vec<PathBuf> = std::fs::read_dir(out.join("logs"))
        .with_context(|| format!("{}/logs", out.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
        .collect();
    parts.sort();
    let mut h = histogram();
    for p in &parts {
        let (samples, _) = hiprehab_log::mcap_io::read_mcap_samples(p)?;
        h.add(loop_histogram(&samples))
            .map_err(|e| anyhow::anyhow!("{e:?}"))?;
    }
    if h.is_empty() {
        bail!(
            "the demo's log ({}) has no Enabled and moving cycle",
            out.join("logs").display()
        );
    }
    Ok(h)
}

fn fmt_row(name: &str, f: &Figures) -> String {
    format!(
        "| {name} | {} | {:.1} | {:.1} | {:.1} | {:.0} | {} ({:.1}/10⁴) |",
        f.samples,
        f.p50_us,
        f.p99_us,
        f.p999_us,
        f.max_us,
        f.late,
        f.late_per_10k()
    )
}

/// The Markdown table of a report.
pub fn markdown(r: &Report) -> String {
    let mut s = format!(
        "# hiprehab bench\n\nCPU {}, SCHED_FIFO {}, period {} µs; rounds alternate cyclictest \
         (alone) and the loop (Enabled and moving, `hiprehab demo`).\n\n\
         | | wake-ups | p50 µs | p99 µs | p99.9 µs | max µs | ≥ 1 period late |\n|---|---|---|---|---|---|---|\n",
        r.cpu,
        r.priority,
        r.period_ns / 1000
    );
    for (k, c) in r.rounds.iter().enumerate() {
        s += &fmt_row(&format!("round {} cyclictest", k + 1), &c.cyclictest);
        s += "\n";
        s += &fmt_row(&format!("round {} hiprehabd", k + 1), &c.hiprehabd);
        s += "\n";
    }
    s += &fmt_row("**pooled cyclictest**", &r.pooled.cyclictest);
    s += "\n";
    s += &fmt_row("**pooled hiprehabd**", &r.pooled.hiprehabd);
    s += "\n";
    let q = r.pooled.ratio;
    s += &format!(
        "\nhiprehabd / cyclictest (pooled): p50 {:.2}, p99 {:.2}, p99.9 {:.2}, max {:.2}, late \
         wake-ups per 10⁴ {:.2}.\n",
        q[0], q[1], q[2], q[3], q[4]
    );
    s
}

/// Runs the rounds and writes `bench.json`, `bench.md` and each round's files under `out`.
pub fn run(opts: &BenchOptions) -> Result<Report> {
    if opts.rounds == 0 || opts.cyclictest_s == 0 {
        bail!("--rounds and --cyclictest-s must be at least 1");
    }
    let cfg = Config::load(&opts.config)?;
    // A degraded loop (no SCHED_FIFO) has nothing to compare with cyclictest's.
    crate::demo::rt_privileges(i32::from(cfg.daemon.priority))
        .map_err(|why| anyhow::anyhow!("hiprehab bench measures the real-time loop: {why}"))?;
    std::fs::create_dir_all(&opts.out).with_context(|| format!("{}", opts.out.display()))?;
    let period_ns = cfg.robot.period_ns();
    let (mut ct_all, mut loop_all) = (histogram(), histogram());
    let mut rounds = Vec::new();
    for k in 1..=opts.rounds {
        let dir = opts.out.join(format!("round{k}"));
        std::fs::create_dir_all(&dir)?;
        eprintln!(
            "hiprehab bench: round {k}/{}: cyclictest {} s on CPU {} at SCHED_FIFO {}",
            opts.rounds, opts.cyclictest_s, cfg.daemon.cpu, cfg.daemon.priority
        );
        let ct = cyclictest(opts, &cfg, &dir.join("cyclictest.txt"))?;
        eprintln!(
            "hiprehab bench: round {k}/{}: the loop (hiprehab demo, {})",
            opts.rounds,
            opts.session
                .as_ref()
                .map_or("the paper's session".into(), |s| s.display().to_string())
        );
        let lp = demo(opts, &dir.join("demo"))?;
        let c = Comparison::new(&ct, &lp, period_ns);
        eprintln!(
            "hiprehab bench: round {k}: p99.9 cyclictest {:.1} µs, hiprehabd {:.1} µs",
            c.cyclictest.p999_us, c.hiprehabd.p999_us
        );
        ct_all.add(&ct).map_err(|e| anyhow::anyhow!("{e:?}"))?;
        loop_all.add(&lp).map_err(|e| anyhow::anyhow!("{e:?}"))?;
        rounds.push(c);
    }
    let report = Report {
        cpu: cfg.daemon.cpu,
        priority: cfg.daemon.priority,
        period_ns,
        pooled: Comparison::new(&ct_all, &loop_all, period_ns),
        rounds,
    };
    std::fs::write(
        opts.out.join("bench.json"),
        serde_json::to_string_pretty(&report)? + "\n",
    )?;
    std::fs::write(opts.out.join("bench.md"), markdown(&report))?;
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;
    use hiprehab_shm::LEG_RIGHT;

    fn sample(state: State, rate_rad_s: f64, wake_ns: u64) -> Telemetry {
        let mut t = Telemetry::zeroed();
        t.state = state as u8;
        t.leg_mask = 1 << LEG_RIGHT;
        t.legs[LEG_RIGHT as usize].pose_ref_rate_rad_s = [rate_rad_s, 0.0, 0.0];
        t.wake_latency_ns = wake_ns;
        t
    }

    #[test]
    fn only_enabled_and_moving_cycles_count() {
        let samples = [
            sample(State::Enabled, 0.2, 30_000),
            sample(State::Enabled, -0.2, 50_000),
            sample(State::Enabled, 0.0, 9_000_000), // holding still
            sample(State::Disabled, 0.2, 9_000_000),
            sample(State::Fault, 0.2, 9_000_000),
        ];
        let h = loop_histogram(&samples);
        assert_eq!(h.len(), 2);
        assert!(h.max() < 60_000, "{}", h.max());
        // A moving reference on a leg that is not configured does not count either.
        let mut t = sample(State::Enabled, 0.0, 1);
        t.legs[1].pose_ref_rate_rad_s = [1.0, 0.0, 0.0];
        assert!(!enabled_and_moving(&t));
    }

    #[test]
    fn figures_and_ratios() {
        let (mut ct, mut lp) = (histogram(), histogram());
        for _ in 0..9_990 {
            ct.record(20_000).unwrap();
            lp.record(40_000).unwrap();
        }
        for _ in 0..10 {
            ct.record(2_000_000).unwrap(); // 10 late wake-ups
        }
        for _ in 0..5 {
            lp.record(1_000_000).unwrap(); // exactly one period: late
        }
        let c = Comparison::new(&ct, &lp, 1_000_000);
        assert_eq!(c.cyclictest.late, 10);
        assert_eq!(c.hiprehabd.late, 5);
        assert!((c.ratio[0] - 2.0).abs() < 0.01, "{:?}", c.ratio);
        assert!((c.ratio[3] - 0.5).abs() < 0.01, "{:?}", c.ratio);
        let per = c.hiprehabd.late_per_10k() / c.cyclictest.late_per_10k();
        assert!((c.ratio[4] - per).abs() < 1e-12);
        let md = markdown(&Report {
            cpu: 1,
            priority: 80,
            period_ns: 1_000_000,
            rounds: vec![c],
            pooled: c,
        });
        assert!(md.contains("| round 1 hiprehabd | 9995 |"), "{md}");
        assert!(md.contains("max 0.50"), "{md}");
    }

    #[test]
    fn an_empty_cyclictest_is_refused() {
        let e = cyclictest_histogram(&CyclictestHist::default()).unwrap_err();
        assert!(e.to_string().contains("no wake-up"), "{e}");
    }
}
