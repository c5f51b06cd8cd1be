//! Unit helpers. Units live in names: `_rad`, `_deg`, `_s`, `_ns`, `_v`, `_a`.

/// Degrees to radians.
#[inline]
pub fn deg_to_rad(deg: f64) -> f64 {
    deg.to_radians()
}

/// Radians to degrees.
#[inline]
pub fn rad_to_deg(rad: f64) -> f64 {
    rad.to_degrees()
}

/// Revolutions per minute to radians per second.
#[inline]
pub fn rpm_to_rad_s(rpm: f64) -> f64 {
    rpm * core::f64::consts::TAU / 60.0
}

/// Radians per second to revolutions per minute.
#[inline]
pub fn rad_s_to_rpm(rad_s: f64) -> f64 {
    rad_s * 60.0 / core::f64::consts::TAU
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn rpm_round_trip() {
        assert!((rpm_to_rad_s(60.0) - core::f64::consts::TAU).abs() < 1e-12);
        assert!((rad_s_to_rpm(rpm_to_rad_s(1234.5)) - 1234.5).abs() < 1e-9);
        assert!((rad_to_deg(deg_to_rad(30.0)) - 30.0).abs() < 1e-12);
    }
}
