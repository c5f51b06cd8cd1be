//! `hiprehab-planner`: thin command line over the `hiprehab_planner` library (see its docs for
//! the session format and the exit codes).

use std::io::IsTerminal;
use std::path::PathBuf;

use clap::{ArgGroup, Parser};
use hiprehab::config::Config;
use hiprehab_planner::stream::exit_code;
use hiprehab_planner::{signal, validate_rate, Checker, Plan, RunOptions, Session, Streamer};

/// Streams checked exercise trajectories to hiprehabd as pose setpoints.
#[derive(Parser, Debug)]
#[command(name = "hiprehab-planner", version, about)]
#[command(group(ArgGroup::new("source").required(true).args(["session", "exercise"])))]
struct Args {
    /// The daemon's configuration (legs, geometry, limits). Default: the search order of every
    /// binary (`hiprehab::config::locate`: $HIPREHAB_CONFIG, the checkout's config/hiprehab.toml,
    /// /etc/hiprehab/hiprehab.toml).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Session file (TOML, see the crate docs / docs/SETPOINT_API.md).
    #[arg(long)]
    session: Option<PathBuf>,
    /// Quick exercise, repeatable: "sine:axis=x,amp_deg=30,freq_hz=1,cycles=3".
    #[arg(long)]
    exercise: Vec<String>,
    /// Setpoint rate, Hz (100..=1000).
    #[arg(long, default_value_t = 1000.0)]
    rate_hz: f64,
    /// Wait up to this long for the daemon to be Enabled before streaming, s.
    #[arg(long, visible_alias = "wait-enabled", default_value_t = 30.0)]
    wait_enabled_s: f64,
    /// Do not wait for Enabled: stream at once.
    #[arg(long)]
    no_wait_enabled: bool,
    /// No approach move from the robot's pose (the robot must be at the session's start).
    #[arg(long)]
    no_approach: bool,
    /// Only check the plan against the limits and print a summary; publish nothing.
    #[arg(long)]
    check: bool,
    /// With --check: the assumed current pose "alpha,beta,gamma" in degrees (default 0,0,0).
    #[arg(long, requires = "check", allow_hyphen_values = true)]
    from_deg: Option<String>,
    /// With --check: print the summary as JSON.
    #[arg(long, requires = "check")]
    json: bool,
}

fn fail(code: i32, msg: impl std::fmt::Display) -> i32 {
    eprintln!("hiprehab-planner: error: {msg}");
    code
}

fn parse_pose_deg(s: &str) -> Result<[f64; 3], String> {
    let v: Vec<f64> = s.split(',').map(|x| x.trim().parse::<f64>().map_err(|_| format!("--from-deg {s:?}: `{x}` is not a number"))).collect::<Result<_, _>>()?;
    match v.as_slice() {
        [a, b, g] if v.iter().all(|x| x.is_finite() && x.abs() <= 90.0) => Ok([*a, *b, *g]),
        _ => Err(format!("--from-deg {s:?}: expected three angles within ±90°, e.g. 0,5,-2")),
    }
}

fn run() -> i32 {
    let args = Args::parse();
    let cfg = match Config::find_and_load(args.config.as_deref()) {
        Ok((c, _)) => c,
        Err(e) => return fail(exit_code::REFUSED, e),
    };
    if let Err(e) = validate_rate(args.rate_hz, cfg.daemon.setpoint_hold_s) {
        return fail(exit_code::REFUSED, e);
    }
    if !(args.wait_enabled_s.is_finite() && args.wait_enabled_s >= 0.0) {
        return fail(exit_code::REFUSED, format!("--wait-enabled-s {}: must be a number ≥ 0", args.wait_enabled_s));
    }
    let session = match (&args.session, args.exercise.is_empty()) {
        (Some(p), _) => Session::load(p),
        (None, false) => Session::from_quick(&args.exercise, &std::env::current_dir().unwrap_or_default()),
        (None, true) => unreachable!("clap requires --session or --exercise"),
    };
    let session = match session {
        Ok(s) => s,
        Err(e) => return fail(exit_code::REFUSED, e),
    };

    if args.check {
        let from = match args.from_deg.as_deref().map(parse_pose_deg).transpose() {
            Ok(p) => p.unwrap_or([0.0; 3]).map(f64::to_radians),
            Err(e) => return fail(exit_code::REFUSED, e),
        };
        let plan = Plan::build(&session, &cfg.robot.legs, (!args.no_approach).then_some([from; 2]));
        return match Checker::new(&cfg, args.rate_hz).check(&plan) {
            Ok(summary) => {
                if args.json {
                    println!("{}", serde_json::to_string_pretty(&summary).expect("summary serialises"));
                } else {
                    println!("session \"{}\" ({}), {} exercise(s)", session.name, args.session.as_ref().map(|p| p.display().to_string()).unwrap_or_else(|| "--exercise".into()), session.exercises.len());
                    for (i, e) in session.exercises.iter().enumerate() {
                        println!("  {}. {}: {}", i + 1, e.name, e.summary);
                    }
                    println!("{summary}");
                }
                exit_code::OK
            }
            Err(v) => fail(exit_code::REFUSED, v),
        };
    }

    if let Err(e) = signal::install_signal_handlers() {
        return fail(exit_code::RUNTIME, format!("installing SIGINT/SIGTERM handlers: {e}"));
    }
    let streamer = match Streamer::open_named(&session.name) {
        Ok(s) => s,
        Err(e) => return fail(e.exit_code(), e),
    };
    let opts = RunOptions {
        rate_hz: args.rate_hz,
        wait_enabled_s: (!args.no_wait_enabled).then_some(args.wait_enabled_s),
        approach: !args.no_approach,
        live: std::io::stdout().is_terminal(),
    };
    let mut out = std::io::stdout();
    match streamer.run(&cfg, &session, &opts, &mut out) {
        Ok(report) => report.exit_code(),
        Err(e) => fail(e.exit_code(), e),
    }
}

fn main() {
    std::process::exit(run());
}
