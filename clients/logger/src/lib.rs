//! # hiprehab-logger
//!
//! The recorder of the hiprehab stack and the offline report.
//!
//! * [`logger`]: the `hiprehab-logger` process. A reader thread waits on the telemetry event,
//!   drains the Telemetry subscriber completely on every wake-up and moves the samples into a
//!   large in-memory queue (default 60 s at 1 kHz); a writer thread encodes and writes them, so a
//!   slow disk never reaches the daemon (whose publisher discards when the subscriber buffer is
//!   full). Lost cycles are never silent: gaps are detected by the cycle counter, attributed to
//!   the logger's queue or to the transport, logged as events in the MCAP, listed in the summary
//!   and printed on stderr.
//! * [`record`]: the JSON message and JSON Schema of a sample (MCAP `json`/`jsonschema`, opened by
//!   Foxglove and PlotJuggler as is), and the CSV row.
//! * [`mcap_io`]: session/part files, rotation by size and time, reading logs back.
//! * [`export`]: a session's MCAP parts as one CSV (`hiprehab export csv`), the `--csv` columns.
//! * [`sessions`]: one recording per therapy session (found in the telemetry state, named after
//!   the planner's node), the idle rate, pruning by size and age, the wall clock's sanity.
//! * [`analysis`]: gaps, state and fault events, timing percentiles, exercise segments and the
//!   paper's Table-4 metrics (definitions of `hiprehab_core::sim::motor_metrics`).
//! * [`summary`]: the Markdown/JSON summary written next to the log.
//! * [`report()`] and [`plot_fuzzy_surface`]: plots (PNG + SVG) of a log and of the fuzzy
//!   surfaces (the paper's Figs. 4, 12, 13 with the limits, command and current, pose tracking,
//!   the latency histogram with an optional cyclictest overlay); [`plot_sim_fig9`]: the
//!   simulation's Figs. 9/10.

#![warn(missing_docs)]
// Loops over the fixed axes, legs and motor slots index several arrays at once.
#![allow(clippy::needless_range_loop)]

pub mod analysis;
pub mod bode;
pub mod export;
pub mod logger;
pub mod mcap_io;
pub mod plot;
pub mod record;
pub mod sessions;
pub mod summary;

pub use plot::{
    plot_fuzzy_surface, plot_sim_fig9, report, report_with, ReportOptions, ReportPaths,
};
