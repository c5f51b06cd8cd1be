//! Timing histograms (hdrhistogram): wake-up latency, compute time, command → feedback round trip,
//! feedback age (wake-up − the drives' sample time of the feedback computed on).
//!
//! The real-time thread never touches a histogram: it pushes one [`TimingSample`] per cycle into a
//! wait-free SPSC ring (rtrb); the service thread records them. A full ring drops samples and
//! counts the drops (reported with the percentiles), it never blocks the loop.

use hdrhistogram::Histogram;
use hiprehab_shm::LatencyStats;
use std::fmt::Write as _;

/// One cycle's timing, pushed by the real-time thread.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct TimingSample {
    /// Actual − scheduled wake-up, ns.
    pub wake_latency_ns: u64,
    /// Wake-up → command published, ns.
    pub compute_ns: u64,
    /// Command published → its feedback published (0 = none this cycle), ns.
    pub round_trip_ns: u64,
    /// Wake-up − the drives' sample time of the feedback in use (`Telemetry.feedback_age_ns`;
    /// 0 = no feedback yet, not recorded), ns.
    pub feedback_age_ns: u64,
    /// Slots missed before this wake-up.
    pub missed: u64,
    /// The cycle ran past the next slot.
    pub overrun: bool,
}

/// The four distributions.
pub struct Histograms {
    /// Wake-up latency.
    pub wake: Histogram<u64>,
    /// Compute time.
    pub compute: Histogram<u64>,
    /// Round trip.
    pub round_trip: Histogram<u64>,
    /// Feedback age.
    pub feedback_age: Histogram<u64>,
    /// Wake-ups later than one period (deadline misses).
    pub late_wakeups: u64,
    /// Samples lost because the ring was full.
    pub dropped: u64,
}

fn new_hist() -> Histogram<u64> {
    // 1 ns .. 60 s at 3 significant digits, fixed size (no auto-resize: no allocation on record).
    Histogram::new_with_bounds(1, 60_000_000_000, 3).expect("valid histogram bounds")
}

impl Default for Histograms {
    fn default() -> Self {
        Self::new()
    }
}

impl Histograms {
    /// Empty histograms.
    pub fn new() -> Self {
        Self {
            wake: new_hist(),
            compute: new_hist(),
            round_trip: new_hist(),
            feedback_age: new_hist(),
            late_wakeups: 0,
            dropped: 0,
        }
    }

    /// Record one sample.
    pub fn record(&mut self, s: &TimingSample, period_ns: u64) {
        self.wake.saturating_record(s.wake_latency_ns.max(1));
        self.compute.saturating_record(s.compute_ns.max(1));
        if s.round_trip_ns > 0 {
            self.round_trip.saturating_record(s.round_trip_ns);
        }
        if s.feedback_age_ns > 0 {
            self.feedback_age.saturating_record(s.feedback_age_ns);
        }
        if s.missed > 0 || s.wake_latency_ns >= period_ns {
            self.late_wakeups += 1;
        }
    }

    /// Forget everything.
    pub fn reset(&mut self) {
        self.wake.reset();
        self.compute.reset();
        self.round_trip.reset();
        self.feedback_age.reset();
        self.late_wakeups = 0;
        self.dropped = 0;
    }

    /// Percentiles of one histogram.
    pub fn stats(h: &Histogram<u64>) -> LatencyStats {
        if h.is_empty() {
            return LatencyStats::zeroed();
        }
        LatencyStats {
            count: h.len(),
            p50_ns: h.value_at_quantile(0.5),
            p99_ns: h.value_at_quantile(0.99),
            p999_ns: h.value_at_quantile(0.999),
            p9999_ns: h.value_at_quantile(0.9999),
            max_ns: h.max(),
        }
    }

    /// The human summary printed at shutdown and by `hiprehab stats`.
    pub fn summary(&self) -> String {
        let mut s = String::new();
        writeln!(
            s,
            "{:<12} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9}",
            "µs", "count", "p50", "p99", "p99.9", "p99.99", "max"
        )
        .unwrap();
        for (name, h) in [
            ("wake", &self.wake),
            ("compute", &self.compute),
            ("round trip", &self.round_trip),
            ("feedback age", &self.feedback_age),
        ] {
            let st = Self::stats(h);
            let us = |ns: u64| ns as f64 / 1000.0;
            writeln!(
                s,
                "{:<12} {:>9} {:>9.1} {:>9.1} {:>9.1} {:>9.1} {:>9.1}",
                name,
                st.count,
                us(st.p50_ns),
                us(st.p99_ns),
                us(st.p999_ns),
                us(st.p9999_ns),
                us(st.max_ns)
            )
            .unwrap();
        }
        writeln!(
            s,
            "late wake-ups (> 1 period): {}   timing samples dropped: {}",
            self.late_wakeups, self.dropped
        )
        .unwrap();
        s
    }
}

/// The classic HdrHistogram percentile-distribution text (`.hgrm`), values in microseconds, as
/// written by `HistogramLogProcessor` and read by the HdrHistogram plotter: `TotalCount` is the
/// cumulative count of samples at or below `Value` (the last row's equals the total).
pub fn hgrm(h: &Histogram<u64>) -> String {
    let mut s = String::new();
    writeln!(
        s,
        "{:>12} {:>14} {:>10} {:>14}\n",
        "Value", "Percentile", "TotalCount", "1/(1-Percentile)"
    )
    .unwrap();
    if !h.is_empty() {
        let mut total: u64 = 0;
        for v in h.iter_quantiles(1) {
            total += v.count_since_last_iteration();
            let q = v.quantile_iterated_to();
            let inv = if q < 1.0 {
                format!("{:>14.2}", 1.0 / (1.0 - q))
            } else {
                String::new()
            };
            writeln!(
                s,
                "{:>12.3} {:>14.12} {:>10} {}",
                v.value_iterated_to() as f64 / 1000.0,
                q,
                total,
                inv
            )
            .unwrap();
        }
    }
    writeln!(
        s,
        "#[Mean    = {:>12.3}, StdDeviation   = {:>12.3}]",
        h.mean() / 1000.0,
        h.stdev() / 1000.0
    )
    .unwrap();
    writeln!(
        s,
        "#[Max     = {:>12.3}, Total count    = {:>12}]",
        h.max() as f64 / 1000.0,
        h.len()
    )
    .unwrap();
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_and_late_wakeups() {
        let mut h = Histograms::new();
        for i in 0..1000u64 {
            h.record(
                &TimingSample {
                    wake_latency_ns: 10_000 + i,
                    compute_ns: 5_000,
                    round_trip_ns: if i % 2 == 0 { 100_000 } else { 0 },
                    feedback_age_ns: if i < 10 { 0 } else { 500_000 + i },
                    missed: 0,
                    overrun: false,
                },
                1_000_000,
            );
        }
        h.record(
            &TimingSample {
                wake_latency_ns: 4_000_000,
                compute_ns: 5_000,
                round_trip_ns: 0,
                feedback_age_ns: 0,
                missed: 3,
                overrun: false,
            },
            1_000_000,
        );
        let w = Histograms::stats(&h.wake);
        assert_eq!(w.count, 1001);
        assert!(w.p50_ns >= 10_400 && w.p50_ns <= 10_600, "{w:?}");
        assert!(w.max_ns >= 3_990_000);
        assert_eq!(Histograms::stats(&h.round_trip).count, 500);
        // No feedback yet (age 0) is not an age.
        let a = Histograms::stats(&h.feedback_age);
        assert_eq!(a.count, 990);
        // 3 significant digits: buckets of 256 ns at 0.5 ms.
        assert!(a.p50_ns >= 500_000 && a.p50_ns <= 501_000, "{a:?}");
        assert!(h.summary().contains("feedback age"));
        assert_eq!(h.late_wakeups, 1);
        let text = hgrm(&h.wake);
        assert!(text.contains("Total count    =         1001"));
        // TotalCount is cumulative: non-decreasing, the last row holds every sample, and each
        // row's count is the number of samples at or below its value.
        let rows: Vec<(f64, u64)> = text
            .lines()
            .skip(2)
            .take_while(|l| !l.starts_with('#'))
            .map(|l| {
                let f: Vec<&str> = l.split_whitespace().collect();
                (f[0].parse().unwrap(), f[2].parse().unwrap())
            })
            .collect();
        assert!(rows.len() > 10, "{text}");
        assert!(rows.windows(2).all(|w| w[0].1 <= w[1].1), "{text}");
        assert_eq!(rows.last().unwrap().1, 1001, "{text}");
        for (value_us, total) in &rows {
            let below = h.wake.count_between(0, (value_us * 1000.0).round() as u64);
            assert_eq!(*total, below, "row {value_us} µs: {text}");
        }
        assert!(h.summary().contains("late wake-ups (> 1 period): 1"));
        h.reset();
        assert_eq!(Histograms::stats(&h.feedback_age).count, 0);
    }
}
