//! Link-level fault injection, shared by the serial MCU and the CAN drives: drop, corrupt,
//! delay answers, go silent.

use crate::rng::Rng;

/// Injected link faults.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct LinkFaults {
    /// Probability that a frame the emulator would send is not sent.
    pub drop_rate: f64,
    /// Probability that a frame the emulator sends is corrupted (serial: one byte flipped, so
    /// the CRC or the COBS structure breaks; CAN: a wrong DLC or a reserved bit set, which the
    /// decoder rejects — the CAN controller's own CRC would drop any other corruption).
    pub corrupt_rate: f64,
    /// Every answer is sent this long after the command arrived, µs.
    pub delay_us: u64,
    /// Stop transmitting anything this many seconds after start (commands are still received
    /// and applied: a broken transmit line).
    pub silent_after_s: Option<f64>,
    /// Seed of the PRNG.
    pub seed: u64,
}

/// What happened to the frames offered to [`Injector::outgoing`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct InjectStats {
    /// Frames dropped on purpose.
    pub dropped: u64,
    /// Frames corrupted on purpose.
    pub corrupted: u64,
    /// Frames not sent because the link went silent.
    pub silenced: u64,
}

/// Verdict on one outgoing frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    /// Send it unchanged.
    Send,
    /// Send it, corrupted.
    Corrupt,
    /// Do not send it.
    Drop,
}

/// The injector of one link.
#[derive(Debug, Clone)]
pub struct Injector {
    cfg: LinkFaults,
    rng: Rng,
    start_ns: u64,
    stats: InjectStats,
}

impl Injector {
    /// Injector for `cfg`, the emulator started at `start_ns`.
    pub fn new(cfg: LinkFaults, start_ns: u64) -> Self {
        Self {
            cfg,
            rng: Rng::new(cfg.seed),
            start_ns,
            stats: InjectStats::default(),
        }
    }

    /// The configuration.
    pub fn config(&self) -> &LinkFaults {
        &self.cfg
    }

    /// The counters.
    pub fn stats(&self) -> InjectStats {
        self.stats
    }

    /// `true` once the link has gone silent.
    pub fn is_silent(&self, now_ns: u64) -> bool {
        self.cfg
            .silent_after_s
            .is_some_and(|s| now_ns.saturating_sub(self.start_ns) as f64 * 1e-9 >= s)
    }

    /// Decide about one frame to be sent at `now_ns`.
    pub fn outgoing(&mut self, now_ns: u64) -> Verdict {
        if self.is_silent(now_ns) {
            self.stats.silenced += 1;
            return Verdict::Drop;
        }
        if self.rng.chance(self.cfg.drop_rate) {
            self.stats.dropped += 1;
            return Verdict::Drop;
        }
        if self.rng.chance(self.cfg.corrupt_rate) {
            self.stats.corrupted += 1;
            return Verdict::Corrupt;
        }
        Verdict::Send
    }

    /// Random value below `n` (which byte to flip, which corruption).
    pub fn pick(&mut self, n: usize) -> usize {
        self.rng.below(n)
    }

    /// Random non-zero byte.
    pub fn nonzero_byte(&mut self) -> u8 {
        (self.rng.below(255) + 1) as u8
    }
}
