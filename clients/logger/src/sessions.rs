//! Recordings that can run for years (`[logger] record = "sessions"`, docs/RECORDINGS.md): one
//! recording per therapy session, a decimated idle recording between sessions, names a clinician
//! finds, pruning by total size and age, and the wall clock's sanity.
//!
//! Everything here is plain code over plain data (the writer thread of [`crate::logger`] calls
//! it), tested without processes.
//!
//! # How a session is found
//!
//! From what the daemon and the planner already publish, nothing new on the wire:
//!
//! * the daemon's **telemetry state**: a session starts at the first sample in state Enabled
//!   and ends [`SessionDetector`]'s `end_after` (`logger.session_end_s`) after the last one, so a
//!   fault, its reset and the re-enable stay in the same recording;
//! * the **planner's iceoryx2 node**: `hiprehab-planner` names its node
//!   `hiprehab-planner:<session name>` ([`PLANNER_NODE_PREFIX`]; the `[session] name` of its
//!   session file). The logger lists the domain's nodes every [`PLANNER_POLL`]; the session is
//!   named after the planner alive at its start, or, when the operator enabled before starting the
//!   planner, after the first planner seen during it (the recording is renamed). Another planner
//!   process during a session (a new node id) starts a new recording. Without a planner (an
//!   external planner, a manual enable) the session is [`UNNAMED`].

use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use hiprehab_shm::{State, Telemetry};

/// Prefix of the planner's node name; the session name follows.
pub const PLANNER_NODE_PREFIX: &str = "hiprehab-planner:";

/// How often the logger lists the domain's nodes for the planner.
pub const PLANNER_POLL: Duration = Duration::from_millis(500);

/// Name of a session without a planner name.
pub const UNNAMED: &str = "unnamed";

/// Name of the recordings between sessions.
pub const IDLE: &str = "idle";

/// A wall clock before this is not set: 2026-12-01T00:00:00Z, before this logger existed, so no
/// recording of it can truly be older. A board without a battery-backed clock boots at 1970 (or
/// at its image's build date) until NTP or the operator sets it.
pub const CLOCK_SANE_AFTER_UNIX_S: u64 = 1_796_083_200;

/// Marks a recording named while the wall clock was unset (see [`recording_stem`]).
pub const CLOCK_UNSET: &str = "CLOCK-UNSET";

/// Longest session name in a file name, bytes.
pub const MAX_NAME_LEN: usize = 64;

/// The planner seen in the domain.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PlannerSeen {
    /// Its node id (distinguishes two runs of the same session).
    pub id: String,
    /// Its session name, sanitised ([`sanitize_name`]).
    pub name: String,
}

/// The planner of a node name, if it is one: `hiprehab-planner:<name>`.
pub fn planner_of_node(node_name: &str, node_id: &str) -> Option<PlannerSeen> {
    let name = node_name.strip_prefix(PLANNER_NODE_PREFIX)?;
    Some(PlannerSeen {
        id: node_id.to_owned(),
        name: sanitize_name(name),
    })
}

/// A session name as it may stand in a file name: ASCII letters, digits, `-`, `.`; anything else
/// (`_` included, it separates the name from the part number) becomes `-`; at most
/// [`MAX_NAME_LEN`] bytes; empty → [`UNNAMED`].
pub fn sanitize_name(name: &str) -> String {
    let s: String = name
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '.' {
                c
            } else {
                '-'
            }
        })
        .take(MAX_NAME_LEN)
        .collect();
    let s = s.trim_matches(|c| c == '.' || c == '-').to_owned();
    if s.is_empty() {
        UNNAMED.to_owned()
    } else {
        s
    }
}

/// What the detector asks of the writer for one sample.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Transition {
    /// Nothing changes.
    None,
    /// A session starts at this sample, named so.
    Start(String),
    /// The session ended before this sample.
    End,
    /// The running (unnamed) session gets its planner's name.
    Rename(String),
    /// Another planner: the session ends before this sample and a new one, named so, starts.
    Split(String),
}

#[derive(Debug, Clone)]
enum Phase {
    Idle,
    Active {
        last_enabled_ns: u64,
        planner: Option<String>,
    },
}

/// Finds therapy sessions in the telemetry (see the module docs).
#[derive(Debug, Clone)]
pub struct SessionDetector {
    end_after_ns: u64,
    phase: Phase,
}

impl SessionDetector {
    /// A session ends `end_after` after the last Enabled sample.
    pub fn new(end_after: Duration) -> Self {
        SessionDetector {
            end_after_ns: end_after.as_nanos() as u64,
            phase: Phase::Idle,
        }
    }

    /// In a session.
    pub fn active(&self) -> bool {
        matches!(self.phase, Phase::Active { .. })
    }

    /// One sample, with the planner alive in the domain now.
    pub fn step(&mut self, t: &Telemetry, planner: Option<&PlannerSeen>) -> Transition {
        let enabled = t.state == State::Enabled as u8;
        let name = || planner.map_or_else(|| UNNAMED.to_owned(), |p| p.name.clone());
        match &mut self.phase {
            Phase::Idle => {
                if enabled {
                    self.phase = Phase::Active {
                        last_enabled_ns: t.timestamp_ns,
                        planner: planner.map(|p| p.id.clone()),
                    };
                    Transition::Start(name())
                } else {
                    Transition::None
                }
            }
            Phase::Active {
                last_enabled_ns,
                planner: ours,
            } => {
                // a daemon restart (lower timestamps cannot happen on CLOCK_MONOTONIC, but a
                // replayed log may): saturating
                if !enabled && t.timestamp_ns.saturating_sub(*last_enabled_ns) > self.end_after_ns {
                    self.phase = Phase::Idle;
                    return Transition::End;
                }
                if enabled {
                    *last_enabled_ns = t.timestamp_ns;
                }
                match (ours.as_ref(), planner) {
                    (None, Some(p)) => {
                        *ours = Some(p.id.clone());
                        Transition::Rename(p.name.clone())
                    }
                    (Some(id), Some(p)) if *id != p.id && enabled => {
                        *ours = Some(p.id.clone());
                        *last_enabled_ns = t.timestamp_ns;
                        Transition::Split(p.name.clone())
                    }
                    _ => Transition::None,
                }
            }
        }
    }
}

/// Which idle samples are written: one every `1/rate` s counted in the daemon's cycles (its
/// `cycle` counter on the absolute period grid, so the wake-up jitter of the timestamps cannot
/// drop a sample: at a rate equal to the control rate every sample is written), and every sample
/// whose state, fault or warning bits differ from the previous sample's (a fault while idle is
/// always in the recording). Rate 0 writes nothing.
#[derive(Debug, Clone)]
pub struct IdleDecimator {
    interval_cycles: Option<u64>,
    next_cycle: u64,
    prev: Option<(u8, hiprehab_shm::FaultBits, u32)>,
}

impl IdleDecimator {
    /// `rate_hz` samples per second (0: none) of a daemon running at `period_s`; a rate at or
    /// above the control rate keeps every sample.
    pub fn new(rate_hz: f64, period_s: f64) -> Self {
        let interval_cycles =
            (rate_hz > 0.0).then(|| (1.0 / (rate_hz * period_s)).round().max(1.0) as u64);
        IdleDecimator {
            interval_cycles,
            next_cycle: 0,
            prev: None,
        }
    }

    /// Whether the rate is 0 (no idle recording at all).
    pub fn off(&self) -> bool {
        self.interval_cycles.is_none()
    }

    /// Starts over (a new idle stretch: its first sample is written).
    pub fn reset(&mut self) {
        self.next_cycle = 0;
        self.prev = None;
    }

    /// Whether `t` is written.
    pub fn keep(&mut self, t: &Telemetry) -> bool {
        let Some(iv) = self.interval_cycles else {
            return false;
        };
        let key = (t.state, t.fault_bits, t.warning_bits);
        let changed = self.prev.is_some_and(|p| p != key);
        self.prev = Some(key);
        // `cycle < next - iv`: the daemon restarted (its counter began again): start over
        if changed || t.cycle >= self.next_cycle || t.cycle.saturating_add(iv) < self.next_cycle {
            self.next_cycle = t.cycle.saturating_add(iv);
            true
        } else {
            false
        }
    }
}

/// The wall clock now, s since the Unix epoch (0 if before it).
pub fn unix_now_s() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_secs())
}

/// Whether a wall-clock time is after [`CLOCK_SANE_AFTER_UNIX_S`].
pub fn clock_is_sane(unix_s: u64) -> bool {
    unix_s >= CLOCK_SANE_AFTER_UNIX_S
}

/// `2026-12-17T09-30-00Z` of a Unix time (UTC; `-` for `:`, which some file systems and tools
/// refuse).
pub fn utc_file_stamp(unix_s: u64) -> String {
    let s = crate::mcap_io::utc_rfc3339(u128::from(unix_s) * 1_000_000_000);
    // 2026-12-17T09:30:00.000000Z
    format!("{}Z", s[..19].replace(':', "-"))
}

/// The stem of a recording (its parts are `<stem>_NNN.mcap`, its summary
/// `<stem>.summary.md/json`): `<UTC start>_<name>` with a sane clock, else
/// `CLOCK-UNSET_<boot id, 8 hex>-<s since boot>_<name>` — never a 1970 date.
pub fn recording_stem(unix_s: u64, boot_tag: &str, monotonic_s: u64, name: &str) -> String {
    if clock_is_sane(unix_s) {
        format!("{}_{name}", utc_file_stamp(unix_s))
    } else {
        format!("{CLOCK_UNSET}_{boot_tag}-{monotonic_s}s_{name}")
    }
}

/// The first 8 hex digits of this boot's id (`/proc/sys/kernel/random/boot_id`), `noboot` if
/// unreadable.
pub fn boot_tag() -> String {
    std::fs::read_to_string("/proc/sys/kernel/random/boot_id")
        .ok()
        .map(|s| {
            s.trim()
                .chars()
                .filter(|c| c.is_ascii_hexdigit())
                .take(8)
                .collect::<String>()
        })
        .filter(|s| s.len() == 8)
        .unwrap_or_else(|| "noboot".to_owned())
}

/// The UTC start of a recording stem, s since the epoch; `None` for a `CLOCK-UNSET` stem or a
/// file that is not a recording.
pub fn stem_start_unix_s(stem: &str) -> Option<u64> {
    // YYYY-MM-DDTHH-MM-SSZ_
    let b = stem.as_bytes();
    if b.len() < 21 || b[20] != b'_' || b[19] != b'Z' || b[10] != b'T' {
        return None;
    }
    let n = |r: std::ops::Range<usize>| stem.get(r)?.parse::<u64>().ok();
    let (y, mo, d, h, mi, s) = (
        n(0..4)?,
        n(5..7)?,
        n(8..10)?,
        n(11..13)?,
        n(14..16)?,
        n(17..19)?,
    );
    if !(1..=12).contains(&mo) || !(1..=31).contains(&d) || h > 23 || mi > 59 || s > 60 || y < 1970
    {
        return None;
    }
    // Howard Hinnant's days from civil
    let (y, mo) = (y as i64, mo as i64);
    let y2 = if mo <= 2 { y - 1 } else { y };
    let era = y2.div_euclid(400);
    let yoe = y2 - era * 400;
    let mp = (mo + 9) % 12;
    let doy = (153 * mp + 2) / 5 + d as i64 - 1;
    let doe = yoe * 365 + yoe / 4 - yoe / 100 + doy;
    let days = era * 146_097 + doe - 719_468;
    Some(days as u64 * 86_400 + h * 3600 + mi * 60 + s)
}

/// The recording stem of a file name in the recordings directory: `<stem>_NNN.mcap|csv` or
/// `<stem>.summary.md|json`, where the stem is a session recording's (a UTC stamp or
/// `CLOCK-UNSET_`). Other files are never touched by pruning.
pub fn recording_of_file(file_name: &str) -> Option<&str> {
    let stem = if let Some(s) = file_name
        .strip_suffix(".summary.md")
        .or_else(|| file_name.strip_suffix(".summary.json"))
    {
        s
    } else {
        let base = file_name
            .strip_suffix(".mcap")
            .or_else(|| file_name.strip_suffix(".csv"))?;
        let (stem, idx) = base.rsplit_once('_')?;
        if idx.len() != 3 || !idx.bytes().all(|b| b.is_ascii_digit()) {
            return None;
        }
        stem
    };
    (stem_start_unix_s(stem).is_some() || stem.starts_with(&format!("{CLOCK_UNSET}_")))
        .then_some(stem)
}

/// Limits of [`prune`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PruneLimits {
    /// All recordings together at most this many bytes.
    pub max_total_bytes: u64,
    /// Recordings that started longer ago than this are removed, s.
    pub max_age_s: u64,
}

/// What [`prune`] did.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PruneReport {
    /// Recordings removed (stems), oldest first.
    pub removed: Vec<String>,
    /// Bytes freed.
    pub freed_bytes: u64,
    /// Bytes of the recordings left (the open one included).
    pub total_bytes: u64,
    /// Files that could not be removed (name: error).
    pub errors: Vec<String>,
}

/// Removes whole recordings of `dir` (every part and the summary) — never `keep` (the open one)
/// and never a file that is not a recording ([`recording_of_file`]):
///
/// 1. every recording that started more than `max_age_s` before `now_unix_s` (by the UTC start
///    in its name; not while the clock is unset, and never a `CLOCK-UNSET` one, whose age is
///    unknown);
/// 2. then the oldest (by the newest modification time of its files) while all of them together
///    exceed `max_total_bytes`.
pub fn prune(
    dir: &Path,
    limits: PruneLimits,
    now_unix_s: u64,
    keep: Option<&str>,
) -> std::io::Result<PruneReport> {
    use std::collections::BTreeMap;
    struct Rec {
        files: Vec<PathBuf>,
        bytes: u64,
        newest: SystemTime,
    }
    let mut recs: BTreeMap<String, Rec> = BTreeMap::new();
    for e in std::fs::read_dir(dir)? {
        let e = e?;
        let name = e.file_name();
        let Some(name) = name.to_str() else { continue };
        let Some(stem) = recording_of_file(name) else {
            continue;
        };
        let Ok(md) = e.metadata() else { continue };
        if !md.is_file() {
            continue;
        }
        let r = recs.entry(stem.to_owned()).or_insert(Rec {
            files: Vec::new(),
            bytes: 0,
            newest: UNIX_EPOCH,
        });
        r.files.push(e.path());
        r.bytes += md.len();
        r.newest = r.newest.max(md.modified().unwrap_or(UNIX_EPOCH));
    }
    let mut report = PruneReport {
        total_bytes: recs.values().map(|r| r.bytes).sum(),
        ..Default::default()
    };
    let remove = |stem: &str, r: &Rec, report: &mut PruneReport| {
        for f in &r.files {
            if let Err(e) = std::fs::remove_file(f) {
                if e.kind() != std::io::ErrorKind::NotFound {
                    report.errors.push(format!("{}: {e}", f.display()));
                }
            }
        }
        report.removed.push(stem.to_owned());
        report.freed_bytes += r.bytes;
        report.total_bytes -= r.bytes;
    };
    let candidates: Vec<String> = recs
        .keys()
        .filter(|s| Some(s.as_str()) != keep)
        .cloned()
        .collect();
    let mut left = Vec::new();
    for stem in candidates {
        let old = clock_is_sane(now_unix_s)
            && stem_start_unix_s(&stem)
                .is_some_and(|t| now_unix_s.saturating_sub(t) > limits.max_age_s);
        if old {
            remove(&stem, &recs[&stem], &mut report);
        } else {
            left.push(stem);
        }
    }
    left.sort_by_key(|s| (recs[s].newest, s.clone()));
    for stem in left {
        if report.total_bytes <= limits.max_total_bytes {
            break;
        }
        remove(&stem, &recs[&stem], &mut report);
    }
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tel(ts_ms: u64, state: State) -> Telemetry {
        let mut t = Telemetry::zeroed();
        t.cycle = ts_ms;
        t.timestamp_ns = ts_ms * 1_000_000;
        t.state = state as u8;
        t
    }

    fn planner(id: &str, name: &str) -> PlannerSeen {
        PlannerSeen {
            id: id.into(),
            name: name.into(),
        }
    }

    #[test]
    fn a_session_is_an_enabled_stretch_named_after_its_planner() {
        let mut d = SessionDetector::new(Duration::from_secs(2));
        let p = planner("n1", "paper");
        // a planner waiting for Enable does not start a session
        assert_eq!(d.step(&tel(0, State::Disabled), Some(&p)), Transition::None);
        assert_eq!(
            d.step(&tel(1, State::Enabled), Some(&p)),
            Transition::Start("paper".into())
        );
        assert_eq!(
            d.step(&tel(500, State::Enabled), Some(&p)),
            Transition::None
        );
        // a fault, reset and re-enable within session_end_s stay in the session
        assert_eq!(d.step(&tel(600, State::Fault), Some(&p)), Transition::None);
        assert_eq!(d.step(&tel(2500, State::Disabled), None), Transition::None);
        assert_eq!(d.step(&tel(2550, State::Enabled), None), Transition::None);
        // the planner gone, disabled: the session ends session_end_s after the last Enabled
        assert_eq!(d.step(&tel(3000, State::Disabled), None), Transition::None);
        assert_eq!(d.step(&tel(4550, State::Disabled), None), Transition::None);
        assert_eq!(d.step(&tel(4551, State::Disabled), None), Transition::End);
        assert!(!d.active());
        assert_eq!(d.step(&tel(4552, State::Disabled), None), Transition::None);
    }

    #[test]
    fn enable_before_the_planner_renames_and_a_new_planner_splits() {
        let mut d = SessionDetector::new(Duration::from_secs(30));
        assert_eq!(
            d.step(&tel(0, State::Enabled), None),
            Transition::Start(UNNAMED.into())
        );
        assert_eq!(d.step(&tel(1, State::Enabled), None), Transition::None);
        let a = planner("n1", "paper");
        assert_eq!(
            d.step(&tel(2, State::Enabled), Some(&a)),
            Transition::Rename("paper".into())
        );
        assert_eq!(d.step(&tel(3, State::Enabled), Some(&a)), Transition::None);
        assert_eq!(d.step(&tel(4, State::Enabled), None), Transition::None);
        // the same session name from another planner run is another session
        let b = planner("n2", "paper");
        assert_eq!(
            d.step(&tel(5, State::Enabled), Some(&b)),
            Transition::Split("paper".into())
        );
        assert_eq!(d.step(&tel(6, State::Enabled), Some(&b)), Transition::None);
    }

    #[test]
    fn idle_samples_are_decimated_but_state_changes_kept() {
        let mut dec = IdleDecimator::new(2.0, 0.001);
        let kept: Vec<u64> = (0..3000)
            .filter(|&ms| {
                let st = if (1200..1210).contains(&ms) {
                    State::Fault
                } else {
                    State::Disabled
                };
                dec.keep(&tel(ms, st))
            })
            .collect();
        // every 500 ms, plus the sample entering Fault (1200) and the one leaving it (1210)
        assert_eq!(kept, vec![0, 500, 1000, 1200, 1210, 1710, 2210, 2710]);
        let mut off = IdleDecimator::new(0.0, 0.001);
        assert!(off.off() && (0..100).all(|ms| !off.keep(&tel(ms, State::Fault))));
    }

    #[test]
    fn idle_decimation_counts_cycles_so_jitter_drops_nothing() {
        // At the control rate every sample is kept, however the wake-up times jitter (a late
        // cycle followed by on-time ones: 0.25 ms apart on the sample clock, one cycle apart).
        let mut all = IdleDecimator::new(1000.0, 0.001);
        let lat_us = [0u64, 900, 0, 30, 700, 0, 0, 450, 10, 0];
        let jittered = |c: u64| {
            let mut t = tel(c, State::Disabled);
            t.timestamp_ns = c * 1_000_000 + lat_us[(c % 10) as usize] * 1000;
            t
        };
        assert!(
            (0..5000).all(|c| all.keep(&jittered(c))),
            "a sample at the control rate was left out"
        );
        // 250 Hz idle recording of a 1 kHz daemon: every 4th cycle, jitter or not
        let mut quarter = IdleDecimator::new(250.0, 0.001);
        let kept: Vec<u64> = (0..20).filter(|&c| quarter.keep(&jittered(c))).collect();
        assert_eq!(kept, vec![0, 4, 8, 12, 16]);
        // a restarted daemon (cycle counter from 1 again) is recorded at once
        let mut r = IdleDecimator::new(1.0, 0.001);
        assert!(r.keep(&tel(50_000, State::Disabled)));
        assert!(!r.keep(&tel(50_001, State::Disabled)));
        assert!(
            r.keep(&tel(1, State::Disabled)),
            "the first sample of a restarted daemon"
        );
        assert!(!r.keep(&tel(2, State::Disabled)));
    }

    #[test]
    fn names_never_say_1970() {
        assert_eq!(utc_file_stamp(1_797_500_000), "2026-12-17T09-33-20Z");
        assert_eq!(
            recording_stem(1_797_500_000, "abcd0123", 7, "paper"),
            "2026-12-17T09-33-20Z_paper"
        );
        assert_eq!(
            recording_stem(0, "abcd0123", 7, "paper"),
            "CLOCK-UNSET_abcd0123-7s_paper"
        );
        assert_eq!(
            recording_stem(CLOCK_SANE_AFTER_UNIX_S - 1, "b", 1, "x"),
            "CLOCK-UNSET_b-1s_x"
        );
        assert!(
            clock_is_sane(unix_now_s()),
            "this machine's clock is before {CLOCK_SANE_AFTER_UNIX_S}"
        );
        assert_eq!(
            stem_start_unix_s("2026-12-17T09-33-20Z_paper"),
            Some(1_797_500_000)
        );
        assert_eq!(
            stem_start_unix_s("2000-02-29T00-00-00Z_x"),
            Some(951_782_400)
        );
        assert_eq!(stem_start_unix_s("CLOCK-UNSET_b-1s_x"), None);
        assert_eq!(sanitize_name("Paper session_2/α"), "Paper-session-2");
        assert_eq!(sanitize_name("../.."), UNNAMED);
        assert_eq!(
            planner_of_node("hiprehab-planner:demo-short", "7"),
            Some(planner("7", "demo-short"))
        );
        assert_eq!(planner_of_node("hiprehab-planner", "7"), None);
        assert_eq!(
            recording_of_file("2026-12-17T09-33-20Z_paper_003.mcap"),
            Some("2026-12-17T09-33-20Z_paper")
        );
        assert_eq!(
            recording_of_file("2026-12-17T09-33-20Z_paper.summary.json"),
            Some("2026-12-17T09-33-20Z_paper")
        );
        assert_eq!(
            recording_of_file("CLOCK-UNSET_b-1s_idle_000.csv"),
            Some("CLOCK-UNSET_b-1s_idle")
        );
        for other in [
            "hiprehab_20261217T093320Z_000.mcap",
            "notes.txt",
            "2026-12-17T09-33-20Z_paper_3.mcap",
            "x.summary.md",
        ] {
            assert_eq!(recording_of_file(other), None, "{other}");
        }
    }

    #[test]
    fn pruning_by_age_and_total_size_spares_the_open_recording_and_other_files() {
        let dir = tempfile::tempdir().unwrap();
        let day = 86_400;
        let now = 1_800_000_000;
        let write = |stem: &str, bytes: usize| {
            std::fs::write(
                dir.path().join(format!("{stem}_000.mcap")),
                vec![0u8; bytes],
            )
            .unwrap();
            std::fs::write(dir.path().join(format!("{stem}.summary.json")), b"{}").unwrap();
            std::thread::sleep(Duration::from_millis(20)); // distinct modification times
        };
        let stem = |t: u64, n: &str| format!("{}_{n}", utc_file_stamp(t));
        let ancient = stem(now - 400 * day, "old");
        let a = stem(now - 3 * day, "a");
        let b = stem(now - 2 * day, "b");
        let unset = "CLOCK-UNSET_abcd0123-5s_c".to_owned();
        let open = stem(now - 10, "open");
        for (s, n) in [
            (&ancient, 100),
            (&a, 1000),
            (&b, 1000),
            (&unset, 1000),
            (&open, 1000),
        ] {
            write(s, n);
        }
        std::fs::write(dir.path().join("notes.txt"), vec![0u8; 5000]).unwrap();
        let limits = PruneLimits {
            max_total_bytes: 3000 + 8,
            max_age_s: 365 * day,
        };
        let r = prune(dir.path(), limits, now, Some(&open)).unwrap();
        // the ancient one by age, then the oldest (a) by size; b, the unset one and the open one stay
        assert_eq!(r.removed, vec![ancient.clone(), a.clone()]);
        assert!(r.errors.is_empty());
        assert_eq!(r.total_bytes, 3000 + 3 * 2);
        let left: Vec<String> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().into_string().unwrap())
            .collect();
        assert!(
            left.contains(&"notes.txt".to_owned())
                && left.iter().any(|f| f.starts_with(&open))
                && left.iter().any(|f| f.starts_with(&unset))
        );
        assert!(!left
            .iter()
            .any(|f| f.starts_with(&a) || f.starts_with(&ancient)));
        // the open recording is never removed, even over the limit
        let r = prune(
            dir.path(),
            PruneLimits {
                max_total_bytes: 0,
                max_age_s: 0,
            },
            now,
            Some(&open),
        )
        .unwrap();
        assert_eq!(r.removed.len(), 2);
        assert!(dir.path().join(format!("{open}_000.mcap")).exists());
        // an unset clock removes nothing by age
        write(&ancient, 10);
        let r = prune(
            dir.path(),
            PruneLimits {
                max_total_bytes: u64::MAX,
                max_age_s: 1,
            },
            5,
            Some(&open),
        )
        .unwrap();
        assert!(r.removed.is_empty());
    }
}
