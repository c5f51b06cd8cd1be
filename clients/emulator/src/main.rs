//! `hiprehab-emulator`: see the library documentation (`hiprehab_emulator`).

use std::process::ExitCode;

use clap::Parser;

fn main() -> ExitCode {
    let args = hiprehab_emulator::cli::Args::parse();
    match hiprehab_emulator::run::run(&args) {
        Ok(summary) => {
            println!("{summary}");
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("hiprehab-emulator: error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
