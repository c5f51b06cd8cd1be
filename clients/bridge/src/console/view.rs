//! What the page shows of one telemetry sample, as JSON: angles in degrees, times in µs or ms
//! (the unit in every key). Names are the recordings' (`hiprehab_log::record`), faults the
//! shm-types tables' names.

use hiprehab_log::record::{state_name, LEG_NAMES, MOTOR_NAMES};
use hiprehab_shm::{active_legs, active_motor_slots, motor_fault, warning, Telemetry};
use serde_json::{json, Value};

fn deg3(a: [f64; 3]) -> [f64; 3] {
    a.map(f64::to_degrees)
}

/// `t` as the page's JSON; `now_ns` (CLOCK_MONOTONIC) gives the sample's age.
pub fn telemetry_json(t: &Telemetry, now_ns: u64) -> Value {
    let motors: Vec<Value> = active_motor_slots(t.leg_mask)
        .map(|slot| {
            let m = &t.motors[slot];
            json!({
                "name": MOTOR_NAMES[slot],
                "ref_deg": m.ref_rad.to_degrees(),
                "meas_deg": m.meas_rad.to_degrees(),
                "e_deg": m.e_rad.to_degrees(),
                "u_v": m.u_v,
                "u_unsat_v": m.u_unsat_v,
                "current_a": m.current_a,
                "current_limit_a": m.current_limit_a,
                "faults": motor_fault::names(m.fault).collect::<Vec<_>>(),
            })
        })
        .collect();
    let legs: Vec<Value> = active_legs(t.leg_mask)
        .map(|leg| {
            let l = &t.legs[leg as usize];
            let err: [f64; 3] = std::array::from_fn(|i| l.pose_ref_rad[i] - l.pose_fk_rad[i]);
            json!({
                "name": LEG_NAMES[leg as usize],
                "pose_ref_deg": deg3(l.pose_ref_rad),
                "pose_meas_deg": deg3(l.pose_fk_rad),
                "pose_err_deg": deg3(err),
            })
        })
        .collect();
    let us = |ns: u64| ns as f64 / 1e3;
    json!({
        "cycle": t.cycle,
        "state": state_name(t.state),
        "faults": t.fault_names().collect::<Vec<_>>(),
        "warnings": warning::names(t.warning_bits).collect::<Vec<_>>(),
        "supply_voltage_v": t.supply_voltage_v,
        "timing": {
            "wake_latency_us": us(t.wake_latency_ns),
            "compute_us": us(t.compute_ns),
            "round_trip_us": us(t.round_trip_ns),
            "feedback_age_us": us(t.feedback_age_ns),
            "setpoint_age_ms": (t.setpoint_sequence > 0)
                .then(|| t.timestamp_ns.saturating_sub(t.setpoint_timestamp_ns) as f64 / 1e6),
            "telemetry_age_ms": now_ns.saturating_sub(t.timestamp_ns) as f64 / 1e6,
        },
        "counters": {
            "deadline_misses": t.counters.deadline_misses,
            "overruns": t.counters.overruns,
            "rejected_setpoints": t.counters.rejected_setpoints,
            "accepted_setpoints": t.counters.accepted_setpoints,
            "fault_events": t.counters.fault_events,
        },
        "motors": motors,
        "legs": legs,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use hiprehab_shm::{fault, State, LEG_MASK_BOTH};

    #[test]
    fn names_units_and_legs_come_from_the_sample() {
        let mut t = Telemetry {
            leg_mask: LEG_MASK_BOTH,
            state: State::Fault as u8,
            fault_bits: fault::TRACKING_ERROR | fault::ESTOP,
            timestamp_ns: 5_000_000,
            wake_latency_ns: 12_500,
            ..Default::default()
        };
        t.motors[4].ref_rad = std::f64::consts::FRAC_PI_2;
        t.motors[4].meas_rad = std::f64::consts::FRAC_PI_4;
        t.motors[4].fault = motor_fault::STALL;
        t.legs[1].pose_ref_rad = [0.1, 0.0, 0.0];
        t.legs[1].pose_fk_rad = [0.05, 0.0, f64::NAN];
        let v = telemetry_json(&t, 7_000_000);
        assert_eq!(v["state"], "fault");
        assert_eq!(v["faults"], json!(["TrackingError", "EStop"]));
        assert_eq!(v["timing"]["wake_latency_us"], 12.5);
        assert_eq!(v["timing"]["telemetry_age_ms"], 2.0);
        assert_eq!(v["timing"]["setpoint_age_ms"], Value::Null);
        assert_eq!(v["motors"].as_array().unwrap().len(), 6);
        assert_eq!(v["motors"][4]["name"], "left2");
        assert!((v["motors"][4]["ref_deg"].as_f64().unwrap() - 90.0).abs() < 1e-9);
        assert_eq!(v["motors"][4]["faults"], json!(["Stall"]));
        assert_eq!(v["legs"][1]["name"], "left");
        let e = v["legs"][1]["pose_err_deg"][0].as_f64().unwrap();
        assert!((e - 0.05f64.to_degrees()).abs() < 1e-9);
        // a non-finite value is null, never an invalid JSON number
        assert_eq!(v["legs"][1]["pose_meas_deg"][2], Value::Null);
        t.leg_mask = hiprehab_shm::LEG_MASK_RIGHT;
        let v = telemetry_json(&t, 0);
        assert_eq!(v["motors"].as_array().unwrap().len(), 3);
        assert_eq!(v["legs"].as_array().unwrap().len(), 1);
    }
}
