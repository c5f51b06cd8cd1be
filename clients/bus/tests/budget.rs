//! Bus-load budgets: frame bit counts and the worked numbers of
//! docs/PROTOCOL.md.

use hiprehab_bus::budget::{
    can_bus_load, check_can_budget, check_serial_budget, classic_frame_bits_unstuffed,
    classic_frame_bits_worst_case, BudgetError, CanOverBudget, SerialOverBudget, DEFAULT_MAX_LOAD,
};
use hiprehab_bus::can::{CanCommand, CanMessage, Heartbeat, NmtState, NodeId};
use hiprehab_bus::serial::{SerialCommand, SerialFeedback};
use hiprehab_bus::{DriveStatus, MotorCommand, MotorFeedback};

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
    let cmd = CanMessage::from(CanCommand {
        node: n,
        cycle: 0,
        motor: MotorCommand::DISABLED,
    })
    .encode();
    let hb = CanMessage::from(Heartbeat {
        node: n,
        state: NmtState::Operational,
    })
    .encode();
    assert_eq!(classic_frame_bits_worst_case(cmd.len), 135);
    assert_eq!(classic_frame_bits_worst_case(hb.len), 65);
    // Serial: the budget's byte counts are what the encoder really writes.
    for motors in 1..=6 {
        let Err(BudgetError::SerialOverBudget(e)) = check_serial_budget(9_600, motors, MS, 0.7)
        else {
            panic!("9600 baud cannot fit");
        };
        let mut buf = [0u8; 64];
        let c = SerialCommand::new(0, 0, &vec![MotorCommand::DISABLED; motors]).unwrap();
        let fb = MotorFeedback {
            encoder_counts: 0,
            current_ma: 0,
            status: DriveStatus::EMPTY,
        };
        let f = SerialFeedback::new(0, 0, &vec![fb; motors], 0, 0).unwrap();
        assert_eq!(c.encode(&mut buf).unwrap(), e.command_bytes);
        assert_eq!(f.encode(&mut buf).unwrap(), e.feedback_bytes);
    }
}

#[test]
fn can_bus_load_of_frame_sets() {
    // The two 8-byte frames of 3 motors per 1 ms: 810 bits of 1000.
    assert!(close(can_bus_load(1_000_000, &[8; 6], MS), 0.81));
    // The same for 6 motors: 1620 bits, 162 %.
    assert!(close(can_bus_load(1_000_000, &[8; 12], MS), 1.62));
    assert!(close(can_bus_load(500_000, &[1], MS), 0.13));
    assert_eq!(can_bus_load(1_000_000, &[], MS), 0.0);
    assert_eq!(can_bus_load(0, &[8], MS), f64::INFINITY);
    assert_eq!(can_bus_load(1_000_000, &[8], 0.0), f64::INFINITY);
    assert_eq!(can_bus_load(1_000_000, &[8], f64::NAN), f64::INFINITY);
}

#[test]
fn can_one_leg_at_1khz_does_not_fit_70_percent() {
    // Per motor and 1 ms cycle: 135 + 135 + 135/10 + 65/100 = 284.15 bits.
    let e = can_err(check_can_budget(1_000_000, 3, MS, DEFAULT_MAX_LOAD));
    assert!(close(e.bits_per_cycle, 852.45));
    assert!(close(e.load, 0.85245));
    assert_eq!(e.max_motors_per_bus, 2);
    assert!(close(e.min_period_s.unwrap(), 850.5 / 698_050.0));
    assert_eq!(
        BudgetError::CanOverBudget(e).to_string(),
        "3 motors need 3 × (135 command + 135 TPDO1 + 135/10 TPDO2 + 65 × 0.01 heartbeat) \
         = 852.45 bits per 1 ms cycle = 85.2 % of 1 Mbit/s (worst-case bit stuffing), limit 70 %: \
         at most 2 motors fit on one bus at this cycle, use 2 buses, or a cycle of at least 1.218 ms"
    );
    // It fits with a 90 % limit ...
    let ok = check_can_budget(1_000_000, 3, MS, 0.90).unwrap();
    assert!(close(ok.load, 0.85245));
    assert!(close(ok.capacity_bits_per_cycle, 1000.0));
    // ... or at 800 Hz: 3 × (283.5 + 0.8125) = 852.9375 bits per 1.25 ms.
    let ok = check_can_budget(1_000_000, 3, 1.25 * MS, DEFAULT_MAX_LOAD).unwrap();
    assert!(close(ok.bits_per_cycle, 852.9375));
    assert!(close(ok.load, 0.68235));
    // ... or at 500 Hz: 42.7 %.
    let ok = check_can_budget(1_000_000, 3, 2.0 * MS, DEFAULT_MAX_LOAD).unwrap();
    assert!(close(ok.load, 0.4272));
    // Two motors per bus fit at 1 kHz: 56.8 %.
    let ok = check_can_budget(1_000_000, 2, MS, DEFAULT_MAX_LOAD).unwrap();
    assert!(close(ok.bits_per_cycle, 568.3));
}

#[test]
fn can_six_motors_on_one_bus_refused() {
    let e = can_err(check_can_budget(1_000_000, 6, MS, DEFAULT_MAX_LOAD));
    assert!(close(e.bits_per_cycle, 1704.9));
    assert_eq!(e.max_motors_per_bus, 2);
    assert_eq!(
        e.to_string(),
        "6 motors need 6 × (135 command + 135 TPDO1 + 135/10 TPDO2 + 65 × 0.01 heartbeat) \
         = 1704.9 bits per 1 ms cycle = 170.5 % of 1 Mbit/s (worst-case bit stuffing), limit 70 %: \
         at most 2 motors fit on one bus at this cycle, use 3 buses, or a cycle of at least 2.444 ms"
    );
    // At 500 Hz one bus per leg is enough.
    let e = can_err(check_can_budget(1_000_000, 6, 2.0 * MS, DEFAULT_MAX_LOAD));
    assert_eq!(e.max_motors_per_bus, 4);
    assert!(e.to_string().contains("use 2 buses (one per leg)"), "{e}");
    assert!(check_can_budget(1_000_000, 3, 2.0 * MS, DEFAULT_MAX_LOAD).is_ok());
    // Nothing fits at 125 kbit/s and 1 kHz.
    let e = can_err(check_can_budget(125_000, 1, MS, DEFAULT_MAX_LOAD));
    assert_eq!(e.max_motors_per_bus, 0);
    assert!(e.to_string().contains("of 125 kbit/s"));
    assert!(e.to_string().contains("not even one motor fits"));
}

#[test]
fn serial_115200_too_small_for_1khz() {
    let e = serial_err(check_serial_budget(115_200, 3, MS, DEFAULT_MAX_LOAD));
    assert_eq!((e.command_bytes, e.feedback_bytes), (22, 38));
    assert_eq!(e.bits_per_cycle, 600.0);
    assert!(close(e.load, 600.0 / 115.2));
    assert_eq!(e.min_baud, 857_143);
    assert_eq!(
        e.to_string(),
        "3 motors need 22 B command + 38 B feedback = 60 B × 10 bit (8N1) = 600 bits per 1 ms cycle \
         = 520.8 % of 115200 baud, limit 70 %: use at least 857143 baud (e.g. 921600), \
         or a cycle of at least 7.44 ms"
    );
    // Even one motor does not fit: 16 + 24 bytes = 400 bits > 115.2.
    let e = serial_err(check_serial_budget(115_200, 1, MS, DEFAULT_MAX_LOAD));
    assert_eq!(e.bits_per_cycle, 400.0);
}

#[test]
fn serial_fast_links_fit() {
    let ok = check_serial_budget(2_000_000, 3, MS, DEFAULT_MAX_LOAD).unwrap();
    assert!(close(ok.load, 0.30));
    let ok = check_serial_budget(921_600, 3, MS, DEFAULT_MAX_LOAD).unwrap();
    assert!(close(ok.load, 600.0 / 921.6));
    // All six motors on one link: 31 + 59 bytes = 900 bits.
    let ok = check_serial_budget(2_000_000, 6, MS, DEFAULT_MAX_LOAD).unwrap();
    assert!(close(ok.bits_per_cycle, 900.0));
    assert!(close(ok.load, 0.45));
    let e = serial_err(check_serial_budget(1_000_000, 6, MS, DEFAULT_MAX_LOAD));
    assert!(close(e.load, 0.90));
    assert_eq!(e.min_baud, 1_285_715);
    assert!(e.to_string().contains("(e.g. 1500000)"), "{e}");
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
