//! `hiprehab export csv`: a recording's telemetry, every MCAP part of its session in order, as one
//! CSV file with the columns and number formats of the logger's own `--csv` output
//! ([`csv_header`], [`csv_row`]), so a spreadsheet or pandas reads a recording made without
//! `--csv` the same way.

use std::io::Write;
use std::path::Path;

use anyhow::{bail, Context, Result};

use crate::mcap_io::{read_mcap, session_parts};
use crate::record::{csv_header, csv_row};

/// What an export wrote.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ExportStats {
    /// MCAP part files read.
    pub parts: usize,
    /// CSV rows written (telemetry samples), the header not counted.
    pub rows: u64,
}

/// Writes the telemetry of `log`'s session (all its `.mcap` parts, `log` being any of them) to
/// `out` as CSV: the header, then one row per sample in file order. One CSV holds one leg
/// layout: a sample whose leg mask differs from the first one's is an error, as is a session
/// without any sample or a log that is not MCAP.
pub fn export_csv(log: &Path, out: &mut impl Write) -> Result<ExportStats> {
    if log.extension().is_none_or(|e| e != "mcap") {
        bail!(
            "{}: not an .mcap recording (export reads the MCAP parts of a session)",
            log.display()
        );
    }
    let parts = session_parts(log);
    let mut leg_mask: Option<u8> = None;
    let mut line = String::new();
    let mut rows = 0u64;
    for part in &parts {
        read_mcap(
            part,
            |t| {
                let mask = *leg_mask.get_or_insert(t.leg_mask);
                if rows == 0 {
                    writeln!(out, "{}", csv_header(mask))?;
                }
                if t.leg_mask != mask {
                    bail!(
                        "cycle {}: leg mask {:#x} differs from the session's first sample's {:#x} (one CSV holds one leg layout)",
                        t.cycle,
                        t.leg_mask,
                        mask
                    );
                }
                line.clear();
                csv_row(&t, mask, &mut line);
                out.write_all(line.as_bytes())?;
                rows += 1;
                Ok(())
            },
            |_| {},
        )
        .with_context(|| format!("exporting {}", part.display()))?;
    }
    if rows == 0 {
        bail!("{}: no telemetry sample in the session", log.display());
    }
    out.flush()?;
    Ok(ExportStats {
        parts: parts.len(),
        rows,
    })
}
