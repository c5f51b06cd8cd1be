//! `hiprehab-motor-io`: see the library documentation (`hiprehab_motor_io`).

use std::process::ExitCode;

use clap::Parser;

/// The loop thread allocates from a static TLSF pool (iceoryx2's per-sample bookkeeping), every
/// other thread from the system allocator; see `hiprehab_rt::rt_alloc`.
#[global_allocator]
static ALLOCATOR: hiprehab_rt::RtAllocator = hiprehab_rt::RtAllocator;

fn main() -> ExitCode {
    let args = hiprehab_motor_io::cli::Args::parse();
    match hiprehab_motor_io::app::run(&args) {
        Ok(summary) => {
            println!("{summary}");
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("hiprehab-motor-io: error: {e:#}");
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
