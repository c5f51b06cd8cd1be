//! `hiprehabd` — thin binary over the `hiprehabd` library.

use clap::Parser;
use hiprehab_core::config::{Config, RtPolicy};
use hiprehab_rt::RtAllocator;
use std::path::PathBuf;
use std::time::Duration;

#[global_allocator]
static ALLOC: RtAllocator = RtAllocator;

/// The hiprehab 1 kHz real-time control daemon.
#[derive(Parser, Debug)]
#[command(name = "hiprehabd", version, about)]
struct Args {
    /// Configuration file. Default: the search order of every binary (`hiprehab_core::config::locate`:
    /// $HIPREHAB_CONFIG, the checkout's config/hiprehab.toml, /etc/hiprehab/hiprehab.toml).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Without real-time rights: refuse (require) or run with a loud warning (degrade).
    /// Default: `daemon.rt_policy` of the config.
    #[arg(long, value_enum)]
    rt: Option<RtPolicy>,
    /// Stop after this many seconds (benchmarks); default: run until SIGINT/SIGTERM.
    #[arg(long)]
    duration_s: Option<f64>,
    /// Write wake_latency.hgrm, compute.hgrm, round_trip.hgrm here at shutdown.
    #[arg(long)]
    hgrm_dir: Option<PathBuf>,
    /// Print the shutdown summary as JSON on stdout.
    #[arg(long)]
    json: bool,
    /// The motor-io executable: only a process running it counts as motor-io alive (its
    /// `/proc/<pid>/exe`, not its node name). Default: `hiprehab-motor-io` next to hiprehabd.
    #[arg(long, value_name = "FILE")]
    motor_io_exe: Option<PathBuf>,
}

fn main() {
    let args = Args::parse();
    let cfg = match Config::find_and_load(args.config.as_deref()) {
        Ok((c, loc)) => {
            eprintln!(
                "hiprehabd: config {} ({})",
                loc.path.display(),
                loc.source.as_str()
            );
            c
        }
        Err(e) => {
            eprintln!("hiprehabd: {e}");
            std::process::exit(2);
        }
    };
    if let Some(d) = args.duration_s {
        if !(d.is_finite() && d > 0.0) {
            eprintln!("hiprehabd: --duration-s must be a positive number, got {d}");
            std::process::exit(2);
        }
    }
    let motor_io_exe = match hiprehabd::daemon::motor_io_exe(args.motor_io_exe.as_deref()) {
        Ok(p) => p,
        Err(e) => {
            eprintln!("hiprehabd: {e}");
            std::process::exit(2);
        }
    };
    let opts = hiprehabd::daemon::Options {
        rt_policy: args.rt,
        duration: args.duration_s.map(Duration::from_secs_f64),
        hgrm_dir: args.hgrm_dir,
        json_summary: args.json,
        motor_io_exe: Some(motor_io_exe),
    };
    match hiprehabd::daemon::run(cfg, opts) {
        Ok(summary) => {
            if args.json {
                println!("{summary}");
            } else {
                eprint!("{summary}");
            }
        }
        Err(e) => {
            eprintln!("hiprehabd: error: {e:#}");
            std::process::exit(1);
        }
    }
}
