//! `hiprehab`: the command line. Thin: parsing and formatting only, the work is in the core.

mod analyze;
mod bench;
mod config_cmd;
mod control;
mod demo;
mod offline;

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand, ValueEnum};
use hiprehab_core::config::Config;
use hiprehab_core::kinematics::{FkMethod, Leg};
use std::path::{Path, PathBuf};

/// hiprehab — control stack of the 3-RRPS/S parallel hip rehabilitation robot.
#[derive(Parser, Debug)]
#[command(name = "hiprehab", version, about, propagate_version = true)]
struct Cli {
    /// Configuration file. Default: the search order of every binary ($HIPREHAB_CONFIG, the
    /// checkout's config/hiprehab.toml, /etc/hiprehab/hiprehab.toml; `hiprehab config path`);
    /// ik, fk, fuzzy, sim and analyze use built-in defaults when none is found.
    #[arg(long, global = true)]
    config: Option<PathBuf>,
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand, Debug)]
enum Cmd {
    /// Inverse kinematics: pose (α, β, γ) → actuated joints (θ11, θ21, θ31) and passive joints.
    Ik(IkArgs),
    /// Forward kinematics: actuated joints → pose, by Newton (or Broyden) iteration.
    Fk(FkArgs),
    /// Fuzzy inference of the adaptive PD: (E, Ec) → (U_kp, U_kd); `fuzzy surface` prints Fig. 4.
    Fuzzy(FuzzyArgs),
    /// Closed-loop simulation without processes: the paper's Fig. 9/10 and Table 4.
    Sim(SimArgs),
    /// Discrete-time loop analysis of one motor (docs/CONTROL.md): gain and phase margins,
    /// crossovers, bandwidth and closed-loop poles over the whole fuzzy gain range, at the stack's
    /// timing; writes a Bode plot PNG and a JSON report. Exit status 1 when the ≥ 6 dB / ≥ 45°
    /// requirement is not met.
    Analyze(AnalyzeArgs),
    /// The whole stack on the motor emulator (no hardware): emulator, motor-io, hiprehabd,
    /// logger, planner; enable, run the session, disable, shut down, print the results.
    ///
    /// Runs in a private iceoryx2 domain (printed at start; removed at the end). Ctrl-C at any
    /// time ramps the motion down, disables, then stops every process. Without real-time
    /// privileges (SCHED_FIFO, memory locking) it warns and runs degraded.
    /// Exit status: 0 session completed, 130 stopped by Ctrl-C (SIGINT), 143 by SIGTERM, 1 failure.
    Demo(DemoArgs),
    /// The stack without a planner: emulator, motor-io, hiprehabd and logger in a private
    /// iceoryx2 domain; prints the domain's variables and the commands that point a planner
    /// (hiprehab-planner, a Rust or Python custom planner) at it, and runs until Ctrl-C, which
    /// disables and stops every process (exit 0; 1 when a process of the stack failed).
    Stack(StackArgs),
    /// The loop's wake-up latency against cyclictest's: rounds of cyclictest alone on the
    /// daemon's CPU, priority and period, then `hiprehab demo` (Enabled and moving); writes
    /// per-round and pooled percentiles, late wake-ups and their ratios to OUT/bench.json and
    /// OUT/bench.md (BENCHMARKS.md §2). Needs root (SCHED_FIFO) and cyclictest (rt-tests).
    Bench(BenchArgs),
    /// Render a log (MCAP or CSV from hiprehab-logger) as PNG/SVG plots and a Markdown summary.
    Report(ReportArgs),
    /// Export a recording: `export csv LOG --out FILE` writes every MCAP part of the log's
    /// session as one CSV with the logger's `--csv` columns (`-` for stdout).
    Export {
        #[command(subcommand)]
        format: ExportFormat,
    },
    /// Daemon state, faults and counters.
    Status(JsonArg),
    /// Enable the motors (only from Disabled, with no fault latched and motor feedback present).
    Enable(JsonArg),
    /// Disable the motors (zero voltage).
    Disable(JsonArg),
    /// Emergency stop: brake, latched until reset.
    Estop(JsonArg),
    /// Clear latched faults (only when their causes are gone); never enables.
    Reset(JsonArg),
    /// Timing percentiles (wake-up latency, compute, round trip) and counters.
    Stats(StatsArgs),
    /// The configuration: `check [FILE]` validates it as the processes do at start (exit 0
    /// valid, 2 invalid); `path` prints which file the search order finds.
    Config {
        #[command(subcommand)]
        sub: ConfigSub,
    },
}

#[derive(Subcommand, Debug)]
enum ConfigSub {
    /// Validate FILE (default: the file the search order finds) with every check hiprehabd and
    /// motor-io do at start: keys, versions, physical bounds, the kinematics over the range of
    /// motion, the link budget. Exit 0 valid, 2 invalid.
    Check {
        /// The configuration file.
        file: Option<PathBuf>,
    },
    /// Print the configuration file the binaries would read, and why.
    Path,
}

#[derive(clap::Args, Debug)]
struct BenchArgs {
    /// Rounds, each cyclictest then the loop.
    #[arg(long, default_value_t = 3)]
    rounds: u32,
    /// cyclictest's duration per round, s (about the session's length).
    #[arg(long, default_value_t = 25)]
    cyclictest_s: u32,
    /// The loop rounds' planner session (default: the demo's, the paper's session).
    #[arg(long)]
    session: Option<PathBuf>,
    /// Output directory.
    #[arg(long, default_value = "out/bench")]
    out: PathBuf,
    /// The demo's motor side.
    #[arg(long, value_parser = ["serial", "sim"], default_value = "serial")]
    backend: String,
}

#[derive(clap::Args, Debug)]
struct StackArgs {
    /// Output directory (the stack's config, log, timing histograms, process logs).
    #[arg(long, default_value = "out/stack")]
    out: PathBuf,
    /// Motor side: the emulator over a pty and motor-io's serial backend, or motor-io's in-process plant.
    #[arg(long, value_parser = ["serial", "sim"], default_value = "serial")]
    backend: String,
    /// The leg's weight loads the emulated motors and the daemon's feed-forward models it
    /// (serial backend only).
    #[arg(long)]
    gravity: bool,
    /// Enable the daemon once it has motor feedback (otherwise: `hiprehab enable` in the domain).
    #[arg(long)]
    enable: bool,
    /// Also run hiprehab-bridge with this configuration, in the stack's domain: the operator
    /// console, the Foxglove live view, Zenoh (docs/BRIDGE.md; e.g. config/bridge.toml).
    #[arg(long, value_name = "FILE")]
    bridge: Option<PathBuf>,
}

#[derive(clap::Args, Debug)]
struct DemoArgs {
    /// Planner session (exercises). Default: the paper's session, compiled in (the checkout's
    /// config/sessions/paper.toml), so the demo runs from any directory.
    #[arg(long)]
    session: Option<PathBuf>,
    /// Output directory (logs, plots, timing histograms, process logs).
    #[arg(long, default_value = "out/demo")]
    out: PathBuf,
    /// Motor side: the emulator over a pty and motor-io's serial backend, or motor-io's in-process plant.
    #[arg(long, value_parser = ["serial", "sim"], default_value = "serial")]
    backend: String,
    /// The leg's weight loads the emulated motors and the daemon's feed-forward models it
    /// (serial backend only).
    #[arg(long)]
    gravity: bool,
}

#[derive(clap::Args, Debug)]
struct ReportArgs {
    /// The log (first part of a session, .mcap or .csv).
    log: PathBuf,
    /// Output directory (default: next to the log, `<session>_report`).
    #[arg(long)]
    out_dir: Option<PathBuf>,
    /// `cyclictest -h N` output taken during the same run: overlaid on the latency histogram
    /// and percentiles (e.g. `cyclictest -m -p 80 -a 1 -i 1000 -h 2000 -q > ct.txt`).
    #[arg(long, value_name = "FILE")]
    cyclictest: Option<PathBuf>,
}

#[derive(clap::Subcommand, Debug)]
enum ExportFormat {
    /// CSV: the header and one row per telemetry sample, degrees and names as the logger's
    /// `--csv` writes them (docs/RECORDINGS.md).
    Csv {
        /// The recording (any .mcap part of a session).
        log: PathBuf,
        /// The CSV file to write (`-`: standard output). An existing file is not overwritten.
        #[arg(long, short)]
        out: PathBuf,
    },
}

#[derive(clap::Args, Debug)]
struct JsonArg {
    /// JSON output.
    #[arg(long)]
    json: bool,
}

#[derive(clap::Args, Debug)]
struct StatsArgs {
    /// JSON output.
    #[arg(long)]
    json: bool,
    /// Reset the histograms after reading them.
    #[arg(long)]
    reset: bool,
}

#[derive(clap::Args, Debug)]
struct IkArgs {
    /// Pose in degrees: α,β,γ (flexion, abduction, rotation).
    #[arg(
        long,
        value_name = "A,B,G",
        allow_hyphen_values = true,
        conflicts_with = "trajectory"
    )]
    pose_deg: Option<String>,
    /// Offline IK of a CSV trajectory with header t_s,alpha_deg,beta_deg,gamma_deg.
    #[arg(long, value_name = "CSV")]
    trajectory: Option<PathBuf>,
    /// Output CSV for --trajectory (default: stdout).
    #[arg(long, short)]
    output: Option<PathBuf>,
    /// Leg (default: the first leg of the config).
    #[arg(long, value_enum)]
    leg: Option<LegArg>,
    /// JSON output.
    #[arg(long)]
    json: bool,
}

#[derive(clap::Args, Debug)]
struct FkArgs {
    /// Actuated joints in degrees: θ11,θ21,θ31.
    #[arg(long, value_name = "T1,T2,T3", allow_hyphen_values = true)]
    joints_deg: String,
    /// Initial guess in degrees (default 0,0,0).
    #[arg(long, value_name = "A,B,G", allow_hyphen_values = true)]
    guess_deg: Option<String>,
    /// Iteration method.
    #[arg(long, value_enum, default_value_t = MethodArg::Newton)]
    method: MethodArg,
    /// Leg (default: the first leg of the config).
    #[arg(long, value_enum)]
    leg: Option<LegArg>,
    /// JSON output.
    #[arg(long)]
    json: bool,
}

#[derive(clap::Args, Debug)]
#[command(args_conflicts_with_subcommands = true)]
struct FuzzyArgs {
    #[command(subcommand)]
    sub: Option<FuzzySub>,
    /// Fuzzy input E (already quantised, universe [-3, 3]; clipped).
    #[arg(long, allow_negative_numbers = true)]
    e: Option<f64>,
    /// Fuzzy input Ec (already quantised, universe [-3, 3]; clipped).
    #[arg(long, allow_negative_numbers = true)]
    ec: Option<f64>,
    /// JSON output.
    #[arg(long)]
    json: bool,
}

#[derive(Subcommand, Debug)]
enum FuzzySub {
    /// The inference surfaces of the paper's Fig. 4 as CSV e,ec,u_kp,u_kd.
    Surface {
        /// Grid points per axis over [-3, 3].
        #[arg(long, default_value_t = 61)]
        n: usize,
        /// Output file (default: stdout).
        #[arg(long, short)]
        output: Option<PathBuf>,
        /// Also render the surfaces (Fig. 4) to this PNG/SVG file or directory.
        #[arg(long)]
        plot: Option<PathBuf>,
    },
}

#[derive(clap::Args, Debug)]
struct AnalyzeArgs {
    /// Which controller: the configured one, or the paper's presets taken literally.
    #[arg(long, value_enum, default_value_t = analyze::Preset::Configured)]
    preset: analyze::Preset,
    /// Feedback age at the daemon's wake-up, µs (default: the stack's measured value).
    #[arg(long)]
    feedback_age_us: Option<f64>,
    /// Wake-up to the command acting at the drive, µs (default: the stack's measured value).
    #[arg(long)]
    command_delay_us: Option<f64>,
    /// Output directory for bode.png and analysis.json.
    #[arg(long, default_value = "out/analyze")]
    out: PathBuf,
    /// JSON output.
    #[arg(long)]
    json: bool,
}

#[derive(clap::Args, Debug)]
struct SimArgs {
    /// Scenario.
    #[arg(long, value_enum, default_value_t = Scenario::All)]
    scenario: Scenario,
    /// Output directory for the CSV files, the Fig. 9/10 plot (fig9.png/.svg) and summary.md.
    #[arg(long, default_value = "out/sim")]
    out: PathBuf,
    /// Leg (default: the first leg of the config).
    #[arg(long, value_enum)]
    leg: Option<LegArg>,
    /// JSON summary on stdout instead of tables.
    #[arg(long)]
    json: bool,
}

#[derive(ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
enum Scenario {
    /// Fig. 9/10: motor reference 15°·sin(0.5πt), PD against fuzzy PD.
    Fig9,
    /// Table 4: pose 30°·sin(2πt) about X, Y, Z.
    Table4,
    /// Both.
    All,
}

#[derive(ValueEnum, Clone, Copy, Debug)]
enum LegArg {
    Right,
    Left,
}

#[derive(ValueEnum, Clone, Copy, Debug)]
enum MethodArg {
    Newton,
    Broyden,
}

/// The configuration of the offline commands: the search order's file, or the built-in
/// defaults when none is found (an explicit --config or $HIPREHAB_CONFIG must exist).
fn load_config(path: &Option<PathBuf>) -> Result<Config> {
    match Config::find_and_load(path.as_deref()) {
        Ok((cfg, _)) => Ok(cfg),
        Err(hiprehab_core::config::ConfigError::NotFound { .. }) => Ok(Config::default()),
        Err(e) => Err(e.into()),
    }
}

fn leg_of(cfg: &Config, arg: Option<LegArg>) -> Leg {
    match arg {
        Some(LegArg::Right) => Leg::Right,
        Some(LegArg::Left) => Leg::Left,
        None => cfg.robot.legs[0],
    }
}

/// Parse "a,b,c" into three finite numbers.
pub fn parse_triple(what: &str, s: &str) -> Result<[f64; 3]> {
    let parts: Vec<&str> = s.split(',').map(str::trim).collect();
    if parts.len() != 3 {
        bail!("{what}: expected three comma-separated numbers, got {s:?}");
    }
    let mut out = [0.0; 3];
    for (i, p) in parts.iter().enumerate() {
        let v: f64 = p
            .parse()
            .with_context(|| format!("{what}: {p:?} is not a number"))?;
        if !v.is_finite() {
            bail!("{what}: {p:?} is not a finite number");
        }
        out[i] = v;
    }
    Ok(out)
}

fn run(cli: Cli) -> Result<()> {
    use hiprehab_shm::ControlCommand as C;
    match &cli.cmd {
        Cmd::Status(a) => return control::run(C::Status, a.json),
        Cmd::Enable(a) => return control::run(C::Enable, a.json),
        Cmd::Disable(a) => return control::run(C::Disable, a.json),
        Cmd::Estop(a) => return control::estop(a.json),
        Cmd::Reset(a) => return control::reset(a.json),
        Cmd::Config { sub } => {
            let global = config_cmd::opt(&cli.config);
            std::process::exit(match sub {
                ConfigSub::Check { file } => config_cmd::run_check(file.as_deref(), global),
                ConfigSub::Path => config_cmd::run_path(global),
            });
        }
        Cmd::Stats(a) => {
            control::run(C::Stats, a.json)?;
            if a.reset {
                control::request(C::ResetStats, std::time::Duration::from_secs(2))?;
            }
            return Ok(());
        }
        _ => {}
    }
    if let Cmd::Demo(a) = &cli.cmd {
        return demo::run(demo::DemoOptions {
            config: hiprehab_core::config::locate(cli.config.as_deref())?.path,
            session: Some(
                a.session
                    .clone()
                    .map_or(demo::Session::BuiltIn, demo::Session::File),
            ),
            enable: true,
            out: a.out.clone(),
            backend: a.backend.clone(),
            gravity: a.gravity,
            bridge: None,
        });
    }
    if let Cmd::Stack(a) = &cli.cmd {
        return demo::run(demo::DemoOptions {
            config: hiprehab_core::config::locate(cli.config.as_deref())?.path,
            session: None,
            enable: a.enable,
            out: a.out.clone(),
            backend: a.backend.clone(),
            gravity: a.gravity,
            bridge: a.bridge.clone(),
        });
    }
    if let Cmd::Bench(a) = &cli.cmd {
        let report = bench::run(&bench::BenchOptions {
            config: hiprehab_core::config::locate(cli.config.as_deref())?.path,
            session: a.session.clone(),
            rounds: a.rounds,
            cyclictest_s: a.cyclictest_s,
            out: a.out.clone(),
            backend: a.backend.clone(),
        })?;
        print!("{}", bench::markdown(&report));
        println!("{}", a.out.join("bench.json").display());
        return Ok(());
    }
    if let Cmd::Report(a) = &cli.cmd {
        let out = a
            .out_dir
            .clone()
            .unwrap_or_else(|| hiprehab_log::plot::default_report_dir(&a.log));
        let opts = hiprehab_log::ReportOptions {
            cyclictest: a.cyclictest.clone(),
        };
        let paths = hiprehab_log::report_with(&a.log, &out, &opts)?;
        for p in paths.all() {
            println!("{}", p.display());
        }
        return Ok(());
    }
    if let Cmd::Export {
        format: ExportFormat::Csv { log, out },
    } = &cli.cmd
    {
        return export_csv(log, out);
    }
    let cfg = load_config(&cli.config)?;
    match cli.cmd {
        Cmd::Demo(_) | Cmd::Stack(_) | Cmd::Bench(_) | Cmd::Report(_) | Cmd::Export { .. } => {
            unreachable!("handled above")
        }
        Cmd::Status(_)
        | Cmd::Enable(_)
        | Cmd::Disable(_)
        | Cmd::Estop(_)
        | Cmd::Reset(_)
        | Cmd::Stats(_)
        | Cmd::Config { .. } => unreachable!("handled above"),
        Cmd::Ik(a) => {
            let leg = leg_of(&cfg, a.leg);
            if let Some(path) = a.trajectory {
                return offline::ik_trajectory(&cfg, leg, &path, a.output.as_deref());
            }
            let Some(p) = a.pose_deg else {
                bail!("ik: give --pose-deg A,B,G or --trajectory CSV")
            };
            offline::ik_pose(&cfg, leg, parse_triple("--pose-deg", &p)?, a.json)
        }
        Cmd::Fk(a) => {
            let leg = leg_of(&cfg, a.leg);
            let joints = parse_triple("--joints-deg", &a.joints_deg)?;
            let guess = match a.guess_deg {
                Some(g) => parse_triple("--guess-deg", &g)?,
                None => [0.0; 3],
            };
            let method = match a.method {
                MethodArg::Newton => FkMethod::Newton,
                MethodArg::Broyden => FkMethod::Broyden,
            };
            offline::fk(&cfg, leg, joints, guess, method, a.json)
        }
        Cmd::Fuzzy(a) => match a.sub {
            Some(FuzzySub::Surface { n, output, plot }) => {
                // Arguments first: without --output the surface goes to stdout and there is no CSV
                // to plot.
                if plot.is_some() && output.is_none() {
                    bail!("--plot needs --output (the CSV to plot)");
                }
                offline::fuzzy_surface(n, output.as_deref())?;
                if let Some(p) = plot {
                    let csv = output.clone().expect("checked above");
                    for f in hiprehab_log::plot_fuzzy_surface(&csv, &p)? {
                        eprintln!("{}", f.display());
                    }
                }
                Ok(())
            }
            None => {
                let (Some(e), Some(ec)) = (a.e, a.ec) else {
                    bail!("fuzzy: give --e and --ec, or `fuzzy surface`")
                };
                if !e.is_finite() || !ec.is_finite() {
                    bail!("fuzzy: --e and --ec must be finite numbers");
                }
                offline::fuzzy_point(e, ec, a.json)
            }
        },
        Cmd::Analyze(a) => {
            let mut timing = hiprehab_core::analysis::LoopTiming::stack(cfg.robot.period_s);
            if let Some(us) = a.feedback_age_us {
                timing.feedback_age_s = us * 1e-6;
            }
            if let Some(us) = a.command_delay_us {
                timing.command_delay_s = us * 1e-6;
            }
            if !analyze::analyze(&cfg, a.preset, timing, &a.out, a.json)? {
                std::process::exit(1);
            }
            Ok(())
        }
        Cmd::Sim(a) => {
            let leg = leg_of(&cfg, a.leg);
            offline::sim(
                &cfg,
                leg,
                a.scenario == Scenario::Fig9 || a.scenario == Scenario::All,
                a.scenario == Scenario::Table4 || a.scenario == Scenario::All,
                &a.out,
                a.json,
            )
        }
    }
}

fn main() {
    let cli = Cli::parse();
    if let Err(e) = run(cli) {
        if let Some(i) = e.downcast_ref::<demo::Interrupted>() {
            eprintln!("hiprehab demo: {i}");
            std::process::exit(i.exit_code());
        }
        if e.downcast_ref::<control::Refused>().is_none() {
            eprintln!("hiprehab: error: {e:#}");
        }
        std::process::exit(1);
    }
}

/// `hiprehab export csv`: to a new file (never over an existing one, e.g. the logger's own CSV
/// part) or to standard output; the row count on stderr.
fn export_csv(log: &Path, out: &Path) -> Result<()> {
    let stats = if out == Path::new("-") {
        let stdout = std::io::stdout();
        hiprehab_log::export::export_csv(log, &mut std::io::BufWriter::new(stdout.lock()))?
    } else {
        let file = std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(out)
            .with_context(|| {
                format!(
                    "cannot create {} (an existing file is not overwritten)",
                    out.display()
                )
            })?;
        let mut w = std::io::BufWriter::new(file);
        match hiprehab_log::export::export_csv(log, &mut w) {
            Ok(s) => s,
            Err(e) => {
                // nothing half-written stays behind
                drop(w);
                let _ = std::fs::remove_file(out);
                return Err(e);
            }
        }
    };
    eprintln!(
        "hiprehab export csv: {} rows from {} MCAP part(s) of {}{}",
        stats.rows,
        stats.parts,
        log.display(),
        if out == Path::new("-") {
            String::new()
        } else {
            format!(" → {}", out.display())
        }
    );
    Ok(())
}
