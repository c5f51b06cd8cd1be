//! The command-line flow shared by `hiprehab-planner` and every custom planner
//! ([`crate::custom::run_main`]): `--check` or stream, with the same flags, messages and exit
//! codes ([`crate::stream::exit_code`]).

use std::io::IsTerminal;

use hiprehab_core::config::Config;

use crate::stream::exit_code;
use crate::{signal, validate_rate, Checker, Plan, RunOptions, Session, Streamer};

/// The streaming flags of a planner program.
#[derive(clap::Args, Debug, Clone)]
pub struct RunArgs {
    /// Setpoint rate, Hz (100..=1000).
    #[arg(long, default_value_t = 1000.0)]
    pub rate_hz: f64,
    /// Wait up to this long for the daemon to be Enabled before streaming, s.
    #[arg(long, visible_alias = "wait-enabled", default_value_t = 30.0)]
    pub wait_enabled_s: f64,
    /// Do not wait for Enabled: stream at once.
    #[arg(long)]
    pub no_wait_enabled: bool,
    /// No approach move from the robot's pose (the robot must be at the session's start).
    #[arg(long)]
    pub no_approach: bool,
    /// Only check the plan against the limits and print a summary; publish nothing.
    #[arg(long)]
    pub check: bool,
    /// With --check: the assumed current pose "alpha,beta,gamma" in degrees (default 0,0,0).
    #[arg(long, requires = "check", allow_hyphen_values = true)]
    pub from_deg: Option<String>,
    /// With --check: print the summary as JSON.
    #[arg(long, requires = "check")]
    pub json: bool,
}

/// Prints `<program>: error: <msg>` and returns `code`.
pub fn fail(program: &str, code: i32, msg: impl std::fmt::Display) -> i32 {
    eprintln!("{program}: error: {msg}");
    code
}

fn parse_pose_deg(s: &str) -> Result<[f64; 3], String> {
    let v: Vec<f64> = s
        .split(',')
        .map(|x| {
            x.trim()
                .parse::<f64>()
                .map_err(|_| format!("--from-deg {s:?}: `{x}` is not a number"))
        })
        .collect::<Result<_, _>>()?;
    match v.as_slice() {
        [a, b, g] if v.iter().all(|x| x.is_finite() && x.abs() <= 90.0) => Ok([*a, *b, *g]),
        _ => Err(format!(
            "--from-deg {s:?}: expected three angles within ±90°, e.g. 0,5,-2"
        )),
    }
}

/// Checks (`--check`) or streams `session` with `args` over iceoryx2 on this machine; `source`
/// names where the session came from in the `--check` summary. Returns the exit code.
pub fn run_session(
    program: &str,
    cfg: &Config,
    session: &Session,
    args: &RunArgs,
    source: &str,
) -> i32 {
    run_session_on(program, cfg, session, args, source, &|| {
        Streamer::open_named(&session.name)
    })
}

/// [`run_session`] with the streamer `open` opens (after the checks of the flags and the
/// signal handlers, not for `--check`): another [`crate::Transport`].
pub fn run_session_on(
    program: &str,
    cfg: &Config,
    session: &Session,
    args: &RunArgs,
    source: &str,
    open: &dyn Fn() -> Result<Streamer, crate::RunError>,
) -> i32 {
    if let Err(e) = validate_rate(args.rate_hz, cfg.daemon.setpoint_hold_s) {
        return fail(program, exit_code::REFUSED, e);
    }
    if !(args.wait_enabled_s.is_finite() && args.wait_enabled_s >= 0.0) {
        return fail(
            program,
            exit_code::REFUSED,
            format!(
                "--wait-enabled-s {}: must be a number ≥ 0",
                args.wait_enabled_s
            ),
        );
    }
    if args.check {
        let from = match args.from_deg.as_deref().map(parse_pose_deg).transpose() {
            Ok(p) => p.unwrap_or([0.0; 3]).map(f64::to_radians),
            Err(e) => return fail(program, exit_code::REFUSED, e),
        };
        let plan = Plan::build(
            session,
            &cfg.robot.legs,
            (!args.no_approach).then_some([from; 2]),
        );
        return match Checker::new(cfg, args.rate_hz).check(&plan) {
            Ok(summary) => {
                if args.json {
                    println!(
                        "{}",
                        serde_json::to_string_pretty(&summary).expect("summary serialises")
                    );
                } else {
                    println!(
                        "session \"{}\" ({source}), {} exercise(s)",
                        session.name,
                        session.exercises.len()
                    );
                    for (i, e) in session.exercises.iter().enumerate() {
                        println!("  {}. {}: {}", i + 1, e.name, e.summary);
                    }
                    println!("{summary}");
                }
                exit_code::OK
            }
            Err(v) => fail(program, exit_code::REFUSED, v),
        };
    }

    if let Err(e) = signal::install_signal_handlers() {
        return fail(
            program,
            exit_code::RUNTIME,
            format!("installing SIGINT/SIGTERM handlers: {e}"),
        );
    }
    let streamer = match open() {
        Ok(s) => s,
        Err(e) => return fail(program, e.exit_code(), e),
    };
    let opts = RunOptions {
        rate_hz: args.rate_hz,
        wait_enabled_s: (!args.no_wait_enabled).then_some(args.wait_enabled_s),
        approach: !args.no_approach,
        live: std::io::stdout().is_terminal(),
    };
    let mut out = std::io::stdout();
    match streamer.run(cfg, session, &opts, &mut out) {
        Ok(report) => report.exit_code(),
        Err(e) => fail(program, e.exit_code(), e),
    }
}
