//! `hiprehab-planner`: thin command line over the `hiprehab_planner` library (see its docs for
//! the session format and the exit codes).

use std::path::PathBuf;

use clap::{ArgGroup, Parser};
use hiprehab_core::config::Config;
use hiprehab_planner::cli::{fail, run_session, RunArgs};
use hiprehab_planner::stream::exit_code;
use hiprehab_planner::Session;

const PROGRAM: &str = "hiprehab-planner";

/// Streams checked exercise trajectories to hiprehabd as pose setpoints.
#[derive(Parser, Debug)]
#[command(name = "hiprehab-planner", version, about)]
#[command(group(ArgGroup::new("source").required(true).args(["session", "exercise"])))]
struct Args {
    /// The daemon's configuration (legs, geometry, limits). Default: the search order of every
    /// binary (`hiprehab_core::config::locate`: $HIPREHAB_CONFIG, the checkout's config/hiprehab.toml,
    /// /etc/hiprehab/hiprehab.toml).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Session file (TOML, see the crate docs / docs/SETPOINT_API.md).
    #[arg(long)]
    session: Option<PathBuf>,
    /// Quick exercise, repeatable: "sine:axis=x,amp_deg=30,freq_hz=1,cycles=3".
    #[arg(long)]
    exercise: Vec<String>,
    #[command(flatten)]
    run: RunArgs,
}

fn run() -> i32 {
    let args = Args::parse();
    let cfg = match Config::find_and_load(args.config.as_deref()) {
        Ok((c, _)) => c,
        Err(e) => return fail(PROGRAM, exit_code::REFUSED, e),
    };
    let session = match (&args.session, args.exercise.is_empty()) {
        (Some(p), _) => Session::load(p),
        (None, false) => {
            Session::from_quick(&args.exercise, &std::env::current_dir().unwrap_or_default())
        }
        (None, true) => unreachable!("clap requires --session or --exercise"),
    };
    let session = match session {
        Ok(s) => s,
        Err(e) => return fail(PROGRAM, exit_code::REFUSED, e),
    };
    let source = args
        .session
        .as_ref()
        .map(|p| p.display().to_string())
        .unwrap_or_else(|| "--exercise".into());
    run_session(PROGRAM, &cfg, &session, &args.run, &source)
}

fn main() {
    std::process::exit(run());
}
