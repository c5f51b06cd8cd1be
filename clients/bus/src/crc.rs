//! CRC-16/CCITT-FALSE: width 16, polynomial 0x1021, init 0xFFFF, no input or
//! output reflection, no final XOR. Check value: `"123456789"` → `0x29B1`.
//!
//! Table driven (one 512-byte table built at compile time); it is a dozen
//! lines, so the crate carries no CRC dependency.

const POLY: u16 = 0x1021;
const INIT: u16 = 0xFFFF;

const TABLE: [u16; 256] = build_table();

// Only evaluated at compile time: an out-of-range index would fail the build.
#[allow(clippy::indexing_slicing)]
const fn build_table() -> [u16; 256] {
    let mut table = [0u16; 256];
    let mut i = 0;
    while i < 256 {
        let mut crc = (i as u16) << 8;
        let mut bit = 0;
        while bit < 8 {
            crc = if crc & 0x8000 != 0 {
                (crc << 1) ^ POLY
            } else {
                crc << 1
            };
            bit += 1;
        }
        table[i] = crc;
        i += 1;
    }
    table
}

/// CRC-16/CCITT-FALSE of `data`.
pub fn crc16_ccitt_false(data: &[u8]) -> u16 {
    data.iter().fold(INIT, |crc, &byte| {
        let idx = usize::from(((crc >> 8) as u8) ^ byte);
        // `idx` < 256 by construction; `get` keeps the no-panic lint happy.
        let entry = TABLE.get(idx).copied().unwrap_or(0);
        (crc << 8) ^ entry
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn check_value() {
        assert_eq!(crc16_ccitt_false(b"123456789"), 0x29B1);
        assert_eq!(crc16_ccitt_false(b""), 0xFFFF);
        // Known table entries of the 0x1021 polynomial.
        assert_eq!(TABLE[1], 0x1021);
        assert_eq!(TABLE[0x80], 0x9188);
        assert_eq!(TABLE[0xFF], 0x1EF0);
    }
}
