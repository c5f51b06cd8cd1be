//! `hiprehab-motor-io`: see the library documentation (`hiprehab_motor_io`).

use std::process::ExitCode;

use clap::Parser;

#[global_allocator]
static ALLOCATOR: hiprehab_motor_io::alloc_count::CountingAllocator =
    hiprehab_motor_io::alloc_count::CountingAllocator;

fn main() -> ExitCode {
    let args = hiprehab_motor_io::cli::Args::parse();
    match hiprehab_motor_io::app::run(&args) {
        Ok(summary) => {
            println!("{summary}");
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("hiprehab-motor-io: error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
