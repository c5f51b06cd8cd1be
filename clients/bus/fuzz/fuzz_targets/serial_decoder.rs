//! Arbitrary bytes, fed in arbitrary chunk sizes, through the streaming serial
//! decoder. Checks: no panic; exactly one counted outcome per non-empty
//! delimited frame and per oversize run; every accepted message re-encodes to
//! exactly the bytes it was received as.
#![no_main]

use hiprehab_bus::serial::{SerialDecoder, SERIAL_MAX_WIRE_LEN, SERIAL_RX_BUFFER_LEN};
use libfuzzer_sys::fuzz_target;

/// Outcomes an independent model expects: one per non-empty frame of at most
/// `SERIAL_RX_BUFFER_LEN` bytes before its delimiter, one per longer run.
fn expected_outcomes(wire: &[u8]) -> u64 {
    let (mut n, mut seg) = (0u64, 0usize);
    for &b in wire {
        if b == 0 {
            if seg > 0 && seg <= SERIAL_RX_BUFFER_LEN {
                n += 1;
            }
            seg = 0;
        } else {
            seg += 1;
            if seg == SERIAL_RX_BUFFER_LEN + 1 {
                n += 1;
            }
        }
    }
    n
}

fuzz_target!(|data: &[u8]| {
    // The first byte picks the chunk size, the rest is the wire.
    let Some((&chunk, wire)) = data.split_first() else {
        return;
    };
    let chunk = usize::from(chunk).max(1);

    let mut dec = SerialDecoder::new();
    let mut outcomes = 0u64;
    let mut offset = 0usize;
    for part in wire.chunks(chunk) {
        let mut it = dec.feed(part);
        while let Some(outcome) = it.next() {
            outcomes += 1;
            // Index of the byte that produced this outcome.
            let at = offset + part.len() - it.remaining().len() - 1;
            if let Ok(msg) = outcome {
                assert_eq!(wire[at], 0, "a frame completes on a delimiter");
                let start = wire[..at]
                    .iter()
                    .rposition(|&b| b == 0)
                    .map_or(0, |i| i + 1);
                let mut buf = [0u8; SERIAL_MAX_WIRE_LEN];
                let n = msg.encode(&mut buf).expect("an accepted message encodes");
                assert_eq!(
                    &buf[..n],
                    &wire[start..=at],
                    "accepted frames are canonical"
                );
            }
        }
        offset += part.len();
    }
    let s = dec.stats();
    assert_eq!(outcomes, expected_outcomes(wire));
    assert_eq!(s.frames_ok + s.errors(), outcomes);
});
