//! The E-stop path that needs neither a healthy daemon nor a new iceoryx2 node
//! (docs/PROTOCOL.md §8): `hiprehab estop` sends [`ESTOP_SIGNAL`] to motor-io, whose pid it reads
//! from [`motor_io_pidfile`], as well as the `EStop` request to the daemon; motor-io brakes every
//! motor at once and latches. `hiprehab reset` sends [`ESTOP_RELEASE_SIGNAL`] before the daemon's
//! `Reset`; motor-io releases only at a fresh, not-enabled command of the daemon.
//!
//! The numbers are Linux's (x86-64 and aarch64); motor-io's tests pin them against `libc`.

use std::os::unix::ffi::OsStrExt;
use std::path::PathBuf;

use iceoryx2::config::Config;
use iceoryx2::prelude::SemanticString as _;

/// `SIGUSR1`: trip motor-io's E-stop.
pub const ESTOP_SIGNAL: i32 = 10;
/// `SIGUSR2`: the operator's release of motor-io's E-stop (the reset path).
pub const ESTOP_RELEASE_SIGNAL: i32 = 12;
/// File name (after the domain's prefix) of motor-io's pidfile in the domain's root directory.
pub const MOTOR_IO_PIDFILE_NAME: &str = "motor-io.pid";

/// `<root>/<prefix>motor-io.pid` of the domain of `config` (the root is the run directory,
/// `/run/hiprehab` under systemd; each test domain has its own).
pub fn motor_io_pidfile(config: &Config) -> PathBuf {
    let root = std::ffi::OsStr::from_bytes(config.global.root_path().as_bytes());
    let prefix = std::ffi::OsStr::from_bytes(config.global.prefix.as_bytes());
    let mut name = prefix.to_os_string();
    name.push(MOTOR_IO_PIDFILE_NAME);
    PathBuf::from(root).join(name)
}
