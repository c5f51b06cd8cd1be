//! Bounded waits on file descriptors: one `ppoll(2)` wrapper for every loop that waits for input
//! with a deadline (motor-io's command event and serial port, the emulator's links).

/// A `pollfd` asking for input on `fd`.
pub const fn poll_in(fd: libc::c_int) -> libc::pollfd {
    libc::pollfd {
        fd,
        events: libc::POLLIN,
        revents: 0,
    }
}

/// `ppoll(2)` on `fds` for at most `timeout_ns`, without changing the signal mask; each entry's
/// `revents` is set. Returns the number of entries with events; a signal ends the wait early
/// with `Ok(0)` (the caller looks at its shutdown flag). Allocation-free, no other system call.
pub fn ppoll_ns(fds: &mut [libc::pollfd], timeout_ns: u64) -> std::io::Result<usize> {
    let ts = libc::timespec {
        tv_sec: (timeout_ns / 1_000_000_000) as libc::time_t,
        tv_nsec: (timeout_ns % 1_000_000_000) as libc::c_long,
    };
    // SAFETY: `fds` is a valid, exclusively borrowed pollfd array of the given length; `ts` is a
    // valid timespec; a null signal mask leaves the mask unchanged.
    let rc = unsafe {
        libc::ppoll(
            fds.as_mut_ptr(),
            fds.len() as libc::nfds_t,
            &ts,
            core::ptr::null(),
        )
    };
    if rc >= 0 {
        return Ok(rc as usize);
    }
    let e = std::io::Error::last_os_error();
    if e.raw_os_error() == Some(libc::EINTR) {
        for p in fds.iter_mut() {
            p.revents = 0;
        }
        Ok(0)
    } else {
        Err(e)
    }
}

/// `revents` of an entry that failed (error, hang-up, invalid descriptor) without input: such an
/// entry makes every poll return at once, so a loop must not keep polling it.
pub const fn failed_without_input(p: &libc::pollfd) -> bool {
    p.revents & libc::POLLIN == 0
        && p.revents & (libc::POLLERR | libc::POLLHUP | libc::POLLNVAL) != 0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn times_out_sees_input_and_sees_a_hang_up() {
        let mut fds = [0 as libc::c_int; 2];
        // SAFETY: a valid array of two descriptors.
        assert_eq!(unsafe { libc::pipe(fds.as_mut_ptr()) }, 0);
        let (r, w) = (fds[0], fds[1]);
        let mut p = [poll_in(r)];
        let t0 = crate::now_ns();
        assert_eq!(ppoll_ns(&mut p, 2_000_000).unwrap(), 0);
        assert!(crate::now_ns() - t0 >= 2_000_000, "waited the timeout");
        // SAFETY: writing one byte from a valid buffer to our pipe.
        assert_eq!(unsafe { libc::write(w, b"x".as_ptr().cast(), 1) }, 1);
        assert_eq!(ppoll_ns(&mut p, 1_000_000_000).unwrap(), 1);
        assert!(p[0].revents & libc::POLLIN != 0 && !failed_without_input(&p[0]));
        let mut b = [0u8; 1];
        // SAFETY: reading one byte into a valid buffer; then closing our write end.
        unsafe {
            assert_eq!(libc::read(r, b.as_mut_ptr().cast(), 1), 1);
            libc::close(w);
        }
        assert_eq!(ppoll_ns(&mut p, 1_000_000_000).unwrap(), 1);
        assert!(failed_without_input(&p[0]), "revents {:#x}", p[0].revents);
        // SAFETY: closing our read end.
        unsafe { libc::close(r) };
    }
}
