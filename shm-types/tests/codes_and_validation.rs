//! Codes, names, helpers and the pure validation of incoming samples.

use hiprehab_shm::codes::{join_names, BitInfo};
use hiprehab_shm::*;

#[test]
fn leg_and_slot_helpers() {
    assert_eq!(motor_slot(LEG_RIGHT, 0), 0);
    assert_eq!(motor_slot(LEG_RIGHT, 2), 2);
    assert_eq!(motor_slot(LEG_LEFT, 0), 3);
    assert_eq!(motor_slot(LEG_LEFT, 2), 5);
    assert_eq!(motor_count_for_mask(LEG_MASK_RIGHT), 3);
    assert_eq!(motor_count_for_mask(LEG_MASK_LEFT), 3);
    assert_eq!(motor_count_for_mask(LEG_MASK_BOTH), 6);
    assert_eq!(motor_count_for_mask(0), 0);
    assert_eq!(
        active_motor_slots(LEG_MASK_RIGHT).collect::<Vec<_>>(),
        [0, 1, 2]
    );
    assert_eq!(
        active_motor_slots(LEG_MASK_LEFT).collect::<Vec<_>>(),
        [3, 4, 5]
    );
    assert_eq!(active_motor_slots(LEG_MASK_BOTH).count(), MAX_MOTORS);
    assert_eq!(
        active_legs(LEG_MASK_BOTH).collect::<Vec<_>>(),
        [LEG_RIGHT, LEG_LEFT]
    );
    assert!(is_valid_leg_mask(LEG_MASK_LEFT));
    assert!(!is_valid_leg_mask(0));
    assert!(!is_valid_leg_mask(0b100));
    assert_eq!(DEFAULT_LEG_MASK, LEG_MASK_RIGHT);
}

fn check_table(table: &[BitInfo]) {
    let mut seen = 0u32;
    for b in table {
        assert_eq!(b.bit.count_ones(), 1, "{} is not a single bit", b.name);
        assert_eq!(seen & b.bit, 0, "{} reuses a bit", b.name);
        seen |= b.bit;
        assert!(!b.name.is_empty() && !b.description.is_empty());
    }
}

#[test]
fn bit_sets_are_single_distinct_documented_bits() {
    check_table(fault::ALL);
    check_table(motor_status::ALL);
    check_table(motor_fault::ALL);
    assert_eq!(
        fault::KNOWN.bits(),
        fault::ALL.iter().fold(0, |a, b| a | b.bit)
    );
    assert_eq!(
        motor_fault::KNOWN.bits(),
        motor_fault::ALL.iter().fold(0, |a, b| a | b.bit)
    );
    for required in [
        fault::FEEDBACK_STALE,
        fault::MOTOR_IO_DEAD,
        fault::JOINT_LIMIT,
        fault::POSE_LIMIT,
        fault::TRACKING_ERROR,
        fault::OVERVOLTAGE,
        fault::FK_FAILURE,
        fault::IK_FAILURE,
        fault::SETPOINT_INVALID,
        fault::BUS_FAULT,
        fault::MOTOR_FAULT,
        fault::SINGULARITY,
    ] {
        assert!(fault::name(required).is_some());
    }
}

#[test]
fn fault_names_lists_set_bits_then_unknown() {
    assert_eq!(fault_names(FaultBits::empty()).count(), 0);
    assert_eq!(
        fault_names(fault::FEEDBACK_STALE | fault::SINGULARITY).collect::<Vec<_>>(),
        ["FeedbackStale", "Singularity"]
    );
    assert_eq!(
        fault_names(fault::IK_FAILURE | FaultBits::from_bits_retain(1 << 31)).collect::<Vec<_>>(),
        ["IkFailure", "Unknown"]
    );
    assert_eq!(join_names(fault_names(FaultBits::empty())), "none");
    assert_eq!(
        join_names(fault_names(fault::OVERVOLTAGE | fault::BUS_FAULT)),
        "Overvoltage|BusFault"
    );
    assert_eq!(
        join_names(motor_fault::names(motor_fault::ENCODER)),
        "Encoder"
    );
    assert_eq!(
        join_names(motor_status::names(
            motor_status::ONLINE | motor_status::BRAKE
        )),
        "Online|Brake"
    );
    assert_eq!(backend::name(backend::SOCKETCAN), "socketcan");
    assert_eq!(error_code::name(error_code::FAULT_ACTIVE), "FaultActive");
}

#[test]
fn enums_decode_and_parse() {
    assert_eq!(State::from_u8(0), Some(State::Disabled));
    assert_eq!(State::from_u8(3), Some(State::EStop));
    assert_eq!(State::from_u8(4), None);
    assert_eq!(State::try_from(2), Ok(State::Fault));
    assert_eq!(State::default(), State::Disabled);
    for (i, c) in ControlCommand::ALL.iter().enumerate() {
        assert_eq!(c.as_u8() as usize, i);
        assert_eq!(c.as_str().parse::<ControlCommand>(), Ok(*c));
    }
    assert_eq!(
        "E-Stop".parse::<ControlCommand>(),
        Ok(ControlCommand::EStop)
    );
    assert_eq!(
        "ResetStats".parse::<ControlCommand>(),
        Ok(ControlCommand::ResetStats)
    );
    assert_eq!(
        "reset-stats".parse::<ControlCommand>(),
        Ok(ControlCommand::ResetStats)
    );
    assert!("launch".parse::<ControlCommand>().is_err());
    assert_eq!(MotorMode::from_u8(2), Some(MotorMode::Brake));
    assert_eq!(MotorMode::from_u8(9), None);
    assert_eq!(u8::from(MotorMode::Voltage), 1);
    assert_eq!(State::EStop.to_string(), "estop");
}

#[test]
fn response_message_helpers() {
    let mut r = ControlResponse::answering(&ControlRequest::new(5, ControlCommand::Reset));
    assert_eq!(
        (r.request_id, r.command(), r.is_accepted()),
        (5, Some(ControlCommand::Reset), false)
    );
    assert_eq!(r.message(), "");
    assert!(r.set_message("fault still present: Overvoltage"));
    assert_eq!(r.message(), "fault still present: Overvoltage");
    // Too long: truncated at a character boundary, NUL-terminated.
    let long = "é".repeat(100); // 200 bytes
    assert!(!r.set_message(&long));
    assert_eq!(r.message(), "é".repeat(63)); // 126 bytes ≤ 127
    assert_eq!(r.message[MESSAGE_LEN - 1], 0);
    // Shorter text overwrites the whole buffer.
    r.set_message("ok");
    assert_eq!(r.message(), "ok");
    assert!(r.message[2..].iter().all(|b| *b == 0));
    // Invalid UTF-8 from a misbehaving peer: the valid prefix.
    r.message[..4].copy_from_slice(&[b'o', b'k', 0xff, b'x']);
    assert_eq!(r.message(), "ok");
}

#[test]
fn setpoint_validation() {
    let now = 1_000_000;
    let good = PoseSetpoint::new(1, now).with_leg(LEG_RIGHT, [0.1, 0.2, 0.3], [0.0; 3]);
    assert_eq!(good.validate(), Ok(()));
    assert_eq!(good.validate_for(LEG_MASK_RIGHT), Ok(()));
    assert_eq!(good.validate_for(LEG_MASK_BOTH), Ok(()));
    assert_eq!(
        good.validate_for(LEG_MASK_LEFT),
        Err(ValidationError::LegNotConfigured {
            leg_mask: LEG_MASK_RIGHT,
            configured: LEG_MASK_LEFT
        })
    );
    assert!(good.leg(LEG_RIGHT).is_some() && good.leg(LEG_LEFT).is_none());

    let mut nan = good;
    nan.legs[0].angle_rad[1] = f64::NAN;
    assert_eq!(
        nan.validate(),
        Err(ValidationError::NonFinite {
            field: "legs.angle_rad",
            index: 0
        })
    );
    let mut inf = good;
    inf.legs[0].rate_rad_s[2] = f64::INFINITY;
    assert_eq!(
        inf.validate(),
        Err(ValidationError::NonFinite {
            field: "legs.rate_rad_s",
            index: 0
        })
    );
    // Garbage in a leg that is not in the mask is ignored.
    let mut other = good;
    other.legs[1].angle_rad[0] = f64::NAN;
    assert_eq!(other.validate(), Ok(()));

    assert_eq!(
        PoseSetpoint::new(1, now).validate(),
        Err(ValidationError::InvalidLegMask { leg_mask: 0 })
    );
    let mut bad_mask = good;
    bad_mask.leg_mask = 0b101;
    assert_eq!(
        bad_mask.validate(),
        Err(ValidationError::InvalidLegMask { leg_mask: 0b101 })
    );
    let mut no_time = good;
    no_time.timestamp_ns = 0;
    assert_eq!(no_time.validate(), Err(ValidationError::MissingTimestamp));
    assert!(!ValidationError::MissingTimestamp.to_string().is_empty());
}

#[test]
fn feedback_validation() {
    let mut f = MotorFeedback::for_legs(LEG_MASK_BOTH);
    f.timestamp_ns = 5;
    f.supply_voltage_v = 24.0;
    assert_eq!(f.validate(LEG_MASK_BOTH), Ok(()));
    assert_eq!(
        f.validate(LEG_MASK_RIGHT),
        Err(ValidationError::LegMaskMismatch {
            leg_mask: LEG_MASK_BOTH,
            expected: LEG_MASK_RIGHT
        })
    );
    let mut count = f;
    count.motor_count = 3;
    assert_eq!(
        count.validate(LEG_MASK_BOTH),
        Err(ValidationError::MotorCountMismatch {
            motor_count: 3,
            expected: 6
        })
    );
    let mut nan = f;
    nan.motors[4].current_a = f64::NAN;
    assert_eq!(
        nan.validate(LEG_MASK_BOTH),
        Err(ValidationError::NonFinite {
            field: "motors.current_a",
            index: 4
        })
    );
    let mut v = f;
    v.supply_voltage_v = f64::NEG_INFINITY;
    assert!(v.validate(LEG_MASK_BOTH).is_err());
    let mut t = f;
    t.timestamp_ns = 0;
    assert_eq!(
        t.validate(LEG_MASK_BOTH),
        Err(ValidationError::MissingTimestamp)
    );

    // One-leg (left) feedback: only slots 3..6 are looked at.
    let mut left = MotorFeedback::for_legs(LEG_MASK_LEFT);
    left.timestamp_ns = 1;
    left.motors[0].angle_rad = f64::NAN;
    assert_eq!(left.validate(LEG_MASK_LEFT), Ok(()));
    left.motors[3].fault = motor_fault::STALL;
    left.motors[0].fault = motor_fault::ENCODER; // not present, ignored
    assert_eq!(left.any_motor_fault(), motor_fault::STALL);
}

#[test]
fn command_validation() {
    let mut c = MotorCommand::disabled(1, 10, LEG_MASK_RIGHT);
    assert_eq!(c.validate(LEG_MASK_RIGHT, 12.0), Ok(()));
    c.enable = 1;
    c.motors[0] = MotorDrive::voltage(11.9);
    c.motors[1] = MotorDrive::brake();
    assert_eq!(c.validate(LEG_MASK_RIGHT, 12.0), Ok(()));
    assert_eq!(c.motors[1].mode(), Some(MotorMode::Brake));
    let mut over = c;
    over.motors[0].voltage_v = -12.5;
    assert!(matches!(
        over.validate(LEG_MASK_RIGHT, 12.0),
        Err(ValidationError::VoltageOutOfRange { slot: 0, .. })
    ));
    assert!(c.validate(LEG_MASK_RIGHT, f64::NAN).is_err());
    let mut mode = c;
    mode.motors[2].mode = 7;
    assert_eq!(
        mode.validate(LEG_MASK_RIGHT, 12.0),
        Err(ValidationError::InvalidMotorMode { slot: 2, mode: 7 })
    );
    let mut flag = c;
    flag.enable = 2;
    assert_eq!(
        flag.validate(LEG_MASK_RIGHT, 12.0),
        Err(ValidationError::InvalidFlag {
            field: "enable",
            value: 2
        })
    );
    let mut nan = c;
    nan.motors[0].voltage_v = f64::NAN;
    assert!(matches!(
        nan.validate(LEG_MASK_RIGHT, 12.0),
        Err(ValidationError::NonFinite { .. })
    ));

    let b = MotorCommand::braking(3, 4, LEG_MASK_LEFT);
    assert!(b.is_enabled());
    assert_eq!(b.validate(LEG_MASK_LEFT, 1.0), Ok(()));
    assert!(b.motors[..3]
        .iter()
        .all(|m| m.mode() == Some(MotorMode::Disabled)));
    assert!(b.motors[3..]
        .iter()
        .all(|m| m.mode() == Some(MotorMode::Brake)));
}

#[test]
fn request_validation() {
    assert_eq!(
        ControlRequest::new(1, ControlCommand::EStop).validate(),
        Ok(ControlCommand::EStop)
    );
    let mut r = ControlRequest::new(1, ControlCommand::Enable);
    r.command = 200;
    assert_eq!(
        r.validate(),
        Err(ValidationError::UnknownCommand { command: 200 })
    );
    r.protocol_version = PROTOCOL_VERSION + 1;
    assert_eq!(
        r.validate(),
        Err(ValidationError::ProtocolMismatch {
            got: PROTOCOL_VERSION + 1,
            expected: PROTOCOL_VERSION
        })
    );
}

#[test]
fn timestamps() {
    let a = now_ns();
    let b = now_ns();
    assert!(a > 0 && b >= a);
    assert_eq!(age_ns(100, 40), Some(60));
    assert_eq!(age_ns(100, 0), None);
    assert_eq!(age_ns(100, 101), None);
}

#[test]
fn service_names_are_unique_and_prefixed() {
    let mut names = ALL_SERVICES.to_vec();
    names.sort();
    names.dedup();
    assert_eq!(names.len(), ALL_SERVICES.len());
    assert!(ALL_SERVICES.iter().all(|n| n.starts_with("hiprehab/")));
    assert_eq!(SERVICE_POSE_SETPOINT, "hiprehab/pose_setpoint");
    assert_eq!(SERVICE_CONTROL, "hiprehab/control");
}

#[test]
fn qos_numbers() {
    use hiprehab_shm::qos;
    for q in [
        qos::POSE_SETPOINT,
        qos::MOTOR_COMMAND,
        qos::MOTOR_FEEDBACK,
        qos::TELEMETRY,
    ] {
        assert_eq!(q.max_publishers, 1);
        assert_eq!(q.history_size, 0);
        assert!(q.enable_safe_overflow);
    }
    assert_eq!(qos::CONTROL.max_servers, 1);
    const { assert!(!qos::CONTROL.enable_safe_overflow_for_requests) };
    assert_eq!(qos::MOTOR_FEEDBACK_EVENT.max_notifiers, 1);
    const { assert!(qos::EVENT_ID_NOTIFIER_DEAD <= qos::MOTOR_FEEDBACK_EVENT.event_id_max_value) };
}

#[test]
fn typed_fault_bits_keep_the_u32_layout_and_every_bit() {
    use core::mem::{align_of, size_of};
    assert_eq!(size_of::<FaultBits>(), size_of::<u32>());
    assert_eq!(align_of::<FaultBits>(), align_of::<u32>());
    assert_eq!(size_of::<MotorFaultBits>(), size_of::<u32>());
    assert_eq!(align_of::<MotorFaultBits>(), align_of::<u32>());
    // The module consts are the associated consts, with the documented bit values.
    assert_eq!(fault::OVERCURRENT, FaultBits::OVERCURRENT);
    assert_eq!(fault::OVERCURRENT.bits(), 1 << 7);
    assert_eq!(motor_fault::OVERCURRENT.bits(), 1);
    assert_eq!(FaultBits::default(), FaultBits::empty());
    assert_eq!(MotorFaultBits::default(), MotorFaultBits::empty());

    // | |= & contains intersects remove difference is_empty
    let mut f = fault::FEEDBACK_STALE | fault::MOTOR_FAULT;
    assert!(f.contains(fault::MOTOR_FAULT) && !f.contains(fault::MOTOR_FAULT | fault::ESTOP));
    assert!(f.intersects(fault::MOTOR_FAULT | fault::ESTOP));
    assert!(!f.intersects(fault::ESTOP));
    f |= fault::ESTOP;
    assert_eq!(f & fault::ESTOP, fault::ESTOP);
    f.remove(fault::ESTOP | fault::FEEDBACK_STALE);
    assert_eq!(f, fault::MOTOR_FAULT);
    assert!((f & fault::ESTOP).is_empty() && !f.is_empty());
    assert_eq!(f.difference(fault::MOTOR_FAULT), FaultBits::empty());

    // Unknown bits are kept by every operation (`!` included) and reported.
    let raw = motor_fault::ENCODER.bits() | 1 << 31;
    let m = MotorFaultBits::from_bits_retain(raw);
    assert_eq!(m.bits(), raw);
    assert_eq!(m.unknown().bits(), 1 << 31);
    assert_eq!(
        MotorFaultBits::from_known_bits(raw),
        Err(MotorFaultBits::from_bits_retain(1 << 31))
    );
    assert_eq!(
        MotorFaultBits::from_known_bits(motor_fault::ENCODER.bits()),
        Ok(motor_fault::ENCODER)
    );
    assert_eq!((m & !motor_fault::ENCODER).bits(), 1 << 31);
    assert_eq!((!MotorFaultBits::empty()).bits(), u32::MAX);
    assert_eq!(MotorFaultBits::from_bits_truncate(raw).bits(), raw);
    assert!(MotorFaultBits::KNOWN.unknown().is_empty());
    assert_eq!(MotorFaultBits::KNOWN, motor_fault::KNOWN);

    // The names, as the tables print them (CamelCase, then "Unknown" once).
    assert_eq!(m.names().collect::<Vec<_>>(), ["Encoder", "Unknown"]);
    assert_eq!(
        join_names((fault::OVERCURRENT | fault::MOTOR_FAULT).names()),
        "Overcurrent|MotorFault"
    );
    assert_eq!(
        fault::name(fault::THERMAL_OVERLOAD),
        Some("ThermalOverload")
    );
    assert_eq!(fault::name(fault::ESTOP | fault::INTERNAL), None);
    assert_eq!(
        motor_fault::name(motor_fault::COMMAND_TIMEOUT),
        Some("CommandTimeout")
    );
}
