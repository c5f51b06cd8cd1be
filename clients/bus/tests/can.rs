//! CAN codec: golden frames, round trips, every rejection, counters.

use hiprehab_bus::can::{
    decode, CanCommand, CanDecodeError, CanDecodeStats, CanDecoder, CanFeedback, CanFeedbackExt,
    CanField, CanFrame, CanMessage, DriveCycleCounter, EmcyCode, Emergency, ErrorRegister,
    Heartbeat, Nmt, NmtCommand, NmtState, NodeId, NodeSet, NodeSetError,
};
use hiprehab_bus::{DriveMode, DriveStatus, WireCommand, WireFeedback};
use proptest::prelude::*;

fn node(n: u8) -> NodeId {
    NodeId::new(n).unwrap()
}

fn frame(id: u16, payload: &[u8]) -> CanFrame {
    CanFrame::new(id, payload).unwrap()
}

fn all_nodes() -> NodeSet {
    NodeSet::from_ids(&(1..=127).collect::<Vec<u8>>()).unwrap()
}

fn golden() -> Vec<(CanMessage, CanFrame)> {
    vec![
        (
            CanCommand::numbered(
                node(1),
                0x1234_5678,
                [
                    WireCommand::voltage(-1000),
                    WireCommand::voltage(2000),
                    WireCommand::BRAKE,
                ],
            )
            .into(),
            // Modes: slot 0 voltage (1), slot 1 voltage (1 << 2), slot 2 brake (2 << 4) = 0x25.
            frame(0x201, &[0x18, 0xFC, 0xD0, 0x07, 0x00, 0x00, 0x25, 0x78]),
        ),
        (CanMessage::Sync, frame(0x080, &[])),
        (
            CanFeedback {
                node: node(4),
                seq_echo: 0x78,
                feedback: WireFeedback {
                    encoder_counts: 100_000,
                    current_ma: -250,
                    status: DriveStatus::ENABLED | DriveStatus::OVER_CURRENT,
                },
            }
            .into(),
            frame(0x184, &[0xA0, 0x86, 0x01, 0x00, 0x06, 0xFF, 0x05, 0x78]),
        ),
        (
            CanFeedbackExt {
                node: node(6),
                cycle_echo: 0x1234_5670,
                drive_temp_decidegc: 452,
                bus_voltage_mv: 24_000,
            }
            .into(),
            frame(0x286, &[0x70, 0x56, 0x34, 0x12, 0xC4, 0x01, 0xC0, 0x5D]),
        ),
        (
            Heartbeat {
                node: node(2),
                state: NmtState::Operational,
            }
            .into(),
            frame(0x702, &[0x05]),
        ),
        (
            Heartbeat {
                node: node(2),
                state: NmtState::BootUp,
            }
            .into(),
            frame(0x702, &[0x00]),
        ),
        (
            Emergency {
                node: node(3),
                code: EmcyCode::OVER_CURRENT,
                error_register: ErrorRegister::GENERIC.union(ErrorRegister::CURRENT),
                manufacturer: [1, 2, 3, 4, 5],
            }
            .into(),
            frame(0x083, &[0x10, 0x23, 0x03, 1, 2, 3, 4, 5]),
        ),
        (
            Nmt {
                command: NmtCommand::Start,
                target: None,
            }
            .into(),
            frame(0x000, &[0x01, 0x00]),
        ),
        (
            Nmt {
                command: NmtCommand::ResetNode,
                target: Some(node(5)),
            }
            .into(),
            frame(0x000, &[0x81, 0x05]),
        ),
        (
            Nmt {
                command: NmtCommand::EnterPreOperational,
                target: Some(node(1)),
            }
            .into(),
            frame(0x000, &[0x80, 0x01]),
        ),
    ]
}

#[test]
fn golden_frames() {
    for (msg, wire) in golden() {
        assert_eq!(msg.encode(), wire, "{msg:?}");
        assert_eq!(decode(&wire, NodeSet::BOTH_LEGS), Ok(msg), "{wire:02x?}");
    }
}

#[test]
fn command_seq_is_cycle_low_byte() {
    let c = CanCommand::numbered(node(1), 0x1_DEAD_BE01, [WireCommand::DISABLED; 3]);
    assert_eq!(c.seq, 0x01);
    let f = CanMessage::from(c).encode();
    assert_eq!((f.len, f.data[6], f.data[7]), (8, 0x00, 0x01));
    assert_eq!(f.len, hiprehab_bus::can::RPDO1_DLC);
}

#[test]
fn drive_cycle_counter_extends_the_sequence() {
    let mut c = DriveCycleCounter::new();
    assert_eq!(c.last(), None);
    assert_eq!(c.extend(0xFE), 0xFE);
    assert_eq!(c.extend(0xFF), 0xFF);
    assert_eq!(c.extend(0x00), 0x100); // wrap
    assert_eq!(c.extend(0x05), 0x105); // 4 lost
    assert_eq!(c.extend(0x04), 0x104); // late: mapped to the past
    assert_eq!(c.last(), Some(0x105));
    assert_eq!(c.extend(0x05), 0x105); // repeated
    assert_eq!(c.extend(0x84), 0x184); // 127 lost: still exact
    assert_eq!(c.last(), Some(0x184));
    // Master cycle 0x1234_5600 + k ↔ drive cycle 0x100 + k: a constant offset
    // that is a multiple of 256, and the low bytes agree.
    let mut c = DriveCycleCounter::new();
    for k in 0..1000u64 {
        let master = 0x1234_5600u64 + k;
        let ext = c.extend(master as u8);
        assert_eq!(ext as u8, master as u8);
        assert_eq!(master - u64::from(ext), 0x1234_5600);
    }
}

#[test]
fn replay_guard_applies_only_newer_commands() {
    let mut c = DriveCycleCounter::new();
    assert_eq!(c.accept(0x10), Some(0x10));
    assert_eq!(c.accept(0x11), Some(0x11));
    // The same frame again, or an older one: not applied, the counter unmoved.
    assert_eq!(c.accept(0x11), None);
    assert_eq!(c.accept(0x0F), None);
    assert_eq!(c.accept(0x92), None, "128 behind is older, not newer");
    assert_eq!(c.last(), Some(0x11));
    // Newer after a gap of up to 127 (lost commands).
    assert_eq!(c.accept(0x90), Some(0x90));
    // Wrap.
    assert_eq!(c.accept(0xFF), Some(0xFF));
    assert_eq!(c.accept(0x00), Some(0x100));
    // A replay of a recorded, non-consecutive set of old frames never gets in...
    for s in [0xF0u8, 0xE0, 0xF1, 0xD0, 0xF2, 0xC0] {
        assert_eq!(c.accept(s), None, "{s:#x}");
    }
    // ...while a master that restarted its numbering (consecutive sequence bytes behind the
    // counter) is followed at its 3rd command, the wrap count moving on.
    assert_eq!(c.accept(0x81), None);
    assert_eq!(c.accept(0x82), None);
    assert_eq!(c.accept(0x83), Some(0x283));
    assert_eq!(c.accept(0x84), Some(0x284));
    assert_eq!(c.accept(0x84), None);
}

#[test]
fn answered_cycle_maps_echo_to_command() {
    let fb = |seq_echo| CanFeedback {
        node: node(1),
        seq_echo,
        feedback: WireFeedback {
            encoder_counts: 0,
            current_ma: 0,
            status: DriveStatus::EMPTY,
        },
    };
    assert_eq!(fb(0x05).answered_cycle(0x0000_1205), 0x0000_1205);
    assert_eq!(fb(0x04).answered_cycle(0x0000_1205), 0x0000_1204);
    assert_eq!(fb(0xFF).answered_cycle(0x0000_1201), 0x0000_11FF);
    // 255 cycles late is still exact.
    assert_eq!(fb(0x06).answered_cycle(0x0000_1205), 0x0000_1106);
    // Across the 32-bit wrap.
    assert_eq!(fb(0xFA).answered_cycle(0x0000_0005), 0xFFFF_FFFA);
}

#[test]
fn frame_constructor_and_payload() {
    assert_eq!(CanFrame::new(0x800, &[]), None);
    assert_eq!(CanFrame::new(0x123, &[0; 9]), None);
    let f = frame(0x7FF, &[1, 2, 3]);
    assert_eq!((f.len, f.payload()), (3, &[1u8, 2, 3][..]));
    let weird = CanFrame {
        id: 1,
        len: 200,
        data: [7; 8],
    };
    assert_eq!(weird.payload(), &[7; 8]);
}

#[test]
fn node_sets() {
    assert_eq!(NodeId::new(0), None);
    assert_eq!(NodeId::new(128), None);
    assert_eq!(NodeId::new(127).map(NodeId::get), Some(127));
    assert_eq!(
        NodeSet::RIGHT_LEG
            .iter()
            .map(NodeId::get)
            .collect::<Vec<_>>(),
        [1, 2, 3]
    );
    assert_eq!(
        NodeSet::LEFT_LEG
            .iter()
            .map(NodeId::get)
            .collect::<Vec<_>>(),
        [4, 5, 6]
    );
    assert_eq!(NodeSet::BOTH_LEGS.len(), 6);
    assert_eq!(NodeSet::from_ids(&[1, 2, 3]), Ok(NodeSet::RIGHT_LEG));
    assert_eq!(
        NodeSet::from_ids(&[1, 0]),
        Err(NodeSetError::InvalidNodeId(0))
    );
    assert_eq!(
        NodeSet::from_ids(&[130]),
        Err(NodeSetError::InvalidNodeId(130))
    );
    assert_eq!(
        NodeSet::from_ids(&[4, 5, 4]),
        Err(NodeSetError::Duplicate(4))
    );
    assert!(NodeSet::EMPTY.is_empty());
    assert!(NodeSet::EMPTY.with(node(127)).contains(node(127)));
    assert!(!NodeSet::RIGHT_LEG.contains(node(4)));
}

#[test]
fn every_rejection_is_typed_and_counted() {
    use CanDecodeError::*;
    let bad = |id, field, value| BadValue { id, field, value };
    let cases: Vec<(CanFrame, CanDecodeError)> = vec![
        (
            CanFrame {
                id: 0x800,
                len: 8,
                data: [0; 8],
            },
            NotStandardId { id: 0x800 },
        ),
        (
            CanFrame {
                id: 0xFFFF,
                len: 0,
                data: [0; 8],
            },
            NotStandardId { id: 0xFFFF },
        ),
        (frame(0x100, &[0; 6]), UnknownId { id: 0x100 }), // TIME
        (frame(0x200, &[0; 8]), UnknownId { id: 0x200 }), // RPDO1 of node 0
        (frame(0x301, &[0; 8]), UnknownId { id: 0x301 }), // RPDO2
        (frame(0x581, &[0; 8]), UnknownId { id: 0x581 }), // SDO
        (frame(0x001, &[1, 0]), UnknownId { id: 0x001 }),
        (
            frame(0x204, &[0; 8]),
            NodeNotConfigured { id: 0x204, node: 4 },
        ),
        (
            frame(0x77F, &[5]),
            NodeNotConfigured {
                id: 0x77F,
                node: 127,
            },
        ),
        (
            frame(0x000, &[0x01, 0x04]),
            NodeNotConfigured { id: 0, node: 4 },
        ),
        (
            frame(0x201, &[0; 4]),
            BadDlc {
                id: 0x201,
                expected: 8,
                got: 4,
            },
        ),
        (
            frame(0x080, &[0]),
            BadDlc {
                id: 0x080,
                expected: 0,
                got: 1,
            },
        ),
        (
            frame(0x181, &[]),
            BadDlc {
                id: 0x181,
                expected: 8,
                got: 0,
            },
        ),
        (
            frame(0x701, &[5, 0]),
            BadDlc {
                id: 0x701,
                expected: 1,
                got: 2,
            },
        ),
        (
            frame(0x000, &[1]),
            BadDlc {
                id: 0,
                expected: 2,
                got: 1,
            },
        ),
        (
            frame(0x081, &[0; 3]),
            BadDlc {
                id: 0x081,
                expected: 8,
                got: 3,
            },
        ),
        (
            CanFrame {
                id: 0x281,
                len: 9,
                data: [0; 8],
            },
            BadDlc {
                id: 0x281,
                expected: 8,
                got: 9,
            },
        ),
        (
            frame(0x201, &[0, 0, 0, 0, 0, 0, 0x0C, 0]),
            bad(0x201, CanField::Mode, 0x0C),
        ),
        (
            frame(0x201, &[0, 0, 0, 0, 0, 0, 0x40, 0]),
            bad(0x201, CanField::Mode, 0x40),
        ),
        (
            frame(0x182, &[0, 0, 0, 0, 0, 0, 0x80, 0]),
            bad(0x182, CanField::Status, 0x80),
        ),
        (frame(0x703, &[0x01]), bad(0x703, CanField::NmtState, 1)),
        (
            frame(0x081, &[0x10, 0x23, 0x40, 0, 0, 0, 0, 0]),
            bad(0x081, CanField::ErrorRegister, 0x40),
        ),
        (frame(0x000, &[0x03, 0x00]), bad(0, CanField::NmtCommand, 3)),
        (frame(0x000, &[0x01, 0x80]), bad(0, CanField::NmtNode, 0x80)),
    ];
    let mut dec = CanDecoder::new(NodeSet::RIGHT_LEG);
    for (f, expected) in &cases {
        assert_eq!(dec.decode(f), Err(*expected), "{f:02x?}");
    }
    for (msg, f) in golden() {
        if msg.node().is_none_or(|n| NodeSet::RIGHT_LEG.contains(n)) {
            assert!(dec.decode(&f).is_ok());
        }
    }
    assert_eq!(
        *dec.stats(),
        CanDecodeStats {
            frames_ok: 7,
            not_standard_id: 2,
            unknown_id: 5,
            node_not_configured: 3,
            bad_dlc: 7,
            bad_value: 7,
        }
    );
    assert_eq!(dec.stats().errors(), cases.len() as u64);
    assert_eq!(dec.nodes(), NodeSet::RIGHT_LEG);
}

#[test]
fn error_text_names_the_frame() {
    assert_eq!(
        CanDecodeError::BadDlc {
            id: 0x201,
            expected: 4,
            got: 8
        }
        .to_string(),
        "CAN id 0x201: DLC 8, expected 4"
    );
    assert_eq!(
        CanDecodeError::NodeNotConfigured { id: 0x184, node: 4 }.to_string(),
        "CAN id 0x184: node 4 is not configured on this bus"
    );
    assert_eq!(
        EmcyCode(0x7305).description(),
        Some("incremental encoder fault")
    );
    assert_eq!(EmcyCode(0xFF00).description(), None);
}

fn node_id() -> impl Strategy<Value = NodeId> {
    (1u8..=127).prop_map(node)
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

fn can_message() -> impl Strategy<Value = CanMessage> {
    let mode = || {
        prop_oneof![
            Just(DriveMode::Disabled),
            Just(DriveMode::Voltage),
            Just(DriveMode::Brake)
        ]
    };
    let state = prop_oneof![
        Just(NmtState::BootUp),
        Just(NmtState::Stopped),
        Just(NmtState::Operational),
        Just(NmtState::PreOperational)
    ];
    let cs = prop_oneof![
        Just(NmtCommand::Start),
        Just(NmtCommand::Stop),
        Just(NmtCommand::EnterPreOperational),
        Just(NmtCommand::ResetNode),
        Just(NmtCommand::ResetCommunication)
    ];
    prop_oneof![
        (
            node_id(),
            any::<u8>(),
            prop::array::uniform3((any::<i16>(), mode()))
        )
            .prop_map(|(node, seq, m)| {
                CanMessage::Command(CanCommand {
                    node,
                    seq,
                    motors: m.map(|(voltage_mv, mode)| WireCommand { voltage_mv, mode }),
                })
            }),
        Just(CanMessage::Sync),
        (node_id(), any::<u8>(), motor_feedback()).prop_map(|(node, seq_echo, feedback)| {
            CanMessage::Feedback(CanFeedback {
                node,
                seq_echo,
                feedback,
            })
        }),
        (node_id(), any::<u32>(), any::<i16>(), any::<u16>()).prop_map(|(node, c, t, v)| {
            CanMessage::FeedbackExt(CanFeedbackExt {
                node,
                cycle_echo: c,
                drive_temp_decidegc: t,
                bus_voltage_mv: v,
            })
        }),
        (node_id(), state)
            .prop_map(|(node, state)| CanMessage::Heartbeat(Heartbeat { node, state })),
        (node_id(), any::<u16>(), any::<u8>(), any::<[u8; 5]>()).prop_map(
            |(node, code, reg, manufacturer)| {
                CanMessage::Emergency(Emergency {
                    node,
                    code: EmcyCode(code),
                    error_register: ErrorRegister::from_bits(reg & !ErrorRegister::RESERVED_MASK)
                        .unwrap(),
                    manufacturer,
                })
            }
        ),
        (cs, prop::option::of(node_id()))
            .prop_map(|(command, target)| CanMessage::Nmt(Nmt { command, target })),
    ]
}

proptest! {
    #[test]
    fn round_trip(msg in can_message()) {
        let f = msg.encode();
        prop_assert!(f.id <= 0x7FF);
        prop_assert!(f.len <= 8);
        prop_assert_eq!(decode(&f, all_nodes()), Ok(msg));
        // A set without the message's node rejects it, never misattributes it.
        if let Some(n) = msg.node() {
            let others = all_nodes().iter().filter(|&m| m != n).fold(NodeSet::EMPTY, NodeSet::with);
            let is_node_error = matches!(decode(&f, others), Err(CanDecodeError::NodeNotConfigured { node, .. }) if node == n.get());
            prop_assert!(is_node_error);
        }
    }
}
