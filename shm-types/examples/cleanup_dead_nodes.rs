//! Removes the stale resources of crashed hiprehab processes in the current domain, as the
//! daemon and motor-io do at start-up.
//!
//! ```text
//! cargo run -p hiprehab-shm-types --example cleanup_dead_nodes
//! ```

use hiprehab_shm::iceoryx2::prelude::ipc;
use hiprehab_shm::*;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let config = config_from_env()?;
    let report = cleanup_dead_nodes::<ipc::Service>(&config)?;
    println!(
        "alive {}, dead cleaned {}, cleanup failed {}, inaccessible/undefined {}",
        report.alive, report.cleaned, report.failed, report.other
    );
    Ok(())
}
