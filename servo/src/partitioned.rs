//! Partitioned IBVS (Corke & Hutchinson, "A New Partitioned Approach to Image-Based Visual
//! Servo Control", IEEE T-RA 17(4), 2001): the two degrees of freedom along and about the
//! optical axis from global features of the pattern, the other four from IBVS.
//!
//! - `ω_z` from the pattern's in-plane angle (§ IV-A): the angle `α` that turns the desired
//!   pattern onto the current one about their centroids. The paper takes the angle of one
//!   segment between two points; here the least-squares angle of all points (2-D Procrustes,
//!   `α = atan2(Σ d_i × c_i, Σ d_i · c_i)` over centred points) — the same quantity, less
//!   noisy, and defined over the whole `(−π, π]`. Image points turn by `−ω_z`, so `ω_z = λ α`.
//! - `v_z` from the square root of the pattern's area `σ` (§ IV-B): `σ ∝ 1/Z`, so
//!   `v_z = λ Z̄ ln(σ*/σ)` (the paper's `γ ln(σ*/σ)` with the gain made metric by the mean
//!   depth `Z̄`).
//! - `(v_x, v_y, ω_x, ω_y) = −L_xy⁺ (λ e + L_z (v_z, ω_z))` (eq 12) with the current
//!   interaction matrix (eq 5 of the paper).

use nalgebra::{Vector2, Vector3};

use crate::error::ServoError;
use crate::features::{Depths, Features};
use crate::interaction::Interaction;
use crate::law::{LawInput, UnitCommand};
use crate::pose::Increment;

/// The angle (rad, in `(−π, π]`) that turns `desired` onto `current` about their centroids.
pub fn in_plane_angle(current: &Features, desired: &Features) -> f64 {
    let (cc, cd) = (centroid(current), centroid(desired));
    let (mut cross, mut dot) = (0.0, 0.0);
    for (c, d) in current.points().iter().zip(desired.points()) {
        let (c, d) = (c - cc, d - cd);
        cross += d.x * c.y - d.y * c.x;
        dot += d.x * c.x + d.y * c.y;
    }
    cross.atan2(dot)
}

/// The polygon's area (shoelace, points in their order: the pattern's outline).
pub fn area(f: &Features) -> f64 {
    let p = f.points();
    let n = p.len();
    let twice: f64 = (0..n)
        .map(|i| {
            let (a, b) = (p[i], p[(i + 1) % n]);
            a.x * b.y - b.x * a.y
        })
        .sum();
    0.5 * twice.abs()
}

fn centroid(f: &Features) -> Vector2<f64> {
    f.points().iter().fold(Vector2::zeros(), |a, p| a + p) / f.len() as f64
}

fn mean(d: &Depths) -> f64 {
    d.as_slice().iter().sum::<f64>() / d.len() as f64
}

/// The partitioned command for λ = 1, with the current interaction matrix.
pub fn unit_command(input: &LawInput<'_>, max_condition: f64) -> Result<UnitCommand, ServoError> {
    let (s, sd) = (area(input.features), area(input.desired));
    if !(s > 0.0 && sd > 0.0) {
        return Err(ServoError::RankDeficient {
            which: "partitioned (zero pattern area)",
        });
    }
    let w_z = in_plane_angle(input.features, input.desired);
    let v_z = mean(input.depths) * (sd.sqrt() / s.sqrt()).ln();
    let l = Interaction::new(input.features, input.depths);
    let normal = l.normal(&input.error());
    let xy = normal.solve_xy(&Vector2::new(v_z, w_z), max_condition)?;
    UnitCommand::checked(
        Increment::new(
            Vector3::new(-xy.x[0], -xy.x[1], v_z),
            Vector3::new(-xy.x[2], -xy.x[3], w_z),
        ),
        xy.condition,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rect() -> Features {
        Features::from_slice(&[[-0.2, -0.1], [0.2, -0.1], [0.2, 0.1], [-0.2, 0.1]]).unwrap()
    }

    fn turned(f: &Features, a: f64, scale: f64) -> Features {
        let (s, c) = a.sin_cos();
        Features::from_iter_checked(
            "turned",
            f.points()
                .iter()
                .map(|p| Vector2::new(c * p.x - s * p.y, s * p.x + c * p.y) * scale),
        )
        .unwrap()
    }

    #[test]
    fn angle_and_area_of_known_patterns() {
        let d = rect();
        for a in [0.3, -2.0, 3.0, std::f64::consts::PI] {
            let got = in_plane_angle(&turned(&d, a, 1.0), &d);
            // The same angle modulo 2π (π and −π are one).
            let diff = (got - a).sin().abs() + (1.0 - (got - a).cos());
            assert!(diff < 1e-12, "{a}: {got}");
        }
        assert!((area(&d) - 0.08).abs() < 1e-15);
        assert!((area(&turned(&d, 1.0, 2.0)) - 0.32).abs() < 1e-12);
    }

    /// A pattern seen turned by α and at twice the depth (half the size): ω_z = α exactly and
    /// v_z = Z ln 2 forward, whatever the IBVS part does.
    #[test]
    fn the_z_axis_commands_come_from_angle_and_area() {
        let d = rect();
        let f = turned(&d, 2.5, 0.5);
        let z = Depths::constant("depths", 4, 1.2).unwrap();
        let command = |features: &Features| {
            let input = LawInput {
                features,
                desired: &d,
                depths: &z,
                desired_depths: None,
            };
            unit_command(&input, 1e6).unwrap().per_unit_gain
        };
        let u = command(&f);
        assert!((u.rotation.z - 2.5).abs() < 1e-12, "{u:?}");
        assert!((u.translation.z - 1.2 * 2f64.ln()).abs() < 1e-12, "{u:?}");
        // At the desired view: nothing to do.
        let u = command(&d);
        assert!(u.translation.norm() < 1e-12 && u.rotation.norm() < 1e-12);
    }
}
