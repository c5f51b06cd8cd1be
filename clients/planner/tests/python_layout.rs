//! The Python package's ctypes mirror (clients/python/hiprehab/wire.py) has the layout of the
//! Rust types of shm-types, field by field: every field's offset and size, the sizes and
//! alignments, and the iceoryx2 type names. A field that moves, grows or is renamed in either
//! language fails here. Needs only `python3` (ctypes; no iceoryx2, no venv). Also pins the
//! iceoryx2 version of the package to the Rust crate's.

use std::collections::BTreeMap;
use std::mem::{align_of, offset_of, size_of};
use std::path::PathBuf;
use std::process::Command;

use hiprehab_shm::{
    BusCounters, Counters, LegPose, LegTelemetry, MotorTelemetry, PoseSetpoint, Telemetry,
    MAX_LEGS, MAX_MOTORS,
};

type Fields = BTreeMap<String, (usize, usize)>;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../..")
        .canonicalize()
        .unwrap()
}

/// `(name, offset, size)` of a field of `$t`.
macro_rules! field {
    ($t:ty, $f:ident) => {{
        let v = std::mem::MaybeUninit::<$t>::uninit();
        // SAFETY: only the address of the field is taken (addr_of!, no read of the memory).
        let size = unsafe { size_of_ptr(std::ptr::addr_of!((*v.as_ptr()).$f)) };
        (stringify!($f).to_string(), offset_of!($t, $f), size)
    }};
}

fn size_of_ptr<T>(_: *const T) -> usize {
    size_of::<T>()
}

/// Inserts `(name, off, size)` under `prefix` at `base`, and its sub-fields (`sub`) when given.
fn put(
    out: &mut Fields,
    prefix: &str,
    base: usize,
    (name, off, size): (String, usize, usize),
    sub: Option<(&Fields, usize, Option<usize>)>,
) {
    let path = format!("{prefix}{name}");
    out.insert(path.clone(), (base + off, size));
    match sub {
        // An array of structures: element by element, `path[i].field`.
        Some((fields, el_size, Some(n))) => {
            for i in 0..n {
                for (p, (o, s)) in fields {
                    out.insert(
                        format!("{path}[{i}].{p}"),
                        (base + off + i * el_size + o, *s),
                    );
                }
            }
        }
        // A structure: `path.field`.
        Some((fields, _, None)) => {
            for (p, (o, s)) in fields {
                out.insert(format!("{path}.{p}"), (base + off + o, *s));
            }
        }
        None => {}
    }
}

fn flat(list: Vec<(String, usize, usize)>) -> Fields {
    let mut f = Fields::new();
    for x in list {
        put(&mut f, "", 0, x, None);
    }
    f
}

fn rust_layout() -> BTreeMap<&'static str, (usize, usize, Fields)> {
    let leg_pose = flat(vec![
        field!(LegPose, angle_rad),
        field!(LegPose, rate_rad_s),
    ]);
    let mut sp = flat(vec![
        field!(PoseSetpoint, sequence),
        field!(PoseSetpoint, timestamp_ns),
        field!(PoseSetpoint, leg_mask),
        field!(PoseSetpoint, _reserved0),
    ]);
    put(
        &mut sp,
        "",
        0,
        field!(PoseSetpoint, legs),
        Some((&leg_pose, size_of::<LegPose>(), Some(MAX_LEGS))),
    );

    let counters = flat(vec![
        field!(Counters, cycles),
        field!(Counters, deadline_misses),
        field!(Counters, overruns),
        field!(Counters, rejected_setpoints),
        field!(Counters, stale_feedback),
        field!(Counters, accepted_setpoints),
        field!(Counters, feedback_received),
        field!(Counters, fault_events),
    ]);
    let bus = flat(vec![
        field!(BusCounters, rx_errors),
        field!(BusCounters, tx_errors),
        field!(BusCounters, crc_errors),
        field!(BusCounters, dropped_frames),
        field!(BusCounters, bus_off_count),
        field!(BusCounters, _reserved0),
    ]);
    let leg_tel = flat(vec![
        field!(LegTelemetry, pose_ref_rad),
        field!(LegTelemetry, pose_ref_rate_rad_s),
        field!(LegTelemetry, pose_fk_rad),
        field!(LegTelemetry, jacobian_condition),
        field!(LegTelemetry, fk_iterations),
        field!(LegTelemetry, _reserved0),
    ]);
    let motor = flat(vec![
        field!(MotorTelemetry, ref_rad),
        field!(MotorTelemetry, ref_vel_rad_s),
        field!(MotorTelemetry, meas_rad),
        field!(MotorTelemetry, meas_vel_rad_s),
        field!(MotorTelemetry, e_rad),
        field!(MotorTelemetry, edot_rad_s),
        field!(MotorTelemetry, kp_v_per_rad),
        field!(MotorTelemetry, kd_v_per_rad_s),
        field!(MotorTelemetry, u_v),
        field!(MotorTelemetry, u_unsat_v),
        field!(MotorTelemetry, u_ff_v),
        field!(MotorTelemetry, i2t_frac),
        field!(MotorTelemetry, current_limit_a),
        field!(MotorTelemetry, current_a),
        field!(MotorTelemetry, status),
        field!(MotorTelemetry, fault),
    ]);
    let mut tel = flat(vec![
        field!(Telemetry, cycle),
        field!(Telemetry, timestamp_ns),
        field!(Telemetry, setpoint_sequence),
        field!(Telemetry, setpoint_timestamp_ns),
        field!(Telemetry, feedback_cycle),
        field!(Telemetry, feedback_timestamp_ns),
        field!(Telemetry, wake_latency_ns),
        field!(Telemetry, compute_ns),
        field!(Telemetry, round_trip_ns),
        field!(Telemetry, feedback_age_ns),
        field!(Telemetry, supply_voltage_v),
        field!(Telemetry, fault_bits),
        field!(Telemetry, state),
        field!(Telemetry, leg_mask),
        field!(Telemetry, motor_count),
        field!(Telemetry, _reserved0),
        field!(Telemetry, warning_bits),
        field!(Telemetry, _reserved1),
    ]);
    put(
        &mut tel,
        "",
        0,
        field!(Telemetry, counters),
        Some((&counters, 0, None)),
    );
    put(
        &mut tel,
        "",
        0,
        field!(Telemetry, bus),
        Some((&bus, 0, None)),
    );
    put(
        &mut tel,
        "",
        0,
        field!(Telemetry, legs),
        Some((&leg_tel, size_of::<LegTelemetry>(), Some(MAX_LEGS))),
    );
    put(
        &mut tel,
        "",
        0,
        field!(Telemetry, motors),
        Some((&motor, size_of::<MotorTelemetry>(), Some(MAX_MOTORS))),
    );

    BTreeMap::from([
        (
            "hiprehab::v1::LegPose",
            (size_of::<LegPose>(), align_of::<LegPose>(), leg_pose),
        ),
        (
            "hiprehab::v1::PoseSetpoint",
            (size_of::<PoseSetpoint>(), align_of::<PoseSetpoint>(), sp),
        ),
        (
            "hiprehab::v1::Telemetry",
            (size_of::<Telemetry>(), align_of::<Telemetry>(), tel),
        ),
    ])
}

#[test]
fn the_python_mirror_has_the_rust_layout_field_by_field() {
    let out = Command::new(std::env::var("PYTHON").unwrap_or_else(|_| "python3".into()))
        .args([
            "-c",
            "import json, hiprehab.wire as w; print(json.dumps(w.layout()))",
        ])
        .env("PYTHONPATH", root().join("clients/python"))
        .output()
        .expect("python3 (needed by the Python package's layout test)");
    assert!(
        out.status.success(),
        "python: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let py: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let rust = rust_layout();
    let py_types: Vec<&str> = py.as_object().unwrap().keys().map(String::as_str).collect();
    assert_eq!(
        py_types,
        rust.keys().copied().collect::<Vec<_>>(),
        "the mirrored types and their iceoryx2 type names"
    );
    for (name, (size, align, fields)) in &rust {
        let p = &py[*name];
        assert_eq!(p["size"].as_u64(), Some(*size as u64), "{name}: size");
        assert_eq!(
            p["align"].as_u64(),
            Some(*align as u64),
            "{name}: alignment"
        );
        let pf: Fields = p["fields"]
            .as_object()
            .unwrap()
            .iter()
            .map(|(k, v)| {
                (
                    k.clone(),
                    (
                        v[0].as_u64().unwrap() as usize,
                        v[1].as_u64().unwrap() as usize,
                    ),
                )
            })
            .collect();
        for (f, want) in fields {
            assert_eq!(
                pf.get(f),
                Some(want),
                "{name}.{f}: (offset, size) in Python vs Rust"
            );
        }
        assert_eq!(
            pf.keys().collect::<Vec<_>>(),
            fields.keys().collect::<Vec<_>>(),
            "{name}: the same fields"
        );
        // The leaf fields tile the type: nothing in Rust that Python does not mirror.
        let leaves: usize = fields
            .iter()
            .filter(|(k, _)| {
                !fields.keys().any(|o| {
                    o.len() > k.len()
                        && o.starts_with(k.as_str())
                        && matches!(o.as_bytes()[k.len()], b'.' | b'[')
                })
            })
            .map(|(_, (_, s))| s)
            .sum();
        assert_eq!(
            leaves, *size,
            "{name}: fields cover every byte (no padding in the protocol types)"
        );
    }
}

#[test]
fn the_python_package_pins_the_iceoryx2_of_the_workspace() {
    let lock = std::fs::read_to_string(root().join("Cargo.lock")).unwrap();
    let at = lock
        .find("name = \"iceoryx2\"\n")
        .expect("iceoryx2 in Cargo.lock");
    let version = lock[at..]
        .lines()
        .nth(1)
        .and_then(|l| l.strip_prefix("version = \""))
        .and_then(|v| v.strip_suffix('"'))
        .expect("its version");
    let pin = format!("iceoryx2=={version}");
    let pyproject = std::fs::read_to_string(root().join("clients/python/pyproject.toml")).unwrap();
    assert!(
        pyproject.contains(&format!("dependencies = [\"{pin}\"]")),
        "clients/python/pyproject.toml must depend on {pin}"
    );
    let req = std::fs::read_to_string(root().join("clients/python/requirements.txt")).unwrap();
    assert!(
        req.lines().any(|l| l.trim() == pin),
        "clients/python/requirements.txt must pin {pin}"
    );
}

/// `NAME = value` of a module-level constant in a Python source (one name per line).
fn python_const(src: &str, name: &str) -> f64 {
    src.lines()
        .find_map(|l| {
            l.strip_prefix(name)?
                .trim_start()
                .strip_prefix('=')
                .map(str::trim)
        })
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no `{name} = <number>` line"))
}

#[test]
fn the_python_sdk_supervises_with_the_rust_sdks_constants() {
    use hiprehab_planner::stream::{REST_RATE_DEG_S, TELEMETRY_TIMEOUT_S};
    let robot = std::fs::read_to_string(root().join("clients/python/hiprehab/robot.py")).unwrap();
    // the bridge refuses a telemetry rate too low for this time-out (its config.rs) and both
    // SDKs end a stream on it: one value
    assert_eq!(
        python_const(&robot, "TELEMETRY_TIMEOUT_S"),
        TELEMETRY_TIMEOUT_S
    );
    assert_eq!(python_const(&robot, "REST_RATE_DEG_S"), REST_RATE_DEG_S);
}
