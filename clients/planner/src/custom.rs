//! Trajectories of your own, run with everything `hiprehab-planner` does for its sessions.
//!
//! Implement [`Trajectory`] — the pose, rate and acceleration at time `t_s`, and the duration —
//! and hand it to [`run_main`] (a complete planner program: `--config`, `--rate-hz`,
//! `--wait-enabled-s`, `--check`, the exit codes of `hiprehab-planner`) or to
//! [`Session::custom`] and [`crate::Streamer::run`]. The trajectory becomes one exercise of a
//! [`Session`], so it gets, unchanged:
//!
//! * the **approach** from wherever the robot is to its first pose, and the return to neutral;
//! * the **pre-flight check** of the whole plan ([`crate::check`]): range of motion, rate,
//!   acceleration, setpoint-to-setpoint change, IK, joint range, condition number — nothing is
//!   published on a violation (exit 2);
//! * **pacing** on an absolute grid (missed slots skipped, never a burst), the daemon's sequence
//!   continued;
//! * **supervision** by telemetry (daemon leaves Enabled, telemetry lost, rejected setpoints),
//!   the **smooth stop** on SIGINT/SIGTERM along the trajectory's own path ([`crate::StopRamp`]),
//!   and **re-entry** after a stall ([`crate::Plan::reentry`]: re-approach, clock ramp, the rest).
//!
//! ```no_run
//! use hiprehab_core::trajectory::{Envelope, Sine};
//! use hiprehab_planner::{custom, PoseSample};
//!
//! /// 10° flexion at 0.25 Hz, 3 cycles, 2 s min-jerk ramps (core's `Envelope`).
//! #[derive(Debug)]
//! struct Flexion(Envelope, Sine);
//!
//! impl custom::Trajectory for Flexion {
//!     fn duration_s(&self) -> f64 { self.0.duration_s() }
//!     fn sample(&self, t_s: f64) -> PoseSample {
//!         let a = self.0.apply(t_s, self.1.sample(t_s));
//!         PoseSample { pos_rad: [a.pos_rad, 0.0, 0.0], vel_rad_s: [a.vel_rad_s, 0.0, 0.0], acc_rad_s2: [a.acc_rad_s2, 0.0, 0.0] }
//!     }
//! }
//!
//! fn main() {
//!     let env = Envelope { ramp_in_s: 2.0, hold_s: 12.0, ramp_out_s: 2.0 };
//!     let sine = Sine { amplitude_rad: 10f64.to_radians(), frequency_hz: 0.25, phase_rad: 0.0 };
//!     std::process::exit(custom::run_main("flexion", Flexion(env, sine)));
//! }
//! ```
//!
//! What a trajectory must satisfy (checked by [`CustomMotion::new`], a clear error otherwise):
//! a finite duration in (0, [`MAX_DURATION_S`]] s, and **at rest at both ends** (every rate
//! below [`REST_RATE_RAD_S`]): the approach, the transitions and the return start and end at
//! rest, and a trajectory that started moving would ask the daemon for a velocity step. Poses
//! are in right-leg coordinates; the left leg gets them through the session's `left_leg` frame
//! (mirrored by default, docs/CONVENTIONS.md). The acceleration is used by the check and the
//! stop/start ramps: give the true one (the checker samples 10× finer than the setpoints).

use std::fmt;
use std::path::PathBuf;
use std::sync::Arc;

use clap::Parser;
use hiprehab_core::config::Config;

use crate::motion::PoseSample;
use crate::session::{Exercise, ExerciseKind, Session, SessionOptions};

/// Longest custom trajectory, s (one hour: a rehabilitation session, not a daemon).
pub const MAX_DURATION_S: f64 = 3600.0;
/// A trajectory's rate at its start and end must be below this on every axis, rad/s.
pub const REST_RATE_RAD_S: f64 = 1e-6;

/// A trajectory of your own: a pure function of time.
pub trait Trajectory: Send + Sync + fmt::Debug {
    /// Duration, s (finite, > 0).
    fn duration_s(&self) -> f64;
    /// Pose `[α, β, γ]` (rad), rate (rad/s) and acceleration (rad/s²) at `t_s` ∈ [0, duration]
    /// (the caller clamps), in right-leg coordinates.
    fn sample(&self, t_s: f64) -> PoseSample;
}

/// A [`Trajectory`] that passed [`CustomMotion::new`]'s checks, as a plan's motion.
#[derive(Clone)]
pub struct CustomMotion {
    name: String,
    trajectory: Arc<dyn Trajectory>,
    duration_s: f64,
}

/// Why a trajectory cannot be used.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum CustomError {
    /// Duration not finite, not positive or too long.
    #[error("trajectory {name:?}: duration_s() = {duration_s}: must be finite, > 0 and <= {MAX_DURATION_S} s")]
    Duration {
        /// Its name.
        name: String,
        /// What it returned.
        duration_s: f64,
    },
    /// Not finite, or not at rest, at one end.
    #[error("trajectory {name:?} at t = {t_s} s ({end}): {what}; a trajectory must start and end at rest (rates below {REST_RATE_RAD_S} rad/s) with finite values")]
    End {
        /// Its name.
        name: String,
        /// `start` or `end`.
        end: &'static str,
        /// Time sampled, s.
        t_s: f64,
        /// What is wrong.
        what: String,
    },
}

impl CustomMotion {
    /// Checks `trajectory` (duration; finite and at rest at both ends); `name` labels it in the
    /// plan's segments and messages.
    pub fn new(
        name: impl Into<String>,
        trajectory: Arc<dyn Trajectory>,
    ) -> Result<Self, CustomError> {
        let name = name.into();
        let duration_s = trajectory.duration_s();
        if !(duration_s.is_finite() && duration_s > 0.0 && duration_s <= MAX_DURATION_S) {
            return Err(CustomError::Duration { name, duration_s });
        }
        for (end, t_s) in [("start", 0.0), ("end", duration_s)] {
            let s = trajectory.sample(t_s);
            let what = if !s.is_finite() {
                Some(format!("not finite: {s:?}"))
            } else {
                s.vel_rad_s
                    .iter()
                    .position(|v| v.abs() >= REST_RATE_RAD_S)
                    .map(|k| {
                        format!(
                            "{} rate {} rad/s",
                            crate::motion::AXIS_NAMES[k],
                            s.vel_rad_s[k]
                        )
                    })
            };
            if let Some(what) = what {
                return Err(CustomError::End {
                    name,
                    end,
                    t_s,
                    what,
                });
            }
        }
        Ok(Self {
            name,
            trajectory,
            duration_s,
        })
    }

    /// Its name.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// Duration, s.
    pub fn duration_s(&self) -> f64 {
        self.duration_s
    }

    /// Sample at `t_s`, clamped to [0, duration].
    pub fn sample(&self, t_s: f64) -> PoseSample {
        self.trajectory.sample(t_s.clamp(0.0, self.duration_s))
    }
}

impl fmt::Debug for CustomMotion {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("CustomMotion")
            .field("name", &self.name)
            .field("duration_s", &self.duration_s)
            .field("trajectory", &self.trajectory)
            .finish()
    }
}

/// The same trajectory object (plans compare motions; a trait object has no value equality).
impl PartialEq for CustomMotion {
    fn eq(&self, other: &Self) -> bool {
        self.name == other.name && Arc::ptr_eq(&self.trajectory, &other.trajectory)
    }
}

impl Session {
    /// A session of one exercise: `trajectory`, with `options` (left-leg frame, return to
    /// neutral, the automatic moves' rate). Checked by [`CustomMotion::new`].
    pub fn custom(
        name: &str,
        trajectory: Arc<dyn Trajectory>,
        options: SessionOptions,
    ) -> Result<Session, CustomError> {
        let motion = CustomMotion::new(name, trajectory)?;
        let summary = format!("custom trajectory, {:.2} s", motion.duration_s());
        Ok(Session {
            name: name.to_string(),
            description: String::new(),
            options,
            exercises: vec![Exercise {
                name: name.to_string(),
                summary,
                kind: ExerciseKind::Custom(motion),
                dwell_s: 0.0,
                repeat: 1,
            }],
        })
    }
}

/// The command line of a custom planner ([`run_main`]).
#[derive(Parser, Debug)]
#[command(
    about = "Streams a custom trajectory to hiprehabd (checked, paced and supervised by hiprehab-planner)."
)]
pub struct CustomArgs {
    /// The daemon's configuration (legs, geometry, limits).
    #[arg(long, default_value = "config/hiprehab.toml")]
    pub config: PathBuf,
    #[command(flatten)]
    pub run: crate::cli::RunArgs,
    /// `--connect`: through hiprehab-bridge from another computer (the `zenoh` feature).
    #[cfg(feature = "zenoh")]
    #[command(flatten)]
    pub remote: crate::remote::RemoteArgs,
}

/// A complete planner program for `trajectory`: parses [`CustomArgs`] from the command line,
/// loads the configuration, then checks and streams it exactly as `hiprehab-planner` streams a
/// session ([`crate::cli::run_session`]); with the `zenoh` feature and `--connect ENDPOINT`,
/// through hiprehab-bridge from another computer (`remote::ZenohTransport`), the same checks,
/// pacing, supervision and smooth stop. Returns the process exit code (0 done, 2 refused,
/// 3 another publisher, 4 not Enabled, 5 the daemon left Enabled or did not accept, 130/143
/// stopped by a signal after the smooth stop).
pub fn run_main<T: Trajectory + 'static>(name: &str, trajectory: T) -> i32 {
    let args = CustomArgs::parse();
    let cfg = match Config::load(&args.config) {
        Ok(c) => c,
        Err(e) => return crate::cli::fail(name, crate::stream::exit_code::REFUSED, e),
    };
    let session = match Session::custom(name, Arc::new(trajectory), SessionOptions::default()) {
        Ok(s) => s,
        Err(e) => return crate::cli::fail(name, crate::stream::exit_code::REFUSED, e),
    };
    #[cfg(feature = "zenoh")]
    if let Some(endpoint) = &args.remote.connect {
        let prefix = &args.remote.key_prefix;
        return crate::cli::run_session_on(
            name,
            &cfg,
            &session,
            &args.run,
            "custom trajectory",
            &|| {
                crate::remote::ZenohTransport::connect(endpoint, prefix)
                    .map(crate::Streamer::with_transport)
            },
        );
    }
    crate::cli::run_session(name, &cfg, &session, &args.run, "custom trajectory")
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{Checker, Plan};
    use hiprehab_core::kinematics::Leg;
    use hiprehab_core::trajectory::{Envelope, Sine};

    #[derive(Debug)]
    struct Flexion {
        env: Envelope,
        sine: Sine,
        offset_rad_s: f64,
    }

    impl Trajectory for Flexion {
        fn duration_s(&self) -> f64 {
            self.env.duration_s()
        }
        fn sample(&self, t_s: f64) -> PoseSample {
            let a = self.env.apply(t_s, self.sine.sample(t_s));
            PoseSample {
                pos_rad: [a.pos_rad, 0.1, 0.0],
                vel_rad_s: [a.vel_rad_s + self.offset_rad_s, 0.0, 0.0],
                acc_rad_s2: [a.acc_rad_s2, 0.0, 0.0],
            }
        }
    }

    fn flexion(amp_deg: f64, offset_rad_s: f64) -> Arc<dyn Trajectory> {
        Arc::new(Flexion {
            env: Envelope {
                ramp_in_s: 1.0,
                hold_s: 2.0,
                ramp_out_s: 1.0,
            },
            sine: Sine {
                amplitude_rad: amp_deg.to_radians(),
                frequency_hz: 0.5,
                phase_rad: 0.0,
            },
            offset_rad_s,
        })
    }

    #[test]
    fn a_custom_trajectory_is_an_exercise_of_a_plan_with_approach_and_return() {
        let s = Session::custom("flex", flexion(10.0, 0.0), SessionOptions::default()).unwrap();
        let plan = Plan::build(&s, &[Leg::Right, Leg::Left], Some([[0.0; 3]; 2]));
        let kinds: Vec<_> = plan.segments().iter().map(|s| s.kind).collect();
        use crate::plan::SegmentKind::*;
        assert_eq!(kinds, [Approach, Exercise, Return]);
        // The exercise is the trajectory, the left leg mirrored (β = 0.1 → −0.1).
        let ex = &plan.segments()[1];
        let t = ex.start_s + 1.7;
        let want = flexion(10.0, 0.0).sample(t - ex.start_s);
        let got = plan.sample(t);
        let close = |a: [f64; 3], b: [f64; 3]| (0..3).all(|k| (a[k] - b[k]).abs() < 1e-12);
        assert!(close(got[0].pos_rad, want.pos_rad), "{got:?} vs {want:?}");
        assert!(
            close(got[1].pos_rad, [want.pos_rad[0], -0.1, 0.0]),
            "{got:?}"
        );
        assert!(
            close(got[0].vel_rad_s, want.vel_rad_s),
            "{got:?} vs {want:?}"
        );
        // The planner's pre-flight check runs on it: fine at 10°, refused far outside the range.
        let cfg = Config::default();
        Checker::new(&cfg, 200.0).check(&plan).unwrap();
        let big = Session::custom("big", flexion(80.0, 0.0), SessionOptions::default()).unwrap();
        let v = Checker::new(&cfg, 200.0)
            .check(&Plan::build(&big, &[Leg::Right], Some([[0.0; 3]; 2])))
            .unwrap_err();
        assert!(v.to_string().contains("big"), "{v}");
    }

    #[test]
    fn a_trajectory_not_at_rest_or_with_a_bad_duration_is_refused() {
        let e =
            Session::custom("moving", flexion(10.0, 0.01), SessionOptions::default()).unwrap_err();
        assert!(matches!(&e, CustomError::End { end: "start", .. }), "{e}");
        assert!(e.to_string().contains("at rest"), "{e}");
        #[derive(Debug)]
        struct Bad(f64);
        impl Trajectory for Bad {
            fn duration_s(&self) -> f64 {
                self.0
            }
            fn sample(&self, _: f64) -> PoseSample {
                PoseSample::at_rest([f64::NAN; 3])
            }
        }
        for d in [0.0, -1.0, f64::NAN, f64::INFINITY, MAX_DURATION_S * 2.0] {
            assert!(
                matches!(
                    CustomMotion::new("bad", Arc::new(Bad(d))),
                    Err(CustomError::Duration { .. })
                ),
                "{d}"
            );
        }
        let e = CustomMotion::new("nan", Arc::new(Bad(1.0))).unwrap_err();
        assert!(e.to_string().contains("not finite"), "{e}");
    }

    #[test]
    fn the_smooth_stop_and_the_reentry_run_along_a_custom_trajectory() {
        let s = Session::custom("flex", flexion(10.0, 0.0), SessionOptions::default()).unwrap();
        let plan = Arc::new(Plan::build(&s, &[Leg::Right], Some([[0.05, 0.0, 0.0]; 2])));
        let cfg = Config::default();
        let checker = Checker::new(&cfg, 200.0);
        let mid = plan.segments()[1].start_s + 1.5;
        let stop = crate::StopRamp::choose(&plan, mid, checker.accel_limit_rad_s2());
        let end = stop.sample(&plan, stop.duration_s)[0];
        assert!(end.vel_rad_s.iter().all(|v| v.abs() < 1e-9), "{end:?}");
        let re = plan.reentry(mid, [[0.0, 0.1, 0.0]; 2], checker.accel_limit_rad_s2());
        assert_eq!(re.plan.sample(0.0)[0].pos_rad, [0.0, 0.1, 0.0]);
        checker.check(&re.plan).unwrap();
    }
}
