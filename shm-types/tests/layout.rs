//! Binary layout of every message, asserted against literal numbers.
//!
//! Other processes (and the Python ctypes mirror of `PoseSetpoint`) depend on these exact
//! sizes and offsets. If a test here fails, you changed the wire format: bump
//! `PROTOCOL_VERSION` (and the `v1` in every type name), update `docs/SHM.md` and these tables
//! on purpose, never just the tables.

use core::mem::{align_of, offset_of, size_of, size_of_val};

use hiprehab_shm::iceoryx2::prelude::ZeroCopySend;
use hiprehab_shm::*;

type Rows = Vec<(&'static str, usize, usize)>;

/// Asserts size, alignment, every field's offset and size, and that the fields tile the struct
/// without gaps (no implicit padding). Returns the rows for the doc check.
macro_rules! layout {
    ($ty:ty, size = $size:expr, align = $align:expr, [$(($field:ident, $off:expr, $fsize:expr)),+ $(,)?]) => {{
        let v = <$ty>::zeroed();
        let mut rows: Rows = Vec::new();
        $(
            assert_eq!(offset_of!($ty, $field), $off, "{}::{} offset", stringify!($ty), stringify!($field));
            assert_eq!(size_of_val(&v.$field), $fsize, "{}::{} size", stringify!($ty), stringify!($field));
            rows.push((stringify!($field), $off, $fsize));
        )+
        assert_eq!(size_of::<$ty>(), $size, "size_of {}", stringify!($ty));
        assert_eq!(align_of::<$ty>(), $align, "align_of {}", stringify!($ty));
        let mut end = 0;
        for (name, off, sz) in &rows {
            assert_eq!(*off, end, "{}: gap (implicit padding) before {name}", stringify!($ty));
            end = off + sz;
        }
        assert_eq!(end, $size, "{}: trailing padding", stringify!($ty));
        (stringify!($ty), $size as usize, rows)
    }};
}

fn all_layouts() -> Vec<(&'static str, usize, Rows)> {
    vec![
        layout!(
            LegPose,
            size = 48,
            align = 8,
            [(angle_rad, 0, 24), (rate_rad_s, 24, 24)]
        ),
        layout!(
            PoseSetpoint,
            size = 120,
            align = 8,
            [
                (sequence, 0, 8),
                (timestamp_ns, 8, 8),
                (leg_mask, 16, 1),
                (_reserved0, 17, 7),
                (legs, 24, 96),
            ]
        ),
        layout!(
            MotorDrive,
            size = 16,
            align = 8,
            [(voltage_v, 0, 8), (mode, 8, 1), (_reserved0, 9, 7)]
        ),
        layout!(
            MotorCommand,
            size = 120,
            align = 8,
            [
                (cycle, 0, 8),
                (timestamp_ns, 8, 8),
                (leg_mask, 16, 1),
                (motor_count, 17, 1),
                (enable, 18, 1),
                (_reserved0, 19, 5),
                (motors, 24, 96),
            ]
        ),
        layout!(
            BusCounters,
            size = 24,
            align = 4,
            [
                (rx_errors, 0, 4),
                (tx_errors, 4, 4),
                (crc_errors, 8, 4),
                (dropped_frames, 12, 4),
                (bus_off_count, 16, 4),
                (_reserved0, 20, 4),
            ]
        ),
        layout!(
            MotorState,
            size = 32,
            align = 8,
            [
                (angle_rad, 0, 8),
                (velocity_rad_s, 8, 8),
                (current_a, 16, 8),
                (status, 24, 4),
                (fault, 28, 4),
            ]
        ),
        layout!(
            MotorFeedback,
            size = 256,
            align = 8,
            [
                (cycle, 0, 8),
                (sequence, 8, 8),
                (timestamp_ns, 16, 8),
                (backend_id, 24, 4),
                (leg_mask, 28, 1),
                (motor_count, 29, 1),
                (_reserved0, 30, 2),
                (supply_voltage_v, 32, 8),
                (bus, 40, 24),
                (motors, 64, 192),
            ]
        ),
        layout!(
            Counters,
            size = 64,
            align = 8,
            [
                (cycles, 0, 8),
                (deadline_misses, 8, 8),
                (overruns, 16, 8),
                (rejected_setpoints, 24, 8),
                (stale_feedback, 32, 8),
                (accepted_setpoints, 40, 8),
                (feedback_received, 48, 8),
                (fault_events, 56, 8),
            ]
        ),
        layout!(
            LegTelemetry,
            size = 88,
            align = 8,
            [
                (pose_ref_rad, 0, 24),
                (pose_ref_rate_rad_s, 24, 24),
                (pose_fk_rad, 48, 24),
                (jacobian_condition, 72, 8),
                (fk_iterations, 80, 4),
                (_reserved0, 84, 4),
            ]
        ),
        layout!(
            MotorTelemetry,
            size = 120,
            align = 8,
            [
                (ref_rad, 0, 8),
                (ref_vel_rad_s, 8, 8),
                (meas_rad, 16, 8),
                (meas_vel_rad_s, 24, 8),
                (e_rad, 32, 8),
                (edot_rad_s, 40, 8),
                (kp_v_per_rad, 48, 8),
                (kd_v_per_rad_s, 56, 8),
                (u_v, 64, 8),
                (u_unsat_v, 72, 8),
                (u_ff_v, 80, 8),
                (i2t_frac, 88, 8),
                (current_limit_a, 96, 8),
                (current_a, 104, 8),
                (status, 112, 4),
                (fault, 116, 4),
            ]
        ),
        layout!(
            Telemetry,
            size = 1088,
            align = 8,
            [
                (cycle, 0, 8),
                (timestamp_ns, 8, 8),
                (setpoint_sequence, 16, 8),
                (setpoint_timestamp_ns, 24, 8),
                (feedback_cycle, 32, 8),
                (feedback_timestamp_ns, 40, 8),
                (wake_latency_ns, 48, 8),
                (compute_ns, 56, 8),
                (round_trip_ns, 64, 8),
                (feedback_age_ns, 72, 8),
                (supply_voltage_v, 80, 8),
                (fault_bits, 88, 4),
                (state, 92, 1),
                (leg_mask, 93, 1),
                (motor_count, 94, 1),
                (_reserved0, 95, 1),
                (warning_bits, 96, 4),
                (_reserved1, 100, 4),
                (counters, 104, 64),
                (bus, 168, 24),
                (legs, 192, 176),
                (motors, 368, 720),
            ]
        ),
        layout!(
            ControlRequest,
            size = 16,
            align = 8,
            [
                (request_id, 0, 8),
                (protocol_version, 8, 4),
                (command, 12, 1),
                (_reserved0, 13, 3),
            ]
        ),
        layout!(
            LatencyStats,
            size = 48,
            align = 8,
            [
                (count, 0, 8),
                (p50_ns, 8, 8),
                (p99_ns, 16, 8),
                (p999_ns, 24, 8),
                (p9999_ns, 32, 8),
                (max_ns, 40, 8),
            ]
        ),
        layout!(
            ControlResponse,
            size = 376,
            align = 8,
            [
                (request_id, 0, 8),
                (uptime_ns, 8, 8),
                (cycle, 16, 8),
                (protocol_version, 24, 4),
                (error_code, 28, 4),
                (fault_bits, 32, 4),
                (accepted, 36, 1),
                (state, 37, 1),
                (command, 38, 1),
                (leg_mask, 39, 1),
                (counters, 40, 64),
                (wake_latency, 104, 48),
                (compute, 152, 48),
                (round_trip, 200, 48),
                (message, 248, 128),
            ]
        ),
    ]
}

#[test]
fn every_message_has_the_documented_layout() {
    let layouts = all_layouts();
    assert_eq!(layouts.len(), 14);
}

#[test]
fn array_lengths_are_fixed() {
    assert_eq!(MAX_MOTORS, 6);
    assert_eq!(MAX_LEGS, 2);
    assert_eq!(MESSAGE_LEN, 128);
    let t = Telemetry::zeroed();
    assert_eq!(t.motors.len(), MAX_MOTORS);
    assert_eq!(t.legs.len(), MAX_LEGS);
    assert_eq!(MotorCommand::zeroed().motors.len(), MAX_MOTORS);
    assert_eq!(MotorFeedback::zeroed().motors.len(), MAX_MOTORS);
    assert_eq!(PoseSetpoint::zeroed().legs.len(), MAX_LEGS);
}

fn type_name<T: ZeroCopySend>() -> &'static str {
    // SAFETY: `type_name` only returns the name given by `#[type_name(...)]`.
    unsafe { <T as ZeroCopySend>::type_name() }
}

#[test]
fn type_names_are_explicit_and_versioned() {
    let names = [
        (type_name::<PoseSetpoint>(), "PoseSetpoint"),
        (type_name::<MotorCommand>(), "MotorCommand"),
        (type_name::<MotorFeedback>(), "MotorFeedback"),
        (type_name::<Telemetry>(), "Telemetry"),
        (type_name::<ControlRequest>(), "ControlRequest"),
        (type_name::<ControlResponse>(), "ControlResponse"),
        (type_name::<LegPose>(), "LegPose"),
        (type_name::<MotorDrive>(), "MotorDrive"),
        (type_name::<MotorState>(), "MotorState"),
        (type_name::<BusCounters>(), "BusCounters"),
        (type_name::<Counters>(), "Counters"),
        (type_name::<LegTelemetry>(), "LegTelemetry"),
        (type_name::<MotorTelemetry>(), "MotorTelemetry"),
        (type_name::<LatencyStats>(), "LatencyStats"),
    ];
    for (name, ty) in names {
        assert_eq!(name, format!("hiprehab::v{PROTOCOL_VERSION}::{ty}"));
    }
}

#[test]
fn zeroed_is_all_zero_bytes_and_default_is_one_leg() {
    fn bytes<T>(v: &T) -> &[u8] {
        // SAFETY: the message types have no padding (asserted above), so every byte is
        // initialised.
        unsafe { core::slice::from_raw_parts(v as *const T as *const u8, size_of::<T>()) }
    }
    assert!(bytes(&PoseSetpoint::zeroed()).iter().all(|b| *b == 0));
    assert!(bytes(&Telemetry::zeroed()).iter().all(|b| *b == 0));
    assert!(bytes(&ControlResponse::zeroed()).iter().all(|b| *b == 0));
    assert_eq!(PoseSetpoint::default().leg_mask, LEG_MASK_RIGHT);
    let c = MotorCommand::default();
    assert_eq!(
        (c.leg_mask, c.motor_count, c.enable),
        (LEG_MASK_RIGHT, 3, 0)
    );
    let f = MotorFeedback::default();
    assert_eq!((f.leg_mask, f.motor_count), (LEG_MASK_RIGHT, 3));
    let t = Telemetry::default();
    assert_eq!(
        (t.leg_mask, t.motor_count, t.state()),
        (LEG_MASK_RIGHT, 3, Some(State::Disabled))
    );
    assert_eq!(ControlRequest::default().protocol_version, PROTOCOL_VERSION);
    assert_eq!(
        ControlResponse::default().protocol_version,
        PROTOCOL_VERSION
    );
}

/// docs/SHM.md has a section per type, headed ``### `Type` `` with "size N", and one row
/// `| offset | size | `field` | …` per field. Keeps the doc from drifting.
#[test]
fn shm_doc_matches_the_layout() {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../docs/SHM.md");
    let doc = std::fs::read_to_string(path).expect("docs/SHM.md");
    for (ty, size, rows) in all_layouts() {
        let header = format!("### `{ty}`");
        let start = doc
            .find(&header)
            .unwrap_or_else(|| panic!("docs/SHM.md has no section {header}"));
        let rest = &doc[start + header.len()..];
        let section = &rest[..rest.find("\n### ").unwrap_or(rest.len())];
        let first_line = section.lines().find(|l| !l.trim().is_empty()).unwrap_or("");
        assert!(
            first_line.contains(&format!("size {size}")),
            "docs/SHM.md {header}: first line must state `size {size}`, is {first_line:?}"
        );
        for (field, off, sz) in rows {
            let row = format!("| {off} | {sz} | `{field}` |");
            assert!(
                section.contains(&row),
                "docs/SHM.md {header}: missing row starting {row:?}"
            );
        }
    }
}
