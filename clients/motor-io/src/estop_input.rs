//! motor-io's E-stop input (docs/PROTOCOL.md §8): [`hiprehab_shm::estop::ESTOP_SIGNAL`] trips,
//! [`hiprehab_shm::estop::ESTOP_RELEASE_SIGNAL`] asks for the release. The handlers only set an
//! atomic flag (async-signal-safe); the loop takes the flags after every wake-up. The signals are
//! blocked in motor-io's other threads, so the kernel delivers them to the loop thread and its
//! `ppoll` returns at once (otherwise the loop sees the flag at its next wake-up, at most one
//! sample slot later).
//!
//! The E-stop socket ([`EstopSocket`], `hiprehab_shm::estop::estop_socket`) is the input of the
//! operators, who are members of the service's group but not its user, so `kill` is refused to
//! them: its thread ([`spawn_socket_thread`]) reads each datagram, and for a trip or a release
//! request sets the same flag as the signal and sends that signal to the loop thread
//! (`tgkill`), which wakes it as the operator's own signal would. One latch, taken in one place
//! (the loop, before it looks at any command); the loop never touches the socket.
//!
//! The pidfile `hiprehab estop` reads (`hiprehab_shm::estop::motor_io_pidfile`) and the socket
//! are created when the loop starts and removed when it stops.

use std::os::fd::{AsRawFd, FromRawFd, OwnedFd};
use std::os::unix::fs::{FileTypeExt, PermissionsExt};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;

use hiprehab_shm::estop::{EstopRequest, ESTOP_RELEASE_SIGNAL, ESTOP_SIGNAL, ESTOP_SOCKET_MODE};

static TRIPPED: AtomicBool = AtomicBool::new(false);
static RELEASE: AtomicBool = AtomicBool::new(false);

extern "C" fn on_signal(sig: libc::c_int) {
    if sig == ESTOP_SIGNAL {
        TRIPPED.store(true, Ordering::SeqCst);
    } else if sig == ESTOP_RELEASE_SIGNAL {
        RELEASE.store(true, Ordering::SeqCst);
    }
}

fn mask() -> libc::sigset_t {
    // SAFETY: plain libc calls on a local, zero-initialised set.
    unsafe {
        let mut set: libc::sigset_t = core::mem::zeroed();
        libc::sigemptyset(&mut set);
        libc::sigaddset(&mut set, ESTOP_SIGNAL);
        libc::sigaddset(&mut set, ESTOP_RELEASE_SIGNAL);
        set
    }
}

/// Installs the handlers (no `SA_RESTART`: a blocking call of the loop returns with EINTR).
pub fn install() -> std::io::Result<()> {
    for sig in [ESTOP_SIGNAL, ESTOP_RELEASE_SIGNAL] {
        // SAFETY: the handler only stores to atomics, which is async-signal-safe.
        let rc = unsafe {
            let mut sa: libc::sigaction = core::mem::zeroed();
            sa.sa_sigaction = on_signal as *const () as usize;
            libc::sigemptyset(&mut sa.sa_mask);
            sa.sa_flags = 0;
            libc::sigaction(sig, &sa, core::ptr::null_mut())
        };
        if rc != 0 {
            return Err(std::io::Error::last_os_error());
        }
    }
    Ok(())
}

/// Blocks both signals in the calling thread (every thread but the loop's; threads inherit it).
pub fn block_in_this_thread() {
    let set = mask();
    // SAFETY: a valid set; only this thread's mask changes.
    unsafe {
        libc::pthread_sigmask(libc::SIG_BLOCK, &set, core::ptr::null_mut());
    }
}

/// Unblocks both signals in the calling thread (the loop thread, after the others started).
pub fn unblock_in_this_thread() {
    let set = mask();
    // SAFETY: as above.
    unsafe {
        libc::pthread_sigmask(libc::SIG_UNBLOCK, &set, core::ptr::null_mut());
    }
}

/// `true` once per trip signal received since the last call.
pub fn take_trip() -> bool {
    TRIPPED.swap(false, Ordering::SeqCst)
}

/// `true` once per release signal received since the last call.
pub fn take_release() -> bool {
    RELEASE.swap(false, Ordering::SeqCst)
}

/// The pidfile, removed on drop.
#[derive(Debug)]
pub struct Pidfile(PathBuf);

impl Pidfile {
    /// Writes this process' pid to `path` (atomically: a temporary file renamed over it).
    pub fn create(path: &Path) -> std::io::Result<Self> {
        let tmp = path.with_extension("pid.tmp");
        std::fs::write(&tmp, format!("{}\n", std::process::id()))?;
        std::fs::rename(&tmp, path)?;
        Ok(Self(path.to_owned()))
    }

    /// Where it is.
    pub fn path(&self) -> &Path {
        &self.0
    }
}

impl Drop for Pidfile {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
    }
}

/// The calling thread's kernel thread id (the loop thread's, for [`spawn_socket_thread`]).
pub fn this_thread_tid() -> libc::pid_t {
    // SAFETY: gettid has no arguments and cannot fail.
    unsafe { libc::syscall(libc::SYS_gettid) as libc::pid_t }
}

/// What the E-stop socket received (the exit summary's figures).
#[derive(Debug, Default)]
pub struct SocketCounters {
    /// Trip datagrams.
    pub trips: AtomicU64,
    /// Release-request datagrams.
    pub release_requests: AtomicU64,
    /// Datagrams that were neither (another version, garbage, truncated): counted, ignored.
    pub ignored: AtomicU64,
}

impl SocketCounters {
    /// `(trips, release requests, ignored)`.
    pub fn snapshot(&self) -> (u64, u64, u64) {
        (
            self.trips.load(Ordering::Relaxed),
            self.release_requests.load(Ordering::Relaxed),
            self.ignored.load(Ordering::Relaxed),
        )
    }
}

/// motor-io's E-stop socket: a Unix datagram socket bound at its path, mode
/// [`ESTOP_SOCKET_MODE`], receiving the sender's credentials (`SO_PASSCRED`) with every
/// datagram. The file is removed on drop.
#[derive(Debug)]
pub struct EstopSocket {
    fd: OwnedFd,
    path: PathBuf,
}

/// A datagram sender's `(pid, uid, gid)` as the kernel attests it (SO_PASSCRED).
type Credentials = (i32, u32, u32);

impl EstopSocket {
    /// Binds the socket at `path`. A socket file left there by a dead motor-io is replaced (a
    /// live one cannot be: motor-io opens its single-publisher feedback port before this); any
    /// other file there is an error. The group is the directory's (the 2770 root is set-group-ID,
    /// so `hiprehab`), the mode [`ESTOP_SOCKET_MODE`].
    pub fn bind(path: &Path) -> std::io::Result<Self> {
        match std::fs::symlink_metadata(path) {
            Ok(m) if m.file_type().is_socket() => std::fs::remove_file(path)?,
            Ok(_) => {
                return Err(std::io::Error::new(
                    std::io::ErrorKind::AlreadyExists,
                    "exists and is not a socket",
                ))
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => return Err(e),
        }
        let bytes = std::os::unix::ffi::OsStrExt::as_bytes(path.as_os_str());
        // SAFETY: plain socket calls on a descriptor this function owns; the address is a
        // zeroed sockaddr_un with a NUL-terminated path that fits (checked).
        unsafe {
            let raw = libc::socket(libc::AF_UNIX, libc::SOCK_DGRAM | libc::SOCK_CLOEXEC, 0);
            if raw < 0 {
                return Err(std::io::Error::last_os_error());
            }
            let fd = OwnedFd::from_raw_fd(raw);
            let mut addr: libc::sockaddr_un = core::mem::zeroed();
            addr.sun_family = libc::AF_UNIX as libc::sa_family_t;
            if bytes.len() >= addr.sun_path.len() {
                return Err(std::io::Error::new(
                    std::io::ErrorKind::InvalidInput,
                    "path too long for a socket",
                ));
            }
            for (d, s) in addr.sun_path.iter_mut().zip(bytes) {
                *d = *s as libc::c_char;
            }
            let one: libc::c_int = 1;
            if libc::setsockopt(
                raw,
                libc::SOL_SOCKET,
                libc::SO_PASSCRED,
                (&one as *const libc::c_int).cast(),
                core::mem::size_of::<libc::c_int>() as libc::socklen_t,
            ) != 0
            {
                return Err(std::io::Error::last_os_error());
            }
            if libc::bind(
                raw,
                (&addr as *const libc::sockaddr_un).cast(),
                core::mem::size_of::<libc::sockaddr_un>() as libc::socklen_t,
            ) != 0
            {
                return Err(std::io::Error::last_os_error());
            }
            let socket = Self {
                fd,
                path: path.to_owned(),
            };
            // bind created the file with the umask's mode; this is the one that counts
            std::fs::set_permissions(path, std::fs::Permissions::from_mode(ESTOP_SOCKET_MODE))?;
            Ok(socket)
        }
    }

    /// Where it is.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// One datagram within `timeout_ns` (`None` on time-out): its bytes (at most `buf.len()`;
    /// the datagram's own length is returned, so a longer one is seen as such) and the sender's
    /// `(pid, uid, gid)` as the kernel attests it.
    fn receive(
        &self,
        buf: &mut [u8],
        timeout_ns: u64,
    ) -> std::io::Result<Option<(usize, Option<Credentials>)>> {
        let mut pfd = [hiprehab_rt::poll_in(self.fd.as_raw_fd())];
        if hiprehab_rt::ppoll_ns(&mut pfd, timeout_ns)? == 0 {
            return Ok(None);
        }
        // SAFETY: recvmsg into `buf` and a control buffer sized for one SCM_CREDENTIALS, both
        // alive for the call; the control messages are walked with the libc macros.
        unsafe {
            let mut iov = libc::iovec {
                iov_base: buf.as_mut_ptr().cast(),
                iov_len: buf.len(),
            };
            let mut control = [0u64; 8];
            let mut msg: libc::msghdr = core::mem::zeroed();
            msg.msg_iov = &mut iov;
            msg.msg_iovlen = 1;
            msg.msg_control = control.as_mut_ptr().cast();
            msg.msg_controllen = core::mem::size_of_val(&control) as _;
            let n = libc::recvmsg(
                self.fd.as_raw_fd(),
                &mut msg,
                libc::MSG_DONTWAIT | libc::MSG_TRUNC,
            );
            if n < 0 {
                let e = std::io::Error::last_os_error();
                return match e.kind() {
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::Interrupted => Ok(None),
                    _ => Err(e),
                };
            }
            let mut peer = None;
            let mut cmsg = libc::CMSG_FIRSTHDR(&msg);
            while !cmsg.is_null() {
                if (*cmsg).cmsg_level == libc::SOL_SOCKET
                    && (*cmsg).cmsg_type == libc::SCM_CREDENTIALS
                {
                    let cred: libc::ucred = core::ptr::read_unaligned(libc::CMSG_DATA(cmsg).cast());
                    peer = Some((cred.pid, cred.uid, cred.gid));
                }
                cmsg = libc::CMSG_NXTHDR(&msg, cmsg);
            }
            Ok(Some((n as usize, peer)))
        }
    }
}

impl Drop for EstopSocket {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.path);
    }
}

/// Sets `flag` and sends `sig` to the loop thread `loop_tid`, whose handler sets it again and
/// whose `ppoll` returns at once. Should the signal fail, the flag alone is seen at the loop's
/// next wake-up (at most one sample slot later).
fn raise_in_loop(flag: &AtomicBool, sig: libc::c_int, loop_tid: libc::pid_t) {
    flag.store(true, Ordering::SeqCst);
    // SAFETY: tgkill to a thread of this process with a valid signal number.
    unsafe {
        libc::syscall(libc::SYS_tgkill, libc::getpid(), loop_tid, sig);
    }
}

/// The E-stop socket's thread: every datagram read at once; a trip or release request raised in
/// the loop thread `loop_tid` (as the signals do), who sent it logged (uid, gid, pid: the
/// kernel's credentials, not the sender's word), anything else counted and ignored. Ends when
/// `shutdown` is set (seen within 100 ms); it owns the socket, so the file goes with it.
/// Started after the real-time set-up, it runs at motor-io's priority: it sleeps in `ppoll`
/// until a datagram comes and then takes microseconds.
pub fn spawn_socket_thread(
    socket: EstopSocket,
    loop_tid: libc::pid_t,
    counters: Arc<SocketCounters>,
    shutdown: Arc<AtomicBool>,
) -> std::io::Result<std::thread::JoinHandle<()>> {
    std::thread::Builder::new().name("estop-input".into()).spawn(move || {
        let mut buf = [0u8; 64];
        let mut failures = 0u32;
        while !shutdown.load(Ordering::SeqCst) {
            let (len, peer) = match socket.receive(&mut buf, 100_000_000) {
                Ok(Some(r)) => r,
                Ok(None) => continue,
                Err(e) => {
                    // never spin on a broken descriptor; the signal input stays
                    failures += 1;
                    eprintln!("hiprehab-motor-io: E-stop socket {}: {e}", socket.path().display());
                    if failures > 10 {
                        eprintln!("hiprehab-motor-io: WARNING: E-stop socket given up; the signal input remains");
                        return;
                    }
                    std::thread::sleep(std::time::Duration::from_millis(100));
                    continue;
                }
            };
            let who = match peer {
                Some((pid, uid, gid)) => format!("uid {uid} gid {gid} pid {pid}"),
                None => "a sender without credentials".to_owned(),
            };
            match EstopRequest::decode(&buf[..len.min(buf.len())]).filter(|_| len <= buf.len()) {
                Some(EstopRequest::Trip) => {
                    raise_in_loop(&TRIPPED, ESTOP_SIGNAL, loop_tid);
                    counters.trips.fetch_add(1, Ordering::Relaxed);
                    eprintln!("hiprehab-motor-io: E-STOP from the E-stop socket by {who}: every motor braked, latched");
                }
                Some(EstopRequest::ReleaseRequest) => {
                    raise_in_loop(&RELEASE, ESTOP_RELEASE_SIGNAL, loop_tid);
                    counters.release_requests.fetch_add(1, Ordering::Relaxed);
                    eprintln!("hiprehab-motor-io: E-stop release requested on the E-stop socket by {who}");
                }
                None => {
                    let n = counters.ignored.fetch_add(1, Ordering::Relaxed) + 1;
                    if n <= 10 || n.is_power_of_two() {
                        eprintln!("hiprehab-motor-io: E-stop socket: ignored a datagram of {len} bytes from {who} (not a request; {n} so far)");
                    }
                }
            }
        }
        drop(socket);
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The socket thread raises the same flags as the signals, in the loop thread; anything that
    /// is not exactly a request is counted and ignored.
    #[test]
    fn socket_datagrams_raise_the_signal_flags_and_garbage_is_ignored() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("x_estop.sock");
        std::fs::write(&path, b"not a socket").unwrap();
        assert!(
            EstopSocket::bind(&path).is_err(),
            "a regular file is not replaced"
        );
        std::fs::remove_file(&path).unwrap();
        let socket = EstopSocket::bind(&path).unwrap();
        assert_eq!(
            std::fs::metadata(&path).unwrap().permissions().mode() & 0o7777,
            ESTOP_SOCKET_MODE
        );
        install().unwrap();
        // This test thread plays the loop: the flags must be set and the signal delivered here.
        let tid = this_thread_tid();
        let counters = Arc::new(SocketCounters::default());
        let shutdown = Arc::new(AtomicBool::new(false));
        let _ = take_trip();
        let _ = take_release();
        let thread =
            spawn_socket_thread(socket, tid, Arc::clone(&counters), Arc::clone(&shutdown)).unwrap();
        let tx = std::os::unix::net::UnixDatagram::unbound().unwrap();
        let wait = |what: &str, f: &dyn Fn() -> bool| {
            let t = std::time::Instant::now();
            while !f() {
                assert!(t.elapsed() < std::time::Duration::from_secs(5), "{what}");
                std::thread::sleep(std::time::Duration::from_millis(1));
            }
        };
        for garbage in [
            &b"ESTOP"[..],
            b"ESTOP",
            b"ESTOP
",
            &[0u8; 200][..],
            b"",
        ] {
            tx.send_to(garbage, &path).unwrap();
        }
        wait("5 datagrams ignored", &|| counters.snapshot().2 == 5);
        assert!(!take_trip() && !take_release(), "garbage raised a flag");
        tx.send_to(EstopRequest::Trip.encode(), &path).unwrap();
        wait("trip counted", &|| counters.snapshot().0 == 1);
        assert!(take_trip() && !take_release());
        tx.send_to(EstopRequest::ReleaseRequest.encode(), &path)
            .unwrap();
        wait("release counted", &|| counters.snapshot().1 == 1);
        assert!(take_release() && !take_trip());
        shutdown.store(true, Ordering::SeqCst);
        thread.join().unwrap();
        assert!(!path.exists(), "the socket file goes with the thread");
    }

    #[test]
    fn the_shared_signal_numbers_are_the_platforms() {
        assert_eq!(hiprehab_shm::estop::ESTOP_SIGNAL, libc::SIGUSR1);
        assert_eq!(hiprehab_shm::estop::ESTOP_RELEASE_SIGNAL, libc::SIGUSR2);
    }
}
