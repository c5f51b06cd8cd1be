//! `hiprehab config check FILE` end to end: the shipped and the VM configs are valid (exit 0);
//! a bad key, an out-of-bounds value, a range of motion the kinematics cannot reach, a CAN
//! budget that does not fit, a drive's EDS that does not allow the master's objects, another
//! version and a missing file are refused with exit 2 and a
//! message naming the cause; `config path` follows the search order.

use std::path::Path;
use std::process::Command;

const ROOT: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../..");

fn hiprehab(args: &[&str], env: &[(&str, &str)]) -> (i32, String) {
    let mut c = Command::new(env!("CARGO_BIN_EXE_hiprehab"));
    c.args(args).current_dir("/").env_remove("HIPREHAB_CONFIG");
    for (k, v) in env {
        c.env(k, v);
    }
    let o = c.output().expect("hiprehab runs");
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    (o.status.code().unwrap_or(-1), text)
}

fn check(file: &Path) -> (i32, String) {
    hiprehab(&["config", "check", file.to_str().unwrap()], &[])
}

#[test]
fn valid_configs_pass() {
    for f in [
        "config/hiprehab.toml",
        "tests/vm/stack-config/hiprehab.toml",
    ] {
        let (code, text) = check(&Path::new(ROOT).join(f));
        assert_eq!(code, 0, "{f}: {text}");
        assert!(
            text.contains("valid") && text.contains("version 1") && text.contains("7³ grid"),
            "{text}"
        );
    }
    // The CiA 402 backend: its own budget (docs/PROTOCOL.md §9.6).
    let dir = tempfile::tempdir().unwrap();
    let shipped = std::fs::read_to_string(Path::new(ROOT).join("config/hiprehab.toml")).unwrap();
    let f = dir.path().join("hiprehab.toml");
    let text = shipped
        .replace("backend = \"sim\"", "backend = \"can_cia402\"")
        .replace("sample_lead_us = 500 ", "sample_lead_us = 600 ");
    assert_ne!(text, shipped);
    std::fs::write(&f, &text).unwrap();
    let (code, out) = check(&f);
    assert_eq!(code, 0, "{out}");
    assert!(
        out.contains("CAN CiA 402 bus load (worst case) can0 63.2 %"),
        "{out}"
    );
    // ... and the drives' EDS files (docs/PROTOCOL.md §9.10).
    let eds = std::fs::canonicalize(Path::new(ROOT).join("tests/vm/canopen/drive.eds")).unwrap();
    let eds = eds.to_str().unwrap();
    let with_eds = text.replace(
        "eds_files = []",
        &format!("eds_files = [[{eds:?}, {eds:?}, {eds:?}]]"),
    );
    assert_ne!(with_eds, text);
    std::fs::write(&f, with_eds).unwrap();
    let (code, out) = check(&f);
    assert_eq!(code, 0, "{out}");
    assert!(
        out.contains("motor_io: 3 drives' EDS/DCF files allow every object"),
        "{out}"
    );
}

#[test]
fn invalid_configs_exit_2_naming_the_cause() {
    let dir = tempfile::tempdir().unwrap();
    let shipped = std::fs::read_to_string(Path::new(ROOT).join("config/hiprehab.toml")).unwrap();
    // An EDS whose controlword cannot be mapped.
    let bad_eds = dir.path().join("bad.eds");
    let drive =
        std::fs::read_to_string(Path::new(ROOT).join("tests/vm/canopen/drive.eds")).unwrap();
    let controlword = "ParameterName=Controlword\nObjectType=0x7\nDataType=0x0006\nAccessType=rw\nDefaultValue=0\nPDOMapping=1";
    assert!(drive.contains(controlword));
    std::fs::write(
        &bad_eds,
        drive.replace(
            controlword,
            &controlword.replace("PDOMapping=1", "PDOMapping=0"),
        ),
    )
    .unwrap();
    let bad_eds = bad_eds.to_str().unwrap();
    let cases: Vec<(String, &str)> = vec![
        (
            shipped.replace("[limits]", "[limits]\nbogus_deg = 1.0"),
            "bogus_deg",
        ),
        (
            shipped.replace("max_total_gb = 20.0", "max_total_gb = 1e9"),
            "logger.max_total_gb",
        ),
        (
            shipped.replace("joint_deg = [-60.0, 60.0]", "joint_deg = [-20.0, 20.0]"),
            "limits.joint_deg",
        ),
        (shipped.replace("version = 1 ", "version = 2 "), "version 2"),
        (
            shipped
                .replace("backend = \"sim\"", "backend = \"can\"")
                .replace("can_bitrate_bps = 1000000", "can_bitrate_bps = 125000"),
            "CAN",
        ),
        (
            shipped
                .replace("backend = \"sim\"", "backend = \"can_cia402\"")
                .replace("sample_lead_us = 500 ", "sample_lead_us = 600 ")
                .replace("can_bitrate_bps = 1000000", "can_bitrate_bps = 800000"),
            "CAN CiA 402 bus budget",
        ),
        (
            shipped
                .replace("backend = \"sim\"", "backend = \"can_cia402\"")
                .replace("sample_lead_us = 500 ", "sample_lead_us = 600 ")
                .replace(
                    "eds_files = []",
                    &format!("eds_files = [[\"\", {bad_eds:?}, \"\"]]"),
                ),
            "node 2: its EDS",
        ),
        ("this is not toml".to_owned(), "hiprehab.toml"),
    ];
    for (i, (text, cause)) in cases.iter().enumerate() {
        assert_ne!(text, &shipped, "case {i} changed nothing");
        let f = dir.path().join(format!("{i}/hiprehab.toml"));
        std::fs::create_dir_all(f.parent().unwrap()).unwrap();
        std::fs::write(&f, text).unwrap();
        let (code, out) = check(&f);
        assert_eq!(code, 2, "case {i} ({cause}): {out}");
        assert!(
            out.contains("INVALID") && out.contains(cause),
            "case {i}: {out}"
        );
    }
    let (code, out) = check(&dir.path().join("absent.toml"));
    assert_eq!(code, 2);
    assert!(
        out.contains("cannot read") && out.contains("absent.toml"),
        "{out}"
    );
    // without `version`: valid, read as version 1, and said so
    let f = dir.path().join("unversioned.toml");
    std::fs::write(&f, shipped.replace("version = 1 ", "# version = 1 ")).unwrap();
    let (code, out) = check(&f);
    assert_eq!(code, 0, "{out}");
    assert!(out.contains("no `version` key: read as version 1"), "{out}");
}

#[test]
fn config_path_follows_the_search_order() {
    // from `/`, this test's binary lies in the checkout's target/: the checkout's file
    let (code, out) = hiprehab(&["config", "path"], &[]);
    assert_eq!(code, 0, "{out}");
    let expected = std::fs::canonicalize(Path::new(ROOT).join("config/hiprehab.toml")).unwrap();
    let got = std::fs::canonicalize(out.split(" (").next().unwrap().trim()).unwrap();
    assert_eq!(got, expected, "{out}");
    assert!(out.contains("checkout"), "{out}");
    let (code, out) = hiprehab(&["config", "path"], &[("HIPREHAB_CONFIG", "/x/y.toml")]);
    assert_eq!((code, out.trim()), (0, "/x/y.toml (HIPREHAB_CONFIG)"));
    let (code, out) = hiprehab(
        &["--config", "/a/b.toml", "config", "path"],
        &[("HIPREHAB_CONFIG", "/x/y.toml")],
    );
    assert_eq!((code, out.trim()), (0, "/a/b.toml (--config)"));
    // `config check` without FILE checks what the order finds
    let (code, out) = hiprehab(&["config", "check"], &[]);
    assert_eq!(code, 0, "{out}");
}
