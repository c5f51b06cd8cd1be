//! Writing the log (MCAP + optional CSV, rotated by size and time) and reading it back.
//!
//! # Files
//!
//! A logging *session* is `<out-dir>/<name>_<UTC start, YYYYMMDDTHHMMSSZ>`; its parts are
//! `<session>_000.mcap`, `<session>_001.mcap`, … (and with `--csv` the matching
//! `<session>_NNN.csv`), its summary `<session>.summary.md` / `.summary.json`. A new part starts
//! when the MCAP or CSV part reaches `--rotate-mb` or the samples of the part span `--rotate-s`
//! (by their timestamps), and when the leg mask changes (the CSV columns follow it).
//!
//! Every MCAP part is self-contained: profile empty, zstd-compressed chunks, the schema
//! `hiprehab.v1.Telemetry` (`jsonschema`) and channel [`TELEMETRY_TOPIC`] (`json`), the events
//! channel [`EVENTS_TOPIC`], and a metadata record `hiprehab` (logger and protocol version,
//! session, part, wall-clock and CLOCK_MONOTONIC at start, `log_time_offset_ns`). Message
//! `log_time` and `publish_time` are Unix-epoch ns, as MCAP and Foxglove tools expect: the
//! sample's `timestamp_ns` (CLOCK_MONOTONIC, as every timestamp of the protocol, kept as it is in
//! the message) mapped by the session's [`EpochClock`], whose offset is `log_time_offset_ns`;
//! `sequence` is the cycle (mod 2³²). The bridge's Foxglove view stamps its messages with the
//! same mapping.
//! The writer finishes a chunk at least every second of data so a crash loses at most about a
//! second; the readers here accept a part without its summary section (a crashed logger).

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use hiprehab_shm::Telemetry;
use serde::{Deserialize, Serialize};

use crate::record::{
    csv_header, csv_row, decode_json, encode_json, events_json_schema, telemetry_json_schema,
    EVENTS_SCHEMA_NAME, EVENTS_TOPIC, TELEMETRY_SCHEMA_NAME, TELEMETRY_TOPIC,
};

/// A `Write + Seek` that knows how long the file is (`len` is shared, so it can be read while
/// the MCAP writer owns the file).
struct Counting<W> {
    inner: W,
    pos: u64,
    len: u64,
    shared_len: Arc<AtomicU64>,
}

impl<W> Counting<W> {
    fn new(inner: W) -> Self {
        Counting {
            inner,
            pos: 0,
            len: 0,
            shared_len: Arc::new(AtomicU64::new(0)),
        }
    }
}

impl<W: Write> Write for Counting<W> {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let n = self.inner.write(buf)?;
        self.pos += n as u64;
        if self.pos > self.len {
            self.len = self.pos;
            self.shared_len.store(self.len, Ordering::Relaxed);
        }
        Ok(n)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.inner.flush()
    }
}

impl<W: Seek> Seek for Counting<W> {
    fn seek(&mut self, p: SeekFrom) -> std::io::Result<u64> {
        self.pos = self.inner.seek(p)?;
        if self.pos > self.len {
            self.len = self.pos;
            self.shared_len.store(self.len, Ordering::Relaxed);
        }
        Ok(self.pos)
    }
}

/// Options of a [`LogWriter`].
#[derive(Debug, Clone)]
pub struct LogOptions {
    /// Directory of the files (created if missing).
    pub out_dir: PathBuf,
    /// File name prefix (`--name`).
    pub prefix: String,
    /// Also write CSV.
    pub csv: bool,
    /// Rotate when a part file reaches this many bytes.
    pub rotate_bytes: Option<u64>,
    /// Rotate when a part spans this many ns of sample timestamps.
    pub rotate_ns: Option<u64>,
    /// MCAP target (uncompressed) chunk size, bytes.
    pub chunk_size: u64,
    /// zstd compression of the MCAP chunks.
    pub compress: bool,
    /// Finish the MCAP chunk (and flush the files) at least this often in sample time, ns.
    pub flush_ns: u64,
    /// Extra key/values for the `hiprehab` metadata record of every part.
    pub metadata: BTreeMap<String, String>,
}

impl LogOptions {
    /// Defaults for `out_dir`: prefix `hiprehab`, no CSV, no rotation, 1 MiB chunks, zstd, flush
    /// every second.
    pub fn new(out_dir: impl Into<PathBuf>) -> Self {
        LogOptions {
            out_dir: out_dir.into(),
            prefix: "hiprehab".into(),
            csv: false,
            rotate_bytes: None,
            rotate_ns: None,
            chunk_size: 1 << 20,
            compress: true,
            flush_ns: 1_000_000_000,
            metadata: BTreeMap::new(),
        }
    }
}

/// One finished (or current) part of a session.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PartInfo {
    /// The MCAP file.
    pub mcap: PathBuf,
    /// The CSV file (`--csv`).
    pub csv: Option<PathBuf>,
    /// MCAP bytes.
    pub mcap_bytes: u64,
    /// CSV bytes.
    pub csv_bytes: u64,
    /// Telemetry messages.
    pub samples: u64,
    /// First cycle.
    pub first_cycle: Option<u64>,
    /// Last cycle.
    pub last_cycle: Option<u64>,
}

/// A logger event written to [`EVENTS_TOPIC`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LogEvent {
    /// `gap`, `restart` or `repeat`.
    pub kind: String,
    /// First missing cycle (gap) or the new cycle (restart).
    pub first_cycle: u64,
    /// Last missing cycle (gap).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub last_cycle: Option<u64>,
    /// Missing cycles (gap).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub count: Option<u64>,
    /// Gap cause (`queue_overflow`, `not_received`, `mixed`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cause: Option<String>,
    /// Timestamp the event is logged at, ns.
    pub timestamp_ns: u64,
}

struct Part {
    mcap: mcap::Writer<Counting<BufWriter<File>>>,
    mcap_len: Arc<AtomicU64>,
    telemetry_channel: u16,
    events_channel: u16,
    events_seq: u32,
    csv: Option<Counting<BufWriter<File>>>,
    leg_mask: u8,
    first_ts: Option<u64>,
    last_flush_ts: u64,
    /// Samples (and the last cycle) that had reached the file at the last successful flush.
    durable_samples: u64,
    durable_last_cycle: Option<u64>,
    info: PartInfo,
}

/// The one mapping from CLOCK_MONOTONIC (every timestamp of the protocol) to Unix-epoch ns, the
/// time base MCAP and Foxglove tools expect of `log_time`: the offset CLOCK_REALTIME −
/// CLOCK_MONOTONIC, taken once, so the times of one recording or one live view stay as
/// monotonic as the clock they come from when the wall clock is stepped later (NTP).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EpochClock {
    /// CLOCK_REALTIME − CLOCK_MONOTONIC, ns (the metadata's `log_time_offset_ns`).
    pub offset_ns: i64,
}

impl EpochClock {
    /// The offset now ([`clock_pair`]).
    pub fn now() -> Self {
        let (unix_ns, monotonic_ns) = clock_pair();
        let offset = unix_ns as i128 - i128::from(monotonic_ns);
        EpochClock {
            offset_ns: offset.clamp(i64::MIN.into(), i64::MAX.into()) as i64,
        }
    }

    /// Unix-epoch ns of a CLOCK_MONOTONIC timestamp (0 for one before the epoch: an unset clock).
    pub fn epoch_ns(self, monotonic_ns: u64) -> u64 {
        let t = i128::from(monotonic_ns) + i128::from(self.offset_ns);
        t.clamp(0, u64::MAX.into()) as u64
    }
}

/// Writes a session: MCAP parts (and CSV), rotating.
pub struct LogWriter {
    opts: LogOptions,
    /// The session's `log_time` mapping, taken when the session is created.
    epoch: EpochClock,
    session: PathBuf,
    part_index: usize,
    current: Option<Part>,
    parts: Vec<PartInfo>,
    json: Vec<u8>,
    csv: String,
    /// Samples lost when closing a part failed: `(samples, first cycle)`.
    lost_on_close: Option<(u64, u64)>,
}

/// `YYYYMMDDTHHMMSSZ` of a Unix time.
pub fn utc_stamp(unix_s: u64) -> String {
    let (y, mo, d, h, mi, s) = civil(unix_s);
    format!("{y:04}{mo:02}{d:02}T{h:02}{mi:02}{s:02}Z")
}

/// RFC 3339 UTC of a Unix time in ns.
pub fn utc_rfc3339(unix_ns: u128) -> String {
    let (y, mo, d, h, mi, s) = civil((unix_ns / 1_000_000_000) as u64);
    format!(
        "{y:04}-{mo:02}-{d:02}T{h:02}:{mi:02}:{s:02}.{:06}Z",
        (unix_ns % 1_000_000_000) / 1000
    )
}

fn civil(unix_s: u64) -> (i64, u32, u32, u32, u32, u32) {
    let days = (unix_s / 86_400) as i64;
    let secs = unix_s % 86_400;
    // Howard Hinnant's days → civil
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let y = yoe + era * 400;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = (doy - (153 * mp + 2) / 5 + 1) as u32;
    let m = if mp < 10 { mp + 3 } else { mp - 9 } as u32;
    let y = if m <= 2 { y + 1 } else { y };
    (
        y,
        m,
        d,
        (secs / 3600) as u32,
        (secs / 60 % 60) as u32,
        (secs % 60) as u32,
    )
}

impl LogWriter {
    /// Creates the output directory and the session `<out_dir>/<prefix>_<stamp>` (with `-2`,
    /// `-3`, … appended if that session exists already). No file is opened before the first
    /// sample.
    pub fn create(opts: LogOptions, stamp: &str) -> Result<Self> {
        let stem = format!("{}_{stamp}", opts.prefix);
        Self::create_named(opts, &stem)
    }

    /// Like [`LogWriter::create`], the session `<out_dir>/<stem>` (`-2`, `-3`, … appended if
    /// taken).
    pub fn create_named(opts: LogOptions, stem: &str) -> Result<Self> {
        std::fs::create_dir_all(&opts.out_dir)
            .with_context(|| format!("cannot create {}", opts.out_dir.display()))?;
        let session = free_session(&opts.out_dir, stem);
        Ok(LogWriter {
            opts,
            epoch: EpochClock::now(),
            session,
            part_index: 0,
            current: None,
            parts: Vec::new(),
            json: Vec::with_capacity(8192),
            csv: String::with_capacity(4096),
            lost_on_close: None,
        })
    }

    /// Renames the session to `<out_dir>/<stem>` (`-2` … if taken): every part written so far,
    /// the open one included (its file stays open), and the parts to come. The metadata of the
    /// parts already open keeps the old name; a `hiprehab` metadata record with the new one is
    /// added to the open part.
    pub fn rename(&mut self, stem: &str) -> Result<()> {
        let new = free_session(&self.opts.out_dir, stem);
        let moves = |info: &mut PartInfo, index: usize, new: &Path| -> Result<()> {
            let to = part_path(new, index, "mcap");
            std::fs::rename(&info.mcap, &to)
                .with_context(|| format!("renaming {}", info.mcap.display()))?;
            info.mcap = to;
            if let Some(c) = info.csv.as_mut() {
                let to = part_path(new, index, "csv");
                std::fs::rename(&*c, &to).with_context(|| format!("renaming {}", c.display()))?;
                *c = to;
            }
            Ok(())
        };
        for (i, info) in self.parts.iter_mut().enumerate() {
            moves(info, i, &new)?;
        }
        let open_index = self.parts.len();
        if let Some(p) = self.current.as_mut() {
            moves(&mut p.info, open_index, &new)?;
        }
        self.session = new;
        if let Some(p) = self.current.as_mut() {
            let mut md = self.opts.metadata.clone();
            md.insert(
                "session".into(),
                self.session
                    .file_name()
                    .unwrap_or_default()
                    .to_string_lossy()
                    .into_owned(),
            );
            md.insert("renamed".into(), "true".into());
            p.mcap.write_metadata(&mcap::records::Metadata {
                name: "hiprehab".into(),
                metadata: md,
            })?;
        }
        Ok(())
    }

    /// Gives up the open part after a failed write (disk full, I/O error): the file keeps what
    /// reached it (readable up to its last complete chunk); the next sample opens a new part.
    /// Returns the samples written into the part since its last successful flush — held in
    /// memory, so lost with it — and the first cycle after the flushed ones: `(samples, cycle)`.
    /// (What the file finally holds is at least what was flushed.)
    pub fn abandon_part(&mut self) -> Option<(u64, u64)> {
        // a part whose closing (rotation) failed is already listed; its loss is pending
        let pending = self.lost_on_close.take();
        let Some(mut p) = self.current.take() else {
            return pending;
        };
        p.info.mcap_bytes = p.mcap_len.load(Ordering::Relaxed);
        p.info.csv_bytes = p.csv.as_ref().map_or(0, |c| c.len);
        let lost = p.info.samples - p.durable_samples;
        let first_lost = p
            .durable_last_cycle
            .map_or(p.info.first_cycle.unwrap_or(0), |c| c + 1);
        p.info.samples = p.durable_samples;
        p.info.last_cycle = p.durable_last_cycle;
        if p.info.samples == 0 {
            p.info.first_cycle = None;
        }
        let info = p.info.clone();
        // dropping finishes what it can (the MCAP writer's drop writes its summary if the disk
        // takes it); every error is ignored: the part is given up
        drop(p);
        self.parts.push(info);
        match (pending, lost > 0) {
            (Some((n, first)), true) => Some((n + lost, first.min(first_lost))),
            (Some(x), false) => Some(x),
            (None, true) => Some((lost, first_lost)),
            (None, false) => None,
        }
    }

    /// Samples written to the parts of the session so far.
    pub fn samples(&self) -> u64 {
        self.parts.iter().map(|p| p.samples).sum::<u64>()
            + self.current.as_ref().map_or(0, |p| p.info.samples)
    }

    /// `<out_dir>/<prefix>_<stamp>`: the parts and the summary are named after it.
    pub fn session(&self) -> &Path {
        &self.session
    }

    /// Path of the summary file with extension `ext` (`md`, `json`).
    pub fn summary_path(&self, ext: &str) -> PathBuf {
        summary_path(&self.session, ext)
    }

    fn open_part(&mut self, leg_mask: u8) -> Result<Part> {
        // the index of the part follows the parts kept (abandoned ones included), so a part that
        // could not be opened leaves no hole in the numbering (readers stop at a missing index)
        self.part_index = self.parts.len();
        let r = self.try_open_part(leg_mask);
        if r.is_err() {
            // nothing of a part that could not be opened stays behind
            let _ = std::fs::remove_file(part_path(&self.session, self.part_index, "mcap"));
            if self.opts.csv {
                let _ = std::fs::remove_file(part_path(&self.session, self.part_index, "csv"));
            }
        }
        r
    }

    fn try_open_part(&mut self, leg_mask: u8) -> Result<Part> {
        let path = part_path(&self.session, self.part_index, "mcap");
        let file = File::options()
            .write(true)
            .create_new(true)
            .open(&path)
            .with_context(|| format!("cannot create {}", path.display()))?;
        let w = Counting::new(BufWriter::with_capacity(1 << 20, file));
        let mcap_len = w.shared_len.clone();
        let compression = if self.opts.compress {
            Some(mcap::Compression::Zstd)
        } else {
            None
        };
        let mut mcap = mcap::WriteOptions::new()
            .compression(compression)
            .chunk_size(Some(self.opts.chunk_size))
            .compression_threads(0)
            .library(format!("hiprehab-logger {}", env!("CARGO_PKG_VERSION")))
            .create(w)
            .with_context(|| format!("cannot start MCAP {}", path.display()))?;
        let schema = serde_json::to_vec(&telemetry_json_schema())?;
        let sid = mcap.add_schema(TELEMETRY_SCHEMA_NAME, "jsonschema", &schema)?;
        let telemetry_channel = mcap.add_channel(sid, TELEMETRY_TOPIC, "json", &BTreeMap::new())?;
        let esid = mcap.add_schema(
            EVENTS_SCHEMA_NAME,
            "jsonschema",
            &serde_json::to_vec(&events_json_schema())?,
        )?;
        let events_channel = mcap.add_channel(esid, EVENTS_TOPIC, "json", &BTreeMap::new())?;
        let mut md = self.opts.metadata.clone();
        md.insert("logger_version".into(), env!("CARGO_PKG_VERSION").into());
        md.insert(
            "protocol_version".into(),
            hiprehab_shm::PROTOCOL_VERSION.to_string(),
        );
        md.insert(
            "session".into(),
            self.session
                .file_name()
                .unwrap_or_default()
                .to_string_lossy()
                .into_owned(),
        );
        md.insert("part".into(), self.part_index.to_string());
        let (unix_ns, mono_ns) = clock_pair();
        md.insert("part_opened_utc".into(), utc_rfc3339(unix_ns));
        md.insert("part_opened_unix_ns".into(), unix_ns.to_string());
        md.insert("part_opened_monotonic_ns".into(), mono_ns.to_string());
        md.insert(
            "log_time_offset_ns".into(),
            self.epoch.offset_ns.to_string(),
        );
        md.insert("leg_mask".into(), leg_mask.to_string());
        mcap.write_metadata(&mcap::records::Metadata {
            name: "hiprehab".into(),
            metadata: md,
        })?;
        let mut csv = if self.opts.csv {
            let p = part_path(&self.session, self.part_index, "csv");
            let f = File::options()
                .write(true)
                .create_new(true)
                .open(&p)
                .with_context(|| format!("cannot create {}", p.display()))?;
            let mut w = Counting::new(BufWriter::with_capacity(1 << 20, f));
            writeln!(w, "{}", csv_header(leg_mask))?;
            Some(w)
        } else {
            None
        };
        // the header must reach the disk now: a full disk is found here, not by the first chunk
        mcap.flush()?;
        if let Some(c) = csv.as_mut() {
            c.flush()?;
        }
        let info = PartInfo {
            mcap: path,
            csv: self
                .opts
                .csv
                .then(|| part_path(&self.session, self.part_index, "csv")),
            mcap_bytes: 0,
            csv_bytes: 0,
            samples: 0,
            first_cycle: None,
            last_cycle: None,
        };
        self.part_index += 1;
        Ok(Part {
            mcap,
            mcap_len,
            telemetry_channel,
            events_channel,
            events_seq: 0,
            csv,
            leg_mask,
            first_ts: None,
            last_flush_ts: 0,
            durable_samples: 0,
            durable_last_cycle: None,
            info,
        })
    }

    /// Finishes a part. When that fails (a full disk), the part is still listed with what had
    /// reached its file at its last flush, and the samples after it are kept for
    /// [`LogWriter::abandon_part`] to report as lost.
    fn close_part(&mut self, p: Part) -> Result<()> {
        let durable = (p.durable_samples, p.durable_last_cycle);
        let mut info = p.info.clone();
        match Self::finish_part(p, &mut info) {
            Ok(()) => {
                self.parts.push(info);
                Ok(())
            }
            Err(e) => {
                let lost = info.samples - durable.0;
                let first = durable.1.map_or(info.first_cycle.unwrap_or(0), |c| c + 1);
                info.samples = durable.0;
                info.last_cycle = durable.1;
                if info.samples == 0 {
                    info.first_cycle = None;
                }
                self.parts.push(info);
                if lost > 0 {
                    self.lost_on_close = Some((lost, first));
                }
                Err(e)
            }
        }
    }

    fn finish_part(mut p: Part, info: &mut PartInfo) -> Result<()> {
        p.mcap
            .finish()
            .with_context(|| format!("finishing {}", info.mcap.display()))?;
        let w = p.mcap.into_inner();
        info.mcap_bytes = w.len;
        let file = w.inner.into_inner().map_err(|e| e.into_error())?;
        file.sync_all()?;
        if let Some(c) = p.csv {
            info.csv_bytes = c.len;
            let f = c.inner.into_inner().map_err(|e| e.into_error())?;
            f.sync_all()?;
        }
        Ok(())
    }

    fn needs_rotation(&self, p: &Part, t: &Telemetry) -> bool {
        if p.info.samples == 0 {
            return false;
        }
        if p.leg_mask != t.leg_mask && self.opts.csv {
            return true;
        }
        if let Some(limit) = self.opts.rotate_bytes {
            let csv_len = p.csv.as_ref().map_or(0, |c| c.len);
            if p.mcap_len.load(Ordering::Relaxed) >= limit || csv_len >= limit {
                return true;
            }
        }
        if let (Some(limit), Some(first)) = (self.opts.rotate_ns, p.first_ts) {
            if t.timestamp_ns.saturating_sub(first) >= limit {
                return true;
            }
        }
        false
    }

    fn part_for(&mut self, t: &Telemetry) -> Result<&mut Part> {
        let rotate = match &self.current {
            Some(p) => self.needs_rotation(p, t),
            None => true,
        };
        if rotate {
            if let Some(p) = self.current.take() {
                self.close_part(p)?;
            }
            let p = self.open_part(t.leg_mask)?;
            self.current = Some(p);
        }
        Ok(self.current.as_mut().expect("part"))
    }

    /// Writes one sample (rotating first if the part is full).
    pub fn write(&mut self, t: &Telemetry) -> Result<()> {
        encode_json(t, &mut self.json);
        let csv_on = self.opts.csv;
        if csv_on {
            self.csv.clear();
        }
        let flush_ns = self.opts.flush_ns;
        let json = std::mem::take(&mut self.json);
        let mut csv = std::mem::take(&mut self.csv);
        let log_time = self.epoch.epoch_ns(t.timestamp_ns);
        let p = self.part_for(t)?;
        p.mcap.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id: p.telemetry_channel,
                sequence: t.cycle as u32,
                log_time,
                publish_time: log_time,
            },
            &json,
        )?;
        if let Some(c) = p.csv.as_mut() {
            csv_row(t, p.leg_mask, &mut csv);
            c.write_all(csv.as_bytes())?;
        }
        p.info.samples += 1;
        p.info.first_cycle.get_or_insert(t.cycle);
        p.info.last_cycle = Some(t.cycle);
        if p.first_ts.is_none() {
            p.first_ts = Some(t.timestamp_ns);
            p.last_flush_ts = t.timestamp_ns;
        }
        if t.timestamp_ns.saturating_sub(p.last_flush_ts) >= flush_ns {
            p.last_flush_ts = t.timestamp_ns;
            p.mcap.flush()?;
            if let Some(c) = p.csv.as_mut() {
                c.flush()?;
            }
            p.durable_samples = p.info.samples;
            p.durable_last_cycle = p.info.last_cycle;
        }
        self.json = json;
        self.csv = csv;
        Ok(())
    }

    /// Writes a logger event into the current part (opened if none yet: an event before any
    /// sample goes into part 0).
    pub fn write_event(&mut self, ev: &LogEvent) -> Result<()> {
        if self.current.is_none() {
            let p = self.open_part(hiprehab_shm::DEFAULT_LEG_MASK)?;
            self.current = Some(p);
        }
        let log_time = self.epoch.epoch_ns(ev.timestamp_ns);
        let p = self.current.as_mut().expect("part");
        let data = serde_json::to_vec(ev)?;
        p.events_seq += 1;
        p.mcap.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id: p.events_channel,
                sequence: p.events_seq,
                log_time,
                publish_time: log_time,
            },
            &data,
        )?;
        Ok(())
    }

    /// Bytes of the current MCAP part on disk so far.
    pub fn current_bytes(&self) -> u64 {
        self.current
            .as_ref()
            .map_or(0, |p| p.mcap_len.load(Ordering::Relaxed))
    }

    /// Finishes the current part; returns every part of the session.
    pub fn finish(mut self) -> Result<Vec<PartInfo>> {
        if let Some(p) = self.current.take() {
            self.close_part(p)?;
        }
        Ok(std::mem::take(&mut self.parts))
    }
}

impl Drop for LogWriter {
    fn drop(&mut self) {
        if let Some(p) = self.current.take() {
            let _ = self.close_part(p);
        }
    }
}

/// `<dir>/<stem>`, or `<dir>/<stem>-2`, `-3`, … when a recording of that name exists.
fn free_session(dir: &Path, stem: &str) -> PathBuf {
    let mut session = dir.join(stem);
    let mut n = 1;
    while part_path(&session, 0, "mcap").exists() || summary_path(&session, "json").exists() {
        n += 1;
        session = dir.join(format!("{stem}-{n}"));
    }
    session
}

/// `(CLOCK_REALTIME ns, CLOCK_MONOTONIC ns)` taken together.
pub fn clock_pair() -> (u128, u64) {
    let unix = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos())
        .unwrap_or(0);
    (unix, hiprehab_shm::now_ns())
}

/// `<session>_NNN.<ext>`.
pub fn part_path(session: &Path, index: usize, ext: &str) -> PathBuf {
    let mut s = session.as_os_str().to_owned();
    s.push(format!("_{index:03}.{ext}"));
    PathBuf::from(s)
}

/// `<session>.summary.<ext>`.
pub fn summary_path(session: &Path, ext: &str) -> PathBuf {
    let mut s = session.as_os_str().to_owned();
    s.push(format!(".summary.{ext}"));
    PathBuf::from(s)
}

/// The session of a part path (`…/name_stamp_007.mcap` → `…/name_stamp`), if it is one.
pub fn session_of(part: &Path) -> Option<PathBuf> {
    let name = part.file_name()?.to_str()?;
    let stem = name.rsplit_once('.')?.0;
    let (session, idx) = stem.rsplit_once('_')?;
    (idx.len() == 3 && idx.bytes().all(|b| b.is_ascii_digit()))
        .then(|| part.with_file_name(session))
}

/// Every part of the session `log` belongs to, in order, with the same extension; just `log`
/// if it is not named like a part.
pub fn session_parts(log: &Path) -> Vec<PathBuf> {
    let ext = log
        .extension()
        .and_then(|e| e.to_str())
        .unwrap_or("mcap")
        .to_owned();
    match session_of(log) {
        Some(session) => {
            let parts: Vec<PathBuf> = (0..)
                .map(|i| part_path(&session, i, &ext))
                .take_while(|p| p.exists())
                .collect();
            if parts.is_empty() {
                vec![log.to_owned()]
            } else {
                parts
            }
        }
        None => vec![log.to_owned()],
    }
}

/// What [`read_mcap`] found.
#[derive(Debug, Default)]
pub struct ReadStats {
    /// Telemetry messages decoded.
    pub samples: u64,
    /// Messages of other channels.
    pub other: u64,
    /// The file ended without a complete summary (logger crashed or still writing).
    pub truncated: bool,
    /// `hiprehab` metadata of the last part.
    pub metadata: BTreeMap<String, String>,
}

/// Reads one MCAP file, calling `on_sample` for every telemetry message and `on_event` for
/// every logger event, in file order. A file cut short (no summary/footer) is read up to the
/// last complete chunk.
pub fn read_mcap(
    path: &Path,
    on_sample: impl FnMut(Telemetry) -> Result<()>,
    on_event: impl FnMut(LogEvent),
) -> Result<ReadStats> {
    read_mcap_impl(path, Some(on_sample), on_event)
}

/// The logger events and the `hiprehab` metadata of an MCAP file, without decoding the
/// telemetry messages.
pub fn read_mcap_events(path: &Path) -> Result<(Vec<LogEvent>, ReadStats)> {
    let mut events = Vec::new();
    let stats = read_mcap_impl(path, None::<fn(Telemetry) -> Result<()>>, |e| {
        events.push(e)
    })?;
    Ok((events, stats))
}

fn read_mcap_impl(
    path: &Path,
    mut on_sample: Option<impl FnMut(Telemetry) -> Result<()>>,
    mut on_event: impl FnMut(LogEvent),
) -> Result<ReadStats> {
    let data = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    let mut stats = ReadStats::default();
    if !data.starts_with(mcap::MAGIC) {
        bail!("{} is not an MCAP file", path.display());
    }
    let complete = data.ends_with(mcap::MAGIC) && data.len() > 2 * mcap::MAGIC.len();
    let reader = if complete {
        mcap::read::ChunkFlattener::new(&data)?
    } else {
        mcap::read::ChunkFlattener::new_with_options(
            &data,
            mcap::read::Options::IgnoreEndMagic.into(),
        )?
    };
    let mut channels: BTreeMap<u16, String> = BTreeMap::new();
    for rec in reader {
        let rec = match rec {
            Ok(r) => r,
            Err(e) => {
                if complete {
                    return Err(e).with_context(|| format!("reading {}", path.display()));
                }
                // a crashed logger: the last chunk is incomplete
                stats.truncated = true;
                break;
            }
        };
        match rec {
            mcap::records::Record::Channel(c) => {
                channels.insert(c.id, c.topic.clone());
            }
            mcap::records::Record::Metadata(m) if m.name == "hiprehab" => {
                stats.metadata = m.metadata
            }
            mcap::records::Record::Message { header, data } => {
                match channels.get(&header.channel_id).map(String::as_str) {
                    Some(TELEMETRY_TOPIC) => {
                        stats.samples += 1;
                        if let Some(f) = on_sample.as_mut() {
                            let t = decode_json(&data).with_context(|| {
                                format!("{}: telemetry message {}", path.display(), stats.samples)
                            })?;
                            f(t)?;
                        }
                    }
                    Some(EVENTS_TOPIC) => {
                        stats.other += 1;
                        if let Ok(ev) = serde_json::from_slice::<LogEvent>(&data) {
                            on_event(ev);
                        }
                    }
                    _ => stats.other += 1,
                }
            }
            _ => {}
        }
    }
    if !complete {
        stats.truncated = true;
    }
    Ok(stats)
}

/// Reads every telemetry sample of an MCAP file into memory (tests, small logs).
pub fn read_mcap_samples(path: &Path) -> Result<(Vec<Telemetry>, Vec<LogEvent>)> {
    let mut samples = Vec::new();
    let mut events = Vec::new();
    read_mcap(
        path,
        |t| {
            samples.push(t);
            Ok(())
        },
        |e| events.push(e),
    )?;
    Ok((samples, events))
}

/// Reads a log file of either format, one sample at a time: `.mcap` (with its events) or `.csv`.
pub fn read_log_file(
    path: &Path,
    on_sample: impl FnMut(Telemetry) -> Result<()>,
    on_event: impl FnMut(LogEvent),
) -> Result<ReadStats> {
    match path.extension().and_then(|e| e.to_str()) {
        Some("csv") => {
            let mut on_sample = on_sample;
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("cannot read {}", path.display()))?;
            let rows = crate::record::parse_csv(&text)
                .with_context(|| format!("parsing {}", path.display()))?;
            let mut stats = ReadStats {
                samples: rows.len() as u64,
                ..Default::default()
            };
            for r in rows {
                on_sample(r)?;
            }
            stats.truncated = !text.ends_with('\n');
            Ok(stats)
        }
        _ => read_mcap(path, on_sample, on_event),
    }
}

#[cfg(test)]
#[allow(clippy::field_reassign_with_default)]
mod tests {
    use super::*;

    fn synthetic(n: u64) -> Vec<Telemetry> {
        (1..=n)
            .map(|c| {
                let mut t = Telemetry::default();
                t.cycle = c;
                t.timestamp_ns = 10_000_000_000 + c * 1_000_000;
                t.state = 1;
                t.wake_latency_ns = 1000 + c % 97;
                t.legs[0].pose_ref_rad = [0.5 * (c as f64 * 0.00628).sin(), 0.0, 0.0];
                t.legs[0].pose_fk_rad = [0.5 * (c as f64 * 0.00628).sin() - 1e-5, 1e-6, -1e-6];
                for m in 0..3 {
                    t.motors[m].ref_rad = (c as f64 * 0.001 + m as f64).sin();
                    t.motors[m].meas_rad = t.motors[m].ref_rad - 1e-4;
                    t.motors[m].e_rad = 1e-4;
                    t.motors[m].u_v = 1.5;
                }
                t
            })
            .collect()
    }

    /// Equal bit for bit (without printing thousands of samples on failure).
    fn assert_same(a: &[Telemetry], b: &[Telemetry]) {
        assert_eq!(a.len(), b.len());
        if let Some(i) = (0..a.len()).find(|&i| a[i] != b[i]) {
            panic!("sample {i} differs:\n{:?}\n{:?}", a[i], b[i]);
        }
    }

    #[test]
    fn mcap_round_trip_of_synthetic_samples() {
        let dir = tempfile::tempdir().unwrap();
        let samples = synthetic(5000);
        let mut opts = LogOptions::new(dir.path());
        opts.csv = true;
        let mut w = LogWriter::create(opts, "20250101T000000Z").unwrap();
        for s in &samples {
            w.write(s).unwrap();
        }
        w.write_event(&LogEvent {
            kind: "gap".into(),
            first_cycle: 7,
            last_cycle: Some(9),
            count: Some(3),
            cause: Some("not_received".into()),
            timestamp_ns: 1,
        })
        .unwrap();
        let parts = w.finish().unwrap();
        assert_eq!(parts.len(), 1);
        assert_eq!(parts[0].samples, 5000);
        assert!(parts[0]
            .mcap
            .ends_with("hiprehab_20250101T000000Z_000.mcap"));
        let (back, events) = read_mcap_samples(&parts[0].mcap).unwrap();
        assert_eq!(back.len(), samples.len());
        assert_same(&back, &samples);
        assert_eq!(events.len(), 1);
        assert_eq!(events[0].cause.as_deref(), Some("not_received"));
        // the CSV holds the same cycles
        let mut n = 0;
        read_log_file(
            parts[0].csv.as_ref().unwrap(),
            |t| {
                n += 1;
                assert_eq!(t.cycle, n);
                Ok(())
            },
            |_| {},
        )
        .unwrap();
        assert_eq!(n, 5000);
        // the file is a valid MCAP with a summary (the crate's own summary reader)
        let data = std::fs::read(&parts[0].mcap).unwrap();
        let summary = mcap::Summary::read(&data)
            .unwrap()
            .expect("summary section");
        let stats = summary.stats.expect("statistics");
        assert_eq!(stats.message_count, 5001);
        assert_eq!(summary.channels.len(), 2);
        let schema = summary
            .schemas
            .values()
            .find(|s| s.name == TELEMETRY_SCHEMA_NAME)
            .unwrap();
        assert_eq!(schema.encoding, "jsonschema");
    }

    #[test]
    fn rotation_by_size_and_time() {
        let dir = tempfile::tempdir().unwrap();
        let samples = synthetic(20_000);
        let mut opts = LogOptions::new(dir.path());
        opts.rotate_bytes = Some(200_000);
        opts.chunk_size = 64 * 1024;
        let mut w = LogWriter::create(opts, "S").unwrap();
        for s in &samples {
            w.write(s).unwrap();
        }
        let parts = w.finish().unwrap();
        assert!(parts.len() >= 3, "{} parts", parts.len());
        for (i, p) in parts.iter().enumerate() {
            assert!(p
                .mcap
                .to_string_lossy()
                .ends_with(&format!("hiprehab_S_{i:03}.mcap")));
            // one chunk over the limit at most
            assert!(
                p.mcap_bytes < 200_000 + 64 * 1024,
                "part {i}: {} bytes",
                p.mcap_bytes
            );
            assert_eq!(std::fs::metadata(&p.mcap).unwrap().len(), p.mcap_bytes);
        }
        // all parts together hold every cycle once, in order
        let mut cycles = Vec::new();
        for p in session_parts(&parts[1].mcap) {
            let (s, _) = read_mcap_samples(&p).unwrap();
            cycles.extend(s.iter().map(|t| t.cycle));
        }
        assert_eq!(cycles, (1..=20_000).collect::<Vec<u64>>());
        assert_eq!(parts.iter().map(|p| p.samples).sum::<u64>(), 20_000);

        // by time: 20 s of samples, rotate every 5 s → 4 parts
        let mut opts = LogOptions::new(dir.path());
        opts.rotate_ns = Some(5_000_000_000);
        let mut w = LogWriter::create(opts, "T").unwrap();
        for s in &samples {
            w.write(s).unwrap();
        }
        let parts = w.finish().unwrap();
        assert_eq!(parts.len(), 4);
        assert!(parts.iter().all(|p| p.samples == 5000));
    }

    #[test]
    fn a_crashed_log_is_readable_up_to_the_last_chunk() {
        let dir = tempfile::tempdir().unwrap();
        let samples = synthetic(3000);
        let mut opts = LogOptions::new(dir.path());
        opts.flush_ns = 100_000_000;
        let mut w = LogWriter::create(opts, "C").unwrap();
        for s in &samples {
            w.write(s).unwrap();
        }
        let path = part_path(w.session(), 0, "mcap");
        std::mem::forget(w); // a crash: no summary, no footer
        let (back, _) = read_mcap_samples(&path).unwrap();
        assert!(back.len() >= 2800, "{} of 3000 recovered", back.len());
        assert_same(&back, &samples[..back.len()]);
    }

    /// `(log_time, publish_time, message)` of every telemetry message of an MCAP file.
    fn raw_telemetry(path: &Path) -> Vec<(u64, u64, Vec<u8>)> {
        let data = std::fs::read(path).unwrap();
        mcap::MessageStream::new(&data)
            .unwrap()
            .map(Result::unwrap)
            .filter(|m| m.channel.topic == TELEMETRY_TOPIC)
            .map(|m| (m.log_time, m.publish_time, m.data.into_owned()))
            .collect()
    }

    #[test]
    fn log_time_is_epoch_ns_and_timestamp_ns_stays_monotonic() {
        let dir = tempfile::tempdir().unwrap();
        let mut w = LogWriter::create(LogOptions::new(dir.path()), "E").unwrap();
        let epoch = w.epoch;
        let mut t = Telemetry::default();
        for c in 1..=50 {
            t.cycle = c;
            t.timestamp_ns = hiprehab_shm::now_ns();
            w.write(&t).unwrap();
        }
        let parts = w.finish().unwrap();
        let (unix_now, mono_now) = clock_pair();
        let raw = raw_telemetry(&parts[0].mcap);
        assert_eq!(raw.len(), 50);
        let mut last = 0;
        for (log_time, publish_time, data) in raw {
            let back = decode_json(&data).unwrap();
            assert_eq!(log_time, publish_time);
            assert_eq!(log_time, epoch.epoch_ns(back.timestamp_ns));
            // log_time: the wall clock, within seconds
            let age_s = (unix_now as f64 - log_time as f64) / 1e9;
            assert!((0.0..5.0).contains(&age_s), "log_time {age_s} s from now");
            // timestamp_ns: CLOCK_MONOTONIC, as written
            let age_s = (mono_now as f64 - back.timestamp_ns as f64) / 1e9;
            assert!(
                (0.0..5.0).contains(&age_s),
                "timestamp_ns {age_s} s from now"
            );
            assert!(back.timestamp_ns >= last);
            last = back.timestamp_ns;
        }
        let (_, stats) = read_mcap_events(&parts[0].mcap).unwrap();
        assert_eq!(
            stats.metadata["log_time_offset_ns"],
            epoch.offset_ns.to_string()
        );
        // an unset clock (offset below -timestamp) maps to the epoch, never wraps
        let unset = EpochClock { offset_ns: -10 };
        assert_eq!((unset.epoch_ns(3), unset.epoch_ns(13)), (0, 3));
    }

    #[test]
    fn utc_stamps() {
        assert_eq!(utc_stamp(0), "19700101T000000Z");
        assert_eq!(utc_stamp(1_700_000_000), "20231114T221320Z");
        assert_eq!(
            utc_rfc3339(951_782_400_000_000_000),
            "2000-02-29T00:00:00.000000Z"
        );
        assert_eq!(
            session_of(Path::new("/x/hiprehab_20250101T000000Z_012.mcap")).unwrap(),
            Path::new("/x/hiprehab_20250101T000000Z")
        );
        assert!(session_of(Path::new("/x/run.mcap")).is_none());
    }
}
