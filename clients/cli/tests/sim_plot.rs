//! `hiprehab sim --scenario fig9` writes the Fig. 9/10 plot next to its CSV files: PD vs fuzzy
//! adaptive PD with the command's rail and the drive's current limit.

use std::process::Command;

#[test]
fn sim_fig9_writes_the_plot_with_u_and_current() {
    let dir = tempfile::tempdir().unwrap();
    let root = concat!(env!("CARGO_MANIFEST_DIR"), "/../..");
    let o = Command::new(env!("CARGO_BIN_EXE_hiprehab"))
        .current_dir(root)
        .args(["sim", "--scenario", "fig9", "--out"])
        .arg(dir.path())
        .output()
        .expect("hiprehab runs");
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{text}");
    assert!(text.contains("fig9.png"), "{text}");
    let png = std::fs::metadata(dir.path().join("fig9.png"))
        .unwrap()
        .len();
    assert!(png > 30_000, "fig9.png: {png} bytes");
    let svg = std::fs::read_to_string(dir.path().join("fig9.svg")).unwrap();
    for label in [
        "Fig. 9: angle",
        "Fig. 10: tracking error",
        "fuzzy adaptive PD",
        "rail u_max",
        "drive limit",
        "I (A)",
    ] {
        assert!(svg.contains(label), "{label} missing from fig9.svg");
    }
}
