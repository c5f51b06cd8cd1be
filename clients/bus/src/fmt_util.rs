//! Allocation-free number formatting for human-readable error messages.

use core::fmt::{self, Write};

/// A number printed with at most `decimals` decimals and trailing zeros (and a
/// trailing dot) removed: `Num(852.450, 2)` → `852.45`, `Num(70.0, 1)` → `70`.
pub(crate) struct Num(pub f64, pub usize);

struct StackBuf {
    buf: [u8; 64],
    len: usize,
}

impl Write for StackBuf {
    fn write_str(&mut self, s: &str) -> fmt::Result {
        let end = self.len.checked_add(s.len()).ok_or(fmt::Error)?;
        let dst = self.buf.get_mut(self.len..end).ok_or(fmt::Error)?;
        dst.copy_from_slice(s.as_bytes());
        self.len = end;
        Ok(())
    }
}

impl fmt::Display for Num {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let mut sb = StackBuf {
            buf: [0; 64],
            len: 0,
        };
        if write!(sb, "{:.*}", self.1, self.0).is_err() {
            // Does not fit in 64 bytes (astronomic value): print it as is.
            return write!(f, "{}", self.0);
        }
        let mut text =
            core::str::from_utf8(sb.buf.get(..sb.len).unwrap_or(&[])).map_err(|_| fmt::Error)?;
        if text.contains('.') {
            text = text.trim_end_matches('0').trim_end_matches('.');
        }
        if text == "-0" {
            text = "0";
        }
        f.write_str(text)
    }
}

/// A bit rate: `1 Mbit/s`, `500 kbit/s`, `83333 bit/s`.
pub(crate) struct BitRate(pub u32);

impl fmt::Display for BitRate {
    // `u32::is_multiple_of` needs Rust 1.87; the workspace MSRV is 1.85.
    #[allow(clippy::manual_is_multiple_of)]
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let bps = self.0;
        if bps >= 1_000_000 && bps % 1_000 == 0 {
            write!(f, "{} Mbit/s", Num(f64::from(bps) / 1e6, 3))
        } else if bps >= 1_000 && bps % 1_000 == 0 {
            write!(f, "{} kbit/s", bps / 1_000)
        } else {
            write!(f, "{bps} bit/s")
        }
    }
}

/// A duration given in seconds, printed in milliseconds: `1 ms`, `1.218 ms`.
pub(crate) struct Millis(pub f64);

impl fmt::Display for Millis {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} ms", Num(self.0 * 1e3, 3))
    }
}

/// A fraction printed as a percentage with one decimal: `0.8524` → `85.2 %`.
pub(crate) struct Percent(pub f64);

impl fmt::Display for Percent {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} %", Num(self.0 * 100.0, 1))
    }
}
