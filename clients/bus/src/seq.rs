//! Classification of received wrapping sequence numbers.
//!
//! Used on both ends of a link: the drive side tracks command sequence
//! numbers, the master tracks feedback echoes (CAN) or feedback frame
//! sequence numbers (serial).
//!
//! With modulus `M` (256 for `u8`, 65536 for `u16`) and
//! `d = (received - last) mod M`:
//!
//! | `d` | class | `last` becomes |
//! |-----|-------|----------------|
//! | (no last yet) | [`SeqClass::First`] | received |
//! | 0 | [`SeqClass::Repeated`] | unchanged |
//! | 1 | [`SeqClass::InOrder`] | received |
//! | 2 ..= M/2 | [`SeqClass::Gap`] with `missing = d - 1` | received |
//! | M/2 + 1 .. M | [`SeqClass::OutOfOrder`] with `behind = M - d` | unchanged |
//!
//! A sender restart (or a loss longer than M/2) makes every new number look
//! old. So that the tracker never stays stuck, two *consecutive* out-of-order
//! numbers `s`, `s + 1` re-anchor it on the new stream: the second one is
//! classified [`SeqClass::Resync`] and becomes `last`.

mod sealed {
    pub trait Sealed {}
    impl Sealed for u8 {}
    impl Sealed for u16 {}
}

/// A wrapping sequence number type: `u8` or `u16`.
pub trait SeqNum: Copy + Eq + core::fmt::Debug + sealed::Sealed {
    /// Number of distinct values.
    const MODULUS: u32;
    /// The value widened.
    fn widen(self) -> u32;
}

impl SeqNum for u8 {
    const MODULUS: u32 = 1 << 8;
    fn widen(self) -> u32 {
        u32::from(self)
    }
}

impl SeqNum for u16 {
    const MODULUS: u32 = 1 << 16;
    fn widen(self) -> u32 {
        u32::from(self)
    }
}

/// How a received sequence number relates to the previous one.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum SeqClass {
    /// The first number seen since construction or [`SequenceTracker::reset`].
    First,
    /// Exactly the successor of the last one.
    InOrder,
    /// The same as the last one (duplicate).
    Repeated,
    /// Newer than expected: `missing` numbers were skipped.
    Gap {
        /// How many numbers between the last and this one never arrived.
        missing: u32,
    },
    /// Older than the last one (late, reordered, or from a restarted sender).
    OutOfOrder {
        /// How far behind the last one it is.
        behind: u32,
    },
    /// Second of two consecutive out-of-order numbers: the tracker has
    /// re-anchored on the new stream.
    Resync,
}

/// Counters of a [`SequenceTracker`]. `received` equals the sum of the
/// per-class counters.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct SeqStats {
    /// Numbers observed.
    pub received: u64,
    /// [`SeqClass::First`].
    pub first: u64,
    /// [`SeqClass::InOrder`].
    pub in_order: u64,
    /// [`SeqClass::Repeated`].
    pub repeated: u64,
    /// [`SeqClass::Gap`] events.
    pub gaps: u64,
    /// Sum of `missing` over all gaps.
    pub missing: u64,
    /// [`SeqClass::OutOfOrder`].
    pub out_of_order: u64,
    /// [`SeqClass::Resync`].
    pub resyncs: u64,
}

/// Tracks one stream of wrapping sequence numbers; see the [module
/// docs](self) for the rules.
#[derive(Debug, Clone)]
pub struct SequenceTracker<T: SeqNum> {
    last: Option<T>,
    stray: Option<T>,
    stats: SeqStats,
}

impl<T: SeqNum> Default for SequenceTracker<T> {
    fn default() -> Self {
        Self::new()
    }
}

impl<T: SeqNum> SequenceTracker<T> {
    /// Tracker that has seen nothing.
    pub const fn new() -> Self {
        Self {
            last: None,
            stray: None,
            stats: SeqStats {
                received: 0,
                first: 0,
                in_order: 0,
                repeated: 0,
                gaps: 0,
                missing: 0,
                out_of_order: 0,
                resyncs: 0,
            },
        }
    }

    /// Classify `seq` and update the state and counters.
    pub fn observe(&mut self, seq: T) -> SeqClass {
        let class = match self.last {
            None => SeqClass::First,
            Some(last) => {
                let d = seq.widen().wrapping_sub(last.widen()) & (T::MODULUS - 1);
                if d == 0 {
                    SeqClass::Repeated
                } else if d == 1 {
                    SeqClass::InOrder
                } else if d <= T::MODULUS / 2 {
                    SeqClass::Gap { missing: d - 1 }
                } else {
                    let follows_stray = self.stray.is_some_and(|s| {
                        seq.widen().wrapping_sub(s.widen()) & (T::MODULUS - 1) == 1
                    });
                    if follows_stray {
                        SeqClass::Resync
                    } else {
                        SeqClass::OutOfOrder {
                            behind: T::MODULUS - d,
                        }
                    }
                }
            }
        };
        let s = &mut self.stats;
        s.received = s.received.saturating_add(1);
        match class {
            SeqClass::First => s.first = s.first.saturating_add(1),
            SeqClass::InOrder => s.in_order = s.in_order.saturating_add(1),
            SeqClass::Repeated => s.repeated = s.repeated.saturating_add(1),
            SeqClass::Gap { missing } => {
                s.gaps = s.gaps.saturating_add(1);
                s.missing = s.missing.saturating_add(u64::from(missing));
            }
            SeqClass::OutOfOrder { .. } => s.out_of_order = s.out_of_order.saturating_add(1),
            SeqClass::Resync => s.resyncs = s.resyncs.saturating_add(1),
        }
        match class {
            SeqClass::First | SeqClass::InOrder | SeqClass::Gap { .. } | SeqClass::Resync => {
                self.last = Some(seq);
                self.stray = None;
            }
            SeqClass::Repeated => self.stray = None,
            SeqClass::OutOfOrder { .. } => self.stray = Some(seq),
        }
        class
    }

    /// The newest accepted number.
    pub fn last(&self) -> Option<T> {
        self.last
    }

    /// Counters since construction (not cleared by [`reset`](Self::reset)).
    pub fn stats(&self) -> &SeqStats {
        &self.stats
    }

    /// Forget the stream (e.g. after a link restart); the next number is
    /// [`SeqClass::First`].
    pub fn reset(&mut self) {
        self.last = None;
        self.stray = None;
    }
}

/// Refused numbers in a row, each the successor of the one before, after which
/// a [`ReplayGuard`] follows a sender that restarted its numbering.
pub const RESYNC_AFTER_CONSECUTIVE: u8 = 3;

/// What a [`ReplayGuard`] decided about a received number.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Admission {
    /// Newer than the last admitted one (or the first): apply it.
    Newer,
    /// Not newer, but the [`RESYNC_AFTER_CONSECUTIVE`]th consecutive such number
    /// of a restarted sender: apply it, the sender's numbering from here on.
    Resync,
    /// Not newer (the same again, or up to M/2 behind: a duplicated, delayed or
    /// replayed frame): do not apply it.
    Refused,
}

/// The replay guard of a receiver that *applies* what it receives (a drive or
/// the MCU, never the master's feedback tracking): a number is admitted only
/// if it is newer than the last admitted one, `d = (received − last) mod M` in
/// `1 .. M/2`; the same number again or one up to M/2 behind is refused. So
/// that a sender that restarted its numbering is not locked out,
/// [`RESYNC_AFTER_CONSECUTIVE`] refused numbers in a row, each the successor of
/// the one before, are followed ([`Admission::Resync`]). A replay of recorded
/// frames out of their order never gets in; a replay of a recorded run in order
/// does after three frames, so this protects against the link's own duplicates
/// and stale frames, not against a sender that forges frames (docs/SAFETY.md).
///
/// One rule for both links: the CAN drives' sequence byte
/// ([`crate::can::DriveCycleCounter::accept`], `u8`) and the serial MCU's
/// frame counter (`seq`, `u16`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ReplayGuard<T: SeqNum> {
    /// The last refused number and how many refused ones in a row were consecutive.
    refused: Option<(T, u8)>,
}

impl<T: SeqNum> Default for ReplayGuard<T> {
    fn default() -> Self {
        Self::new()
    }
}

impl<T: SeqNum> ReplayGuard<T> {
    /// A guard that has refused nothing.
    pub const fn new() -> Self {
        Self { refused: None }
    }

    /// Decides about `seq` given `last`, the last admitted number (`None`:
    /// none yet, so `seq` is admitted). The caller keeps `last` (it becomes
    /// `seq` unless [`Admission::Refused`]).
    pub fn admit(&mut self, last: Option<T>, seq: T) -> Admission {
        let newer = last.is_none_or(|l| {
            let d = seq.widen().wrapping_sub(l.widen()) & (T::MODULUS - 1);
            d != 0 && d < T::MODULUS / 2
        });
        if newer {
            self.refused = None;
            return Admission::Newer;
        }
        let run = match self.refused {
            Some((prev, n)) if seq.widen().wrapping_sub(prev.widen()) & (T::MODULUS - 1) == 1 => {
                n.saturating_add(1)
            }
            _ => 1,
        };
        if run >= RESYNC_AFTER_CONSECUTIVE {
            self.refused = None;
            return Admission::Resync;
        }
        self.refused = Some((seq, run));
        Admission::Refused
    }
}
