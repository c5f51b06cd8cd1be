//! Every process refuses a configuration it cannot use with the same exit code,
//! [`hiprehab_core::config::EXIT_CONFIG_INVALID`] (2, as for bad arguments), the problem named, nothing
//! started: hiprehabd, motor-io, the emulator, the logger and the planner.

use std::process::Command;

use hiprehab_core::config::EXIT_CONFIG_INVALID;
use hiprehab_shm::testing::TestDomain;
use hiprehab_tests::{bin, repo_root};

#[test]
fn every_process_exits_2_on_a_config_it_refuses() {
    let dom = TestDomain::new("badcfg");
    let tmp = tempfile::tempdir().unwrap();
    let shipped = std::fs::read_to_string(repo_root().join("config/hiprehab.toml")).unwrap();
    // one value beyond its physical bound (60 V SELV), one file that is not TOML, one missing
    let over = tmp.path().join("over.toml");
    std::fs::write(
        &over,
        shipped.replace("rated_voltage_v = 24.0", "rated_voltage_v = 1000.0"),
    )
    .unwrap();
    assert_ne!(
        std::fs::read_to_string(&over).unwrap(),
        shipped,
        "the shipped config changed: adapt the test"
    );
    let garbage = tmp.path().join("garbage.toml");
    std::fs::write(&garbage, "[robot\nperiod_s = = 1\n").unwrap();
    let missing = tmp.path().join("missing.toml");
    let session = repo_root().join("config/sessions/demo-short.toml");
    let out_dir = tmp.path().join("logs");
    let session = session.to_str().unwrap();
    let out_dir = out_dir.to_str().unwrap();
    for (cfg, names) in [
        (&over, "rated_voltage_v"),
        (&garbage, "garbage.toml"),
        (&missing, "missing.toml"),
    ] {
        let cfg = cfg.to_str().unwrap();
        for (name, args) in [
            ("hiprehabd", vec!["--config", cfg, "--rt", "degrade"]),
            (
                "hiprehab-motor-io",
                vec!["--config", cfg, "--backend", "sim", "--rt", "degrade"],
            ),
            ("hiprehab-emulator", vec!["--config", cfg, "--pty"]),
            (
                "hiprehab-logger",
                vec!["--config", cfg, "--out-dir", out_dir],
            ),
            (
                "hiprehab-planner",
                vec!["--config", cfg, "--session", session],
            ),
        ] {
            let o = Command::new(bin(name))
                .args(&args)
                .envs(dom.env())
                .output()
                .unwrap();
            let err = String::from_utf8_lossy(&o.stderr);
            assert_eq!(
                o.status.code(),
                Some(EXIT_CONFIG_INVALID),
                "{name} {args:?}: {err}"
            );
            assert!(
                err.contains(names),
                "{name} does not name the problem ({names}): {err}"
            );
        }
    }
    assert!(
        !std::path::Path::new(out_dir).exists(),
        "the logger wrote a log on a refused config"
    );
    dom.assert_clean();
}
