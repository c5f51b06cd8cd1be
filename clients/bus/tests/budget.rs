//! Bus-load budgets: frame bit counts and the worked numbers of
//! docs/PROTOCOL.md.

use hiprehab_bus::budget::{
    can_bus_load, can_sample_window_ns, check_can_budget, check_can_sample_lead,
    check_serial_budget, check_serial_sample_lead, classic_frame_bits_unstuffed,
    classic_frame_bits_worst_case, serial_sample_exchange_ns, BudgetError, CanOverBudget,
    SerialOverBudget, DEFAULT_MAX_LOAD,
};
use hiprehab_bus::can::{
    CanCommand, CanFeedback, CanMessage, Heartbeat, NmtState, NodeId, HEARTBEAT_PERIOD_MS,
    TPDO2_EVERY_N_CYCLES,
};
use hiprehab_bus::serial::{SerialCommand, SerialFeedback, SerialSampleRequest};
use hiprehab_bus::{DriveStatus, WireCommand, WireFeedback};

const MS: f64 = 1e-3;

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() < 1e-9 * b.abs().max(1.0)
}

fn can_err(r: Result<hiprehab_bus::budget::BusLoad, BudgetError>) -> CanOverBudget {
    match r {
        Err(BudgetError::CanOverBudget(e)) => e,
        other => panic!("expected CanOverBudget, got {other:?}"),
    }
}

fn serial_err(r: Result<hiprehab_bus::budget::BusLoad, BudgetError>) -> SerialOverBudget {
    match r {
        Err(BudgetError::SerialOverBudget(e)) => e,
        other => panic!("expected SerialOverBudget, got {other:?}"),
    }
}

#[test]
fn frame_bits() {
    let worst: Vec<u32> = (0..=8).map(classic_frame_bits_worst_case).collect();
    assert_eq!(worst, [55, 65, 75, 85, 95, 105, 115, 125, 135]);
    let plain: Vec<u32> = (0..=8).map(classic_frame_bits_unstuffed).collect();
    assert_eq!(plain, [47, 55, 63, 71, 79, 87, 95, 103, 111]);
    // DLC 9..15 carry 8 bytes in classic CAN.
    assert_eq!(classic_frame_bits_worst_case(15), 135);
    assert_eq!(classic_frame_bits_unstuffed(9), 111);
}

#[test]
fn protocol_frames_are_the_budgeted_sizes() {
    let n = NodeId::new(1).unwrap();
    let cmd = CanMessage::from(CanCommand::numbered(n, 0, [WireCommand::DISABLED; 3])).encode();
    let sync = CanMessage::Sync.encode();
    let fb = CanMessage::from(CanFeedback {
        node: n,
        seq_echo: 0,
        feedback: WireFeedback {
            encoder_counts: 0,
            current_ma: 0,
            status: DriveStatus::EMPTY,
        },
    })
    .encode();
    let hb = CanMessage::from(Heartbeat {
        node: n,
        state: NmtState::Operational,
    })
    .encode();
    assert_eq!(classic_frame_bits_worst_case(cmd.len), 135);
    assert_eq!(classic_frame_bits_worst_case(sync.len), 55);
    assert_eq!(classic_frame_bits_worst_case(fb.len), 135);
    assert_eq!(classic_frame_bits_worst_case(hb.len), 65);
    // The budget of one leg is built from exactly these frames: one command and one SYNC per
    // cycle, per motor one TPDO1, a TPDO2 every 100th cycle and a heartbeat every 100 ms.
    let leg = check_can_budget(1_000_000, 3, MS, DEFAULT_MAX_LOAD).unwrap();
    let per_motor = f64::from(classic_frame_bits_worst_case(fb.len))
        + 135.0 / f64::from(TPDO2_EVERY_N_CYCLES)
        + 65.0 * MS / (f64::from(HEARTBEAT_PERIOD_MS) / 1000.0);
    let expected = f64::from(classic_frame_bits_worst_case(cmd.len))
        + f64::from(classic_frame_bits_worst_case(sync.len))
        + 3.0 * per_motor;
    assert!(close(leg.bits_per_cycle, expected));
    assert!(close(leg.bits_per_cycle, 601.0));
    // The sample window: one frame of blocking, the SYNC and every TPDO1.
    assert_eq!(
        can_sample_window_ns(1_000_000, 3),
        (135 + u64::from(classic_frame_bits_worst_case(sync.len)) + 3 * 135) * 1000
    );
    // Serial: the budget's byte counts are what the encoder really writes.
    for motors in 1..=6 {
        let Err(BudgetError::SerialOverBudget(e)) = check_serial_budget(9_600, motors, MS, 0.7)
        else {
            panic!("9600 baud cannot fit");
        };
        let mut buf = [0u8; 64];
        let c = SerialCommand::new(0, 0, &vec![WireCommand::DISABLED; motors]).unwrap();
        let fb = WireFeedback {
            encoder_counts: 0,
            current_ma: 0,
            status: DriveStatus::EMPTY,
        };
        let f = SerialFeedback::new(0, 0, &vec![fb; motors], 0, 0).unwrap();
        let r = SerialSampleRequest::new(0, 0, motors).unwrap();
        assert_eq!(c.encode(&mut buf).unwrap(), e.command_bytes);
        assert_eq!(r.encode(&mut buf).unwrap(), e.request_bytes);
        assert_eq!(f.encode(&mut buf).unwrap(), e.feedback_bytes);
        // The exchange inside the sample lead: request + feedback.
        assert_eq!(
            serial_sample_exchange_ns(1_000_000, motors),
            (e.request_bytes + e.feedback_bytes) as u64 * 10 * 1000
        );
    }
}

#[test]
fn can_bus_load_of_frame_sets() {
    // The former per-motor command (DLC 4) + TPDO1 (DLC 8) of 3 motors per 1 ms: 690 bits of 1000.
    assert!(close(
        can_bus_load(1_000_000, &[4, 8, 4, 8, 4, 8], MS),
        0.69
    ));
    // The leg command + SYNC + 3 TPDO1: 595 bits.
    assert!(close(can_bus_load(1_000_000, &[8, 0, 8, 8, 8], MS), 0.595));
    // The old 8-byte command: 810 bits, 81 %.
    assert!(close(can_bus_load(1_000_000, &[8; 6], MS), 0.81));
    assert!(close(can_bus_load(500_000, &[1], MS), 0.13));
    assert_eq!(can_bus_load(1_000_000, &[], MS), 0.0);
    assert_eq!(can_bus_load(0, &[8], MS), f64::INFINITY);
    assert_eq!(can_bus_load(1_000_000, &[8], 0.0), f64::INFINITY);
    assert_eq!(can_bus_load(1_000_000, &[8], f64::NAN), f64::INFINITY);
}

#[test]
fn can_one_leg_per_bus_at_1khz_fits_70_percent() {
    // One 1 ms cycle: 135 command + 55 SYNC + 3 × (135 + 135/100 + 65/100) = 601 bits.
    let ok = check_can_budget(1_000_000, 3, MS, DEFAULT_MAX_LOAD).unwrap();
    assert!(close(ok.bits_per_cycle, 601.0));
    assert!(close(ok.load, 0.601));
    assert!(close(ok.capacity_bits_per_cycle, 1000.0));
    // One and two motors: still one command frame and one SYNC.
    assert!(close(
        check_can_budget(1_000_000, 1, MS, DEFAULT_MAX_LOAD)
            .unwrap()
            .load,
        0.327
    ));
    assert!(close(
        check_can_budget(1_000_000, 2, MS, DEFAULT_MAX_LOAD)
            .unwrap()
            .load,
        0.464
    ));
    // A 4th motor needs a second command frame: 2 × 135 + 55 + 4 × 137 = 873 bits, 87.3 %.
    let e = can_err(check_can_budget(1_000_000, 4, MS, DEFAULT_MAX_LOAD));
    assert!(close(e.bits_per_cycle, 873.0));
    assert_eq!(e.max_motors_per_bus, 3);
    assert!(close(e.min_period_s.unwrap(), 870.4 / 697_400.0));
    // 69 % still carries one leg; 60 % does not.
    assert!(check_can_budget(1_000_000, 3, MS, 0.69).is_ok());
    let e = can_err(check_can_budget(1_000_000, 3, MS, 0.60));
    assert_eq!(e.max_motors_per_bus, 2);
    // 800 Hz: 599.05 + 3 × 0.8125 = 601.4875 bits per 1.25 ms, 48.1 %.
    let ok = check_can_budget(1_000_000, 3, 1.25 * MS, DEFAULT_MAX_LOAD).unwrap();
    assert!(close(ok.bits_per_cycle, 601.4875));
    assert!(close(ok.load, 0.48119));
}

#[test]
fn can_sample_lead_covers_the_sync_answers() {
    // 1 Mbit/s, one leg: 135 blocking + 55 SYNC + 3 × 135 TPDO1 = 595 bits = 595 µs.
    assert_eq!(can_sample_window_ns(1_000_000, 3), 595_000);
    assert!(check_can_sample_lead(1_000_000, 3, 595).is_ok());
    assert!(check_can_sample_lead(1_000_000, 3, 600).is_ok());
    let e = check_can_sample_lead(1_000_000, 3, 500).unwrap_err();
    assert_eq!(e.window_us, 595);
    assert_eq!(
        e.to_string(),
        "sample lead 500 µs is too short: after the SYNC, the last of 3 TPDO1 answers can take \
         595 µs at 1000000 bit/s (worst case: one 135-bit frame already on the wire, the 55-bit \
         SYNC, 3 × 135-bit TPDO1, every bit stuffed): use a lead of at least 595 µs"
    );
    // One motor: 325 µs; 500 kbit/s doubles it.
    assert_eq!(can_sample_window_ns(1_000_000, 1), 325_000);
    assert_eq!(can_sample_window_ns(500_000, 3), 1_190_000);
}

#[test]
fn can_both_legs_on_one_bus_refused() {
    let e = can_err(check_can_budget(1_000_000, 6, MS, DEFAULT_MAX_LOAD));
    assert!(close(e.bits_per_cycle, 1147.0));
    assert!(close(e.load, 1.147));
    assert_eq!(e.max_motors_per_bus, 3);
    assert!(close(e.min_period_s.unwrap(), 1143.1 / 696_100.0));
    assert_eq!(
        BudgetError::CanOverBudget(e).to_string(),
        "6 motors need 2 × 135 command + 55 SYNC + 6 × (135 TPDO1 + 135/100 TPDO2 + 65 × 0.01 \
         heartbeat) = 1147 bits per 1 ms cycle = 114.7 % of 1 Mbit/s (worst-case bit stuffing), \
         limit 70 %: at most 3 motors fit on one bus at this cycle, use 2 buses (one per leg), \
         or a cycle of at least 1.642 ms"
    );
    // At 500 Hz both legs share one bus: 1143.1 + 6 × 1.3 = 1150.9 bits per 2 ms.
    let ok = check_can_budget(1_000_000, 6, 2.0 * MS, DEFAULT_MAX_LOAD).unwrap();
    assert!(close(ok.bits_per_cycle, 1150.9));
    // 500 kbit/s carries one motor at 1 kHz.
    let e = can_err(check_can_budget(500_000, 3, MS, DEFAULT_MAX_LOAD));
    assert_eq!(e.max_motors_per_bus, 1);
    assert!(e.to_string().contains("of 500 kbit/s"), "{e}");
    assert!(e.to_string().contains("use 3 buses"), "{e}");
    // Nothing fits at 125 kbit/s and 1 kHz.
    let e = can_err(check_can_budget(125_000, 1, MS, DEFAULT_MAX_LOAD));
    assert_eq!(e.max_motors_per_bus, 0);
    assert!(e.to_string().contains("of 125 kbit/s"));
    assert!(e.to_string().contains("not even one motor fits"));
    assert!(
        e.to_string().contains("1 motor needs 1 × 135 command"),
        "{e}"
    );
}

#[test]
fn serial_115200_too_small_for_1khz() {
    let e = serial_err(check_serial_budget(115_200, 3, MS, DEFAULT_MAX_LOAD));
    assert_eq!(
        (e.command_bytes, e.request_bytes, e.feedback_bytes),
        (22, 13, 38)
    );
    assert_eq!(e.bits_per_cycle, 730.0);
    assert!(close(e.load, 730.0 / 115.2));
    assert_eq!(e.min_baud, 1_042_858);
    assert_eq!(
        e.to_string(),
        "3 motors need 22 B command + 13 B sample request + 38 B feedback = 73 B × 10 bit (8N1) \
         = 730 bits per 1 ms cycle = 633.7 % of 115200 baud, limit 70 %: use at least 1042858 baud \
         (e.g. 1500000), or a cycle of at least 9.053 ms"
    );
    // Even one motor does not fit: 16 + 13 + 24 bytes = 530 bits > 115.2.
    let e = serial_err(check_serial_budget(115_200, 1, MS, DEFAULT_MAX_LOAD));
    assert_eq!(e.bits_per_cycle, 530.0);
}

#[test]
fn serial_fast_links_fit() {
    let ok = check_serial_budget(2_000_000, 3, MS, DEFAULT_MAX_LOAD).unwrap();
    assert!(close(ok.load, 0.365));
    // The sample request costs 13 B: 921 600 and 1 000 000 baud no longer fit three motors.
    let e = serial_err(check_serial_budget(921_600, 3, MS, DEFAULT_MAX_LOAD));
    assert!(close(e.load, 730.0 / 921.6));
    let e = serial_err(check_serial_budget(1_000_000, 3, MS, DEFAULT_MAX_LOAD));
    assert!(close(e.load, 0.73));
    let ok = check_serial_budget(1_500_000, 3, MS, DEFAULT_MAX_LOAD).unwrap();
    assert!(close(ok.load, 730.0 / 1500.0));
    // All six motors on one link: 31 + 13 + 59 bytes = 1030 bits.
    let ok = check_serial_budget(2_000_000, 6, MS, DEFAULT_MAX_LOAD).unwrap();
    assert!(close(ok.bits_per_cycle, 1030.0));
    assert!(close(ok.load, 0.515));
    let e = serial_err(check_serial_budget(1_000_000, 6, MS, DEFAULT_MAX_LOAD));
    assert!(close(e.load, 1.03));
    assert_eq!(e.min_baud, 1_471_429);
    assert!(e.to_string().contains("(e.g. 1500000)"), "{e}");
}

#[test]
fn serial_sample_lead_covers_the_exchange() {
    // 3 motors at 2 Mbaud: (13 + 38) B × 10 bit = 510 bits = 255 µs; / 70 % = 365 µs.
    assert_eq!(serial_sample_exchange_ns(2_000_000, 3), 255_000);
    assert!(check_serial_sample_lead(2_000_000, 3, 500).is_ok());
    assert!(check_serial_sample_lead(2_000_000, 3, 365).is_ok());
    let e = check_serial_sample_lead(2_000_000, 3, 364).unwrap_err();
    assert_eq!((e.exchange_us, e.min_lead_us), (255, 365));
    assert_eq!(
        e.to_string(),
        "sample lead 364 µs is too short: the sample request and its feedback take 255 µs on the \
         wire at 2000000 baud (3 motors), which must be at most 70 % of the lead: use a lead of at \
         least 365 µs or a faster link"
    );
    // Six motors at 2 Mbaud: (13 + 59) B = 360 µs → at least 515 µs.
    assert_eq!(
        check_serial_sample_lead(2_000_000, 6, 500)
            .unwrap_err()
            .min_lead_us,
        515
    );
}

#[test]
fn invalid_inputs() {
    let invalid = |r: Result<_, BudgetError>| matches!(r, Err(BudgetError::InvalidInput { .. }));
    assert!(invalid(check_can_budget(0, 3, MS, 0.7)));
    assert!(invalid(check_can_budget(2_000_000, 3, MS, 0.7)));
    assert!(invalid(check_can_budget(1_000_000, 0, MS, 0.7)));
    assert!(invalid(check_can_budget(1_000_000, 128, MS, 0.7)));
    assert!(invalid(check_can_budget(1_000_000, 3, 0.0, 0.7)));
    assert!(invalid(check_can_budget(1_000_000, 3, -MS, 0.7)));
    assert!(invalid(check_can_budget(1_000_000, 3, f64::INFINITY, 0.7)));
    assert!(invalid(check_can_budget(1_000_000, 3, MS, 0.0)));
    assert!(invalid(check_can_budget(1_000_000, 3, MS, 1.5)));
    assert!(invalid(check_can_budget(1_000_000, 3, MS, f64::NAN)));
    assert!(invalid(check_serial_budget(0, 3, MS, 0.7)));
    assert!(invalid(check_serial_budget(2_000_000, 7, MS, 0.7)));
    assert!(invalid(check_serial_budget(2_000_000, 0, MS, 0.7)));
    assert!(invalid(check_serial_budget(2_000_000, 3, f64::NAN, 0.7)));
    assert_eq!(
        check_serial_budget(2_000_000, 7, MS, 0.7)
            .unwrap_err()
            .to_string(),
        "invalid budget parameter: a serial link carries 1..=6 motors"
    );
}
