//! motor-io's E-stop input (docs/PROTOCOL.md §8): [`hiprehab_shm::estop::ESTOP_SIGNAL`] trips,
//! [`hiprehab_shm::estop::ESTOP_RELEASE_SIGNAL`] asks for the release. The handlers only set an
//! atomic flag (async-signal-safe); the loop takes the flags after every wake-up. The signals are
//! blocked in motor-io's other threads, so the kernel delivers them to the loop thread and its
//! `ppoll` returns at once (otherwise the loop sees the flag at its next wake-up, at most one
//! sample slot later).
//!
//! The pidfile `hiprehab estop` reads (`hiprehab_shm::estop::motor_io_pidfile`) is written when
//! the loop starts and removed when it stops.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};

use hiprehab_shm::estop::{ESTOP_RELEASE_SIGNAL, ESTOP_SIGNAL};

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

#[cfg(test)]
mod tests {
    #[test]
    fn the_shared_signal_numbers_are_the_platforms() {
        assert_eq!(hiprehab_shm::estop::ESTOP_SIGNAL, libc::SIGUSR1);
        assert_eq!(hiprehab_shm::estop::ESTOP_RELEASE_SIGNAL, libc::SIGUSR2);
    }
}
