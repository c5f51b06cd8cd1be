//! The human leg's weight as a pose-dependent load on the three motors of a leg.
//!
//! # Model
//!
//! The leg (thigh + shank + foot, knee held straight by the orthosis) is one rigid body that
//! rotates with the strap about the hip centre O. Anthropometry (Winter, *Biomechanics and Motor
//! Control of Human Movement*, segment table): thigh 10.0 %, shank 4.65 %, foot 1.45 % of body
//! mass = 16.1 %; for a 70 kg, 172 cm subject that is **11.3 kg**, with the combined centre of
//! mass **0.37 m below the hip centre** in the initial pose (thigh COM 0.433 × 0.42 m, shank COM
//! 0.42 + 0.433 × 0.43 m, foot ≈ 0.88 m below the hip, mass-weighted). Defaults:
//! [`LegGravity::DEFAULT_MASS_KG`], [`LegGravity::DEFAULT_COM_M`].
//!
//! With the COM offset `c = (0, 0, −d)` from O in the initial pose and the pose rotation
//! `R(q) = Rz(γ)·Ry(β)·Rx(α)` (docs/CONVENTIONS.md), the COM height is
//! `z(q) = e_z·R(q)·c = −d·cos α·cos β` (γ turns about the vertical and does not lift the leg),
//! so the potential energy is `U(q) = −m·g·d·cos α·cos β` and the gravity load in pose space is
//!
//! ```text
//! τ_q = ∂U/∂q = m·g·d · (sin α·cos β,  cos α·sin β,  0)        (N·m per rad of α, β, γ)
//! ```
//!
//! a **load** in the plant's sense: positive τ_q,α opposes positive α (flexion lifts the leg).
//! Only the unsupported fraction `1 − support` reaches the motors; the strap / orthosis carries the
//! rest (`--leg-support`, default 0.9: the rated motor torque at the joint is only
//! Ct · 2.3 A · 100 ≈ 5.7 N·m continuous, 11.4 N·m peak, while the whole leg held at 35° flexion
//! needs m·g·d·sin 35° ≈ 23.5 N·m).
//!
//! # Mapping to the motors
//!
//! With `J = ∂θ/∂q` ([`Mechanism::joint_jacobian`]) the motor joint angles move as `δθ = J δq`.
//! Equal virtual work `τ_θ·δθ = τ_q·δq` for every δq gives `Jᵀ τ_θ = τ_q`, so
//!
//! ```text
//! τ_θ = J⁻ᵀ τ_q
//! ```
//!
//! is the joint-side load of each motor (positive opposes positive θ_i1), passed to
//! [`crate::plant::MotorPlant::step`] as `external_joint_torque_nm` unchanged. The pose comes
//! from the forward kinematics of the current (true) joint angles, warm-started from the last
//! pose; where FK or the Jacobian fails (singular pose) the last load is kept.

use crate::kinematics::{FkMethod, Mechanism, Pose};
use nalgebra::Matrix3;

/// Standard gravity, m/s².
pub const G_M_S2: f64 = 9.806_65;

/// Gravity of one leg: mass, COM distance and the supported fraction.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LegGravity {
    /// Leg mass (thigh + shank + foot), kg.
    pub mass_kg: f64,
    /// COM distance below the hip centre in the initial pose, m.
    pub com_m: f64,
    /// Fraction carried by the strap / orthosis, 0..=1.
    pub support: f64,
}

impl LegGravity {
    /// 16.1 % of a 70 kg subject.
    pub const DEFAULT_MASS_KG: f64 = 11.3;
    /// COM 0.37 m below the hip (172 cm subject).
    pub const DEFAULT_COM_M: f64 = 0.37;
    /// 90 % carried by the strap / orthosis.
    pub const DEFAULT_SUPPORT: f64 = 0.9;

    /// The documented defaults.
    pub const fn default_leg() -> Self {
        Self {
            mass_kg: Self::DEFAULT_MASS_KG,
            com_m: Self::DEFAULT_COM_M,
            support: Self::DEFAULT_SUPPORT,
        }
    }

    /// Potential energy relative to the hanging leg's COM height at the hip, J (unsupported part
    /// only): `−(1 − support)·m·g·d·cos α·cos β`.
    pub fn potential_j(&self, pose: &Pose) -> f64 {
        -self.weight_moment_nm() * pose.alpha_rad.cos() * pose.beta_rad.cos()
    }

    /// `(1 − support)·m·g·d`, N·m.
    fn weight_moment_nm(&self) -> f64 {
        (1.0 - self.support.clamp(0.0, 1.0)) * self.mass_kg * G_M_S2 * self.com_m
    }

    /// The load in pose space `τ_q = ∂U/∂q` (see the module documentation), N·m.
    pub fn pose_load_nm(&self, pose: &Pose) -> [f64; 3] {
        let k = self.weight_moment_nm();
        [
            k * pose.alpha_rad.sin() * pose.beta_rad.cos(),
            k * pose.alpha_rad.cos() * pose.beta_rad.sin(),
            0.0,
        ]
    }

    /// Joint-side load of each motor at `pose`, `τ_θ = J⁻ᵀ τ_q`; `None` at a singular pose.
    pub fn joint_loads_nm(&self, mech: &Mechanism, pose: &Pose) -> Option<[f64; 3]> {
        let jac = mech.joint_jacobian(pose).ok()?;
        self.joint_loads_with_jacobian_nm(&jac, pose)
    }

    /// [`LegGravity::joint_loads_nm`] with the Jacobian `J = ∂θ/∂q` at `pose` already known (the
    /// daemon's cycle has it from the reference velocity). No allocation.
    pub fn joint_loads_with_jacobian_nm(
        &self,
        jac: &Matrix3<f64>,
        pose: &Pose,
    ) -> Option<[f64; 3]> {
        let inv_t = jac.transpose().try_inverse()?;
        let tq = self.pose_load_nm(pose);
        let t = inv_t * nalgebra::Vector3::new(tq[0], tq[1], tq[2]);
        t.iter().all(|v| v.is_finite()).then(|| [t[0], t[1], t[2]])
    }
}

/// The daemon's gravity model (`[gravity]` in the configuration): when `feedforward` is on, the
/// leg's gravity load at the reference pose, through `J⁻ᵀ`, is part of the model feed-forward
/// (docs/CONTROL.md). Off by default: the strap's support and the patient's mass are set per
/// patient.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GravityConfig {
    /// Add the gravity load to the feed-forward.
    pub feedforward: bool,
    /// Leg mass (thigh + shank + foot), kg.
    pub leg_mass_kg: f64,
    /// COM distance below the hip centre in the initial pose, m.
    pub leg_com_m: f64,
    /// Fraction carried by the strap / orthosis, 0..=1.
    pub leg_support: f64,
}

impl Default for GravityConfig {
    fn default() -> Self {
        Self {
            feedforward: false,
            leg_mass_kg: LegGravity::DEFAULT_MASS_KG,
            leg_com_m: LegGravity::DEFAULT_COM_M,
            leg_support: LegGravity::DEFAULT_SUPPORT,
        }
    }
}

impl GravityConfig {
    /// The model, `None` when the feed-forward is off.
    pub fn model(&self) -> Option<LegGravity> {
        self.feedforward.then_some(LegGravity {
            mass_kg: self.leg_mass_kg,
            com_m: self.leg_com_m,
            support: self.leg_support,
        })
    }

    /// Every value finite and in range; the error names the key.
    pub fn validate(&self) -> Result<(), String> {
        for (key, v, lo, hi) in [
            ("gravity.leg_mass_kg", self.leg_mass_kg, 0.0, 100.0),
            ("gravity.leg_com_m", self.leg_com_m, 0.0, 1.5),
            ("gravity.leg_support", self.leg_support, 0.0, 1.0),
        ] {
            if !(v.is_finite() && v >= lo && v <= hi) {
                return Err(format!("{key} must be in [{lo}, {hi}] (got {v})"));
            }
        }
        Ok(())
    }
}

/// Gravity of one leg tracked over time: FK warm start and the last good load.
#[derive(Debug, Clone)]
pub struct LegLoad {
    mech: Mechanism,
    gravity: LegGravity,
    method: FkMethod,
    pose: Pose,
    loads_nm: [f64; 3],
    /// FK or Jacobian failures (the last load was kept).
    pub failures: u64,
}

impl LegLoad {
    /// Load model of the leg `mech`, starting at the initial pose.
    pub fn new(mech: Mechanism, gravity: LegGravity, method: FkMethod) -> Self {
        Self {
            mech,
            gravity,
            method,
            pose: Pose::ZERO,
            loads_nm: [0.0; 3],
            failures: 0,
        }
    }

    /// Loads at the true joint angles `theta_rad` (FK warm-started from the last pose).
    pub fn update(&mut self, theta_rad: &[f64; 3]) -> [f64; 3] {
        let solved = self
            .mech
            .fk(theta_rad, &self.pose, self.method)
            .or_else(|_| self.mech.fk(theta_rad, &Pose::ZERO, self.method));
        match solved {
            Ok(s) => {
                self.pose = s.pose;
                match self.gravity.joint_loads_nm(&self.mech, &s.pose) {
                    Some(l) => self.loads_nm = l,
                    None => self.failures += 1,
                }
            }
            Err(_) => self.failures += 1,
        }
        self.loads_nm
    }

    /// The pose of the last update.
    pub fn pose(&self) -> Pose {
        self.pose
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Config;
    use crate::kinematics::Leg;

    fn mech() -> Mechanism {
        Mechanism::new(&Config::default().geometry, Leg::Right)
    }

    #[test]
    fn pose_load_is_the_gradient_of_the_potential() {
        let g = LegGravity::default_leg();
        for &(a, b, c) in &[
            (0.2, 0.0, 0.0),
            (-0.3, 0.1, 0.2),
            (0.1, -0.25, -0.1),
            (0.0, 0.0, 0.0),
        ] {
            let p = Pose::new(a, b, c);
            let t = g.pose_load_nm(&p);
            let h = 1e-6;
            for k in 0..3 {
                let mut q = p.to_array();
                q[k] += h;
                let up = g.potential_j(&Pose::new(q[0], q[1], q[2]));
                q[k] -= 2.0 * h;
                let down = g.potential_j(&Pose::new(q[0], q[1], q[2]));
                assert!((t[k] - (up - down) / (2.0 * h)).abs() < 1e-6, "{k}: {t:?}");
            }
        }
    }

    #[test]
    fn potential_matches_the_rotated_com() {
        // U = m g z(q) with z from the core's rotation matrix R = Rz Ry Rx.
        let g = LegGravity {
            support: 0.0,
            ..LegGravity::default_leg()
        };
        for &(a, b, c) in &[(0.3, 0.2, -0.4), (-0.5, 0.1, 0.9)] {
            let p = Pose::new(a, b, c);
            let z = (p.rotation() * nalgebra::Vector3::new(0.0, 0.0, -g.com_m)).z;
            assert!((g.potential_j(&p) - g.mass_kg * G_M_S2 * z).abs() < 1e-9);
        }
    }

    #[test]
    fn hanging_leg_is_unloaded_and_flexion_is_opposed() {
        let g = LegGravity::default_leg();
        let m = mech();
        let zero = g.joint_loads_nm(&m, &Pose::ZERO).unwrap();
        assert!(zero.iter().all(|t| t.abs() < 1e-12), "{zero:?}");
        // 20° flexion: 1.13 kg·g·0.37 m·sin 20° ≈ 1.40 N·m in pose space, shared by motors 1 and
        // 3 (pure flexion moves θ11 = θ31, θ21 = 0), each a positive load (opposes flexion, and
        // flexion is positive θ11, θ31).
        let p = Pose::from_deg(20.0, 0.0, 0.0);
        let tq = g.pose_load_nm(&p);
        assert!((tq[0] - 0.1 * 11.3 * G_M_S2 * 0.37 * 20f64.to_radians().sin()).abs() < 1e-9);
        let t = g.joint_loads_nm(&m, &p).unwrap();
        assert!(t[0] > 0.0 && t[2] > 0.0, "{t:?}");
        assert!((t[0] - t[2]).abs() < 1e-9 * t[0].abs().max(1.0), "{t:?}");
        // Virtual work: τ_θ·(J δq) = τ_q·δq.
        let jac = m.joint_jacobian(&p).unwrap();
        let dq = nalgebra::Vector3::new(1e-3, -2e-3, 0.5e-3);
        let dth = jac * dq;
        let w_theta: f64 = (0..3).map(|i| t[i] * dth[i]).sum();
        let w_q: f64 = (0..3).map(|i| tq[i] * dq[i]).sum();
        assert!((w_theta - w_q).abs() < 1e-12, "{w_theta} {w_q}");
        // Fully supported: no load.
        let none = LegGravity { support: 1.0, ..g };
        assert!(none
            .joint_loads_nm(&m, &p)
            .unwrap()
            .iter()
            .all(|t| t.abs() < 1e-12));
    }

    #[test]
    fn leg_load_follows_fk_of_the_joint_angles() {
        let m = mech();
        let p = Pose::from_deg(15.0, 5.0, 0.0);
        let theta = m.ik(&p).unwrap().theta_rad;
        let mut l = LegLoad::new(m, LegGravity::default_leg(), FkMethod::Newton);
        let loads = l.update(&theta);
        let expected = LegGravity::default_leg().joint_loads_nm(&m, &p).unwrap();
        for k in 0..3 {
            assert!(
                (loads[k] - expected[k]).abs() < 1e-6,
                "{loads:?} {expected:?}"
            );
        }
        assert!((l.pose().alpha_rad - p.alpha_rad).abs() < 1e-9);
        assert_eq!(l.failures, 0);
    }
}
