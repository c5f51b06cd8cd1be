//! Serial link: CRC, framing, golden frames, round trips, decoder resync and
//! every error path.

mod common;

use common::{cobs_reference, crc16_reference, frame_with_crc};
use hiprehab_bus::crc::crc16_ccitt_false;
use hiprehab_bus::serial::{
    command_body_len, feedback_body_len, sample_body_len, wire_len, SerialCommand,
    SerialDecodeError, SerialDecodeStats, SerialDecoder, SerialEncodeError, SerialFeedback,
    SerialField, SerialMessage, SerialSampleRequest, SERIAL_MAX_MOTORS, SERIAL_MAX_WIRE_LEN,
    SERIAL_RX_BUFFER_LEN,
};
use hiprehab_bus::{DriveMode, DriveStatus, WireCommand, WireFeedback};
use proptest::prelude::*;

fn encode(msg: &SerialMessage) -> Vec<u8> {
    let mut buf = [0u8; SERIAL_MAX_WIRE_LEN];
    let n = msg.encode(&mut buf).expect("encode");
    buf[..n].to_vec()
}

fn decode_all(
    dec: &mut SerialDecoder,
    wire: &[u8],
) -> Vec<Result<SerialMessage, SerialDecodeError>> {
    dec.feed(wire).collect()
}

fn golden_command() -> SerialCommand {
    SerialCommand::new(
        0x0102,
        0x0A0B_0C0D,
        &[
            WireCommand::voltage(1000),
            WireCommand::BRAKE,
            WireCommand::voltage(-1),
        ],
    )
    .unwrap()
}

fn golden_feedback() -> SerialFeedback {
    SerialFeedback::new(
        0xBEEF,
        0x0A0B_0C0D,
        &[WireFeedback {
            encoder_counts: -2,
            current_ma: 1500,
            status: DriveStatus::ENABLED,
        }],
        3,
        0x0100,
    )
    .unwrap()
}

// Computed independently (Python struct + bitwise CRC + textbook COBS).
const GOLDEN_SAMPLE_WIRE: [u8; 13] = [
    0x0C, 0x01, 0x03, 0x03, 0x01, 0x0D, 0x0C, 0x0B, 0x0A, 0x03, 0x17, 0xE7, 0x00,
];
const GOLDEN_COMMAND_WIRE: [u8; 22] = [
    0x0D, 0x01, 0x01, 0x02, 0x01, 0x0D, 0x0C, 0x0B, 0x0A, 0x03, 0xE8, 0x03, 0x01, 0x01, 0x07, 0x02,
    0xFF, 0xFF, 0x01, 0xD9, 0xAA, 0x00,
];
const GOLDEN_FEEDBACK_WIRE: [u8; 24] = [
    0x12, 0x01, 0x02, 0xEF, 0xBE, 0x0D, 0x0C, 0x0B, 0x0A, 0x01, 0xFE, 0xFF, 0xFF, 0xFF, 0xDC, 0x05,
    0x01, 0x03, 0x01, 0x04, 0x01, 0x9F, 0xB4, 0x00,
];

#[test]
fn crc_check_values() {
    assert_eq!(crc16_ccitt_false(b"123456789"), 0x29B1);
    assert_eq!(crc16_ccitt_false(b""), 0xFFFF);
    assert_eq!(crc16_ccitt_false(&[0x00]), 0xE1F0);
    assert_eq!(crc16_ccitt_false(b"A"), 0xB915);
    assert_eq!(crc16_ccitt_false(&[0xFF; 4]), crc16_reference(&[0xFF; 4]));
}

#[test]
fn golden_frames_encode() {
    assert_eq!(
        encode(&SerialMessage::Command(golden_command())),
        GOLDEN_COMMAND_WIRE
    );
    assert_eq!(
        encode(&SerialMessage::Feedback(golden_feedback())),
        GOLDEN_FEEDBACK_WIRE
    );
    assert_eq!(golden_command().wire_len(), GOLDEN_COMMAND_WIRE.len());
    assert_eq!(golden_feedback().wire_len(), GOLDEN_FEEDBACK_WIRE.len());
}

#[test]
fn golden_frames_decode() {
    let mut dec = SerialDecoder::new();
    let wire = [&GOLDEN_COMMAND_WIRE[..], &GOLDEN_FEEDBACK_WIRE[..]].concat();
    assert_eq!(
        decode_all(&mut dec, &wire),
        vec![
            Ok(SerialMessage::Command(golden_command())),
            Ok(SerialMessage::Feedback(golden_feedback()))
        ]
    );
    let cmd = golden_command();
    assert_eq!(cmd.motors().len(), 3);
    assert_eq!(cmd.motors()[1].mode, DriveMode::Brake);
    assert_eq!(dec.stats().frames_ok, 2);
    assert_eq!(dec.stats().errors(), 0);
}

#[test]
fn frame_lengths() {
    for n in 1..=SERIAL_MAX_MOTORS {
        assert_eq!(command_body_len(n), 11 + 3 * n);
        assert_eq!(feedback_body_len(n), 15 + 7 * n);
        let cmd = SerialCommand::new(0, 0, &vec![WireCommand::DISABLED; n]).unwrap();
        let fb = SerialFeedback::new(
            0,
            0,
            &vec![
                WireFeedback {
                    encoder_counts: 0,
                    current_ma: 0,
                    status: DriveStatus::EMPTY
                };
                n
            ],
            0,
            0,
        )
        .unwrap();
        // Bodies < 254 bytes: COBS adds one byte, plus the delimiter.
        assert_eq!(
            encode(&SerialMessage::Command(cmd)).len(),
            command_body_len(n) + 2
        );
        assert_eq!(
            encode(&SerialMessage::Feedback(fb)).len(),
            feedback_body_len(n) + 2
        );
        assert_eq!(wire_len(command_body_len(n)), command_body_len(n) + 2);
    }
    assert_eq!(SERIAL_MAX_WIRE_LEN, feedback_body_len(6) + 2);
    assert_eq!(sample_body_len(), 11);
    for n in 1..=SERIAL_MAX_MOTORS {
        let req = SerialSampleRequest::new(0, 0, n).unwrap();
        assert_eq!(encode(&SerialMessage::Sample(req)).len(), 13);
        assert_eq!(req.wire_len(), 13);
    }
}

/// The sample request of PROTOCOL.md §3.2: seq `0x0103`, last command cycle `0x0A0B0C0D`, a
/// three-motor link.
#[test]
fn golden_sample_request() {
    const BODY: [u8; 11] = [
        0x01, 0x03, 0x03, 0x01, 0x0D, 0x0C, 0x0B, 0x0A, 0x03, 0x00, 0x00,
    ];
    let req = SerialSampleRequest::new(0x0103, 0x0A0B_0C0D, 3).unwrap();
    let wire = encode(&SerialMessage::Sample(req));
    assert_eq!(wire.len(), 13);
    // The CRC over the first nine bytes, little-endian, then COBS.
    let crc = crc16_ccitt_false(&BODY[..9]);
    let mut body = BODY;
    body[9..].copy_from_slice(&crc.to_le_bytes());
    assert_eq!(decode_cobs_reference(&wire), body.to_vec());
    assert_eq!(wire, GOLDEN_SAMPLE_WIRE);
    let mut dec = SerialDecoder::new();
    let got: Vec<_> = dec.feed(&wire).collect();
    assert_eq!(got, vec![Ok(SerialMessage::Sample(req))]);
    assert_eq!(req.motor_count(), 3);
    assert_eq!(
        SerialSampleRequest::new(0, 0, 0),
        Err(SerialEncodeError::BadMotorCount { count: 0 })
    );
    assert_eq!(
        SerialSampleRequest::new(0, 0, 7),
        Err(SerialEncodeError::BadMotorCount { count: 7 })
    );
}

#[test]
fn construction_errors() {
    assert_eq!(
        SerialCommand::new(0, 0, &[]),
        Err(SerialEncodeError::BadMotorCount { count: 0 })
    );
    assert_eq!(
        SerialCommand::new(0, 0, &[WireCommand::DISABLED; 7]),
        Err(SerialEncodeError::BadMotorCount { count: 7 })
    );
    let fb = WireFeedback {
        encoder_counts: 0,
        current_ma: 0,
        status: DriveStatus::EMPTY,
    };
    assert_eq!(
        SerialFeedback::new(0, 0, &[fb; 7], 0, 0),
        Err(SerialEncodeError::BadMotorCount { count: 7 })
    );
    let mut small = [0u8; 21];
    assert_eq!(
        golden_command().encode(&mut small),
        Err(SerialEncodeError::BufferTooSmall {
            needed: 22,
            available: 21
        })
    );
    let mut exact = [0u8; 22];
    assert_eq!(golden_command().encode(&mut exact), Ok(22));
    assert_eq!(exact, GOLDEN_COMMAND_WIRE);
}

#[test]
fn resync_after_garbage() {
    let mut dec = SerialDecoder::new();
    // Garbage without delimiter merges with the next frame: one error, and
    // that frame is lost; the following one is recovered.
    let mut wire = vec![0x13, 0x37, 0x42];
    wire.extend_from_slice(&GOLDEN_COMMAND_WIRE);
    wire.extend_from_slice(&GOLDEN_COMMAND_WIRE);
    let out = decode_all(&mut dec, &wire);
    assert_eq!(out.len(), 2);
    assert!(out[0].is_err());
    assert_eq!(out[1], Ok(SerialMessage::Command(golden_command())));

    // Garbage terminated by a delimiter costs nothing but one error.
    let mut dec = SerialDecoder::new();
    let mut wire = vec![0x55; 40];
    wire.push(0x00);
    wire.extend_from_slice(&GOLDEN_FEEDBACK_WIRE);
    let out = decode_all(&mut dec, &wire);
    assert_eq!(out.len(), 2);
    assert!(out[0].is_err());
    assert_eq!(out[1], Ok(SerialMessage::Feedback(golden_feedback())));
    assert_eq!(dec.stats().frames_ok, 1);
    assert_eq!(dec.stats().errors(), 1);
}

#[test]
fn resync_after_partial_frame() {
    // A receiver that starts in the middle of a frame drops the tail.
    let mut dec = SerialDecoder::new();
    let mut wire = GOLDEN_COMMAND_WIRE[9..].to_vec();
    wire.extend_from_slice(&GOLDEN_COMMAND_WIRE);
    let out = decode_all(&mut dec, &wire);
    assert_eq!(out.len(), 2);
    assert!(out[0].is_err());
    assert_eq!(out[1], Ok(SerialMessage::Command(golden_command())));
}

#[test]
fn delimiter_runs_are_ignored() {
    let mut dec = SerialDecoder::new();
    let mut wire = vec![0x00, 0x00, 0x00];
    wire.extend_from_slice(&GOLDEN_COMMAND_WIRE);
    wire.extend_from_slice(&[0x00, 0x00]);
    wire.extend_from_slice(&GOLDEN_COMMAND_WIRE);
    let out = decode_all(&mut dec, &wire);
    assert_eq!(out.len(), 2);
    assert!(out.iter().all(Result::is_ok));
    assert_eq!(
        dec.stats(),
        &SerialDecodeStats {
            frames_ok: 2,
            ..Default::default()
        }
    );
}

#[test]
fn split_chunks_and_concatenation() {
    let wire: Vec<u8> = [
        &GOLDEN_COMMAND_WIRE[..],
        &GOLDEN_FEEDBACK_WIRE[..],
        &GOLDEN_COMMAND_WIRE[..],
    ]
    .concat();
    for chunk in 1..=wire.len() {
        let mut dec = SerialDecoder::new();
        let mut out = Vec::new();
        for part in wire.chunks(chunk) {
            out.extend(dec.feed(part));
        }
        assert_eq!(out.len(), 3, "chunk size {chunk}");
        assert_eq!(out[1], Ok(SerialMessage::Feedback(golden_feedback())));
        assert!(out.iter().all(Result::is_ok));
    }
    // Byte by byte through push_byte.
    let mut dec = SerialDecoder::new();
    let out: Vec<_> = wire.iter().filter_map(|&b| dec.push_byte(b)).collect();
    assert_eq!(out.len(), 3);
}

#[test]
fn feed_remaining_and_reset() {
    let wire: Vec<u8> = [&GOLDEN_COMMAND_WIRE[..], &GOLDEN_FEEDBACK_WIRE[..]].concat();
    let mut dec = SerialDecoder::new();
    let mut it = dec.feed(&wire);
    assert!(matches!(it.next(), Some(Ok(SerialMessage::Command(_)))));
    assert_eq!(it.remaining(), &GOLDEN_FEEDBACK_WIRE[..]);
    // reset() drops a partial frame so the next one decodes cleanly.
    dec.feed(&GOLDEN_FEEDBACK_WIRE[..10]).for_each(drop);
    dec.reset();
    let out = decode_all(&mut dec, &GOLDEN_FEEDBACK_WIRE);
    assert_eq!(out, vec![Ok(SerialMessage::Feedback(golden_feedback()))]);
    assert_eq!(dec.stats().errors(), 0);
}

/// A command body with a valid header for `n` motors and `records` records.
fn command_body(version: u8, msg_type: u8, n: u8, records: &[(i16, u8)]) -> Vec<u8> {
    let mut b = vec![version, msg_type, 0x34, 0x12, 1, 2, 3, 4, n];
    for &(v, mode) in records {
        b.extend_from_slice(&v.to_le_bytes());
        b.push(mode);
    }
    b
}

#[test]
fn every_error_path_is_counted() {
    let mut status_bad = vec![1u8, 2, 0, 0, 0, 0, 0, 0, 1];
    status_bad.extend_from_slice(&[0, 0, 0, 0, 0, 0, 0x80, 0, 0, 0, 0]);
    let mut crc_bad = GOLDEN_COMMAND_WIRE.to_vec();
    crc_bad[11] ^= 0x40; // inside the records, not a COBS code byte
    let mut oversize = vec![0x11; SERIAL_RX_BUFFER_LEN + 1];
    oversize.push(0x00);
    let cases: Vec<(Vec<u8>, SerialDecodeError)> = vec![
        (vec![0x05, 0x11, 0x22, 0x00], SerialDecodeError::BadCobs),
        (oversize, SerialDecodeError::Oversize),
        (
            frame_with_crc(&[1, 1, 0, 0, 0, 0, 0, 0]),
            SerialDecodeError::BadLength { len: 10 },
        ),
        (
            frame_with_crc(&command_body(1, 1, 2, &[(5, 1)])),
            SerialDecodeError::BadLength { len: 14 },
        ),
        (
            frame_with_crc(&command_body(1, 1, 1, &[(5, 1), (6, 1)])),
            SerialDecodeError::BadLength { len: 17 },
        ),
        (
            crc_bad,
            SerialDecodeError::BadCrc {
                expected: 0,
                got: 0,
            },
        ),
        (
            frame_with_crc(&command_body(2, 1, 1, &[(5, 1)])),
            SerialDecodeError::BadVersion { version: 2 },
        ),
        (
            frame_with_crc(&command_body(1, 4, 1, &[(5, 1)])),
            SerialDecodeError::BadType { msg_type: 4 },
        ),
        (
            // a sample request with a record
            frame_with_crc(&command_body(1, 3, 1, &[(5, 1)])),
            SerialDecodeError::BadLength { len: 14 },
        ),
        (
            frame_with_crc(&command_body(1, 3, 0, &[])),
            SerialDecodeError::BadMotorCount { count: 0 },
        ),
        (
            frame_with_crc(&command_body(1, 1, 0, &[])),
            SerialDecodeError::BadMotorCount { count: 0 },
        ),
        (
            frame_with_crc(&command_body(1, 1, 7, &[(0, 0); 7])),
            SerialDecodeError::BadMotorCount { count: 7 },
        ),
        (
            frame_with_crc(&command_body(1, 1, 2, &[(5, 1), (6, 3)])),
            SerialDecodeError::BadValue {
                field: SerialField::Mode,
                motor: 1,
                value: 3,
            },
        ),
        (
            frame_with_crc(&status_bad),
            SerialDecodeError::BadValue {
                field: SerialField::Status,
                motor: 0,
                value: 0x80,
            },
        ),
    ];
    let mut dec = SerialDecoder::new();
    for (wire, expected) in &cases {
        let out = decode_all(&mut dec, wire);
        assert_eq!(out.len(), 1, "{expected:?}");
        match (&out[0], expected) {
            (
                Err(SerialDecodeError::BadCrc {
                    expected: e,
                    got: g,
                }),
                SerialDecodeError::BadCrc { .. },
            ) => {
                assert_ne!(e, g)
            }
            (got, want) => assert_eq!(got, &Err(*want)),
        }
        // The decoder is in sync again right after every rejected frame.
        assert_eq!(decode_all(&mut dec, &GOLDEN_COMMAND_WIRE).len(), 1);
    }
    let s = dec.stats();
    assert_eq!(
        *s,
        SerialDecodeStats {
            frames_ok: cases.len() as u64,
            bad_cobs: 1,
            oversize: 1,
            bad_length: 4,
            bad_crc: 1,
            bad_version: 1,
            bad_type: 1,
            bad_motor_count: 3,
            bad_value: 2,
        }
    );
    assert_eq!(s.errors(), cases.len() as u64);
}

#[test]
fn error_messages_are_readable() {
    assert_eq!(
        SerialDecodeError::BadCrc {
            expected: 0x1234,
            got: 0xABCD
        }
        .to_string(),
        "CRC 0xabcd, computed 0x1234"
    );
    assert_eq!(
        SerialDecodeError::Oversize.to_string(),
        "frame longer than 256 bytes before a delimiter"
    );
}

fn motor_command() -> impl Strategy<Value = WireCommand> {
    (any::<i16>(), 0u8..3).prop_map(|(voltage_mv, m)| WireCommand {
        voltage_mv,
        mode: DriveMode::from_u8(m).unwrap(),
    })
}

fn motor_feedback() -> impl Strategy<Value = WireFeedback> {
    (any::<i32>(), any::<i16>(), 0u8..0x80).prop_map(|(encoder_counts, current_ma, s)| {
        WireFeedback {
            encoder_counts,
            current_ma,
            status: DriveStatus::from_bits(s).unwrap(),
        }
    })
}

fn serial_message() -> impl Strategy<Value = SerialMessage> {
    prop_oneof![
        (
            any::<u16>(),
            any::<u32>(),
            prop::collection::vec(motor_command(), 1..=6)
        )
            .prop_map(|(seq, cycle, m)| SerialMessage::Command(
                SerialCommand::new(seq, cycle, &m).unwrap()
            )),
        (
            any::<u16>(),
            any::<u32>(),
            prop::collection::vec(motor_feedback(), 1..=6),
            any::<u16>(),
            any::<u16>()
        )
            .prop_map(|(seq, cycle, m, crc, fr)| SerialMessage::Feedback(
                SerialFeedback::new(seq, cycle, &m, crc, fr).unwrap()
            )),
        (any::<u16>(), any::<u32>(), 1..=6usize).prop_map(|(seq, cycle, n)| SerialMessage::Sample(
            SerialSampleRequest::new(seq, cycle, n).unwrap()
        )),
    ]
}

proptest! {
    #[test]
    fn crc_matches_reference(data in prop::collection::vec(any::<u8>(), 0..300)) {
        prop_assert_eq!(crc16_ccitt_false(&data), crc16_reference(&data));
    }

    #[test]
    fn encoding_matches_reference_cobs(msg in serial_message()) {
        let wire = encode(&msg);
        // Undo the framing with the reference encoder: re-encode the body.
        let body_len = wire.len() - 2;
        prop_assert_eq!(wire.iter().filter(|&&b| b == 0).count(), 1);
        prop_assert_eq!(*wire.last().unwrap(), 0);
        let expected_len = match &msg {
            SerialMessage::Command(c) => command_body_len(c.motors().len()),
            SerialMessage::Feedback(f) => feedback_body_len(f.motors().len()),
            SerialMessage::Sample(_) => sample_body_len(),
        };
        prop_assert_eq!(body_len, expected_len);
        let mut dec = SerialDecoder::new();
        let out = decode_all(&mut dec, &wire);
        prop_assert_eq!(out, vec![Ok(msg)]);
        // The reference COBS of the decoded body reproduces the exact wire bytes.
        let body = decode_cobs_reference(&wire);
        prop_assert_eq!(cobs_reference(&body), wire.clone());
        let (content, crc) = body.split_at(body.len() - 2);
        prop_assert_eq!(u16::from_le_bytes([crc[0], crc[1]]), crc16_reference(content));
    }

    #[test]
    fn round_trip_in_random_chunks(
        msgs in prop::collection::vec(serial_message(), 1..8),
        cuts in prop::collection::vec(1usize..40, 0..30),
    ) {
        let wire: Vec<u8> = msgs.iter().flat_map(encode).collect();
        let mut dec = SerialDecoder::new();
        let mut out = Vec::new();
        let mut rest = &wire[..];
        for cut in cuts {
            let (head, tail) = rest.split_at(cut.min(rest.len()));
            out.extend(dec.feed(head));
            rest = tail;
        }
        out.extend(dec.feed(rest));
        let expected: Vec<_> = msgs.into_iter().map(Ok).collect();
        prop_assert_eq!(out, expected);
        prop_assert_eq!(dec.stats().errors(), 0);
    }
}

/// Reference COBS decoder of one delimited frame (test oracle).
fn decode_cobs_reference(wire: &[u8]) -> Vec<u8> {
    let enc = &wire[..wire.len() - 1];
    let mut out = Vec::new();
    let mut i = 0;
    while i < enc.len() {
        let code = enc[i] as usize;
        out.extend_from_slice(&enc[i + 1..i + code]);
        i += code;
        if code != 0xFF && i < enc.len() {
            out.push(0);
        }
    }
    out
}
