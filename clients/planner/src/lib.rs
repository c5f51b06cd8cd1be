//! # hiprehab-planner
//!
//! Exercise trajectories for the hip rehabilitation robot, checked against the configuration's
//! `[limits]` and the kinematics before anything moves, then streamed to `hiprehabd` as
//! [`hiprehab_shm::PoseSetpoint`] at up to 1 kHz. The wire protocol, and what the daemon does
//! with every setpoint, is in `docs/SETPOINT_API.md`; conventions in `docs/CONVENTIONS.md`.
//!
//! * [`motion`]: pure primitives, f(t) → pose, rate, acceleration: per-axis and combined sines
//!   with min-jerk amplitude ramps (core's `trajectory::Envelope`), min-jerk moves, holds;
//! * [`waypoints`]: CSV waypoints interpolated with min-jerk segments or a clamped cubic spline;
//! * [`session`]: session files (TOML) and the `--exercise` quick form;
//! * [`plan`]: a session laid out in time for the configured legs: approach from the robot's
//!   pose → exercises (transitions, dwells, repetitions) → return to neutral; the smooth stop;
//! * [`check`]: the pre-flight check of the whole plan (range of motion, rate, acceleration,
//!   setpoint-to-setpoint change, IK, joint range, condition number);
//! * [`stream`]: waiting for Enabled, streaming on an absolute grid, supervision by telemetry;
//! * [`custom`]: trajectories of your own ([`custom::Trajectory`]) run with all of the above —
//!   approach, pre-flight check, pacing, supervision, smooth stop, re-entry after a stall;
//!   [`custom::run_main`] is a whole planner program around one;
//! * [`cli`]: the command-line flow (`--check` or stream, exit codes) of `hiprehab-planner` and
//!   of every custom planner.
//!
//! ## Command line
//!
//! ```text
//! hiprehab-planner --session config/sessions/paper.toml            # run a session
//! hiprehab-planner --exercise "sine:axis=x,amp_deg=30,freq_hz=1,cycles=3"
//! hiprehab-planner --session config/sessions/paper.toml --check    # check only, publish nothing
//! ```
//!
//! | flag | default | meaning |
//! | --- | --- | --- |
//! | `--config FILE` | `config/hiprehab.toml` | the daemon's configuration: `robot.legs`, `[geometry]`, `[limits]`, `daemon.setpoint_hold_s` |
//! | `--session FILE` | — | session TOML (below) |
//! | `--exercise SPEC` | — | quick form, repeatable: `kind:key=value,…` with the keys of an `[[exercise]]` table (aliases `amp_deg`, `freq_hz`) |
//! | `--rate-hz HZ` | 1000 | setpoint rate, 100–1000 |
//! | `--wait-enabled-s S` (`--wait-enabled S`) | 30 | wait up to S s for telemetry state Enabled (reference at rest) |
//! | `--no-wait-enabled` | — | stream at once (no telemetry: assumes the neutral pose, unsupervised) |
//! | `--no-approach` | — | no approach move: the robot must already be within `setpoint_jump_deg`/2 of the start |
//! | `--check` | — | check the plan and print a summary (duration, peaks vs limits); `--from-deg A,B,G` sets the assumed start pose (default neutral), `--json` prints it as JSON |
//!
//! Exit codes ([`stream::exit_code`]): 0 done; 1 runtime failure; 2 invalid input or the
//! trajectory violates a limit (nothing published); 3 another setpoint publisher exists; 4 the
//! daemon was not Enabled within the wait; 5 the daemon left Enabled (the message names the
//! state and faults), stopped publishing telemetry, or did not accept the setpoints; 130/143
//! stopped by SIGINT/SIGTERM after the smooth stop (a second signal stops streaming at once).
//!
//! On SIGINT/SIGTERM the plan is brought to rest by a [`plan::StopRamp`]: its clock slows from
//! full speed to a standstill with a min-jerk profile over 0.5 s (longer if the acceleration
//! limit needs it), so the robot stops on the already-checked path near where it was; then the
//! planner exits and the daemon holds the last pose.
//!
//! ## Session files
//!
//! ```toml
//! [session]                       # optional, all keys optional
//! name = "paper"                  # default: the file name
//! description = "…"
//! left_leg = "mirror"             # "mirror": the left leg gets (α, −β, −γ), i.e. the same
//!                                 # anatomical motion; "same": identical angles
//! return_to_neutral = true        # end with a min-jerk move to (0, 0, 0)
//! transition_rate_deg_s = 30.0    # peak rate of the automatic moves (approach, transitions,
//!                                 # return); their peak acceleration is 4/s × that
//! transition_min_s = 1.0          # shortest automatic move
//! repeat = 1                      # run the exercise list this many times
//!
//! [[exercise]]                    # one table per exercise, run in order
//! name = "flexion"                # optional, default from the kind
//! kind = "sine"                   # sine | circumduction | combined | waypoints | hold
//! axis = "x"                      # x (α, flexion/extension) | y (β) | z (γ)
//! amplitude_deg = 30.0            # alias amp_deg
//! frequency_hz = 1.0              # alias freq_hz
//! cycles = 5                      # periods at full amplitude (between the ramps)
//! phase_deg = 0.0
//! center_deg = [0.0, 0.0, 0.0]    # pose the motion oscillates about (α, β, γ)
//! ramp_in_s = 1.0                 # min-jerk amplitude ramps (default 1 s, must be > 0);
//! ramp_out_s = 1.0                # or ramp_s = … for both
//! dwell_s = 1.0                   # hold the end pose after each repetition (default 0)
//! repeat = 1                      # repetitions of this exercise (default 1)
//! ```
//!
//! Per kind (besides `name`, `dwell_s`, `repeat`):
//!
//! * `sine`: `axis`, `amplitude_deg`, `frequency_hz`, `cycles`, `phase_deg`, `center_deg`, ramps.
//!   Duration = ramp-in + cycles/frequency + ramp-out. The paper's motions are
//!   `amplitude_deg = 30, frequency_hz = 1` about x, y, z; its motor test is 15°·sin(0.5πt):
//!   `amplitude_deg = 15, frequency_hz = 0.25`.
//! * `circumduction`: α = Aα·sin(2πft + φ), β = Aβ·cos(2πft + φ) (`reverse = true`: −Aβ, the
//!   other direction); `amplitude_deg` (both) or `alpha_amplitude_deg` + `beta_amplitude_deg`;
//!   `frequency_hz`, `cycles`, `phase_deg`, `center_deg`, ramps. The ramps grow the circle from
//!   its centre.
//! * `combined`: `components = [{ axis = "x", amplitude_deg = 20, phase_deg = 0 }, …]` at one
//!   `frequency_hz`; `cycles`, `center_deg`, ramps.
//! * `waypoints`: `file` (CSV `t_s,alpha_deg,beta_deg,gamma_deg`, relative to the session
//!   file, see [`waypoints`]), `interp = "min_jerk"` (default, stops at every waypoint) or
//!   `"cubic"` (clamped spline through them).
//! * `hold`: `duration_s`, `pose_deg` (default: where the previous exercise ended).
//!
//! The plan inserts, automatically: the **approach** (min-jerk from the robot's current pose —
//! each leg's own — to the first exercise's start pose, both legs with one duration), a
//! **transition** wherever an exercise starts elsewhere than the previous one ended, and the
//! **return** to neutral. Every segment starts and ends at rest, so the stream is continuous in
//! position and rate, and no motion starts with a velocity step.
//!
//! ## What is checked before streaming
//!
//! The complete plan (approach included) at every setpoint time and 10× finer for
//! accelerations ([`check`]); the first violation is reported with time, segment, leg, axis,
//! value and limit, and nothing is published (exit 2). The planner keeps a small guard band
//! inside each limit ([`check::Guard`]) so the motion is also within the limits between samples.

pub mod check;
pub mod cli;
pub mod custom;
pub mod motion;
pub mod plan;
pub mod remote;
pub mod session;
pub mod signal;
pub mod stream;
pub mod waypoints;

pub use check::{CheckSummary, Checker, Violation};
pub use custom::{CustomMotion, Trajectory};
pub use motion::{Motion, PoseSample};
pub use plan::{Plan, StopRamp};
pub use session::{Exercise, Session, SessionError};
pub use stream::{Iox2Transport, RunError, RunOptions, RunReport, Streamer, Transport};

/// Smallest setpoint rate the planner publishes at, Hz.
pub const MIN_RATE_HZ: f64 = 100.0;
/// Largest setpoint rate, Hz (the daemon runs at 1 kHz; faster samples would only be dropped).
pub const MAX_RATE_HZ: f64 = 1000.0;

/// Check a `--rate-hz` value against [`MIN_RATE_HZ`]..=[`MAX_RATE_HZ`] and the daemon's stale
/// timeout (`daemon.setpoint_hold_s`): at least four setpoints per hold time.
pub fn validate_rate(rate_hz: f64, setpoint_hold_s: f64) -> Result<(), String> {
    if !(rate_hz.is_finite() && (MIN_RATE_HZ..=MAX_RATE_HZ).contains(&rate_hz)) {
        return Err(format!(
            "--rate-hz {rate_hz}: must be between {MIN_RATE_HZ} and {MAX_RATE_HZ} Hz"
        ));
    }
    if 4.0 / rate_hz > setpoint_hold_s {
        return Err(format!("--rate-hz {rate_hz}: four periods ({:.1} ms) exceed daemon.setpoint_hold_s = {setpoint_hold_s} s: the daemon would see a stale stream", 4e3 / rate_hz));
    }
    Ok(())
}
