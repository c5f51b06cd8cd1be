//! A custom planner in ~20 lines: a trajectory of your own ([`custom::Trajectory`]) streamed with
//! everything `hiprehab-planner` does for its sessions — the approach from the robot's pose, the
//! pre-flight check against `[limits]` and the kinematics, pacing on an absolute grid,
//! supervision by telemetry, the smooth stop on Ctrl-C and the re-entry after a stall
//! (docs/SETPOINT_API.md §7). Only the motion is written here; its maths is core's
//! (`hiprehab_core::trajectory`: `Sine`, the min-jerk `Envelope`).
//!
//! A figure of eight — flexion α = 10°·sin(ωt), abduction β = 5°·sin(2ωt), ω = 2π·0.25 Hz,
//! 3 cycles under 2 s min-jerk amplitude ramps — a motion a session file cannot express (its
//! `combined` kind has one frequency).
//!
//! ```text
//! cargo run -p hiprehab-planner --example external_planner -- --config config/hiprehab.toml --rate-hz 200
//! cargo run -p hiprehab-planner --example external_planner -- --check          # check only
//! ```

use hiprehab_core::trajectory::{Envelope, Sine};
use hiprehab_planner::{custom, PoseSample};

#[derive(Debug)]
struct FigureEight {
    envelope: Envelope,
    flexion: Sine,
    abduction: Sine,
}

impl custom::Trajectory for FigureEight {
    fn duration_s(&self) -> f64 {
        self.envelope.duration_s()
    }

    fn sample(&self, t_s: f64) -> PoseSample {
        let (a, b) = (
            self.envelope.apply(t_s, self.flexion.sample(t_s)),
            self.envelope.apply(t_s, self.abduction.sample(t_s)),
        );
        PoseSample {
            pos_rad: [a.pos_rad, b.pos_rad, 0.0],
            vel_rad_s: [a.vel_rad_s, b.vel_rad_s, 0.0],
            acc_rad_s2: [a.acc_rad_s2, b.acc_rad_s2, 0.0],
        }
    }
}

fn main() {
    let f_hz = 0.25;
    let figure = FigureEight {
        envelope: Envelope {
            ramp_in_s: 2.0,
            hold_s: 3.0 / f_hz,
            ramp_out_s: 2.0,
        },
        flexion: Sine {
            amplitude_rad: 10f64.to_radians(),
            frequency_hz: f_hz,
            phase_rad: 0.0,
        },
        abduction: Sine {
            amplitude_rad: 5f64.to_radians(),
            frequency_hz: 2.0 * f_hz,
            phase_rad: 0.0,
        },
    };
    std::process::exit(custom::run_main("figure-eight", figure));
}
