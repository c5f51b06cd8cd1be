//! Probes of kernel features a process needs before it starts its loop.

/// `Err` with the reason (and the fix) when this kernel cannot open a raw CAN socket at all: no
/// CAN support built in or loaded (like this project's development host), or no right to.
pub fn probe_can_raw() -> Result<(), String> {
    // SAFETY: plain socket(2); the descriptor is closed right away.
    let fd = unsafe { libc::socket(libc::PF_CAN, libc::SOCK_RAW, libc::CAN_RAW) };
    if fd < 0 {
        let e = std::io::Error::last_os_error();
        if matches!(
            e.raw_os_error(),
            Some(libc::EAFNOSUPPORT) | Some(libc::EPROTONOSUPPORT)
        ) {
            return Err(format!(
                "this kernel has no CAN (modprobe can-raw / vcan?): socket(PF_CAN, SOCK_RAW, CAN_RAW): {e}"
            ));
        }
        return Err(format!("cannot open a CAN socket: {e}"));
    }
    // SAFETY: we own fd.
    unsafe { libc::close(fd) };
    Ok(())
}
