//! `hiprehab demo` as a user of an installed package runs it: from a directory that is not the
//! checkout, without `--session` (the paper's session is compiled in). A session that does not
//! exist is refused before anything is created.

use hiprehab_tests::{bin, repo_root};
use std::process::{Command, Stdio};

fn demo_in(dir: &std::path::Path) -> Command {
    let mut c = Command::new(bin("hiprehab"));
    c.current_dir(dir)
        .arg("--config")
        .arg(repo_root().join("config/hiprehab.toml"))
        .arg("demo")
        .stdin(Stdio::null())
        // Not "under cargo": the demo would build its sibling binaries first.
        .env_remove("CARGO")
        .env_remove(hiprehab_shm::ENV_PREFIX)
        .env_remove(hiprehab_shm::ENV_ROOT);
    c
}

#[test]
fn a_missing_session_is_refused_before_anything_is_created() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("out");
    let run = demo_in(tmp.path())
        .args(["--session", "no-such-session.toml", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert_eq!(run.status.code(), Some(1), "{stderr}");
    assert!(stderr.contains("session no-such-session.toml"), "{stderr}");
    assert!(
        !out.exists(),
        "the output directory was created for a run that cannot start"
    );
}

#[test]
fn the_demo_runs_from_any_directory_with_its_built_in_session() {
    let tmp = tempfile::tempdir().unwrap();
    let run = demo_in(tmp.path()).output().unwrap();
    let stdout = String::from_utf8_lossy(&run.stdout);
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(run.status.success(), "stdout {stdout}\nstderr {stderr}");
    // The default output directory, relative to where it ran; the session it ran is the paper's.
    let out = tmp.path().join("out/demo");
    let ran = std::fs::read_to_string(out.join("session-paper.toml")).unwrap();
    let shipped = std::fs::read_to_string(repo_root().join("config/sessions/paper.toml")).unwrap();
    assert_eq!(ran, shipped);
    assert!(stdout.contains("session-paper.toml"), "{stdout}");
    assert!(std::fs::read_dir(out.join("logs")).unwrap().any(|e| e
        .unwrap()
        .path()
        .extension()
        .is_some_and(|x| x == "mcap")));
}
