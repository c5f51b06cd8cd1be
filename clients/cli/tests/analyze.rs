//! `hiprehab analyze` end to end: the shipped controller meets the margin requirement (exit 0,
//! Bode PNG and JSON written, the JSON agreeing with the printed verdict); the paper's preset
//! taken literally does not (exit 1, unstable).

use std::process::Command;

fn analyze(extra: &[&str], out: &std::path::Path) -> (i32, String, serde_json::Value) {
    let root = concat!(env!("CARGO_MANIFEST_DIR"), "/../..");
    let o = Command::new(env!("CARGO_BIN_EXE_hiprehab"))
        .current_dir(root)
        .args(["analyze", "--out"])
        .arg(out)
        .args(extra)
        .output()
        .expect("hiprehab runs");
    let text = String::from_utf8_lossy(&o.stdout).into_owned();
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("analysis.json")).unwrap()).unwrap();
    (o.status.code().unwrap_or(-1), text, json)
}

#[test]
fn the_shipped_controller_meets_the_margins_and_the_literal_preset_does_not() {
    let dir = tempfile::tempdir().unwrap();
    let (code, text, js) = analyze(&[], &dir.path().join("configured"));
    assert_eq!(code, 0, "{text}");
    assert!(
        text.contains("requirement ≥ 6 dB / ≥ 45° over the whole range: met"),
        "{text}"
    );
    assert_eq!(js["meets_requirement"], true);
    assert_eq!(js["report"]["all_stable"], true);
    assert!(
        js["report"]["worst_phase_margin"]["phase_margin_deg"]
            .as_f64()
            .unwrap()
            >= 45.0
    );
    assert_eq!(js["report"]["grid"].as_array().unwrap().len(), 25);
    let png = std::fs::read(dir.path().join("configured/bode.png")).unwrap();
    assert_eq!(&png[1..4], b"PNG");

    let (code, text, js) = analyze(&["--preset", "paper-literal"], &dir.path().join("literal"));
    assert_eq!(code, 1, "{text}");
    assert!(
        text.contains("UNSTABLE") && text.contains("NOT met"),
        "{text}"
    );
    assert_eq!(js["report"]["all_stable"], false);
    assert!(js["report"]["nominal"]["max_pole_radius"].as_f64().unwrap() > 1.0);
    // One count through Kd: the paper's filtered difference vs the observer (docs/CONTROL.md).
    assert!(js["kd_volts_per_encoder_count"].as_f64().unwrap() > 1.0);

    // A slower loop costs phase: 1 ms of feedback age and 0.5 ms of command delay still meet it.
    let (code, text, _) = analyze(
        &["--feedback-age-us", "1000", "--command-delay-us", "500"],
        &dir.path().join("slow"),
    );
    assert_eq!(code, 0, "{text}");
}
