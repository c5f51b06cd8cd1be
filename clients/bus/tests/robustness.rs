//! Fuzz-style properties: arbitrary input never panics, every outcome is
//! counted exactly once, and whatever is accepted is canonical.
//! (Coverage-guided fuzzing of the same entry points: `fuzz/`, `bench/fuzz.sh`.)

use hiprehab_bus::can::{CanDecodeError, CanDecoder, CanFrame, NodeSet};
use hiprehab_bus::serial::{
    SerialCommand, SerialDecodeError, SerialDecoder, SerialFeedback, SerialMessage,
    SERIAL_MAX_WIRE_LEN, SERIAL_RX_BUFFER_LEN,
};
use hiprehab_bus::{DriveMode, DriveStatus, WireCommand, WireFeedback};
use proptest::prelude::*;

fn valid_frame() -> impl Strategy<Value = Vec<u8>> {
    (
        any::<bool>(),
        any::<u16>(),
        any::<u32>(),
        1usize..=6,
        any::<[i32; 6]>(),
        any::<[u8; 6]>(),
    )
        .prop_map(|(is_cmd, seq, cycle, n, vals, small)| {
            let msg = if is_cmd {
                let m: Vec<_> = (0..n)
                    .map(|i| WireCommand {
                        voltage_mv: vals[i] as i16,
                        mode: DriveMode::from_u8(small[i] % 3).unwrap(),
                    })
                    .collect();
                SerialMessage::Command(SerialCommand::new(seq, cycle, &m).unwrap())
            } else {
                let m: Vec<_> = (0..n)
                    .map(|i| WireFeedback {
                        encoder_counts: vals[i],
                        current_ma: (vals[i] >> 8) as i16,
                        status: DriveStatus::from_bits(small[i] & 0x7F).unwrap(),
                    })
                    .collect();
                SerialMessage::Feedback(SerialFeedback::new(seq, cycle, &m, seq, !seq).unwrap())
            };
            let mut buf = [0u8; SERIAL_MAX_WIRE_LEN];
            let len = msg.encode(&mut buf).unwrap();
            buf[..len].to_vec()
        })
}

/// Streams that mix valid frames, corrupted frames, raw noise with zeros,
/// long zero-free runs (oversize) and delimiter runs.
fn stream() -> impl Strategy<Value = Vec<u8>> {
    let piece = prop_oneof![
        4 => valid_frame(),
        2 => (valid_frame(), any::<prop::sample::Index>(), 1u8..=255).prop_map(|(mut f, i, x)| {
            let k = i.index(f.len());
            f[k] ^= x;
            f
        }),
        2 => (valid_frame(), any::<prop::sample::Index>()).prop_map(|(f, i)| f[..i.index(f.len())].to_vec()),
        2 => prop::collection::vec(prop_oneof![3 => any::<u8>(), 1 => Just(0u8)], 0..80),
        1 => prop::collection::vec(1u8..=255, SERIAL_RX_BUFFER_LEN - 5..SERIAL_RX_BUFFER_LEN + 40),
        1 => prop::collection::vec(Just(0u8), 1..4),
    ];
    prop::collection::vec(piece, 0..24).prop_map(|p| p.concat())
}

/// Expected number of outcomes and of oversize errors: one per non-empty
/// delimited frame up to the buffer size, one per run that overflows it.
fn model(wire: &[u8]) -> (usize, usize) {
    let (mut outcomes, mut oversize, mut seg) = (0, 0, 0usize);
    for &b in wire {
        if b == 0 {
            if seg > 0 && seg <= SERIAL_RX_BUFFER_LEN {
                outcomes += 1;
            }
            seg = 0;
        } else {
            seg += 1;
            if seg == SERIAL_RX_BUFFER_LEN + 1 {
                outcomes += 1;
                oversize += 1;
            }
        }
    }
    (outcomes, oversize)
}

/// The zero-terminated segments of `wire` that the decoder parses.
fn complete_segments(wire: &[u8]) -> Vec<&[u8]> {
    let mut v = Vec::new();
    let mut start = 0;
    for (i, &b) in wire.iter().enumerate() {
        if b == 0 {
            let seg = &wire[start..i];
            if !seg.is_empty() && seg.len() <= SERIAL_RX_BUFFER_LEN {
                v.push(&wire[start..=i]);
            }
            start = i + 1;
        }
    }
    v
}

fn check_serial(wire: &[u8], cuts: &[usize]) -> Result<(), TestCaseError> {
    let mut dec = SerialDecoder::new();
    let mut out = Vec::new();
    let mut rest = wire;
    for &cut in cuts {
        let (head, tail) = rest.split_at(cut.min(rest.len()));
        out.extend(dec.feed(head));
        rest = tail;
    }
    out.extend(dec.feed(rest));

    let (outcomes, oversize) = model(wire);
    prop_assert_eq!(out.len(), outcomes);
    let s = *dec.stats();
    prop_assert_eq!(s.frames_ok + s.errors(), out.len() as u64);
    let count = |f: fn(&SerialDecodeError) -> bool| {
        out.iter()
            .filter(|r| r.as_ref().err().is_some_and(f))
            .count() as u64
    };
    prop_assert_eq!(s.frames_ok, out.iter().filter(|r| r.is_ok()).count() as u64);
    prop_assert_eq!(s.oversize, oversize as u64);
    prop_assert_eq!(
        s.oversize,
        count(|e| matches!(e, SerialDecodeError::Oversize))
    );
    prop_assert_eq!(
        s.bad_cobs,
        count(|e| matches!(e, SerialDecodeError::BadCobs))
    );
    prop_assert_eq!(
        s.bad_crc,
        count(|e| matches!(e, SerialDecodeError::BadCrc { .. }))
    );
    prop_assert_eq!(
        s.bad_length,
        count(|e| matches!(e, SerialDecodeError::BadLength { .. }))
    );
    prop_assert_eq!(
        s.bad_version,
        count(|e| matches!(e, SerialDecodeError::BadVersion { .. }))
    );
    prop_assert_eq!(
        s.bad_type,
        count(|e| matches!(e, SerialDecodeError::BadType { .. }))
    );
    prop_assert_eq!(
        s.bad_motor_count,
        count(|e| matches!(e, SerialDecodeError::BadMotorCount { .. }))
    );
    prop_assert_eq!(
        s.bad_value,
        count(|e| matches!(e, SerialDecodeError::BadValue { .. }))
    );

    // Every accepted message is canonical: re-encoding gives back exactly
    // one of the received frames, in order.
    let segments = complete_segments(wire);
    let mut seg_iter = segments.iter();
    for msg in out.iter().filter_map(|r| r.as_ref().ok()) {
        let mut buf = [0u8; SERIAL_MAX_WIRE_LEN];
        let n = msg.encode(&mut buf).unwrap();
        prop_assert!(
            seg_iter.any(|s| *s == &buf[..n]),
            "accepted message does not re-encode to a received frame"
        );
    }
    Ok(())
}

fn can_frame() -> impl Strategy<Value = CanFrame> {
    let id = prop_oneof![
        3 => (prop_oneof![Just(0x000u16), Just(0x080), Just(0x180), Just(0x200), Just(0x280), Just(0x700)], 0u16..8)
            .prop_map(|(base, node)| base + node),
        1 => 0u16..=0x7FF,
        1 => any::<u16>(),
    ];
    (
        id,
        prop_oneof![4 => Just(8u8), 1 => Just(1u8), 1 => Just(2u8), 2 => any::<u8>()],
        any::<[u8; 8]>(),
    )
        .prop_map(|(id, len, data)| CanFrame { id, len, data })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 512, ..ProptestConfig::default() })]

    #[test]
    fn serial_mixed_streams(wire in stream(), cuts in prop::collection::vec(0usize..90, 0..40)) {
        check_serial(&wire, &cuts)?;
    }

    #[test]
    fn serial_arbitrary_bytes(wire in prop::collection::vec(any::<u8>(), 0..2000), cuts in prop::collection::vec(0usize..300, 0..10)) {
        check_serial(&wire, &cuts)?;
    }

    /// Valid frames preceded by a delimiter are always recovered, whatever
    /// garbage came before.
    #[test]
    fn serial_recovers_after_any_garbage(garbage in prop::collection::vec(any::<u8>(), 0..600), frames in prop::collection::vec(valid_frame(), 1..5)) {
        let mut wire = garbage;
        wire.push(0);
        let tail: Vec<u8> = frames.concat();
        wire.extend_from_slice(&tail);
        let mut dec = SerialDecoder::new();
        let out: Vec<_> = dec.feed(&wire).collect();
        prop_assert!(out.len() >= frames.len());
        let good: Vec<_> = out[out.len() - frames.len()..].to_vec();
        prop_assert!(good.iter().all(Result::is_ok));
        let mut buf = [0u8; SERIAL_MAX_WIRE_LEN];
        let reencoded: Vec<u8> = good
            .iter()
            .flat_map(|m| {
                let n = m.as_ref().unwrap().encode(&mut buf).unwrap();
                buf[..n].to_vec()
            })
            .collect();
        prop_assert_eq!(reencoded, tail);
    }

    #[test]
    fn can_arbitrary_frames(frames in prop::collection::vec(can_frame(), 0..200), nodes in any::<u128>()) {
        let ids: Vec<u8> = (1..=127u8).filter(|&i| nodes & (1u128 << i) != 0).collect();
        let set = NodeSet::from_ids(&ids).unwrap();
        let mut dec = CanDecoder::new(set);
        let mut ok = 0u64;
        let mut kinds = [0u64; 5];
        for f in &frames {
            match dec.decode(f) {
                Ok(msg) => {
                    ok += 1;
                    // Accepted frames are canonical.
                    let back = msg.encode();
                    prop_assert_eq!((back.id, back.len, back.payload()), (f.id, f.len, f.payload()));
                    if let Some(n) = msg.node() {
                        prop_assert!(set.contains(n));
                    }
                }
                Err(e) => {
                    let k = match e {
                        CanDecodeError::NotStandardId { .. } => 0,
                        CanDecodeError::UnknownId { .. } => 1,
                        CanDecodeError::NodeNotConfigured { .. } => 2,
                        CanDecodeError::BadDlc { .. } => 3,
                        CanDecodeError::BadValue { .. } => 4,
                    };
                    kinds[k] += 1;
                }
            }
        }
        let s = dec.stats();
        prop_assert_eq!(s.frames_ok, ok);
        prop_assert_eq!(
            [s.not_standard_id, s.unknown_id, s.node_not_configured, s.bad_dlc, s.bad_value],
            kinds
        );
        prop_assert_eq!(s.frames_ok + s.errors(), frames.len() as u64);
    }
}
