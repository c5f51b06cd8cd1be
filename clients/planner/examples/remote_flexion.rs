//! A custom planner of ~20 lines that runs on the robot's computer or on another one: 8° flexion
//! at 0.5 Hz with 1 s min-jerk ramps. The approach, the pre-flight check, the pacing, the
//! supervision, the smooth stop on Ctrl-C and the re-entry after a stall are the SDK's
//! (`hiprehab_planner::custom::run_main`), over iceoryx2 or, with `--connect`, over Zenoh through
//! hiprehab-bridge (docs/BRIDGE.md §3). Needs the crate's `zenoh` feature:
//!
//! ```text
//! cargo run -p hiprehab-planner --features zenoh --example remote_flexion -- \
//!     --config config/hiprehab.toml --rate-hz 100 --connect tcp/192.168.1.10:7447
//! ```

use hiprehab_core::trajectory::{Envelope, Sine};
use hiprehab_planner::{custom, PoseSample};

#[derive(Debug)]
struct Flexion(Envelope, Sine);

impl custom::Trajectory for Flexion {
    fn duration_s(&self) -> f64 {
        self.0.duration_s()
    }
    fn sample(&self, t_s: f64) -> PoseSample {
        let a = self.0.apply(t_s, self.1.sample(t_s));
        PoseSample {
            pos_rad: [a.pos_rad, 0.0, 0.0],
            vel_rad_s: [a.vel_rad_s, 0.0, 0.0],
            acc_rad_s2: [a.acc_rad_s2, 0.0, 0.0],
        }
    }
}

fn main() {
    // cycles of 2 s: `REMOTE_FLEXION_CYCLES` (default 3)
    let cycles: f64 = std::env::var("REMOTE_FLEXION_CYCLES")
        .map_or(3.0, |c| c.parse().expect("REMOTE_FLEXION_CYCLES: a number"));
    let env = Envelope {
        ramp_in_s: 1.0,
        hold_s: 2.0 * cycles,
        ramp_out_s: 1.0,
    };
    let sine = Sine {
        amplitude_rad: 8f64.to_radians(),
        frequency_hz: 0.5,
        phase_rad: std::f64::consts::PI,
    };
    std::process::exit(custom::run_main("remote-flexion", Flexion(env, sine)));
}
