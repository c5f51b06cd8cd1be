//! `hiprehab-logger`: records the daemon's Telemetry to MCAP (and CSV) without losing a sample,
//! and writes a summary at exit. See the crate docs of `hiprehab_log`.
//!
//! ```text
//! hiprehab-logger [--config FILE] [--continuous] [--out-dir DIR] [--name PREFIX] [--csv]
//!                 [--rotate-mb MB] [--rotate-s S] [--duration-s S] [--exercise-marks FILE]
//!                 [--queue-s S | --queue-samples N] [--no-compression] [--quiet]
//! hiprehab-logger report LOG [--out-dir DIR] [--cyclictest FILE]   # plots + summary of a log
//! hiprehab-logger fuzzy-surface CSV OUT                 # the paper's Fig. 4 from `hiprehab fuzzy surface`
//! ```

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use clap::{Parser, Subcommand};
use hiprehab_log::logger::{run, LoggerArgs};

#[derive(Parser)]
#[command(
    name = "hiprehab-logger",
    version,
    about = "hiprehab recorder: Telemetry → MCAP/CSV, gap detection, Table-4 summary"
)]
#[command(args_conflicts_with_subcommands = true)]
struct Cli {
    #[command(flatten)]
    args: LoggerArgs,
    #[command(subcommand)]
    command: Option<Command>,
}

#[derive(Subcommand)]
enum Command {
    /// Plots (PNG + SVG) and summary of a recorded log (.mcap or .csv; all parts of its session).
    Report {
        /// A log file.
        log: PathBuf,
        /// Output directory (default: `<log session>_report` next to the log).
        #[arg(long, value_name = "DIR")]
        out_dir: Option<PathBuf>,
        /// `cyclictest -h N` output of the same run, overlaid on the latency figure.
        #[arg(long, value_name = "FILE")]
        cyclictest: Option<PathBuf>,
    },
    /// Heatmaps of the fuzzy inference surfaces (CSV e,ec,u_kp,u_kd from `hiprehab fuzzy surface`).
    FuzzySurface {
        /// The CSV file.
        csv: PathBuf,
        /// Output .png/.svg file or directory.
        out: PathBuf,
    },
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Some(Command::Report {
            log,
            out_dir,
            cyclictest,
        }) => {
            let out = out_dir.unwrap_or_else(|| hiprehab_log::plot::default_report_dir(&log));
            let opts = hiprehab_log::ReportOptions { cyclictest };
            hiprehab_log::report_with(&log, &out, &opts).map(|p| {
                for f in p.all() {
                    println!("{}", f.display());
                }
            })
        }
        Some(Command::FuzzySurface { csv, out }) => hiprehab_log::plot_fuzzy_surface(&csv, &out)
            .map(|files| {
                for f in files {
                    println!("{}", f.display());
                }
            }),
        None => {
            let stop = Arc::new(AtomicBool::new(false));
            let s = stop.clone();
            if let Err(e) = ctrlc::set_handler(move || s.store(true, Ordering::Relaxed)) {
                eprintln!("hiprehab-logger: cannot install the signal handler: {e}");
                return ExitCode::FAILURE;
            }
            run(&cli.args, stop).map(|_| ())
        }
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("hiprehab-logger: error: {e:#}");
            // a configuration it refuses: the exit code of every hiprehab process for one
            if e.chain()
                .any(|c| c.is::<hiprehab_core::config::ConfigError>())
            {
                ExitCode::from(hiprehab_core::config::EXIT_CONFIG_INVALID as u8)
            } else {
                ExitCode::FAILURE
            }
        }
    }
}
