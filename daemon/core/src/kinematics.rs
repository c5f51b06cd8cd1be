//! Kinematics of the 3-RRPS/S hip mechanism (paper section 2).
//!
//! Conventions are those of `docs/CONVENTIONS.md`; in short:
//! - Base frame B-XYZ on the waist frame: X lateral, Y anterior, Z up (right-handed).
//! - Right leg: A1 = (+a,0,0), A3 = (−a,0,0), axes s11 = s31 = +X; A2 = (0,b,0), axis s21 = +Y.
//!   The left leg mirrors every point in the YZ plane (x → −x); the actuated axes stay +X/+Y.
//! - Strap centre P0 = (0,−c,h); spherical joints D_i0 = P0 + r(sin ψ_i, cos ψ_i, 0),
//!   ψ = (+30°, 0°, −30°) (x mirrored on the left leg).
//! - Pose q = (α, β, γ), Z-Y-X Euler: R = Rz(γ)·Ry(β)·Rx(α); D_i = O + R·(D_i0 − O).
//! - θ_i1 is the right-hand rotation about s_i1 of the plane (A_i, C_i, D_i), zero in the
//!   initial pose. The plane angle of a vector w is measured from −Z towards s × (−Z).
//! - Link A_iC_i (length l) lies in the chain plane perpendicular to s_i1, pointing towards D_i;
//!   the passive revolute at C_i is normal to the plane; the prismatic runs C_i → D_i.
//!   θ_i2 is the passive rotation of C_iD_i relative to the link, zero in the initial pose.
//!
//! Everything is fixed-size nalgebra (no heap) and returns typed errors, never NaN.

use nalgebra::{Matrix3, Rotation3, Vector3};
use serde::{Deserialize, Serialize};
use std::f64::consts::PI;

/// Which leg the mechanism is mounted on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Leg {
    /// Right leg, the paper's geometry.
    #[default]
    Right,
    /// Left leg: the mirror image of the right leg in the YZ plane.
    Left,
}

impl Leg {
    /// Both legs, in index order.
    pub const ALL: [Leg; 2] = [Leg::Right, Leg::Left];

    /// The leg's index in every per-leg array and message (right 0, left 1; shm-types'
    /// `LEG_RIGHT`/`LEG_LEFT` are pinned to it at compile time in hiprehabd).
    pub const fn index(self) -> usize {
        match self {
            Leg::Right => 0,
            Leg::Left => 1,
        }
    }

    /// The leg's bit in a leg mask: `1 << index`.
    pub const fn bit(self) -> u8 {
        1 << self.index()
    }

    /// The mask of `legs` (bit [`Leg::bit`] of each).
    pub fn mask_of(legs: &[Leg]) -> u8 {
        legs.iter().fold(0, |m, l| m | l.bit())
    }

    /// `right` / `left`, as in the config and on the command line.
    pub const fn name(self) -> &'static str {
        match self {
            Leg::Right => "right",
            Leg::Left => "left",
        }
    }

    /// +1 for the right leg, −1 for the left (the sign applied to every x coordinate).
    pub fn mirror_sign(self) -> f64 {
        match self {
            Leg::Right => 1.0,
            Leg::Left => -1.0,
        }
    }
}

/// Geometry of one leg's mechanism, metres. Field names follow the paper.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GeometryConfig {
    /// |BA1| = |BA3| (m).
    pub a_m: f64,
    /// |BA2| (m).
    pub b_m: f64,
    /// Strap centre P0 = (0, −c, h): c (m).
    pub c_m: f64,
    /// Strap centre P0 = (0, −c, h): h (m, negative = below the waist frame).
    pub h_m: f64,
    /// Radius of the spherical joints on the strap |PD_i| (m).
    pub r_m: f64,
    /// Link length |A_iC_i| (m).
    pub l_m: f64,
    /// Hip centre O in the base frame, right-leg coordinates (x is mirrored for the left leg) (m).
    pub hip_centre_m: [f64; 3],
    /// Shortest admissible prismatic length |C_iD_i| (m).
    pub prismatic_min_m: f64,
    /// Longest admissible prismatic length |C_iD_i| (m).
    pub prismatic_max_m: f64,
    /// Smallest admissible distance of D_i from the actuated axis s_i1 (m): closer is singular.
    pub min_axis_distance_m: f64,
}

impl Default for GeometryConfig {
    fn default() -> Self {
        Self {
            a_m: 0.10,
            b_m: 0.04,
            c_m: 0.12,
            h_m: -0.25,
            r_m: 0.09,
            l_m: 0.06,
            hip_centre_m: [0.0, -0.12, 0.0],
            prismatic_min_m: 0.05,
            prismatic_max_m: 0.40,
            min_axis_distance_m: 0.02,
        }
    }
}

/// A rejected geometry configuration.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GeometryError {
    /// A field is NaN or infinite.
    #[error("geometry.{field}: must be finite, got {value}")]
    NonFinite { field: &'static str, value: f64 },
    /// A length that must be positive is not.
    #[error("geometry.{field}: must be > 0 m, got {value}")]
    NotPositive { field: &'static str, value: f64 },
    /// Other inconsistencies.
    #[error("geometry.{field}: {reason}")]
    Invalid { field: &'static str, reason: String },
}

impl GeometryConfig {
    /// Check every field; the error names the key and what is wrong.
    pub fn validate(&self) -> Result<(), GeometryError> {
        let fields = [
            ("a_m", self.a_m),
            ("b_m", self.b_m),
            ("c_m", self.c_m),
            ("h_m", self.h_m),
            ("r_m", self.r_m),
            ("l_m", self.l_m),
            ("hip_centre_m[0]", self.hip_centre_m[0]),
            ("hip_centre_m[1]", self.hip_centre_m[1]),
            ("hip_centre_m[2]", self.hip_centre_m[2]),
            ("prismatic_min_m", self.prismatic_min_m),
            ("prismatic_max_m", self.prismatic_max_m),
            ("min_axis_distance_m", self.min_axis_distance_m),
        ];
        for (field, value) in fields {
            if !value.is_finite() {
                return Err(GeometryError::NonFinite { field, value });
            }
        }
        for (field, value) in [
            ("a_m", self.a_m),
            ("b_m", self.b_m),
            ("r_m", self.r_m),
            ("l_m", self.l_m),
            ("prismatic_min_m", self.prismatic_min_m),
            ("min_axis_distance_m", self.min_axis_distance_m),
        ] {
            if value <= 0.0 {
                return Err(GeometryError::NotPositive { field, value });
            }
        }
        if self.h_m == 0.0 {
            return Err(GeometryError::Invalid {
                field: "h_m",
                reason: "must not be 0 (the strap would lie in the actuator plane)".into(),
            });
        }
        if self.prismatic_max_m <= self.prismatic_min_m {
            return Err(GeometryError::Invalid {
                field: "prismatic_max_m",
                reason: format!(
                    "must be > prismatic_min_m ({} m), got {} m",
                    self.prismatic_min_m, self.prismatic_max_m
                ),
            });
        }
        // The initial pose must itself be a valid, non-singular configuration.
        let mech = Mechanism::new(self, Leg::Right);
        if let Err(e) = mech.ik(&Pose::ZERO) {
            return Err(GeometryError::Invalid {
                field: "geometry",
                reason: format!("the initial pose (α=β=γ=0) is not reachable: {e}"),
            });
        }
        Ok(())
    }
}

/// A pose of the strap about the hip centre: Z-Y-X Euler angles, radians.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Pose {
    /// Flexion(+)/extension(−), rotation about X (rad).
    pub alpha_rad: f64,
    /// Abduction/adduction, rotation about Y (rad).
    pub beta_rad: f64,
    /// Internal/external rotation, rotation about Z (rad).
    pub gamma_rad: f64,
}

impl Pose {
    /// The initial (upright) pose.
    pub const ZERO: Pose = Pose {
        alpha_rad: 0.0,
        beta_rad: 0.0,
        gamma_rad: 0.0,
    };

    /// A pose from radians.
    pub const fn new(alpha_rad: f64, beta_rad: f64, gamma_rad: f64) -> Self {
        Self {
            alpha_rad,
            beta_rad,
            gamma_rad,
        }
    }

    /// A pose from degrees.
    pub fn from_deg(alpha_deg: f64, beta_deg: f64, gamma_deg: f64) -> Self {
        Self::new(
            alpha_deg.to_radians(),
            beta_deg.to_radians(),
            gamma_deg.to_radians(),
        )
    }

    /// (α, β, γ) in degrees.
    pub fn to_deg(self) -> [f64; 3] {
        [
            self.alpha_rad.to_degrees(),
            self.beta_rad.to_degrees(),
            self.gamma_rad.to_degrees(),
        ]
    }

    /// (α, β, γ) as an array in radians.
    pub fn to_array(self) -> [f64; 3] {
        [self.alpha_rad, self.beta_rad, self.gamma_rad]
    }

    fn as_vector(self) -> Vector3<f64> {
        Vector3::new(self.alpha_rad, self.beta_rad, self.gamma_rad)
    }

    fn from_vector(v: Vector3<f64>) -> Self {
        Self::new(v.x, v.y, v.z)
    }

    /// True when every angle is finite.
    pub fn is_finite(self) -> bool {
        self.alpha_rad.is_finite() && self.beta_rad.is_finite() && self.gamma_rad.is_finite()
    }

    /// R = Rz(γ)·Ry(β)·Rx(α), written out as the paper's eq. (1) (six sin/cos, no products of
    /// general rotations).
    pub fn rotation(self) -> Rotation3<f64> {
        let (sa, ca) = self.alpha_rad.sin_cos();
        let (sb, cb) = self.beta_rad.sin_cos();
        let (sg, cg) = self.gamma_rad.sin_cos();
        Rotation3::from_matrix_unchecked(Matrix3::new(
            cb * cg,
            -ca * sg + sa * sb * cg,
            sa * sg + ca * sb * cg,
            cb * sg,
            ca * cg + sa * sb * sg,
            -sa * cg + ca * sb * sg,
            -sb,
            sa * cb,
            ca * cb,
        ))
    }
}

fn rot_x(a: f64) -> Rotation3<f64> {
    let (s, c) = a.sin_cos();
    Rotation3::from_matrix_unchecked(Matrix3::new(1.0, 0.0, 0.0, 0.0, c, -s, 0.0, s, c))
}
fn rot_y(a: f64) -> Rotation3<f64> {
    let (s, c) = a.sin_cos();
    Rotation3::from_matrix_unchecked(Matrix3::new(c, 0.0, s, 0.0, 1.0, 0.0, -s, 0.0, c))
}
fn rot_z(a: f64) -> Rotation3<f64> {
    let (s, c) = a.sin_cos();
    Rotation3::from_matrix_unchecked(Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0))
}

/// Why inverse kinematics refused a pose.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum IkError {
    /// NaN or infinite pose angle.
    #[error("pose is not finite (NaN or infinite angle)")]
    NonFinite,
    /// D_i is too close to the actuated axis: the chain plane is undefined.
    #[error("chain {chain}: spherical joint {distance_m:.4} m from the actuated axis (singular, minimum {min_m} m)")]
    Singular {
        chain: usize,
        distance_m: f64,
        min_m: f64,
    },
    /// The passive prismatic would have to be shorter/longer than its stroke, or point backwards.
    #[error("chain {chain}: prismatic length {length_m:.4} m outside [{min_m}, {max_m}] m (unreachable)")]
    PrismaticOutOfRange {
        chain: usize,
        length_m: f64,
        min_m: f64,
        max_m: f64,
    },
    /// D_i lies between the axis and C_i: the prismatic would point back through the link.
    #[error("chain {chain}: spherical joint inside the link circle (unreachable)")]
    InsideLink { chain: usize },
}

/// Why forward kinematics failed.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum FkError {
    /// NaN or infinite joint angle or initial guess.
    #[error("joint angles or initial guess not finite")]
    NonFinite,
    /// The Jacobian became singular during the iteration.
    #[error("singular Jacobian at iteration {iterations}")]
    Singular { iterations: u32 },
    /// No convergence within the iteration bound.
    #[error("no convergence after {iterations} iterations (last step {last_step_rad:e} rad)")]
    NoConvergence { iterations: u32, last_step_rad: f64 },
    /// Converged onto the mirrored branch of a chain plane (D_i on the wrong side of the axis).
    #[error("converged onto the wrong branch of chain {chain}")]
    WrongBranch { chain: usize },
}

/// The result of inverse kinematics: actuated and passive joint values.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct IkSolution {
    /// Actuated joints (θ11, θ21, θ31), rad.
    pub theta_rad: [f64; 3],
    /// Passive revolutes at C_i (θ12, θ22, θ32), rad, zero in the initial pose.
    pub passive_rad: [f64; 3],
    /// Prismatic lengths |C_iD_i|, m.
    pub prismatic_m: [f64; 3],
}

/// A pose reference in joint space ([`Mechanism::reference`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointReference {
    /// The IK solution of the pose.
    pub ik: IkSolution,
    /// Joint reference rates θ̇ = J·q̇, rad/s.
    pub rate_rad_s: [f64; 3],
    /// The pose-to-joint Jacobian ∂θ/∂q at the pose.
    pub jacobian: Matrix3<f64>,
}

/// Quasi-Newton variant for the forward kinematics.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum FkMethod {
    /// Newton's method on the analytic Jacobian (quadratic convergence).
    #[default]
    Newton,
    /// Broyden's "good" rank-one update of the analytic initial Jacobian (the paper's quasi-Newton).
    Broyden,
}

/// The result of forward kinematics.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct FkSolution {
    /// The pose.
    pub pose: Pose,
    /// Iterations used.
    pub iterations: u32,
    /// Largest plane-constraint residual at the solution (m).
    pub residual_m: f64,
    /// 2-norm condition number of the constraint Jacobian at the solution.
    pub condition: f64,
}

/// Convergence: the last step is at most this (rad). Newton converges quadratically, so the error
/// after such a step is at the floating-point floor.
pub const FK_STEP_TOL_RAD: f64 = 1e-12;
/// Below this step size a step that no longer shrinks is the floating-point floor: converged.
pub const FK_STAGNATION_RAD: f64 = 1e-11;
/// Largest step taken in one iteration (rad).
pub const FK_MAX_STEP_RAD: f64 = 0.1;
/// Iteration bound for Newton.
pub const FK_MAX_ITER_NEWTON: u32 = 20;
/// Iteration bound for Broyden.
pub const FK_MAX_ITER_BROYDEN: u32 = 60;

/// The precomputed mechanism of one leg.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Mechanism {
    leg: Leg,
    l_m: f64,
    prismatic_min_m: f64,
    prismatic_max_m: f64,
    min_axis_distance_m: f64,
    /// Hip centre O.
    o: Vector3<f64>,
    /// Actuated joint positions A_i.
    a: [Vector3<f64>; 3],
    /// Actuated axes s_i1 (unit).
    s: [Vector3<f64>; 3],
    /// In-plane reference direction −Z and its quarter turn s × (−Z).
    e_down: [Vector3<f64>; 3],
    e_side: [Vector3<f64>; 3],
    /// D_i0 − O.
    v: [Vector3<f64>; 3],
    /// Initial plane angles and passive angles.
    plane0_rad: [f64; 3],
    passive0_rad: [f64; 3],
}

fn wrap_pi(x: f64) -> f64 {
    // Arguments are differences of two atan2 results, so |x| < 2π: one conditional step suffices
    // (no fmod on the hot path); anything else falls back to the general reduction.
    if x > PI {
        let y = x - 2.0 * PI;
        if y > -PI && y <= PI {
            return y;
        }
    } else if x <= -PI {
        let y = x + 2.0 * PI;
        if y > -PI && y <= PI {
            return y;
        }
    } else {
        return x;
    }
    let mut y = x % (2.0 * PI);
    if y > PI {
        y -= 2.0 * PI;
    } else if y <= -PI {
        y += 2.0 * PI;
    }
    y
}

impl Mechanism {
    /// Build the mechanism of `leg` from a geometry (assumed validated).
    pub fn new(g: &GeometryConfig, leg: Leg) -> Self {
        let m = leg.mirror_sign();
        let psi = [30f64.to_radians(), 0.0, (-30f64).to_radians()];
        let p0 = Vector3::new(0.0, -g.c_m, g.h_m);
        let o = Vector3::new(m * g.hip_centre_m[0], g.hip_centre_m[1], g.hip_centre_m[2]);
        let a = [
            Vector3::new(m * g.a_m, 0.0, 0.0),
            Vector3::new(0.0, g.b_m, 0.0),
            Vector3::new(-m * g.a_m, 0.0, 0.0),
        ];
        let s = [Vector3::x(), Vector3::y(), Vector3::x()];
        let down = -Vector3::z();
        let e_down = [down; 3];
        let e_side = [s[0].cross(&down), s[1].cross(&down), s[2].cross(&down)];
        let mut v = [Vector3::zeros(); 3];
        for i in 0..3 {
            let d0 = p0 + g.r_m * Vector3::new(m * psi[i].sin(), psi[i].cos(), 0.0);
            v[i] = d0 - o;
        }
        let mut mech = Self {
            leg,
            l_m: g.l_m,
            prismatic_min_m: g.prismatic_min_m,
            prismatic_max_m: g.prismatic_max_m,
            min_axis_distance_m: g.min_axis_distance_m,
            o,
            a,
            s,
            e_down,
            e_side,
            v,
            plane0_rad: [0.0; 3],
            passive0_rad: [0.0; 3],
        };
        for i in 0..3 {
            let w = o + v[i] - a[i];
            mech.plane0_rad[i] = mech.plane_angle(i, &w);
            mech.passive0_rad[i] = mech.passive_abs(i, &w);
        }
        mech
    }

    /// The leg.
    pub fn leg(&self) -> Leg {
        self.leg
    }

    /// Hip centre O in the base frame.
    pub fn hip_centre(&self) -> Vector3<f64> {
        self.o
    }

    /// Actuated joint position A_i (i = 0, 1, 2 for chains 1, 2, 3).
    pub fn joint_position(&self, i: usize) -> Vector3<f64> {
        self.a[i]
    }

    /// Spherical joint position D_i for a pose.
    pub fn spherical_joint(&self, pose: &Pose, i: usize) -> Vector3<f64> {
        self.o + pose.rotation() * self.v[i]
    }

    #[inline]
    fn plane_angle(&self, i: usize, w: &Vector3<f64>) -> f64 {
        w.dot(&self.e_side[i]).atan2(w.dot(&self.e_down[i]))
    }

    /// Absolute passive angle: the direction of C_iD_i from the link direction towards s_i1.
    #[inline]
    fn passive_abs(&self, i: usize, w: &Vector3<f64>) -> f64 {
        let along = w.dot(&self.s[i]);
        let perp = (w - along * self.s[i]).norm();
        along.atan2(perp - self.l_m)
    }

    /// Closed-form inverse kinematics (closed-loop vector method).
    pub fn ik(&self, pose: &Pose) -> Result<IkSolution, IkError> {
        if !pose.is_finite() {
            return Err(IkError::NonFinite);
        }
        let r = pose.rotation();
        let mut out = IkSolution::default();
        for i in 0..3 {
            let w = self.o + r * self.v[i] - self.a[i];
            // The actuated axes are +X (chains 1, 3) and +Y (chain 2): the projections onto the
            // axis and onto the in-plane frame (−Z, s × −Z) are plain components.
            let (along, side, down) = if i == 1 {
                (w.y, -w.x, -w.z)
            } else {
                (w.x, w.y, -w.z)
            };
            let dist = (side * side + down * down).sqrt();
            if dist < self.min_axis_distance_m {
                return Err(IkError::Singular {
                    chain: i + 1,
                    distance_m: dist,
                    min_m: self.min_axis_distance_m,
                });
            }
            let radial = dist - self.l_m;
            if radial <= 0.0 {
                return Err(IkError::InsideLink { chain: i + 1 });
            }
            let len = (radial * radial + along * along).sqrt();
            if len < self.prismatic_min_m || len > self.prismatic_max_m {
                return Err(IkError::PrismaticOutOfRange {
                    chain: i + 1,
                    length_m: len,
                    min_m: self.prismatic_min_m,
                    max_m: self.prismatic_max_m,
                });
            }
            out.theta_rad[i] = wrap_pi(side.atan2(down) - self.plane0_rad[i]);
            out.passive_rad[i] = wrap_pi(along.atan2(radial) - self.passive0_rad[i]);
            out.prismatic_m[i] = len;
        }
        Ok(out)
    }

    /// Plane-constraint residuals f_i = n_i·(D_i − A_i) (m) and their Jacobian ∂f/∂(α,β,γ).
    fn residual_and_jacobian(
        &self,
        q: &Vector3<f64>,
        normals: &[Vector3<f64>; 3],
    ) -> (Vector3<f64>, Matrix3<f64>) {
        let rx = rot_x(q.x);
        let ry = rot_y(q.y);
        let rz = rot_z(q.z);
        let rzy = rz * ry;
        let r = rzy * rx;
        let mut f = Vector3::zeros();
        let mut jac = Matrix3::zeros();
        for i in 0..3 {
            let rv = r * self.v[i];
            let w = self.o + rv - self.a[i];
            let n = &normals[i];
            f[i] = n.dot(&w);
            // ∂R/∂α = R[X]×, ∂R/∂β = Rz Ry [Y]× Rx, ∂R/∂γ = [Z]× R.
            let d_alpha = r * Vector3::x().cross(&self.v[i]);
            let d_beta = rzy * Vector3::y().cross(&(rx * self.v[i]));
            let d_gamma = Vector3::z().cross(&rv);
            jac[(i, 0)] = n.dot(&d_alpha);
            jac[(i, 1)] = n.dot(&d_beta);
            jac[(i, 2)] = n.dot(&d_gamma);
        }
        (f, jac)
    }

    fn normals(&self, theta_rad: &[f64; 3]) -> ([Vector3<f64>; 3], [Vector3<f64>; 3]) {
        let mut n = [Vector3::zeros(); 3];
        let mut u = [Vector3::zeros(); 3];
        for i in 0..3 {
            let ang = theta_rad[i] + self.plane0_rad[i];
            u[i] = ang.cos() * self.e_down[i] + ang.sin() * self.e_side[i];
            n[i] = self.s[i].cross(&u[i]);
        }
        (n, u)
    }

    /// Numerical forward kinematics: the pose whose IK gives `theta_rad`, warm-started at `guess`.
    pub fn fk(
        &self,
        theta_rad: &[f64; 3],
        guess: &Pose,
        method: FkMethod,
    ) -> Result<FkSolution, FkError> {
        if !guess.is_finite() || theta_rad.iter().any(|t| !t.is_finite()) {
            return Err(FkError::NonFinite);
        }
        let (normals, dirs) = self.normals(theta_rad);
        let mut q = guess.as_vector();
        let (mut f, mut jac) = self.residual_and_jacobian(&q, &normals);
        let max_iter = match method {
            FkMethod::Newton => FK_MAX_ITER_NEWTON,
            FkMethod::Broyden => FK_MAX_ITER_BROYDEN,
        };
        let mut last_step = f64::INFINITY;
        let mut iterations = 0;
        let mut converged = false;
        while iterations < max_iter {
            iterations += 1;
            let lu = jac.lu();
            let mut step = match lu.solve(&(-f)) {
                Some(s) if s.iter().all(|x| x.is_finite()) => s,
                _ => return Err(FkError::Singular { iterations }),
            };
            // Damping: a bounded step keeps the iteration on the solution branch nearest the
            // guess (the constraints have other, far-away solutions with the same joints).
            let amax = step.amax();
            if amax > FK_MAX_STEP_RAD {
                step *= FK_MAX_STEP_RAD / amax;
            }
            q += step;
            let prev_step = last_step;
            last_step = step.amax();
            if !q.iter().all(|x| x.is_finite()) {
                return Err(FkError::NonFinite);
            }
            match method {
                FkMethod::Newton => {
                    let (f2, j2) = self.residual_and_jacobian(&q, &normals);
                    f = f2;
                    jac = j2;
                }
                FkMethod::Broyden => {
                    let f2 = self.residual(&q, &normals);
                    let df = f2 - f;
                    let denom = step.dot(&step);
                    if denom > 0.0 {
                        jac += (df - jac * step) * step.transpose() / denom;
                    }
                    f = f2;
                }
            }
            if last_step <= FK_STEP_TOL_RAD
                || (last_step <= FK_STAGNATION_RAD && last_step >= prev_step)
            {
                converged = true;
                break;
            }
        }
        if !converged {
            return Err(FkError::NoConvergence {
                iterations,
                last_step_rad: last_step,
            });
        }
        let pose = Pose::from_vector(q.map(wrap_pi));
        // Branch check and the exact Jacobian at the solution for the condition number.
        let (f, jac) = self.residual_and_jacobian(&pose.as_vector(), &normals);
        let r = pose.rotation();
        for i in 0..3 {
            let w = self.o + r * self.v[i] - self.a[i];
            if w.dot(&dirs[i]) <= 0.0 {
                return Err(FkError::WrongBranch { chain: i + 1 });
            }
        }
        Ok(FkSolution {
            pose,
            iterations,
            residual_m: f.amax(),
            condition: condition_number(&jac),
        })
    }

    fn residual(&self, q: &Vector3<f64>, normals: &[Vector3<f64>; 3]) -> Vector3<f64> {
        let r = Pose::from_vector(*q).rotation();
        let mut f = Vector3::zeros();
        for i in 0..3 {
            f[i] = normals[i].dot(&(self.o + r * self.v[i] - self.a[i]));
        }
        f
    }

    /// Condition number of the FK constraint Jacobian at a pose reached by joints `theta_rad`.
    pub fn condition_at(&self, pose: &Pose, theta_rad: &[f64; 3]) -> f64 {
        let (normals, _) = self.normals(theta_rad);
        let (_, jac) = self.residual_and_jacobian(&pose.as_vector(), &normals);
        condition_number(&jac)
    }

    /// The pose-to-joint Jacobian ∂θ/∂q (rad/rad) at a pose, by implicit differentiation of the
    /// plane constraints: ∂θ/∂q = −(∂f/∂θ)⁻¹ ∂f/∂q. Used to map joint torques to pose space.
    pub fn joint_jacobian(&self, pose: &Pose) -> Result<Matrix3<f64>, IkError> {
        self.joint_jacobian_at(pose, &self.ik(pose)?.theta_rad)
    }

    /// The joint reference of a pose reference `pose` moving at `rate_rad_s` (α̇, β̇, γ̇): IK
    /// once, the pose-to-joint Jacobian at that solution, and the joint rates θ̇ = J·q̇. What the
    /// daemon's cycle and the simulation use every period (one IK per leg).
    pub fn reference(&self, pose: &Pose, rate_rad_s: &[f64; 3]) -> Result<JointReference, IkError> {
        let ik = self.ik(pose)?;
        let jacobian = self.joint_jacobian_at(pose, &ik.theta_rad)?;
        let thd = jacobian * Vector3::from(*rate_rad_s);
        Ok(JointReference {
            ik,
            rate_rad_s: [thd[0], thd[1], thd[2]],
            jacobian,
        })
    }

    /// [`Mechanism::joint_jacobian`] at a pose whose IK solution `theta_rad` is known.
    fn joint_jacobian_at(
        &self,
        pose: &Pose,
        theta_rad: &[f64; 3],
    ) -> Result<Matrix3<f64>, IkError> {
        let (normals, dirs) = self.normals(theta_rad);
        let (_, jq) = self.residual_and_jacobian(&pose.as_vector(), &normals);
        // ∂f_i/∂θ_i = (s × ∂u/∂θ)·w = −(s × ... ) : ∂n/∂θ = s × (s × u) = −u⊥ = −u.
        let r = pose.rotation();
        let mut jt = Matrix3::zeros();
        for i in 0..3 {
            let w = self.o + r * self.v[i] - self.a[i];
            jt[(i, i)] = -dirs[i].dot(&w);
        }
        let inv = jt.try_inverse().ok_or(IkError::Singular {
            chain: 0,
            distance_m: 0.0,
            min_m: self.min_axis_distance_m,
        })?;
        Ok(-(inv * jq))
    }
}

/// 2-norm condition number σ_max/σ_min of a 3×3 matrix (∞ when singular).
pub fn condition_number(m: &Matrix3<f64>) -> f64 {
    let sv = m.singular_values();
    let max = sv.max();
    let min = sv.min();
    if min <= 0.0 || !min.is_finite() {
        f64::INFINITY
    } else {
        max / min
    }
}

/// The paper's closed form, eq. (6), with the constants K1, K2, K3, φ1 = φ3, derived for the
/// right leg. Uses `atan` exactly as printed (valid while the joints stay below the actuator plane,
/// which is the working range); the production IK uses atan2 so no branch is lost.
pub fn ik_paper_eq6(g: &GeometryConfig, pose: &Pose) -> [f64; 3] {
    let (sa, ca) = pose.alpha_rad.sin_cos();
    let (sb, cb) = pose.beta_rad.sin_cos();
    let (sg, cg) = pose.gamma_rad.sin_cos();
    let [xo, yo, zo] = g.hip_centre_m;
    let (r, c, h) = (g.r_m, g.c_m, g.h_m);
    let a1 = 0.5 * r - xo;
    let a2 = xo;
    let a3 = 0.5 * r + xo;
    let b1 = 3f64.sqrt() / 2.0 * r - c - yo;
    let b2 = c + yo - r;
    let c1 = h - zo;
    let k11 = ca * cg + sa * sb * sg;
    let k12 = sa * cg - ca * sb * sg;
    let k21 = ca * sg - sa * sb * cg;
    let k22 = sa * sg + ca * sb * cg;
    let k1 =
        -(yo + a1 * cb * sg + b1 * k11 - c1 * k12) / (zo - a1 * sb + b1 * sa * cb + c1 * ca * cb);
    let k2 =
        (xo - a2 * cb * cg + b2 * k21 + c1 * k22) / (zo + a2 * sb - b2 * sa * cb + c1 * ca * cb);
    let k3 =
        -(yo - a3 * cb * sg + b1 * k11 - c1 * k12) / (zo + a3 * sb + b1 * sa * cb + c1 * ca * cb);
    let phi = ((2.0 * c - 3f64.sqrt() * r) / (2.0 * h)).atan();
    [k1.atan() - phi, k2.atan(), k3.atan() - phi]
}

#[cfg(test)]
mod tests {
    use super::*;

    fn mech(leg: Leg) -> Mechanism {
        Mechanism::new(&GeometryConfig::default(), leg)
    }

    #[test]
    fn reference_is_ik_and_the_joint_jacobian_of_the_same_pose() {
        for leg in Leg::ALL {
            let m = mech(leg);
            for (a, b, g) in [(0.0, 0.0, 0.0), (20.0, -10.0, 5.0), (-15.0, 12.0, -8.0)] {
                let pose = Pose::from_deg(a, b, g);
                let q_dot = [0.3, -0.2, 0.1];
                let r = m.reference(&pose, &q_dot).unwrap();
                assert_eq!(r.ik, m.ik(&pose).unwrap());
                let jac = m.joint_jacobian(&pose).unwrap();
                assert_eq!(r.jacobian, jac);
                let thd = jac * Vector3::from(q_dot);
                assert_eq!(r.rate_rad_s, [thd[0], thd[1], thd[2]]);
            }
            assert_eq!(
                m.reference(&Pose::new(f64::NAN, 0.0, 0.0), &[0.0; 3]),
                Err(m.ik(&Pose::new(f64::NAN, 0.0, 0.0)).unwrap_err())
            );
        }
    }

    #[test]
    fn wrap_pi_maps_into_the_half_open_interval() {
        for k in -2000..=2000 {
            let x = k as f64 * 0.01;
            let y = wrap_pi(x);
            assert!(y > -PI && y <= PI, "{x} → {y}");
            let n = ((x - y) / (2.0 * PI)).round();
            assert!((x - y - n * 2.0 * PI).abs() < 1e-12);
        }
        assert_eq!(wrap_pi(PI), PI);
        assert_eq!(wrap_pi(-PI), PI);
    }

    #[test]
    fn initial_pose_gives_zero_joints() {
        for leg in [Leg::Right, Leg::Left] {
            let s = mech(leg).ik(&Pose::ZERO).unwrap();
            for i in 0..3 {
                assert!(s.theta_rad[i].abs() < 1e-15);
                assert!(s.passive_rad[i].abs() < 1e-15);
            }
        }
    }

    #[test]
    fn geometry_matches_the_paper() {
        let g = GeometryConfig::default();
        let m = mech(Leg::Right);
        let d: Vec<_> = (0..3).map(|i| m.spherical_joint(&Pose::ZERO, i)).collect();
        assert!(((d[0] - d[2]).norm() - g.r_m).abs() < 1e-12);
        assert!(((d[0] - d[1]).norm() - 0.5176 * g.r_m).abs() < 1e-4 * g.r_m);
        assert!(((d[2] - d[1]).norm() - 0.5176 * g.r_m).abs() < 1e-4 * g.r_m);
    }

    #[test]
    fn positive_flexion_rotates_chain_1_positively_about_x() {
        // Flexion lifts the strap forwards (+Y): D moves to +Y, which is a positive rotation
        // of the chain plane about +X.
        let s = mech(Leg::Right)
            .ik(&Pose::from_deg(10.0, 0.0, 0.0))
            .unwrap();
        assert!(s.theta_rad[0] > 0.0 && s.theta_rad[2] > 0.0);
        assert_eq!(s.theta_rad[1], 0.0);
    }

    #[test]
    fn pose_signs_are_right_hand_rotations() {
        let below = Vector3::new(0.0, 0.0, -1.0);
        let front = Vector3::new(0.0, 1.0, 0.0);
        let a = Pose::from_deg(10.0, 0.0, 0.0).rotation() * below;
        assert!(a.y > 0.0 && a.x.abs() < 1e-15);
        let b = Pose::from_deg(0.0, 10.0, 0.0).rotation() * below;
        assert!(b.x < 0.0 && b.y.abs() < 1e-15);
        let g = Pose::from_deg(0.0, 0.0, 10.0).rotation() * front;
        assert!(g.x < 0.0);
        // Z-Y-X order: R = Rz·Ry·Rx.
        let p = Pose::from_deg(10.0, 20.0, 30.0);
        let r = rot_z(p.gamma_rad) * rot_y(p.beta_rad) * rot_x(p.alpha_rad);
        assert!((p.rotation().matrix() - r.matrix()).amax() < 1e-15);
        assert!((r.matrix()[(2, 0)] + p.beta_rad.sin()).abs() < 1e-15); // eq. (1): R31 = −sβ
    }

    #[test]
    fn non_finite_pose_is_an_error() {
        let m = mech(Leg::Right);
        assert_eq!(
            m.ik(&Pose::new(f64::NAN, 0.0, 0.0)),
            Err(IkError::NonFinite)
        );
        assert_eq!(
            m.ik(&Pose::new(0.0, f64::INFINITY, 0.0)),
            Err(IkError::NonFinite)
        );
        assert_eq!(
            m.fk(&[f64::NAN, 0.0, 0.0], &Pose::ZERO, FkMethod::Newton),
            Err(FkError::NonFinite)
        );
    }

    #[test]
    fn unreachable_pose_is_an_error() {
        let g = GeometryConfig {
            prismatic_max_m: 0.19,
            ..Default::default()
        };
        let e = Mechanism::new(&g, Leg::Right).ik(&Pose::ZERO).unwrap_err();
        assert!(
            matches!(e, IkError::PrismaticOutOfRange { chain: 1, .. }),
            "{e:?}"
        );
        let g = GeometryConfig {
            l_m: 0.3,
            ..Default::default()
        };
        let e = Mechanism::new(&g, Leg::Right).ik(&Pose::ZERO).unwrap_err();
        assert!(matches!(e, IkError::InsideLink { chain: 1 }), "{e:?}");
        // A pose that rotates D2 onto the chain-2 axis is singular.
        let m = mech(Leg::Right);
        let bad = (0..3600)
            .map(|k| Pose::from_deg(k as f64 * 0.05, 0.0, 0.0))
            .find(|p| m.ik(p).is_err());
        assert!(bad.is_some());
    }

    #[test]
    fn fk_of_initial_pose() {
        let m = mech(Leg::Right);
        let s = m
            .fk(&[0.0; 3], &Pose::from_deg(3.0, -2.0, 1.0), FkMethod::Newton)
            .unwrap();
        assert!(s.pose.to_array().iter().all(|x| x.abs() < 1e-12), "{s:?}");
        assert!(s.condition.is_finite() && s.condition >= 1.0);
    }

    #[test]
    fn geometry_validation_names_the_field() {
        let g = GeometryConfig {
            r_m: f64::NAN,
            ..Default::default()
        };
        assert!(g
            .validate()
            .unwrap_err()
            .to_string()
            .contains("geometry.r_m"));
        let g = GeometryConfig {
            l_m: -1.0,
            ..Default::default()
        };
        assert!(g
            .validate()
            .unwrap_err()
            .to_string()
            .contains("geometry.l_m"));
        let g = GeometryConfig {
            prismatic_max_m: 0.01,
            ..Default::default()
        };
        assert!(g
            .validate()
            .unwrap_err()
            .to_string()
            .contains("prismatic_max_m"));
        assert!(GeometryConfig::default().validate().is_ok());
    }
}
