//! CiA 301 (SDO, COB-IDs, PDO mapping entries, EMCY classes) and CiA 402 (statusword,
//! controlword, power state machine, cyclic PDOs, volts → torque, bus budget): golden frames
//! from the standards' layouts, client ↔ server round trips, properties.

use std::collections::BTreeMap;

use hiprehab_bus::budget::{check_cia402_budget, cia402_bits_per_cycle, DEFAULT_MAX_LOAD};
use hiprehab_bus::can::{CanFrame, NodeId};
use hiprehab_bus::canopen::{
    classify, Cob, EmcyClass, ObjectAddress, ObjectDictionary, PdoMapping, SdoAbortCode, SdoClient,
    SdoError, SdoServer, SdoStep, DUMMY_16, SDO_MAX_DATA,
};
use hiprehab_bus::cia402::{
    controlword_toward, Controlword, DeviceCommand, DriveTpdo1, DriveTpdo2, LegRpdo, PowerGoal,
    PowerState, Statusword, TorqueScale,
};
use proptest::prelude::*;

fn node(n: u8) -> NodeId {
    NodeId::new(n).unwrap()
}

fn f(id: u16, d: [u8; 8]) -> CanFrame {
    CanFrame {
        id,
        len: 8,
        data: d,
    }
}

/// A dictionary of plain byte values; `0x2000:00` is read-only, a missing object aborts.
#[derive(Default)]
struct Od(BTreeMap<ObjectAddress, Vec<u8>>);

impl ObjectDictionary for Od {
    fn read(&mut self, a: ObjectAddress, out: &mut [u8]) -> Result<usize, SdoAbortCode> {
        let v = self.0.get(&a).ok_or(SdoAbortCode::NO_OBJECT)?;
        out[..v.len()].copy_from_slice(v);
        Ok(v.len())
    }
    fn write(&mut self, a: ObjectAddress, data: &[u8]) -> Result<(), SdoAbortCode> {
        if a == ObjectAddress::new(0x2000, 0) {
            return Err(SdoAbortCode::READ_ONLY);
        }
        self.0.insert(a, data.to_vec());
        Ok(())
    }
}

/// Runs one transfer to completion between a client and a server: the frames exchanged and the
/// outcome.
fn exchange(
    c: &mut SdoClient,
    s: &mut SdoServer,
    od: &mut Od,
    first: CanFrame,
) -> (Vec<CanFrame>, Result<(), SdoError>) {
    let mut log = vec![first];
    let mut req = first;
    loop {
        let Some(resp) = s.on_frame(od, &req) else {
            panic!("no answer to {req:?}")
        };
        log.push(resp);
        match c.on_frame(&resp) {
            SdoStep::Send(next) => {
                log.push(next);
                req = next;
            }
            SdoStep::Done => return (log, Ok(())),
            SdoStep::Failed { error, abort } => {
                if let Some(a) = abort {
                    log.push(a);
                }
                return (log, Err(error));
            }
            SdoStep::Ignored => panic!("ignored {resp:?}"),
        }
    }
}

#[test]
fn sdo_golden_frames_expedited() {
    let mut c = SdoClient::new(node(1));
    let mut s = SdoServer::new(node(1));
    let mut od = Od::default();
    // Write modes of operation 0x6060:00 = 10 (CST), one byte: ccs 1, n 3, e, s → 0x2F.
    let req = c.download(ObjectAddress::new(0x6060, 0), &[10]).unwrap();
    let (log, r) = exchange(&mut c, &mut s, &mut od, req);
    r.unwrap();
    assert_eq!(
        log,
        [
            f(0x601, [0x2F, 0x60, 0x60, 0x00, 0x0A, 0, 0, 0]),
            f(0x581, [0x60, 0x60, 0x60, 0x00, 0, 0, 0, 0])
        ]
    );
    // u16 0x1017:00 = 100 ms → 0x2B; u32 0x1016:01 → 0x23.
    let req = c
        .download(ObjectAddress::new(0x1017, 0), &100u16.to_le_bytes())
        .unwrap();
    assert_eq!(req, f(0x601, [0x2B, 0x17, 0x10, 0x00, 100, 0, 0, 0]));
    exchange(&mut c, &mut s, &mut od, req).1.unwrap();
    let req = c
        .download(ObjectAddress::new(0x1016, 1), &0x007F_00C8u32.to_le_bytes())
        .unwrap();
    assert_eq!(
        req,
        f(0x601, [0x23, 0x16, 0x10, 0x01, 0xC8, 0x00, 0x7F, 0x00])
    );
    exchange(&mut c, &mut s, &mut od, req).1.unwrap();
    // Read it back: upload request 0x40, expedited answer 0x43 (n 0, e, s).
    let req = c.upload(ObjectAddress::new(0x1016, 1)).unwrap();
    let (log, r) = exchange(&mut c, &mut s, &mut od, req);
    r.unwrap();
    assert_eq!(
        log,
        [
            f(0x601, [0x40, 0x16, 0x10, 0x01, 0, 0, 0, 0]),
            f(0x581, [0x43, 0x16, 0x10, 0x01, 0xC8, 0x00, 0x7F, 0x00])
        ]
    );
    assert_eq!(c.data(), 0x007F_00C8u32.to_le_bytes());
    // The u16 answers 0x4B.
    let req = c.upload(ObjectAddress::new(0x1017, 0)).unwrap();
    let (log, _) = exchange(&mut c, &mut s, &mut od, req);
    assert_eq!(log[1], f(0x581, [0x4B, 0x17, 0x10, 0x00, 100, 0, 0, 0]));
}

#[test]
fn sdo_golden_frames_segmented() {
    let mut c = SdoClient::new(node(5));
    let mut s = SdoServer::new(node(5));
    let mut od = Od::default();
    let name = b"hiprehab CST";
    let a = ObjectAddress::new(0x1008, 0);
    let req = c.download(a, name).unwrap();
    let (log, r) = exchange(&mut c, &mut s, &mut od, req);
    r.unwrap();
    assert_eq!(
        log,
        [
            f(0x605, [0x21, 0x08, 0x10, 0x00, 12, 0, 0, 0]),
            f(0x585, [0x60, 0x08, 0x10, 0x00, 0, 0, 0, 0]),
            // Segment 1: toggle 0, 7 bytes, not last.
            f(0x605, [0x00, b'h', b'i', b'p', b'r', b'e', b'h', b'a']),
            f(0x585, [0x20, 0, 0, 0, 0, 0, 0, 0]),
            // Segment 2: toggle 1, 5 bytes (n = 2), last → 0x10 | 2 << 1 | 1.
            f(0x605, [0x15, b'b', b' ', b'C', b'S', b'T', 0, 0]),
            f(0x585, [0x30, 0, 0, 0, 0, 0, 0, 0]),
        ]
    );
    assert_eq!(od.0[&a], name);
    let req = c.upload(a).unwrap();
    let (log, r) = exchange(&mut c, &mut s, &mut od, req);
    r.unwrap();
    assert_eq!(
        log,
        [
            f(0x605, [0x40, 0x08, 0x10, 0x00, 0, 0, 0, 0]),
            f(0x585, [0x41, 0x08, 0x10, 0x00, 12, 0, 0, 0]),
            f(0x605, [0x60, 0, 0, 0, 0, 0, 0, 0]),
            f(0x585, [0x00, b'h', b'i', b'p', b'r', b'e', b'h', b'a']),
            f(0x605, [0x70, 0, 0, 0, 0, 0, 0, 0]),
            f(0x585, [0x15, b'b', b' ', b'C', b'S', b'T', 0, 0]),
        ]
    );
    assert_eq!(c.data(), name);
}

#[test]
fn sdo_aborts_and_timeouts_are_readable_errors() {
    let mut c = SdoClient::new(node(2));
    let mut s = SdoServer::new(node(2));
    let mut od = Od::default();
    // Missing object: abort 0x06020000 from the server, golden frame.
    let req = c.upload(ObjectAddress::new(0x6077, 0)).unwrap();
    let (log, r) = exchange(&mut c, &mut s, &mut od, req);
    assert_eq!(
        log[1],
        f(0x582, [0x80, 0x77, 0x60, 0x00, 0x00, 0x00, 0x02, 0x06])
    );
    let e = r.unwrap_err();
    assert_eq!(
        e.to_string(),
        "node 2: SDO read of 0x6077:00 aborted by the drive: 0x06020000 (object does not exist in the object dictionary)"
    );
    // Read-only.
    let req = c.download(ObjectAddress::new(0x2000, 0), &[1]).unwrap();
    let e = exchange(&mut c, &mut s, &mut od, req).1.unwrap_err();
    assert!(
        matches!(
            e,
            SdoError::Aborted {
                code: SdoAbortCode::READ_ONLY,
                ..
            }
        ),
        "{e}"
    );
    assert!(e
        .to_string()
        .contains("attempt to write a read-only object"));
    // Manufacturer code: said so.
    assert_eq!(
        SdoAbortCode(0x0F00_0001).to_string(),
        "0x0f000001 (not defined by CiA 301: manufacturer-specific)"
    );
    // No answer: the client's timeout aborts with 0x05040000 and names node and object.
    let _ = c.download(ObjectAddress::new(0x6060, 0), &[10]).unwrap();
    assert!(c.busy());
    assert!(matches!(
        c.download(ObjectAddress::new(0x6060, 0), &[10]),
        Err(SdoError::Refused { .. })
    ));
    let (e, abort) = c.timeout().unwrap();
    assert_eq!(
        abort,
        f(0x602, [0x80, 0x60, 0x60, 0x00, 0x00, 0x00, 0x04, 0x05])
    );
    assert_eq!(
        e.to_string(),
        "node 2: SDO write of 0x6060:00 timed out: the drive did not answer"
    );
    assert!(!c.busy() && c.timeout().is_none());
    // Another node's response and frames while idle are ignored.
    assert_eq!(
        c.on_frame(&f(0x583, [0x60, 0x60, 0x60, 0, 0, 0, 0, 0])),
        SdoStep::Ignored
    );
    let _ = c.download(ObjectAddress::new(0x6060, 0), &[10]).unwrap();
    assert_eq!(
        c.on_frame(&f(0x583, [0x60, 0x60, 0x60, 0, 0, 0, 0, 0])),
        SdoStep::Ignored
    );
    // A response for another object is a protocol error: the client aborts.
    match c.on_frame(&f(0x582, [0x60, 0x61, 0x60, 0, 0, 0, 0, 0])) {
        SdoStep::Failed {
            error: SdoError::Protocol { code, .. },
            abort: Some(a),
        } => {
            assert_eq!(code, SdoAbortCode::COMMAND_SPECIFIER);
            assert_eq!(a.id, 0x602);
        }
        other => panic!("{other:?}"),
    }
    // A repeated toggle bit in a segmented upload: abort 0x05030000.
    od.0.insert(ObjectAddress::new(0x1008, 0), b"0123456789".to_vec());
    let _ = c.upload(ObjectAddress::new(0x1008, 0)).unwrap();
    assert!(matches!(
        c.on_frame(&f(0x582, [0x41, 0x08, 0x10, 0, 10, 0, 0, 0])),
        SdoStep::Send(_)
    ));
    assert!(matches!(
        c.on_frame(&f(0x582, [0x00, 1, 2, 3, 4, 5, 6, 7])),
        SdoStep::Send(_)
    ));
    match c.on_frame(&f(0x582, [(4 << 1) | 1, 8, 9, 0, 0, 0, 0, 0])) {
        SdoStep::Failed {
            error: SdoError::Protocol { code, .. },
            ..
        } => assert_eq!(code, SdoAbortCode::TOGGLE_BIT),
        other => panic!("{other:?}"),
    }
    // Too long for the client's buffer.
    assert!(c
        .download(ObjectAddress::new(0x1008, 0), &[0; SDO_MAX_DATA + 1])
        .is_err());
    // The server: a segment without an initiate aborts; an unknown specifier aborts.
    let r = s
        .on_frame(&mut od, &f(0x602, [0x00, 0, 0, 0, 0, 0, 0, 0]))
        .unwrap();
    assert_eq!(r.data[0], 0x80);
    assert_eq!(
        u32::from_le_bytes(r.data[4..8].try_into().unwrap()),
        SdoAbortCode::COMMAND_SPECIFIER.0
    );
    let r = s
        .on_frame(&mut od, &f(0x602, [0xE0, 0, 0, 0, 0, 0, 0, 0]))
        .unwrap();
    assert_eq!(r.data[0], 0x80);
    // Not its node: no answer.
    assert!(s
        .on_frame(&mut od, &f(0x603, [0x40, 0, 0x10, 0, 0, 0, 0, 0]))
        .is_none());
}

#[test]
fn cob_ids_and_mapping_entries() {
    assert_eq!(classify(0x000), Some(Cob::Nmt));
    assert_eq!(classify(0x080), Some(Cob::Sync));
    assert_eq!(classify(0x081), Some(Cob::Emcy(node(1))));
    assert_eq!(classify(0x184), Some(Cob::Tpdo(1, node(4))));
    assert_eq!(classify(0x4FF), Some(Cob::Tpdo(4, node(127))));
    assert_eq!(classify(0x201), Some(Cob::Rpdo(1, node(1))));
    assert_eq!(classify(0x585), Some(Cob::SdoResponse(node(5))));
    assert_eq!(classify(0x605), Some(Cob::SdoRequest(node(5))));
    assert_eq!(classify(0x703), Some(Cob::Heartbeat(node(3))));
    assert_eq!(classify(0x100), None, "TIME is not used");
    assert_eq!(classify(0x200), None, "node 0");
    assert_eq!(classify(0x7E5), None, "LSS");
    assert_eq!(classify(0x800), None);
    // CiA 301's example entry: 0x6041:00, 16 bits → 0x60410010.
    assert_eq!(PdoMapping::new(0x6041, 0, 16).raw(), 0x6041_0010);
    assert_eq!(
        PdoMapping::from_raw(0x6064_0020),
        PdoMapping::new(0x6064, 0, 32)
    );
    assert_eq!(DUMMY_16.raw(), 0x0003_0010);
    assert!(DUMMY_16.is_dummy() && !PdoMapping::new(0x6040, 0, 16).is_dummy());
    // The leg RPDO mapping of slot 1: controlword, dummy, its torque, dummy.
    let m = LegRpdo::mapping(1).unwrap().map(PdoMapping::raw);
    assert_eq!(m, [0x6040_0010, 0x0003_0010, 0x6071_0010, 0x0003_0010]);
    assert!(LegRpdo::mapping(3).is_none());
    assert_eq!(
        DriveTpdo1::MAPPING.map(PdoMapping::raw),
        [0x6041_0010, 0x6064_0020, 0x6078_0010]
    );
    assert_eq!(
        DriveTpdo2::MAPPING.map(PdoMapping::raw),
        [0x606C_0020, 0x6077_0010]
    );
}

#[test]
fn emcy_classes() {
    for (code, class) in [
        (0x0000, EmcyClass::NoError),
        (0x1000, EmcyClass::Generic),
        (0x2310, EmcyClass::Current),
        (0x3210, EmcyClass::Voltage),
        (0x4310, EmcyClass::Temperature),
        (0x5530, EmcyClass::Hardware),
        (0x6320, EmcyClass::Software),
        (0x7305, EmcyClass::Sensor),
        (0x7500, EmcyClass::AdditionalModules),
        (0x8110, EmcyClass::CanOverrun),
        (0x8140, EmcyClass::CanBus),
        (0x8130, EmcyClass::HeartbeatLoss),
        (0x8250, EmcyClass::RpdoTimeout),
        (0x8611, EmcyClass::Monitoring),
        (0x9000, EmcyClass::External),
        (0xFF01, EmcyClass::DeviceSpecific),
        (0xA000, EmcyClass::Other),
    ] {
        assert_eq!(EmcyClass::of(code), class, "{code:#06x}");
    }
}

#[test]
fn statusword_golden_values() {
    // Typical values of real drives (bit 9 remote, bit 4 voltage enabled, bit 7 warning).
    for (sw, state) in [
        (0x0000, PowerState::NotReadyToSwitchOn),
        (0x0250, PowerState::SwitchOnDisabled),
        (0x0231, PowerState::ReadyToSwitchOn),
        (0x0233, PowerState::SwitchedOn),
        (0x1237, PowerState::OperationEnabled),
        (0x0617, PowerState::QuickStopActive),
        (0x021F, PowerState::FaultReactionActive),
        (0x0218, PowerState::Fault),
        (0x02B7, PowerState::OperationEnabled),
    ] {
        assert_eq!(Statusword(sw).state(), Some(state), "{sw:#06x}");
    }
    // Undefined patterns: switched on without ready, operation enabled without switched on.
    assert_eq!(Statusword(0x0022).state(), None);
    assert_eq!(Statusword(0x0025).state(), None);
    assert_eq!(
        Controlword(0x000F).command(),
        Some(DeviceCommand::EnableOperation)
    );
    assert_eq!(Controlword(0x0006).command(), Some(DeviceCommand::Shutdown));
    assert_eq!(Controlword(0x0007).command(), Some(DeviceCommand::SwitchOn));
    assert_eq!(
        Controlword(0x000B).command(),
        Some(DeviceCommand::QuickStop)
    );
    assert_eq!(
        Controlword(0x000D).command(),
        Some(DeviceCommand::DisableVoltage)
    );
    assert_eq!(
        Controlword(0x0080).command(),
        Some(DeviceCommand::DisableVoltage)
    );
}

#[test]
fn power_state_machine_paths() {
    let mut s = PowerState::SwitchOnDisabled;
    let mut prev = Controlword(0);
    let mut path = vec![s];
    for _ in 0..5 {
        let cw = controlword_toward(Some(s), PowerGoal::Enabled);
        s = s.next(cw, prev);
        prev = cw;
        path.push(s);
    }
    assert_eq!(
        &path[..4],
        [
            PowerState::SwitchOnDisabled,
            PowerState::ReadyToSwitchOn,
            PowerState::SwitchedOn,
            PowerState::OperationEnabled
        ]
    );
    assert_eq!(path[5], PowerState::OperationEnabled);
    // E-stop: quick stop, then disable voltage ends it.
    let cw = controlword_toward(Some(s), PowerGoal::QuickStop);
    assert_eq!(cw, Controlword::CMD_QUICK_STOP);
    s = s.next(cw, prev);
    assert_eq!(s, PowerState::QuickStopActive);
    assert_eq!(s.stopped(), PowerState::SwitchOnDisabled);
    // A fault: reaction, then Fault; enable does nothing, only the rising edge of bit 7 resets.
    let f = PowerState::OperationEnabled.on_fault();
    assert_eq!(f, PowerState::FaultReactionActive);
    let f = f.stopped();
    assert_eq!(f, PowerState::Fault);
    assert_eq!(
        f.next(
            controlword_toward(Some(f), PowerGoal::Enabled),
            Controlword(0)
        ),
        PowerState::Fault
    );
    assert_eq!(
        f.next(Controlword::CMD_FAULT_RESET, Controlword::CMD_FAULT_RESET),
        PowerState::Fault,
        "no edge"
    );
    assert_eq!(
        f.next(Controlword::CMD_FAULT_RESET, Controlword(0)),
        PowerState::SwitchOnDisabled
    );
}

fn scale() -> TorqueScale {
    // Maxon RE 40-like: k_t 30.2 mN·m/A, rated 2.3 A, rated torque 2.3 · 30.2 = 69.46 mN·m.
    TorqueScale {
        rated_torque_mnm: 69,
        rated_current_ma: 2300,
        max_torque_permille: 3000,
        torque_constant_nm_per_a: 0.0302,
        back_emf_v_s_per_rad: 0.0302,
        resistance_ohm: 1.0,
        gear_ratio: 100.0,
    }
}

#[test]
fn volts_to_target_torque_worked_example() {
    let s = scale();
    s.validate().unwrap();
    // At rest: 1 V → 1 A → 30.2 mN·m → 437.68 ‰ of 69 mN·m → 438.
    assert_eq!(s.volts_to_target_torque(1.0, 0.0), (438, false));
    assert_eq!(s.volts_to_target_torque(-1.0, 0.0), (-438, false));
    // At 1 rad/s of the joint (100 rad/s at the motor) the back-EMF is 3.02 V: 3.02 V → 0.
    assert_eq!(s.volts_to_target_torque(3.02, 1.0), (0, false));
    // Clamped at 0x6072.
    assert_eq!(s.volts_to_target_torque(24.0, 0.0), (3000, true));
    assert_eq!(s.volts_to_target_torque(f64::NAN, 0.0), (0, false));
    // 0x6078 1000 ‰ = the rated 2.3 A; 0x6077 1000 ‰ = 69 mN·m.
    assert!((s.current_actual_a(1000) - 2.3).abs() < 1e-12);
    assert!((s.torque_nm(1000) - 0.069).abs() < 1e-12);
    assert_eq!(s.amps_to_current_permille(1.15), 500);
    let mut bad = scale();
    bad.rated_torque_mnm = 0;
    assert!(bad.validate().unwrap_err().to_string().contains("0x6076"));
}

#[test]
fn cyclic_pdo_golden_frames() {
    let r = LegRpdo {
        controlword: Controlword(0x000F),
        torque_permille: [438, -438, 0],
    };
    let fr = r.encode(node(4));
    assert_eq!(
        fr,
        f(0x204, [0x0F, 0x00, 0xB6, 0x01, 0x4A, 0xFE, 0x00, 0x00])
    );
    assert_eq!(LegRpdo::decode(&fr), Some(r));
    let t = DriveTpdo1 {
        statusword: Statusword(0x1237),
        position_counts: 100_000,
        current_permille: -250,
    };
    let fr = t.encode(node(1));
    assert_eq!(
        fr,
        f(0x181, [0x37, 0x12, 0xA0, 0x86, 0x01, 0x00, 0x06, 0xFF])
    );
    assert_eq!(DriveTpdo1::decode(&fr), Some(t));
    let t2 = DriveTpdo2 {
        velocity: -2,
        torque_permille: 1000,
    };
    let fr = t2.encode(node(2));
    assert_eq!(
        (fr.id, fr.len, &fr.data[..6]),
        (0x282, 6, &[0xFE, 0xFF, 0xFF, 0xFF, 0xE8, 0x03][..])
    );
    assert_eq!(DriveTpdo2::decode(&fr), Some(t2));
    assert_eq!(DriveTpdo2::decode(&CanFrame { len: 8, ..fr }), None);
}

#[test]
fn cia402_budget_arithmetic() {
    // One leg per bus, 1 kHz, 1 Mbit/s, 100 ms heartbeats (3 drives + the master):
    // 55 + 135 + 3 × (135 + 115 / 10) + 4 × 65 / 100 = 632.1 bits = 63.2 %.
    let bits = cia402_bits_per_cycle(3, 1e-3, 0.1);
    assert!((bits - 632.1).abs() < 1e-9, "{bits}");
    let l = check_cia402_budget(1_000_000, 3, 1e-3, 0.1, DEFAULT_MAX_LOAD).unwrap();
    assert!((l.load - 0.6321).abs() < 1e-9);
    // Both legs on one bus: 55 + 2 × 135 + 6 × 146.5 + 7 × 0.65 = 1208.55 bits: refused.
    let e = check_cia402_budget(1_000_000, 6, 1e-3, 0.1, DEFAULT_MAX_LOAD).unwrap_err();
    assert!(
        e.to_string()
            .contains("120.9 % of the bus, above the 70 % limit"),
        "{e}"
    );
    // 500 kbit/s does not carry one leg at 1 kHz.
    assert!(check_cia402_budget(500_000, 3, 1e-3, 0.1, DEFAULT_MAX_LOAD).is_err());
}

proptest! {
    #[test]
    fn sdo_round_trip_any_object(index in 0x1000u16..=0x9FFF, sub in any::<u8>(), data in proptest::collection::vec(any::<u8>(), 1..=SDO_MAX_DATA), id in 1u8..=127) {
        let mut c = SdoClient::new(node(id));
        let mut s = SdoServer::new(node(id));
        let mut od = Od::default();
        let a = ObjectAddress::new(index, sub);
        prop_assume!(a != ObjectAddress::new(0x2000, 0));
        let req = c.download(a, &data).unwrap();
        let (log, r) = exchange(&mut c, &mut s, &mut od, req);
        prop_assert!(r.is_ok());
        prop_assert_eq!(&od.0[&a], &data);
        // Expedited: 2 frames; segmented: 2 + 2 per 7-byte segment.
        let frames = if data.len() <= 4 { 2 } else { 2 + 2 * data.len().div_ceil(7) };
        prop_assert_eq!(log.len(), frames);
        prop_assert!(log.iter().all(|fr| fr.len == 8));
        let req = c.upload(a).unwrap();
        let (_, r) = exchange(&mut c, &mut s, &mut od, req);
        prop_assert!(r.is_ok());
        prop_assert_eq!(c.data(), &data[..]);
    }

    #[test]
    fn sdo_state_machines_never_panic(frames in proptest::collection::vec((0x580u16..0x610, any::<[u8; 8]>(), 0u8..=8), 0..40)) {
        let mut c = SdoClient::new(node(3));
        let mut s = SdoServer::new(node(3));
        let mut od = Od::default();
        od.0.insert(ObjectAddress::new(0x1008, 0), vec![7; 30]);
        let _ = c.upload(ObjectAddress::new(0x1008, 0));
        for (id, data, len) in frames {
            let fr = CanFrame { id, len, data };
            let _ = s.on_frame(&mut od, &fr);
            if let SdoStep::Failed { .. } | SdoStep::Done = c.on_frame(&fr) {
                let _ = c.download(ObjectAddress::new(0x1008, 0), &[1, 2, 3, 4, 5, 6, 7, 8, 9]);
            }
        }
    }

    #[test]
    fn statusword_state_ignores_the_other_bits(other in any::<u16>(), voltage in any::<bool>(), k in 0usize..8) {
        let states = [
            PowerState::NotReadyToSwitchOn, PowerState::SwitchOnDisabled, PowerState::ReadyToSwitchOn,
            PowerState::SwitchedOn, PowerState::OperationEnabled, PowerState::QuickStopActive,
            PowerState::FaultReactionActive, PowerState::Fault,
        ];
        let s = states[k];
        let mask = match s {
            PowerState::NotReadyToSwitchOn | PowerState::SwitchOnDisabled | PowerState::FaultReactionActive | PowerState::Fault => 0x4F,
            _ => 0x6F,
        };
        let sw = Statusword(s.statusword_bits(voltage) | (other & !mask));
        prop_assert_eq!(sw.state(), Some(s));
    }

    #[test]
    fn power_state_machine_properties(cws in proptest::collection::vec(any::<u16>(), 1..60), faults in proptest::collection::vec(any::<bool>(), 60)) {
        // Random controlwords and faults on the device model.
        let mut s = PowerState::SwitchOnDisabled;
        let mut prev = Controlword(0);
        for (i, &raw) in cws.iter().enumerate() {
            let cw = Controlword(raw);
            let before = s;
            s = s.next(cw, prev);
            if faults[i] && i % 7 == 0 {
                s = s.on_fault().stopped();
            }
            // Operation enabled is entered only by enable operation.
            if s == PowerState::OperationEnabled && before != PowerState::OperationEnabled {
                prop_assert_eq!(cw.command(), Some(DeviceCommand::EnableOperation));
            }
            // Fault is left only by a rising edge of bit 7, and never into a driving state.
            if before == PowerState::Fault && s != PowerState::Fault && !(faults[i] && i % 7 == 0) {
                prop_assert!(cw.has(Controlword::FAULT_RESET) && !prev.has(Controlword::FAULT_RESET));
                prop_assert_eq!(s, PowerState::SwitchOnDisabled);
            }
            prev = cw;
        }
        // A master that wants Disabled or QuickStop never drives, from wherever it is.
        for goal in [PowerGoal::Disabled, PowerGoal::QuickStop] {
            let mut t = s;
            let mut p = prev;
            for _ in 0..5 {
                let cw = controlword_toward(Some(t), goal);
                t = t.next(cw, p).stopped();
                p = cw;
                prop_assert!(!t.drives());
            }
        }
        // A master that wants Enabled reaches Operation enabled within 3 cycles unless in Fault,
        // which it never leaves by itself.
        let mut t = s.stopped();
        let mut p = prev;
        for _ in 0..4 {
            let cw = controlword_toward(Some(t), PowerGoal::Enabled);
            t = t.next(cw, p);
            p = cw;
        }
        if s.stopped() == PowerState::Fault {
            prop_assert_eq!(t, PowerState::Fault);
        } else if s.stopped() != PowerState::NotReadyToSwitchOn {
            prop_assert_eq!(t, PowerState::OperationEnabled);
        }
    }

    #[test]
    fn torque_conversion_properties(u in -48.0f64..48.0, du in 0.001f64..5.0, w in -3.0f64..3.0) {
        let s = scale();
        let (a, _) = s.volts_to_target_torque(u, w);
        let (b, _) = s.volts_to_target_torque(u + du, w);
        prop_assert!(b >= a, "monotonic in volts");
        // Odd symmetry.
        let (n, _) = s.volts_to_target_torque(-u, -w);
        prop_assert_eq!(n, -a);
        // Within the clamp it is the formula, rounded.
        let exact = s.motor_torque_nm(u, w) * 1e6 / f64::from(s.rated_torque_mnm);
        let (t, sat) = s.volts_to_target_torque(u, w);
        if exact.abs() < 2999.5 {
            prop_assert!(!sat);
            prop_assert!((f64::from(t) - exact).abs() <= 0.5 + 1e-9);
        } else {
            prop_assert!(sat && t.unsigned_abs() == 3000);
        }
        // Current ‰ ↔ A within half a ‰.
        let amps = u / 10.0;
        let back = s.current_actual_a(s.amps_to_current_permille(amps));
        prop_assert!((back - amps).abs() <= 0.5e-3 * 2.3 + 1e-12);
    }

    #[test]
    fn pdo_round_trips(cw in any::<u16>(), t in any::<[i16; 3]>(), sw in any::<u16>(), p in any::<i32>(), i in any::<i16>(), v in any::<i32>(), n in 1u8..=127) {
        let r = LegRpdo { controlword: Controlword(cw), torque_permille: t };
        prop_assert_eq!(LegRpdo::decode(&r.encode(node(n))), Some(r));
        let a = DriveTpdo1 { statusword: Statusword(sw), position_counts: p, current_permille: i };
        prop_assert_eq!(DriveTpdo1::decode(&a.encode(node(n))), Some(a));
        let b = DriveTpdo2 { velocity: v, torque_permille: i };
        prop_assert_eq!(DriveTpdo2::decode(&b.encode(node(n))), Some(b));
        prop_assert_eq!(classify(a.encode(node(n)).id), Some(Cob::Tpdo(1, node(n))));
    }
}

#[test]
fn boot_configuration_sequence() {
    use hiprehab_bus::cia402::{boot_writes, BootConfig, InterpolationPeriod, BOOT_WRITES};
    let c = BootConfig {
        interpolation: InterpolationPeriod::from_ns(4_000_000).unwrap(),
        node: node(5),
        slot: 1,
        leg_first_node: node(4),
        master_node: node(127),
        command_timeout_ms: 5,
        heartbeat_ms: 100,
        heartbeat_consumer_ms: 250,
    };
    let w = boot_writes(&c).unwrap();
    assert_eq!(w.len(), BOOT_WRITES);
    let find = |i: u16, s: u8| {
        w.iter()
            .rev()
            .find(|x| x.address == ObjectAddress::new(i, s))
            .unwrap()
    };
    assert_eq!((find(0x6060, 0).value, find(0x6060, 0).len), (10, 1));
    assert_eq!(
        (find(0x60C2, 1).value, find(0x60C2, 2).value),
        (4, 0xFD),
        "the control period, 4 · 10^-3 s"
    );
    // another period, another encoding: the drive runs at the stack's period, not a constant
    let slow = boot_writes(&BootConfig {
        interpolation: InterpolationPeriod::from_ns(50_000_000).unwrap(),
        ..c
    })
    .unwrap();
    let at = |i: u16, s: u8| {
        slow.iter()
            .find(|x| x.address == ObjectAddress::new(i, s))
            .unwrap()
            .value
    };
    assert_eq!((at(0x60C2, 1), at(0x60C2, 2)), (5, 0xFE), "5 · 10^-2 s");
    assert_eq!(
        find(0x1400, 1).value,
        0x204,
        "the leg's RPDO at its first node"
    );
    assert_eq!(find(0x1400, 2).value, 255);
    assert_eq!(find(0x1400, 5).value, 5);
    assert_eq!(
        find(0x1600, 3).value,
        0x6071_0010,
        "slot 1's torque at the second word"
    );
    assert_eq!(find(0x1800, 1).value, 0x185);
    assert_eq!(find(0x1801, 1).value, 0x285);
    assert_eq!(find(0x1801, 2).value, 10);
    assert_eq!(find(0x1016, 1).value, 0x007F_00FA);
    // Every PDO is invalid and its mapping count 0 before its mapping is written, valid after.
    for (comm, map) in [(0x1400u16, 0x1600u16), (0x1800, 0x1A00), (0x1801, 0x1A01)] {
        let pos = |i: u16, s: u8, v: Option<u32>| {
            w.iter()
                .position(|x| {
                    x.address == ObjectAddress::new(i, s) && v.is_none_or(|v| x.value == v)
                })
                .unwrap()
        };
        let invalid = pos(comm, 1, None);
        assert!(w[invalid].value & 0x8000_0000 != 0 && !w[invalid].verify);
        let cleared = pos(map, 0, Some(0));
        let first_entry = pos(map, 1, None);
        let valid = w
            .iter()
            .rposition(|x| x.address == ObjectAddress::new(comm, 1))
            .unwrap();
        assert!(invalid < cleared && cleared < first_entry && first_entry < valid);
        assert!(w[valid].value & 0x8000_0000 == 0 && w[valid].verify);
    }
    // Exactly one verified write per object: the read-back list.
    let verified: Vec<_> = w.iter().filter(|x| x.verify).map(|x| x.address).collect();
    let mut dedup = verified.clone();
    dedup.sort();
    dedup.dedup();
    assert_eq!(dedup.len(), verified.len());
    assert!(boot_writes(&BootConfig { slot: 3, ..c }).is_none());
}

mod leg_power {
    use super::*;
    use hiprehab_bus::cia402::{LegPower, LegRequest};

    /// Three device models on the leg's controlword; `fault[k]` faults drive k this cycle.
    fn step(
        m: &mut LegPower,
        drives: &mut [PowerState; 3],
        prev: &mut Controlword,
        req: LegRequest,
        fault: [bool; 3],
    ) -> Controlword {
        let cw = m.controlword(req);
        for (k, d) in drives.iter_mut().enumerate() {
            *d = d.next(cw, *prev);
            if fault[k] {
                *d = d.on_fault();
            }
            // The fault reaction and a quick stop end by the next cycle.
            let sw = Statusword(d.statusword_bits(true));
            m.on_status(k, sw).unwrap();
            *d = d.stopped();
        }
        *prev = cw;
        cw
    }

    #[test]
    fn enable_fault_latch_reset() {
        let mut m = LegPower::new();
        let mut d = [
            PowerState::SwitchOnDisabled,
            PowerState::ReadyToSwitchOn,
            PowerState::SwitchOnDisabled,
        ];
        let mut prev = Controlword(0);
        for k in 0..3 {
            m.on_status(k, Statusword(d[k].statusword_bits(true)))
                .unwrap();
        }
        // Off: disable voltage, nothing moves.
        assert_eq!(
            step(&mut m, &mut d, &mut prev, LegRequest::Off, [false; 3]),
            Controlword::CMD_DISABLE_VOLTAGE
        );
        let mut cws = Vec::new();
        for _ in 0..5 {
            cws.push(step(&mut m, &mut d, &mut prev, LegRequest::Enable, [false; 3]).0);
            if m.all_enabled() {
                break;
            }
        }
        assert_eq!(cws, [0x06, 0x07, 0x0F]);
        assert!(d.iter().all(|s| *s == PowerState::OperationEnabled));
        // Drive 1 faults by itself while enabled: latched; the leg goes to disable voltage.
        step(
            &mut m,
            &mut d,
            &mut prev,
            LegRequest::Enable,
            [false, true, false],
        );
        assert_eq!(m.left_enabled(), 0b010);
        assert_eq!(
            step(&mut m, &mut d, &mut prev, LegRequest::Enable, [false; 3]),
            Controlword::CMD_DISABLE_VOLTAGE
        );
        assert_eq!(
            d,
            [
                PowerState::SwitchOnDisabled,
                PowerState::Fault,
                PowerState::SwitchOnDisabled
            ]
        );
        // The daemon latched the fault: Off; Enable again stays off while drive 1 is in Fault.
        step(&mut m, &mut d, &mut prev, LegRequest::Off, [false; 3]);
        for _ in 0..3 {
            assert_eq!(
                step(&mut m, &mut d, &mut prev, LegRequest::Enable, [false; 3]),
                Controlword::CMD_DISABLE_VOLTAGE
            );
        }
        assert_eq!(m.left_enabled(), 0b010, "still latched");
        // The operator's reset: one rising edge of bit 7, then disable voltage; nothing enables.
        m.request_reset();
        let cws: Vec<u16> = (0..3)
            .map(|_| step(&mut m, &mut d, &mut prev, LegRequest::Off, [false; 3]).0)
            .collect();
        assert_eq!(cws, [0x80, 0x00, 0x00]);
        assert_eq!(m.left_enabled(), 0);
        assert!(d.iter().all(|s| *s == PowerState::SwitchOnDisabled));
        // Enabled again; E-stop: quick stop, then Switch on disabled.
        for _ in 0..3 {
            step(&mut m, &mut d, &mut prev, LegRequest::Enable, [false; 3]);
        }
        assert!(m.all_enabled());
        assert_eq!(
            step(&mut m, &mut d, &mut prev, LegRequest::QuickStop, [false; 3]),
            Controlword::CMD_QUICK_STOP
        );
        assert!(d.iter().all(|s| *s == PowerState::SwitchOnDisabled));
        assert_eq!(
            m.left_enabled(),
            0,
            "a commanded stop is not a drive leaving by itself"
        );
        // An undefined statusword is refused and makes the drive's state unknown.
        assert!(m.on_status(0, Statusword(0x0022)).is_err());
        assert_eq!(m.state(0), None);
        assert_eq!(
            step(&mut m, &mut d, &mut prev, LegRequest::Enable, [false; 3]).0,
            0x00,
            "unknown holds the leg at disable voltage until reported"
        );
    }

    proptest! {
        #[test]
        fn never_drives_unless_enabled_and_never_around_a_fault(
            reqs in proptest::collection::vec(0u8..3, 1..80),
            faults in proptest::collection::vec(any::<[bool; 3]>(), 80),
            resets in proptest::collection::vec(any::<bool>(), 80),
        ) {
            let mut m = LegPower::new();
            let mut d = [PowerState::SwitchOnDisabled; 3];
            let mut prev = Controlword(0);
            for k in 0..3 {
                m.on_status(k, Statusword(d[k].statusword_bits(true))).unwrap();
            }
            for (i, &r) in reqs.iter().enumerate() {
                let req = [LegRequest::Off, LegRequest::Enable, LegRequest::QuickStop][usize::from(r)];
                if resets[i] && req != LegRequest::Enable {
                    m.request_reset();
                }
                // Rare faults.
                let f = if i % 5 == 0 { faults[i] } else { [false; 3] };
                let before = d;
                step(&mut m, &mut d, &mut prev, req, f);
                for k in 0..3 {
                    if d[k] == PowerState::OperationEnabled && before[k] != PowerState::OperationEnabled {
                        prop_assert_eq!(req, LegRequest::Enable);
                        // Nobody else of the leg was in Fault when it enabled.
                        prop_assert!(before.iter().all(|s| *s != PowerState::Fault));
                    }
                    if before[k] == PowerState::Fault && d[k] != PowerState::Fault {
                        prop_assert!(req != LegRequest::Enable && prev == Controlword::CMD_FAULT_RESET);
                    }
                    if before[k] == PowerState::OperationEnabled && d[k] != PowerState::OperationEnabled && prev == Controlword::CMD_ENABLE_OPERATION {
                        prop_assert!(m.left_enabled() & (1 << k) != 0);
                    }
                }
            }
        }
    }
}

mod drive_boot {
    use super::*;
    use hiprehab_bus::cia402::{BootConfig, BootError, BootStep, DriveBoot};

    const MS: u64 = 1_000_000;

    fn cfg() -> BootConfig {
        BootConfig {
            interpolation: hiprehab_bus::cia402::InterpolationPeriod::from_ns(MS).unwrap(),
            node: node(5),
            slot: 1,
            leg_first_node: node(4),
            master_node: node(127),
            command_timeout_ms: 5,
            heartbeat_ms: 100,
            heartbeat_consumer_ms: 250,
        }
    }

    /// Runs a boot against `od` behind an SDO server; `tamper` may change a response.
    fn run(
        od: &mut Od,
        mut tamper: impl FnMut(CanFrame) -> Option<CanFrame>,
    ) -> (Result<(), BootError>, usize, Vec<CanFrame>) {
        let mut b = DriveBoot::new(&cfg(), 1000 * MS, 20 * MS).unwrap();
        let mut s = SdoServer::new(node(5));
        let mut t = 0;
        let mut sent = Vec::new();
        let mut step = b.poll(t);
        loop {
            match step {
                BootStep::Send(f) => {
                    sent.push(f);
                    if f.id == 0x000 {
                        assert_eq!(f.data[..2], [0x81, 5], "NMT reset node 5");
                        t += 3 * MS;
                        step = b.on_frame(&super::f(0x705, [0; 8]).with_len(1), t);
                        continue;
                    }
                    match s.on_frame(od, &f).and_then(&mut tamper) {
                        Some(resp) => step = b.on_frame(&resp, t),
                        None => {
                            t += 25 * MS;
                            step = b.poll(t);
                        }
                    }
                }
                BootStep::Done => return (Ok(()), sent.len(), sent),
                BootStep::Failed { error, abort } => {
                    sent.extend(abort);
                    return (Err(error), sent.len(), sent);
                }
                BootStep::Wait => {
                    t += MS;
                    step = b.poll(t);
                }
            }
        }
    }

    trait WithLen {
        fn with_len(self, len: u8) -> Self;
    }
    impl WithLen for CanFrame {
        fn with_len(mut self, len: u8) -> Self {
            self.len = len;
            self
        }
    }

    #[test]
    fn configures_and_verifies() {
        let mut od = Od::default();
        let (r, n, _) = run(&mut od, Some);
        r.unwrap();
        // NMT + 31 writes + 25 read-backs (the 6 invalidating/clearing writes are not read).
        assert_eq!(n, 1 + 31 + 25);
        assert_eq!(od.0[&ObjectAddress::new(0x6060, 0)], [10]);
        assert_eq!(od.0[&ObjectAddress::new(0x1400, 1)], 0x204u32.to_le_bytes());
    }

    #[test]
    fn failures_name_the_node_and_the_reason() {
        // No boot-up: the time-out names the node.
        let mut b = DriveBoot::new(&cfg(), 1000 * MS, 20 * MS).unwrap();
        assert!(matches!(b.poll(0), BootStep::Send(_)));
        assert_eq!(b.poll(999 * MS), BootStep::Wait);
        match b.poll(1001 * MS) {
            BootStep::Failed { error, abort: None } => assert_eq!(
                error.to_string(),
                "node 5: no boot-up message within 1000 ms of NMT reset node (is the drive powered, on this bus, at this node id and bit rate?)"
            ),
            other => panic!("{other:?}"),
        }
        // A drive that aborts a write: CiA 301's reason.
        let mut od = Od::default();
        let (r, _, _) = run(&mut od, |f| {
            if f.data[1..4] == [0x60, 0x60, 0x00] && f.data[0] == 0x60 {
                Some(CanFrame {
                    data: [0x80, 0x60, 0x60, 0, 0x30, 0, 0x09, 0x06],
                    ..f
                })
            } else {
                Some(f)
            }
        });
        assert_eq!(
            r.unwrap_err().to_string(),
            "node 5: SDO write of 0x6060:00 aborted by the drive: 0x06090030 (invalid value for parameter)"
        );
        // A drive that stops answering: the master's abort 0x05040000 and a time-out.
        let mut od = Od::default();
        let mut n = 0;
        let (r, _, sent) = run(&mut od, |f| {
            n += 1;
            (n < 10).then_some(f)
        });
        assert!(r
            .unwrap_err()
            .to_string()
            .contains("timed out: the drive did not answer"));
        let abort = sent.last().unwrap();
        assert_eq!(
            (abort.id, abort.data[0], &abort.data[4..]),
            (0x605, 0x80, &[0x00, 0x00, 0x04, 0x05][..])
        );
        // A value that reads back differently.
        let mut od = Od::default();
        let (r, _, _) = run(&mut od, |f| {
            if f.data[0] == 0x4B && f.data[1..4] == [0x00, 0x14, 0x05] {
                Some(CanFrame {
                    data: [0x4B, 0x00, 0x14, 0x05, 50, 0, 0, 0],
                    ..f
                })
            } else {
                Some(f)
            }
        });
        assert_eq!(
            r.unwrap_err().to_string(),
            "node 5: 0x1400:05 reads back 0x32 after writing 0x5"
        );
    }
}

#[test]
fn the_interpolation_period_encodes_every_period_exactly_or_not_at_all() {
    use hiprehab_bus::cia402::InterpolationPeriod as P;
    let p = |ns| P::from_ns(ns).map(|p| (p.value, p.index));
    assert_eq!(p(1_000_000), Some((1, -3)));
    assert_eq!(p(4_000_000), Some((4, -3)));
    assert_eq!(p(8_000_000), Some((8, -3)));
    assert_eq!(p(50_000_000), Some((5, -2)));
    assert_eq!(p(250_000), Some((25, -5)));
    assert_eq!(p(1_000_000_000), Some((1, 0)));
    assert_eq!(p(255_000_000_000), Some((255, 0)));
    // not a whole number of µs, zero, or above 255 s: no encoding
    assert_eq!(p(1_000_500), None);
    assert_eq!(p(0), None);
    assert_eq!(p(256_000_000_000), None);
    // every whole-µs period up to 255 ms that has an encoding decodes to itself
    for us in 1..=255_000u64 {
        if let Some(e) = P::from_ns(us * 1000) {
            assert_eq!(e.ns(), us * 1000, "{us} µs");
            assert!((1..=255).contains(&e.value) && (-6..=0).contains(&e.index));
        }
    }
    assert!(P::from_ns(123_000).is_some() && P::from_ns(1_234_000).is_none());
}
