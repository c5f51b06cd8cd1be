//! Arguments checked before any work, and a missing daemon explained (issue 15, "polish that
//! users hit").

use std::process::Command;

#[test]
fn fuzzy_surface_plot_without_output_fails_before_printing_the_surface() {
    let dir = tempfile::tempdir().unwrap();
    let png = dir.path().join("x.png");
    let o = Command::new(env!("CARGO_BIN_EXE_hiprehab"))
        .args(["fuzzy", "surface", "--plot"])
        .arg(&png)
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(
        o.stdout.is_empty(),
        "printed {} bytes before failing",
        o.stdout.len()
    );
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("--plot needs --output"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(!png.exists());
}

#[test]
fn no_daemon_names_the_domain_and_how_to_reach_systemds() {
    let dir = tempfile::tempdir().unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_hiprehab"))
        .arg("status")
        .env("HIPREHAB_IOX2_ROOT", dir.path())
        .env("HIPREHAB_IOX2_PREFIX", "hiprehab_argtest_")
        .output()
        .unwrap();
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("hiprehabd is not running"), "{e}");
    assert!(
        e.contains(&format!("root {}", dir.path().display()))
            && e.contains("from $HIPREHAB_IOX2_ROOT"),
        "{e}"
    );
    assert!(
        e.contains("prefix \"hiprehab_argtest_\" from $HIPREHAB_IOX2_PREFIX"),
        "{e}"
    );
    assert!(e.contains("HIPREHAB_IOX2_ROOT=/run/hiprehab"), "{e}");
}

#[test]
fn export_csv_never_overwrites_and_leaves_nothing_behind_on_a_bad_log() {
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("x.mcap");
    std::fs::write(&bad, b"not mcap").unwrap();
    let out = dir.path().join("out.csv");
    let o = Command::new(env!("CARGO_BIN_EXE_hiprehab"))
        .args(["export", "csv"])
        .arg(&bad)
        .arg("-o")
        .arg(&out)
        .output()
        .unwrap();
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("is not an MCAP file"), "{e}");
    assert!(!out.exists(), "a half-written CSV stayed behind");
    // An existing file (e.g. the logger's own CSV part) is refused before anything is read.
    std::fs::write(&out, b"keep me").unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_hiprehab"))
        .args(["export", "csv"])
        .arg(&bad)
        .arg("-o")
        .arg(&out)
        .output()
        .unwrap();
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("not overwritten"), "{e}");
    assert_eq!(std::fs::read(&out).unwrap(), b"keep me");
}
