//! Command line of `hiprehab-motor-io`.

use std::path::PathBuf;

use clap::Parser;
pub use hiprehab_core::config::BackendKind;
use hiprehab_core::config::RtPolicy;

/// hiprehab motor I/O: subscribes to the daemon's motor commands, drives the motors through one
/// backend and publishes their feedback; stops every motor when commands stop.
///
/// The iceoryx2 domain comes from HIPREHAB_IOX2_PREFIX / HIPREHAB_IOX2_ROOT, as for every
/// hiprehab process.
#[derive(Debug, Clone, Parser)]
#[command(name = "hiprehab-motor-io", version)]
pub struct Args {
    /// Configuration file (sections robot.legs, plant, motor_io are used). Default: the search
    /// order of every binary (`hiprehab_core::config::locate`: $HIPREHAB_CONFIG, the checkout's
    /// config/hiprehab.toml, /etc/hiprehab/hiprehab.toml).
    #[arg(long)]
    pub config: Option<PathBuf>,

    /// Motor backend [default: motor_io.backend of the config].
    #[arg(long, value_enum)]
    pub backend: Option<BackendKind>,

    /// CPU core to pin the loop thread to [default: motor_io.cpu].
    #[arg(long)]
    pub cpu: Option<usize>,

    /// SCHED_FIFO priority of the loop thread, 1..=99 [default: motor_io.priority].
    #[arg(long, value_parser = clap::value_parser!(u8).range(1..=99))]
    pub priority: Option<u8>,

    /// Missing real-time rights (CAP_SYS_NICE/RLIMIT_RTPRIO, RLIMIT_MEMLOCK, CPU): refuse to
    /// start, or warn once and run degraded.
    #[arg(long, value_enum, default_value_t = RtPolicy::Require)]
    pub rt: RtPolicy,

    /// Watchdog: no valid command for this long stops every motor (0 V) and sets
    /// CommandTimeout in the feedback; also the largest accepted command age. At least two
    /// control periods.
    #[arg(long, default_value_t = 20, value_parser = clap::value_parser!(u64).range(1..=10_000))]
    pub command_timeout_ms: u64,

    /// `can_cia402` backend: each SDO answer of a drive during its boot within this, ms
    /// (CiA 301 sets no value; 100 suits drives that answer from RAM, a slower drive or an
    /// emulated CPU needs more).
    #[arg(long, default_value_t = 100, value_parser = clap::value_parser!(u64).range(1..=10_000))]
    pub sdo_timeout_ms: u64,

    /// `serial` backend: the device [default: motor_io.serial_device].
    #[arg(long, value_name = "PATH")]
    pub serial_device: Option<String>,

    /// `serial` backend: the baud rate [default: motor_io.serial_baud].
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u32).range(1..))]
    pub baud: Option<u32>,

    /// The daemon's executable: only commands of the single motor-command publisher whose
    /// process runs this file (`/proc/<pid>/exe`) are applied [default: `hiprehabd` next to
    /// this executable].
    #[arg(long, value_name = "PATH")]
    pub daemon_exe: Option<PathBuf>,

    /// `can` backend with one leg: the CAN interface [default: motor_io.can_ifaces, one per
    /// leg].
    #[arg(long, value_name = "IFACE")]
    pub iface: Option<String>,
}
