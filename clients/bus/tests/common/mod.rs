//! Independent reference implementations used as test oracles.
#![allow(dead_code)]

/// Bit-by-bit CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF), written
/// independently of the table-driven one in the crate.
pub fn crc16_reference(data: &[u8]) -> u16 {
    let mut crc: u16 = 0xFFFF;
    for &byte in data {
        crc ^= u16::from(byte) << 8;
        for _ in 0..8 {
            crc = if crc & 0x8000 != 0 {
                (crc << 1) ^ 0x1021
            } else {
                crc << 1
            };
        }
    }
    crc
}

/// Textbook COBS encoder (Cheshire & Baker), plus the 0x00 delimiter.
pub fn cobs_reference(data: &[u8]) -> Vec<u8> {
    let mut out = vec![0u8];
    let mut code_idx = 0;
    let mut code = 1u8;
    for &b in data {
        if b == 0 {
            out[code_idx] = code;
            code_idx = out.len();
            out.push(0);
            code = 1;
        } else {
            out.push(b);
            code += 1;
            if code == 0xFF {
                out[code_idx] = code;
                code_idx = out.len();
                out.push(0);
                code = 1;
            }
        }
    }
    out[code_idx] = code;
    out.push(0);
    out
}

/// A wire frame for an arbitrary body: body + CRC (LE), COBS, delimiter.
pub fn frame_with_crc(body: &[u8]) -> Vec<u8> {
    let mut full = body.to_vec();
    full.extend_from_slice(&crc16_reference(body).to_le_bytes());
    cobs_reference(&full)
}
