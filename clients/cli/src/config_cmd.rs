//! `hiprehab config check [FILE]` and `hiprehab config path`: the configuration as the processes
//! see it at start, checked before a restart.
//!
//! `check` runs every check a process does with the file at start: [`Config::validate`] (every
//! key, its physical bounds, the kinematics over the 7³ grid of the range of motion, the version
//! first) — all that hiprehabd checks — and motor-io's link budget for the configured backend
//! (`SerialSettings::check_budget`, `CanSettings::check_budget`: the same functions motor-io
//! calls), with `can_cia402` the drives' EDS/DCF files (`Cia402Settings::check_eds`). Exit 0 valid, 2 invalid (the message names the key), as hiprehabd's own exit for a
//! bad config.

use std::path::{Path, PathBuf};

use hiprehab_core::config::{
    locate, BackendKind, Config, ConfigLocation, ConfigSource, CONFIG_VERSION,
};

/// Exit status of an invalid configuration (hiprehabd's for a bad config too).
pub const EXIT_INVALID: i32 = 2;

/// The configuration `check` looks at: FILE, else the search order's.
fn target(file: Option<&Path>, global: Option<&Path>) -> Result<ConfigLocation, String> {
    match file {
        Some(f) => Ok(ConfigLocation {
            path: f.to_owned(),
            source: ConfigSource::Flag,
        }),
        None => locate(global).map_err(|e| e.to_string()),
    }
}

/// What `check` found valid: one line per fact, for the operator.
pub fn check(path: &Path) -> Result<Vec<String>, String> {
    let cfg = Config::load(path).map_err(|e| e.to_string())?;
    let text = std::fs::read_to_string(path)
        .map_err(|e| format!("cannot read {}: {e}", path.display()))?;
    let mut out = Vec::new();
    let versioned = toml::from_str::<toml::Table>(&text)
        .map(|t| t.contains_key("version"))
        .unwrap_or(false);
    out.push(if versioned {
        format!("version {}", cfg.version)
    } else {
        format!("no `version` key: read as version 1 (add `version = {CONFIG_VERSION}`)")
    });
    let legs: Vec<&str> = cfg.robot.legs.iter().map(|l| l.name()).collect();
    out.push(format!(
        "robot: legs {}, period {} s; every key within its bounds; kinematics fit over the {}³ grid of the range of motion",
        legs.join("+"),
        cfg.robot.period_s,
        hiprehab_core::config::ROM_GRID_POINTS
    ));
    match cfg.motor_io.backend {
        BackendKind::Serial => {
            let s = hiprehab_motor_io::serial::SerialSettings::from_config(&cfg, None, None);
            let load = s
                .check_budget()
                .map_err(|e| format!("motor_io (serial link budget): {e}"))?;
            out.push(format!(
                "motor_io: serial {} at {} baud, link load {:.1} % of the cycle",
                s.device,
                s.baud,
                load.load * 100.0
            ));
        }
        BackendKind::Can => {
            let s = hiprehab_motor_io::can::CanSettings::from_config(&cfg, None)
                .map_err(|e| format!("motor_io: {e}"))?;
            s.check_budget()
                .map_err(|e| format!("motor_io (CAN bus budget): {e}"))?;
            out.push(format!(
                "motor_io: CAN bus load (worst case) {}",
                hiprehab_motor_io::can::budget_text(&s)
            ));
        }
        BackendKind::CanCia402 => {
            let s = hiprehab_motor_io::can_cia402::Cia402Settings::from_config(&cfg, None)
                .map_err(|e| format!("motor_io: {e}"))?;
            s.check_budget()
                .map_err(|e| format!("motor_io (CAN CiA 402 bus budget): {e}"))?;
            out.push(format!(
                "motor_io: CAN CiA 402 bus load (worst case) {}",
                s.budget_text()
            ));
            s.check_eds()
                .map_err(|e| format!("motor_io (EDS files): {e}"))?;
            let files = s.eds.iter().flatten().flatten().count();
            if files > 0 {
                out.push(format!("motor_io: {files} drives' EDS/DCF files allow every object the master writes, reads and maps"));
            }
        }
        BackendKind::Sim => out.push("motor_io: backend sim".into()),
    }
    let l = &cfg.logger;
    out.push(format!(
        "logger: record {:?}, idle {} Hz, parts ≤ {} MB, recordings ≤ {} GB and ≤ {} days",
        l.record, l.idle_rate_hz, l.part_max_mb, l.max_total_gb, l.max_age_days
    ));
    Ok(out)
}

/// `hiprehab config check [FILE]`: prints the verdict, returns the exit status.
pub fn run_check(file: Option<&Path>, global: Option<&Path>) -> i32 {
    let loc = match target(file, global) {
        Ok(l) => l,
        Err(e) => {
            eprintln!("hiprehab config check: {e}");
            return EXIT_INVALID;
        }
    };
    let shown = loc.path.display();
    match check(&loc.path) {
        Ok(lines) => {
            println!("{shown}: valid");
            for l in lines {
                println!("  {l}");
            }
            0
        }
        Err(e) => {
            eprintln!("{shown}: INVALID: {e}");
            EXIT_INVALID
        }
    }
}

/// `hiprehab config path`: the file the search order finds (and which rule).
pub fn run_path(global: Option<&Path>) -> i32 {
    match locate(global) {
        Ok(loc) => {
            println!("{} ({})", loc.path.display(), loc.source.as_str());
            0
        }
        Err(e) => {
            eprintln!("hiprehab config path: {e}");
            EXIT_INVALID
        }
    }
}

/// `PathBuf` of an optional argument.
pub fn opt(p: &Option<PathBuf>) -> Option<&Path> {
    p.as_deref()
}
