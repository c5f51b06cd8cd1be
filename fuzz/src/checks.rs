//! The fuzz targets' bodies: one function per decoder or validator, taking arbitrary bytes,
//! panicking on a violated property. Called by the libFuzzer targets (`fuzz/fuzz_targets/`,
//! `bench/fuzz.sh`) and by the CI short run (`tests/tests/fuzz_short.rs`, which includes this
//! file), so both run exactly the same checks.
//!
//! | target | what | properties |
//! |---|---|---|
//! | `can_decoder` | `hiprehab_bus::can::CanDecoder` over arbitrary frames | no panic; accepted frames re-encode to themselves; only configured nodes; one counted outcome per frame |
//! | `serial_decoder` | `hiprehab_bus::serial::SerialDecoder`, arbitrary bytes in arbitrary chunks | no panic; one outcome per delimited frame or oversize run (independent model); accepted frames re-encode to the bytes received |
//! | `shm_validate` | `PoseSetpoint::validate{,_for}`, `MotorFeedback::validate`, `MotorCommand::validate`, `ControlRequest::validate` on arbitrary bytes as the struct | no panic; accepted ⇔ an independent model of the rules (legs, count, timestamp, finite values, mode, voltage limit, version) |
//! | `config_toml` | `hiprehab_core::config::Config::from_toml_str` on the shipped config with arbitrary values spliced into its keys, and on arbitrary text | no panic; an accepted config has only finite numbers and survives a serialise/parse round trip unchanged |

use hiprehab_bus::can::{CanDecoder, CanFrame, NodeSet};
use hiprehab_bus::serial::{SerialDecoder, SERIAL_MAX_WIRE_LEN, SERIAL_RX_BUFFER_LEN};
use hiprehab_shm::{
    ControlCommand, ControlRequest, MotorCommand, MotorFeedback, MotorMode, PoseSetpoint,
    PROTOCOL_VERSION,
};

/// A fuzz target: its name and its body.
pub type Target = (&'static str, fn(&[u8]));

/// Every target: name and body.
pub const TARGETS: [Target; 4] = [
    ("can_decoder", can_decoder),
    ("serial_decoder", serial_decoder),
    ("shm_validate", shm_validate),
    ("config_toml", config_toml),
];

/// Input: a 16-byte node mask, then frames of id (2 bytes LE), len (1), data (8).
pub fn can_decoder(data: &[u8]) {
    let Some((mask, frames)) = data.split_first_chunk::<16>() else {
        return;
    };
    let mask = u128::from_le_bytes(*mask);
    let ids: Vec<u8> = (1..=127u8).filter(|&i| mask & (1u128 << i) != 0).collect();
    let nodes = NodeSet::from_ids(&ids).expect("ids are distinct and in range");
    let mut dec = CanDecoder::new(nodes);
    let mut count = 0u64;
    for raw in frames.chunks_exact(11) {
        let mut payload = [0u8; 8];
        payload.copy_from_slice(&raw[3..11]);
        let frame = CanFrame {
            id: u16::from_le_bytes([raw[0], raw[1]]),
            len: raw[2],
            data: payload,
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
                assert!(
                    nodes.contains(node),
                    "a message from an unconfigured node {node} was accepted"
                );
            }
        }
    }
    let s = dec.stats();
    assert_eq!(
        s.frames_ok + s.errors(),
        count,
        "one counted outcome per frame"
    );
}

/// Outcomes an independent model expects: one per non-empty frame of at most
/// `SERIAL_RX_BUFFER_LEN` bytes before its delimiter, one per longer run.
fn serial_expected_outcomes(wire: &[u8]) -> u64 {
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

/// Input: the chunk size (1 byte), then the wire.
pub fn serial_decoder(data: &[u8]) {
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
    assert_eq!(
        outcomes,
        serial_expected_outcomes(wire),
        "one outcome per frame (model)"
    );
    assert_eq!(
        dec.stats().frames_ok + dec.stats().errors(),
        outcomes,
        "counters add up"
    );
}

/// `T` from the first `size_of::<T>()` bytes (zero-padded); every message type is plain
/// integers and floats, so every bit pattern is a value.
fn from_bytes<T: Copy>(data: &[u8], zero: T) -> T {
    let mut v = zero;
    let n = data.len().min(std::mem::size_of::<T>());
    // SAFETY: T is a #[repr(C)] struct of integers and floats only (no padding, no invalid
    // bit patterns); at most size_of::<T>() bytes are written into it.
    unsafe { std::ptr::copy_nonoverlapping(data.as_ptr(), (&mut v as *mut T).cast::<u8>(), n) };
    v
}

fn legs_of(mask: u8) -> impl Iterator<Item = usize> {
    (0..2).filter(move |l| mask & (1 << l) != 0)
}

/// Input: a selector byte (which message, which configured legs, which voltage limit), then the
/// message's bytes. The model restates docs/SHM.md §6 independently of `validate.rs`.
pub fn shm_validate(data: &[u8]) {
    let Some((&sel, rest)) = data.split_first() else {
        return;
    };
    let configured = [0x01u8, 0x02, 0x03, 0x00][usize::from(sel >> 2 & 3)];
    let mask_ok = |m: u8| m != 0 && m & !0x03 == 0;
    match sel & 3 {
        0 => {
            let sp = from_bytes(rest, PoseSetpoint::zeroed());
            let model = mask_ok(sp.leg_mask)
                && sp.timestamp_ns != 0
                && legs_of(sp.leg_mask).all(|l| {
                    sp.legs[l]
                        .angle_rad
                        .iter()
                        .chain(&sp.legs[l].rate_rad_s)
                        .all(|x| x.is_finite())
                });
            assert_eq!(
                sp.validate().is_ok(),
                model,
                "PoseSetpoint::validate vs model: {sp:?}"
            );
            let model_for = model && sp.leg_mask & !configured == 0;
            assert_eq!(
                sp.validate_for(configured).is_ok(),
                model_for,
                "validate_for({configured:#x})"
            );
        }
        1 => {
            let fb = from_bytes(rest, MotorFeedback::zeroed());
            let slots = || legs_of(fb.leg_mask).flat_map(|l| l * 3..l * 3 + 3);
            let model = mask_ok(fb.leg_mask)
                && fb.leg_mask == configured
                && u32::from(fb.motor_count) == 3 * fb.leg_mask.count_ones()
                && fb.timestamp_ns != 0
                && fb.supply_voltage_v.is_finite()
                && slots().all(|s| {
                    [
                        fb.motors[s].angle_rad,
                        fb.motors[s].velocity_rad_s,
                        fb.motors[s].current_a,
                    ]
                    .iter()
                    .all(|x| x.is_finite())
                });
            assert_eq!(
                fb.validate(configured).is_ok(),
                model,
                "MotorFeedback::validate({configured:#x}) vs model"
            );
        }
        2 => {
            let Some((limit_sel, msg)) = rest.split_first() else {
                return;
            };
            let limit_v = [24.0, 12.0, 0.0, f64::NAN][usize::from(limit_sel & 3)];
            let cmd = from_bytes(msg, MotorCommand::zeroed());
            let slots = || legs_of(cmd.leg_mask).flat_map(|l| l * 3..l * 3 + 3);
            let model = mask_ok(cmd.leg_mask)
                && cmd.leg_mask == configured
                && u32::from(cmd.motor_count) == 3 * cmd.leg_mask.count_ones()
                && cmd.enable <= 1
                && cmd.timestamp_ns != 0
                && slots().all(|s| {
                    let d = &cmd.motors[s];
                    MotorMode::from_u8(d.mode).is_some()
                        && d.voltage_v.is_finite()
                        && d.voltage_v.abs() <= limit_v
                });
            assert_eq!(
                cmd.validate(configured, limit_v).is_ok(),
                model,
                "MotorCommand::validate({configured:#x}, {limit_v}) vs model"
            );
        }
        _ => {
            let req = from_bytes(rest, ControlRequest::new(0, ControlCommand::Status));
            let model = req.protocol_version == PROTOCOL_VERSION
                && ControlCommand::from_u8(req.command).is_some();
            assert_eq!(
                req.validate().is_ok(),
                model,
                "ControlRequest::validate vs model"
            );
        }
    }
}

/// The shipped configuration, the base of [`config_toml`]'s mutations.
pub const SHIPPED_CONFIG: &str = include_str!("../../config/hiprehab.toml");

/// Every `key = value` line of the shipped config (index into its lines).
fn value_lines() -> &'static [usize] {
    static LINES: std::sync::OnceLock<Vec<usize>> = std::sync::OnceLock::new();
    LINES.get_or_init(|| {
        SHIPPED_CONFIG
            .lines()
            .enumerate()
            .filter(|(_, l)| {
                let l = l.trim_start();
                !l.starts_with('#') && !l.starts_with('[') && l.contains('=')
            })
            .map(|(i, _)| i)
            .collect()
    })
}

/// A value spliced into a key: chosen by the fuzzer from numbers at and beyond the physical
/// edges, special floats, wrong types, or its own text.
fn value_from(kind: u8, bytes: &[u8]) -> String {
    let f = f64::from_le_bytes(
        bytes
            .get(..8)
            .and_then(|b| b.try_into().ok())
            .unwrap_or([0; 8]),
    );
    let i = i64::from_le_bytes(
        bytes
            .get(..8)
            .and_then(|b| b.try_into().ok())
            .unwrap_or([0; 8]),
    );
    match kind % 8 {
        0 => format!("{f:?}").replace("NaN", "nan"),
        1 => i.to_string(),
        2 => [
            "nan",
            "inf",
            "-inf",
            "0",
            "-0.0",
            "1e308",
            "-1e308",
            "4294967295",
            "18446744073709551615",
            "-1",
        ][usize::from(bytes.first().copied().unwrap_or(0)) % 10]
            .to_owned(),
        3 => format!(
            "{}",
            f64::from(bytes.first().copied().unwrap_or(0))
                * 10f64.powi(i32::from(bytes.get(1).copied().unwrap_or(0) as i8) / 8)
        ),
        4 => format!(
            "\"{}\"",
            String::from_utf8_lossy(bytes).replace(['"', '\\', '\n'], "")
        ),
        5 => format!(
            "[{}]",
            bytes
                .iter()
                .take(4)
                .map(|b| b.to_string())
                .collect::<Vec<_>>()
                .join(", ")
        ),
        6 => [
            "true",
            "false",
            "{}",
            "[]",
            "\"sim\"",
            "\"can\"",
            "\"require\"",
        ][usize::from(bytes.first().copied().unwrap_or(0)) % 7]
            .to_owned(),
        _ => String::from_utf8_lossy(bytes).replace('\n', " "),
    }
}

fn check_accepted(cfg: &hiprehab_core::config::Config) {
    let text = toml::to_string(cfg).expect("an accepted config serialises");
    let value: toml::Value = toml::from_str(&text).expect("and parses back");
    fn finite(v: &toml::Value, path: &str) {
        match v {
            toml::Value::Float(x) => assert!(x.is_finite(), "accepted config has {path} = {x}"),
            toml::Value::Table(t) => t
                .iter()
                .for_each(|(k, v)| finite(v, &format!("{path}.{k}"))),
            toml::Value::Array(a) => a.iter().for_each(|v| finite(v, path)),
            _ => {}
        }
    }
    finite(&value, "");
    let again = hiprehab_core::config::Config::from_toml_str(&text, "round trip")
        .expect("an accepted config, serialised, is accepted again");
    assert_eq!(
        toml::to_string(&again).unwrap(),
        text,
        "round trip changes the config"
    );
}

/// Input: mutations `(line selector: 2 bytes, kind: 1 byte, length: 1 byte, value bytes)`
/// spliced into the shipped config; the first byte `0xff` instead feeds the rest as raw text.
pub fn config_toml(data: &[u8]) {
    if data.first() == Some(&0xff) {
        if let Ok(cfg) = hiprehab_core::config::Config::from_toml_str(
            &String::from_utf8_lossy(&data[1..]),
            "fuzz",
        ) {
            check_accepted(&cfg);
        }
        return;
    }
    let mut lines: Vec<String> = SHIPPED_CONFIG.lines().map(str::to_owned).collect();
    let keys = value_lines();
    let mut rest = data;
    for _ in 0..4 {
        let Some((head, tail)) = rest.split_first_chunk::<4>() else {
            break;
        };
        let len = usize::from(head[3] % 16).min(tail.len());
        let (value, tail) = tail.split_at(len);
        let line = keys[usize::from(u16::from_le_bytes([head[0], head[1]])) % keys.len()];
        let key = lines[line]
            .split('=')
            .next()
            .unwrap_or("")
            .trim()
            .to_owned();
        lines[line] = format!("{key} = {}", value_from(head[2], value));
        rest = tail;
    }
    if let Ok(cfg) = hiprehab_core::config::Config::from_toml_str(&lines.join("\n"), "fuzz") {
        check_accepted(&cfg);
    }
}
