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
