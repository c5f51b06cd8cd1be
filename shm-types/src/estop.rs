//! The E-stop path that needs neither a healthy daemon nor a new iceoryx2 node
//! (docs/PROTOCOL.md §8). motor-io has two E-stop inputs, both tripping the same latch:
//!
//! * its **E-stop socket** [`estop_socket`] (`<root>/<prefix>estop.sock`, a Unix datagram
//!   socket mode 0660 in the domain's 2770 root: reachable by every member of group
//!   `hiprehab`, by nobody else). A datagram is [`EstopRequest::Trip`] or
//!   [`EstopRequest::ReleaseRequest`] in [`EstopRequest::encode`]'s format; anything else is
//!   counted and ignored.
//! * the signals [`ESTOP_SIGNAL`] / [`ESTOP_RELEASE_SIGNAL`] to the pid in [`motor_io_pidfile`]
//!   (root or the service user only: `kill` needs the same uid).
//!
//! `hiprehab estop` tries the socket, then the signal, then sends the `EStop` request to the
//! daemon; `hiprehab reset` asks motor-io to release (socket, else signal) before the daemon's
//! `Reset`. motor-io releases only at a fresh, not-enabled command of the daemon.
//!
//! The signal numbers are Linux's (x86-64 and aarch64); motor-io's tests pin them against `libc`.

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
/// File name (after the domain's prefix) of motor-io's E-stop socket in the domain's root.
pub const ESTOP_SOCKET_NAME: &str = "estop.sock";
/// Mode of the E-stop socket: the service user and its group may send, nobody else.
pub const ESTOP_SOCKET_MODE: u32 = 0o660;
/// Version byte, the first byte of every E-stop datagram.
pub const ESTOP_DATAGRAM_VERSION: u8 = 1;

const TRIP_DATAGRAM: &[u8] = b"\x01ESTOP";
const RELEASE_DATAGRAM: &[u8] = b"\x01RELEASE-REQUEST";

/// What a datagram on the E-stop socket asks for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EstopRequest {
    /// Brake every motor at once and latch.
    Trip,
    /// Ask for the release of the latch; motor-io releases only by the rule of
    /// docs/PROTOCOL.md §8 (a fresh, not-enabled command of the daemon within 1 s).
    ReleaseRequest,
}

impl EstopRequest {
    /// The datagram: the version byte [`ESTOP_DATAGRAM_VERSION`], then ASCII `ESTOP` or
    /// `RELEASE-REQUEST`, nothing else (no terminator).
    pub fn encode(self) -> &'static [u8] {
        match self {
            Self::Trip => TRIP_DATAGRAM,
            Self::ReleaseRequest => RELEASE_DATAGRAM,
        }
    }

    /// The request a datagram carries; `None` for anything that is not exactly one of them
    /// (another version, a prefix, trailing bytes).
    pub fn decode(datagram: &[u8]) -> Option<Self> {
        match datagram {
            TRIP_DATAGRAM => Some(Self::Trip),
            RELEASE_DATAGRAM => Some(Self::ReleaseRequest),
            _ => None,
        }
    }
}

/// `<root>/<prefix><name>` of the domain of `config`.
fn in_root(config: &Config, name: &str) -> PathBuf {
    let root = std::ffi::OsStr::from_bytes(config.global.root_path().as_bytes());
    let prefix = std::ffi::OsStr::from_bytes(config.global.prefix.as_bytes());
    let mut file = prefix.to_os_string();
    file.push(name);
    PathBuf::from(root).join(file)
}

/// `<root>/<prefix>motor-io.pid` of the domain of `config` (the root is the run directory,
/// `/run/hiprehab` under systemd; each test domain has its own).
pub fn motor_io_pidfile(config: &Config) -> PathBuf {
    in_root(config, MOTOR_IO_PIDFILE_NAME)
}

/// `<root>/<prefix>estop.sock`, next to the pidfile: motor-io's E-stop socket.
pub fn estop_socket(config: &Config) -> PathBuf {
    in_root(config, ESTOP_SOCKET_NAME)
}

/// Why a datagram did not reach motor-io's E-stop socket ([`send`]).
#[derive(Debug)]
pub struct SendError {
    /// The socket.
    pub path: PathBuf,
    /// What the kernel said.
    pub source: std::io::Error,
}

impl std::fmt::Display for SendError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let hint = match self.source.kind() {
            std::io::ErrorKind::NotFound => " (is hiprehab-motor-io running?)",
            std::io::ErrorKind::ConnectionRefused => " (a stale socket: motor-io is not running)",
            std::io::ErrorKind::PermissionDenied => {
                " (only the service user and members of its group may use it)"
            }
            std::io::ErrorKind::WouldBlock => " (its queue is full: motor-io is not reading it)",
            _ => "",
        };
        write!(
            f,
            "sending to motor-io's E-stop socket {}: {}{hint}",
            self.path.display(),
            self.source
        )
    }
}

impl std::error::Error for SendError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        Some(&self.source)
    }
}

/// Sends `request` as one datagram to the E-stop socket of the domain of `config`
/// ([`estop_socket`]). Needs no iceoryx2 node, no daemon and not motor-io's uid: a member of the
/// service's group may send. Never blocks (a full queue is an error). Returns the socket's path.
/// Used by `hiprehab estop`/`reset` and the bridge's console.
pub fn send(request: EstopRequest, config: &Config) -> Result<PathBuf, SendError> {
    let path = estop_socket(config);
    let sent = std::os::unix::net::UnixDatagram::unbound().and_then(|socket| {
        socket.set_nonblocking(true)?;
        socket.send_to(request.encode(), &path)
    });
    match sent {
        Ok(_) => Ok(path),
        Err(source) => Err(SendError { path, source }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_the_exact_datagrams_are_requests() {
        for r in [EstopRequest::Trip, EstopRequest::ReleaseRequest] {
            assert_eq!(r.encode()[0], ESTOP_DATAGRAM_VERSION);
            assert_eq!(EstopRequest::decode(r.encode()), Some(r));
            let mut longer = r.encode().to_vec();
            longer.push(0);
            assert_eq!(EstopRequest::decode(&longer), None);
            assert_eq!(
                EstopRequest::decode(&r.encode()[..r.encode().len() - 1]),
                None
            );
            assert_eq!(EstopRequest::decode(&r.encode()[1..]), None);
            let mut other_version = r.encode().to_vec();
            other_version[0] = 2;
            assert_eq!(EstopRequest::decode(&other_version), None);
        }
        assert_eq!(EstopRequest::decode(b""), None);
        assert_eq!(EstopRequest::decode(b"\x01estop"), None);
    }

    #[test]
    fn send_delivers_one_datagram_and_names_a_missing_socket() {
        let root = std::env::temp_dir().join(format!("hiprehab-estop-send-{}", std::process::id()));
        std::fs::create_dir_all(&root).unwrap();
        let config = crate::iceoryx2_config(Some("t_"), Some(&root)).unwrap();
        let e = send(EstopRequest::Trip, &config).unwrap_err();
        assert_eq!(e.source.kind(), std::io::ErrorKind::NotFound);
        assert!(
            e.to_string().contains("is hiprehab-motor-io running?"),
            "{e}"
        );
        let rx = std::os::unix::net::UnixDatagram::bind(estop_socket(&config)).unwrap();
        assert_eq!(
            send(EstopRequest::Trip, &config).unwrap(),
            estop_socket(&config)
        );
        let mut buf = [0u8; 64];
        let n = rx.recv(&mut buf).unwrap();
        assert_eq!(EstopRequest::decode(&buf[..n]), Some(EstopRequest::Trip));
        drop(rx);
        std::fs::remove_dir_all(&root).unwrap();
    }

    #[test]
    fn the_socket_lies_next_to_the_pidfile_and_fits_a_socket_path() {
        let config = crate::iceoryx2_config(
            Some("hiprehab_"),
            Some(std::path::Path::new("/run/hiprehab")),
        )
        .unwrap();
        assert_eq!(
            estop_socket(&config),
            PathBuf::from("/run/hiprehab/hiprehab_estop.sock")
        );
        assert_eq!(
            motor_io_pidfile(&config),
            PathBuf::from("/run/hiprehab/hiprehab_motor-io.pid")
        );
        // root + prefix ≤ MAX_ROOT_AND_PREFIX_LEN leaves room in sun_path (108 bytes with NUL)
        assert!(crate::MAX_ROOT_AND_PREFIX_LEN + ESTOP_SOCKET_NAME.len() < 108);
    }
}
