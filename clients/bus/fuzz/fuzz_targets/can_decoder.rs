//! Arbitrary CAN frames through the CAN decoder. Input layout, repeated:
//! id (2 bytes LE), len (1 byte), data (8 bytes); a 16-byte prefix selects
//! the configured node set. Checks: no panic; every accepted frame re-encodes
//! to itself; accepted messages belong to configured nodes; counters add up.
#![no_main]

use hiprehab_bus::can::{CanDecoder, CanFrame, NodeSet};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Some((mask, frames)) = data.split_first_chunk::<16>() else {
        return;
    };
    let mask = u128::from_le_bytes(*mask);
    let ids: Vec<u8> = (1..=127u8).filter(|&i| mask & (1u128 << i) != 0).collect();
    let nodes = NodeSet::from_ids(&ids).expect("ids are distinct and in range");
    let mut dec = CanDecoder::new(nodes);
    let mut count = 0u64;
    for raw in frames.chunks_exact(11) {
        let mut data = [0u8; 8];
        data.copy_from_slice(&raw[3..11]);
        let frame = CanFrame {
            id: u16::from_le_bytes([raw[0], raw[1]]),
            len: raw[2],
            data,
        };
        count += 1;
        if let Ok(msg) = dec.decode(&frame) {
            let back = msg.encode();
            assert_eq!(
                (back.id, back.len, back.payload()),
                (frame.id, frame.len, frame.payload()),
                "accepted frames are canonical"
            );
            if let Some(node) = msg.node() {
                assert!(nodes.contains(node));
            }
        }
    }
    let s = dec.stats();
    assert_eq!(s.frames_ok + s.errors(), count);
});
