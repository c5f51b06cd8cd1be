//! hiprehab control core.
//!
//! Pure maths over plain data, no processes, no I/O, no heap in the cycle:
//! - [`kinematics`]: closed-form inverse and Newton/Broyden forward kinematics of the 3-RRPS/S mechanism.
//! - [`fuzzy`]: the Mamdani engine of the paper's section 3, with an exact centroid.
//! - [`analysis`]: linearised discrete-time loop analysis (margins, bandwidth, Bode).
//! - [`controller`]: the fuzzy adaptive PD per motor (eqs. 12, 14, 15) and the plain PD.
//! - [`gravity`]: the human leg's weight as a pose-dependent load on the motors (J⁻ᵀ).
//! - [`plant`]: the geared DC motor of section 4.1 (eqs. 16-18), encoder, load.
//! - [`sim`]: the closed loop trajectory → IK → controller → plant → encoder → FK.
//! - [`quality`]: control-quality figures (Table-4 tracking figure, the paper's Table 4, saturation, RMS current, HF power, feedback age).
//! - [`thermal`]: the per-motor I²t winding estimator, derated current limit, voltage clamp.
//! - [`config`]: the TOML configuration shared by every process.
//!
//! Conventions (frames, signs, units) are written once, in `docs/CONVENTIONS.md`.

pub mod analysis;
pub mod config;
pub mod controller;
pub mod csv_text;
pub mod drive;
pub mod fuzzy;
pub mod gravity;
pub mod kinematics;
pub mod plant;
pub mod quality;
pub mod sim;
pub mod thermal;
pub mod trajectory;
pub mod units;
