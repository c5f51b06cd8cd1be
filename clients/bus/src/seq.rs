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
