//! Sequence tracker classification, wrap-around and recovery.

use hiprehab_bus::seq::{SeqClass, SeqStats, SequenceTracker};
use proptest::prelude::*;
use SeqClass::*;

fn classify<T: hiprehab_bus::seq::SeqNum>(seqs: &[T]) -> Vec<SeqClass> {
    let mut t = SequenceTracker::<T>::new();
    seqs.iter().map(|&s| t.observe(s)).collect()
}

#[test]
fn basic_classes() {
    assert_eq!(
        classify::<u8>(&[10, 11, 11, 12, 15, 14, 16]),
        [
            First,
            InOrder,
            Repeated,
            InOrder,
            Gap { missing: 2 },
            OutOfOrder { behind: 1 },
            InOrder
        ]
    );
}

#[test]
fn wrap_around_u8() {
    assert_eq!(
        classify::<u8>(&[254, 255, 0, 1, 250, 3]),
        [
            First,
            InOrder,
            InOrder,
            InOrder,
            OutOfOrder { behind: 7 },
            Gap { missing: 1 }
        ]
    );
    assert_eq!(classify::<u8>(&[250, 3]), [First, Gap { missing: 8 }]);
    assert_eq!(classify::<u8>(&[3, 250]), [First, OutOfOrder { behind: 9 }]);
    // Half the modulus is the boundary between a gap and a late number.
    assert_eq!(classify::<u8>(&[0, 128]), [First, Gap { missing: 127 }]);
    assert_eq!(
        classify::<u8>(&[0, 129]),
        [First, OutOfOrder { behind: 127 }]
    );
}

#[test]
fn wrap_around_u16() {
    assert_eq!(
        classify::<u16>(&[65_534, 65_535, 0, 65_530, 5]),
        [
            First,
            InOrder,
            InOrder,
            OutOfOrder { behind: 6 },
            Gap { missing: 4 }
        ]
    );
    assert_eq!(
        classify::<u16>(&[0, 32_768]),
        [First, Gap { missing: 32_767 }]
    );
    assert_eq!(
        classify::<u16>(&[0, 32_769]),
        [First, OutOfOrder { behind: 32_767 }]
    );
}

#[test]
fn restarted_sender_resyncs() {
    // Sender restarts from 0 after 100: two consecutive old-looking numbers
    // re-anchor the tracker.
    assert_eq!(
        classify::<u8>(&[99, 100, 0, 1, 2, 3]),
        [
            First,
            InOrder,
            OutOfOrder { behind: 100 },
            Resync,
            InOrder,
            InOrder
        ]
    );
    // A restart that lands "ahead" (0 after 200) is indistinguishable from a
    // loss and is reported as a gap.
    assert_eq!(
        classify::<u8>(&[200, 0, 1]),
        [First, Gap { missing: 55 }, InOrder]
    );
    // Scattered stale numbers do not.
    assert_eq!(
        classify::<u8>(&[100, 10, 20, 101]),
        [
            First,
            OutOfOrder { behind: 90 },
            OutOfOrder { behind: 80 },
            InOrder
        ]
    );
    // A repeat in between cancels the pending resync candidate.
    assert_eq!(
        classify::<u8>(&[100, 10, 100, 11]),
        [
            First,
            OutOfOrder { behind: 90 },
            Repeated,
            OutOfOrder { behind: 89 }
        ]
    );
}

#[test]
fn stats_and_reset() {
    let mut t = SequenceTracker::<u8>::new();
    for s in [1u8, 2, 2, 5, 4, 6, 9] {
        t.observe(s);
    }
    assert_eq!(t.last(), Some(9));
    assert_eq!(
        *t.stats(),
        SeqStats {
            received: 7,
            first: 1,
            in_order: 2,
            repeated: 1,
            gaps: 2,
            missing: 4,
            out_of_order: 1,
            resyncs: 0
        }
    );
    t.reset();
    assert_eq!(t.last(), None);
    assert_eq!(t.observe(200), First);
    assert_eq!(t.stats().received, 8);
}

proptest! {
    /// A lossy in-order stream: every gap reports exactly the dropped count.
    #[test]
    fn drops_are_counted_exactly(start in any::<u16>(), steps in prop::collection::vec(1u32..100, 1..300)) {
        let mut t = SequenceTracker::<u16>::new();
        let mut seq = start;
        prop_assert_eq!(t.observe(seq), First);
        let mut dropped = 0u64;
        for step in steps {
            seq = seq.wrapping_add(step as u16);
            let expected = if step == 1 { InOrder } else { Gap { missing: step - 1 } };
            prop_assert_eq!(t.observe(seq), expected);
            dropped += u64::from(step - 1);
        }
        prop_assert_eq!(t.stats().missing, dropped);
    }

    /// Counters always add up for arbitrary streams.
    #[test]
    fn counters_add_up(seqs in prop::collection::vec(any::<u8>(), 0..500)) {
        let mut t = SequenceTracker::<u8>::new();
        let mut missing = 0u64;
        for &s in &seqs {
            if let Gap { missing: m } = t.observe(s) {
                missing += u64::from(m);
            }
        }
        let st = t.stats();
        prop_assert_eq!(st.received, seqs.len() as u64);
        prop_assert_eq!(
            st.received,
            st.first + st.in_order + st.repeated + st.gaps + st.out_of_order + st.resyncs
        );
        prop_assert_eq!(st.missing, missing);
        prop_assert_eq!(st.first, u64::from(!seqs.is_empty()));
    }
}

/// The replay guard of a receiver that applies (CAN drives, the serial MCU): only newer numbers,
/// 1 .. M/2 ahead; a restarted sender followed at its third consecutive number; the same rule at
/// both widths.
#[test]
fn replay_guard_admits_only_newer_numbers_at_both_widths() {
    use hiprehab_bus::seq::{Admission, ReplayGuard, RESYNC_AFTER_CONSECUTIVE};
    fn run<T: hiprehab_bus::seq::SeqNum>(seqs: &[T]) -> Vec<Admission> {
        let (mut g, mut last) = (ReplayGuard::<T>::new(), None);
        seqs.iter()
            .map(|&s| {
                let a = g.admit(last, s);
                if a != Admission::Refused {
                    last = Some(s);
                }
                a
            })
            .collect()
    }
    use Admission::{Newer, Refused, Resync};
    assert_eq!(RESYNC_AFTER_CONSECUTIVE, 3);
    // u16: the serial MCU's frame counter, with a wrap and M/2 behind being old
    assert_eq!(
        run::<u16>(&[65534, 65535, 0, 0, 65535, 32768, 3]),
        vec![Newer, Newer, Newer, Refused, Refused, Refused, Newer]
    );
    assert_eq!(
        run::<u16>(&[100, 100 + 32767, 100]),
        vec![Newer, Newer, Refused],
        "32767 ahead is newer, 32769 ahead is not"
    );
    // a restarted sender: two refused, the third consecutive one admitted, then in step
    assert_eq!(
        run::<u16>(&[5000, 0, 1, 2, 3]),
        vec![Newer, Refused, Refused, Resync, Newer]
    );
    // out of order, never consecutive: never admitted
    assert_eq!(
        run::<u16>(&[5000, 10, 20, 11, 30, 12]),
        vec![Newer, Refused, Refused, Refused, Refused, Refused]
    );
    // u8: the CAN drives' sequence byte, the same rule
    assert_eq!(
        run::<u8>(&[0x10, 0x11, 0x11, 0x0F, 0x92, 0x90]),
        vec![Newer, Newer, Refused, Refused, Refused, Newer]
    );
    assert_eq!(
        run::<u8>(&[0x80, 0x00, 0x01, 0x02]),
        vec![Newer, Refused, Refused, Resync]
    );
}
