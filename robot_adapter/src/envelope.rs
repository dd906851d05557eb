//! The robot's own safety envelope (`[safety]` in robot.toml), judged on the flange motion the
//! robot actually sends: the end-effector increment after eq 16, not the camera increment the
//! controller computed (which the hand-eye offset turns into a larger flange motion when it
//! rotates), and the pose that motion leads to in the robot's base frame.
//!
//! A move beyond any bound is refused whole, never clamped (a clamp would change the
//! direction the vision loop asked for), and counted in `RobotState.rejected_envelope`.

use nalgebra::{Isometry3, Vector3};

use crate::driver::LIMIT_SLACK;

/// How long the driver takes for a motion, so a step's speed can be judged before it is sent.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum MotionTiming {
    /// Every motion takes the same time (the sim driver's `motion_time_ms`).
    Fixed { ns: u64 },
    /// The translation and the rotation each at their configured speed; the slower one sets
    /// the time (the HSES driver's `translation_speed_mm_s`, `rotation_speed_deg_s`).
    Speeds {
        translation_m_s: f64,
        rotation_rad_s: f64,
    },
}

impl MotionTiming {
    /// The duration of `motion` (ns, at least 1).
    pub fn duration_ns(&self, motion: &Isometry3<f64>) -> u64 {
        match *self {
            Self::Fixed { ns } => ns.max(1),
            Self::Speeds {
                translation_m_s,
                rotation_rad_s,
            } => {
                let t = motion.translation.vector.norm() / translation_m_s;
                let r = motion.rotation.angle() / rotation_rad_s;
                // Rounded up: a step at exactly the configured speed is not judged faster.
                ((t.max(r) * 1e9).ceil() as u64).max(1)
            }
        }
    }
}

/// The bounds, in SI units (validated by `crate::config`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Envelope {
    /// Largest flange translation of one step (Euclidean norm, m).
    pub max_step_translation_m: f64,
    /// Largest flange rotation of one step (angle of the rotation, rad).
    pub max_step_rotation_rad: f64,
    /// The box, in the base frame, the flange position must stay in (m).
    pub workspace_min_m: Vector3<f64>,
    pub workspace_max_m: Vector3<f64>,
    /// Largest distance of the flange position from where it was when the session started (m).
    pub max_distance_from_start_m: f64,
    /// Largest Cartesian speed of the flange (m/s): step translation / its duration.
    pub max_speed_m_s: f64,
    pub timing: MotionTiming,
}

/// Which bound a move breaks, with the numbers (for the log).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Breach {
    /// Not a finite rigid motion.
    NonFinite,
    Step {
        translation_m: f64,
        rotation_rad: f64,
    },
    Workspace {
        position_m: [f64; 3],
    },
    Distance {
        distance_m: f64,
    },
    Speed {
        speed_m_s: f64,
    },
}

impl Breach {
    pub fn name(&self) -> &'static str {
        match self {
            Self::NonFinite => "non-finite flange motion",
            Self::Step { .. } => "flange step beyond safety.max_step_*",
            Self::Workspace { .. } => "target outside safety.workspace_*_mm",
            Self::Distance { .. } => "target beyond safety.max_distance_from_start_mm",
            Self::Speed { .. } => "speed beyond safety.max_speed_mm_s",
        }
    }
}

impl Envelope {
    /// Judges the flange `motion` (in the current flange frame) from the flange pose `current`
    /// in the base frame, for a session that started at `start`.
    pub fn check(
        &self,
        current: &Isometry3<f64>,
        motion: &Isometry3<f64>,
        start: &Isometry3<f64>,
    ) -> Result<(), Breach> {
        let t = motion.translation.vector;
        let q = motion.rotation.coords;
        if !(t.iter().chain(q.iter()).all(|v| v.is_finite())) {
            return Err(Breach::NonFinite);
        }
        let translation_m = t.norm();
        let rotation_rad = motion.rotation.angle();
        if translation_m > self.max_step_translation_m * LIMIT_SLACK
            || rotation_rad > self.max_step_rotation_rad * LIMIT_SLACK
        {
            return Err(Breach::Step {
                translation_m,
                rotation_rad,
            });
        }
        let target = (current * motion).translation.vector;
        let inside = (0..3)
            .all(|i| target[i] >= self.workspace_min_m[i] && target[i] <= self.workspace_max_m[i]);
        if !inside {
            return Err(Breach::Workspace {
                position_m: [target.x, target.y, target.z],
            });
        }
        let distance_m = (target - start.translation.vector).norm();
        if distance_m > self.max_distance_from_start_m {
            return Err(Breach::Distance { distance_m });
        }
        let speed_m_s = translation_m / (self.timing.duration_ns(motion) as f64 * 1e-9);
        // ns rounding of the duration: a relative 1e-6 is far below any physical margin.
        if speed_m_s > self.max_speed_m_s * (1.0 + 1e-6) {
            return Err(Breach::Speed { speed_m_s });
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion};

    fn envelope() -> Envelope {
        Envelope {
            max_step_translation_m: 0.2,
            max_step_rotation_rad: 10f64.to_radians(),
            workspace_min_m: Vector3::new(0.2, -0.6, 0.2),
            workspace_max_m: Vector3::new(1.2, 0.6, 1.4),
            max_distance_from_start_m: 0.7,
            max_speed_m_s: 3.0,
            timing: MotionTiming::Fixed { ns: 100_000_000 },
        }
    }

    fn at(x: f64, y: f64, z: f64) -> Isometry3<f64> {
        Isometry3::from_parts(Translation3::new(x, y, z), UnitQuaternion::identity())
    }

    fn step(t: [f64; 3], axis_angle: [f64; 3]) -> Isometry3<f64> {
        Isometry3::new(Vector3::from(t), Vector3::from(axis_angle))
    }

    #[test]
    fn each_bound_refuses_what_is_beyond_it_and_passes_what_is_within() {
        let e = envelope();
        let here = at(0.7, 0.0, 0.9);
        assert_eq!(
            e.check(&here, &step([0.1, 0.1, 0.1], [0.0; 3]), &here),
            Ok(())
        );
        // 0.2 m per axis is 0.35 m of flange motion: beyond the 0.2 m step.
        assert!(matches!(
            e.check(&here, &step([0.2, 0.2, 0.2], [0.0; 3]), &here),
            Err(Breach::Step { translation_m, .. }) if (translation_m - 0.3464).abs() < 1e-3
        ));
        // 5° about each axis is 8.7° about one: within 10°; 7° about each is 12°: beyond.
        let r5 = 5f64.to_radians();
        assert_eq!(e.check(&here, &step([0.0; 3], [r5, r5, r5]), &here), Ok(()));
        let r7 = 7f64.to_radians();
        assert!(matches!(
            e.check(&here, &step([0.0; 3], [r7, r7, r7]), &here),
            Err(Breach::Step { .. })
        ));
        let near_wall = at(1.15, 0.0, 0.9);
        assert!(matches!(
            e.check(&near_wall, &step([0.1, 0.0, 0.0], [0.0; 3]), &near_wall),
            Err(Breach::Workspace { .. })
        ));
        // Within the box but 0.75 m from where the session started.
        let start = at(0.3, 0.0, 0.9);
        let far = at(0.95, 0.0, 0.9);
        assert!(matches!(
            e.check(&far, &step([0.1, 0.0, 0.0], [0.0; 3]), &start),
            Err(Breach::Distance { .. })
        ));
        // 0.2 m in 50 ms is 4 m/s.
        let fast = Envelope {
            timing: MotionTiming::Fixed { ns: 50_000_000 },
            ..e
        };
        assert!(matches!(
            fast.check(&here, &step([0.2, 0.0, 0.0], [0.0; 3]), &here),
            Err(Breach::Speed { .. })
        ));
        let nan = Isometry3::from_parts(
            Translation3::new(f64::NAN, 0.0, 0.0),
            UnitQuaternion::identity(),
        );
        assert_eq!(e.check(&here, &nan, &here), Err(Breach::NonFinite));
    }

    #[test]
    fn the_workspace_is_judged_on_the_target_in_the_base_frame() {
        let e = envelope();
        // The flange's x axis points along the base's −x: a +x flange step moves the flange
        // towards the base's lower x bound.
        let turned = Isometry3::from_parts(
            Translation3::new(0.25, 0.0, 0.9),
            UnitQuaternion::from_euler_angles(0.0, 0.0, std::f64::consts::PI),
        );
        assert!(matches!(
            e.check(&turned, &step([0.1, 0.0, 0.0], [0.0; 3]), &turned),
            Err(Breach::Workspace { position_m }) if (position_m[0] - 0.15).abs() < 1e-9
        ));
        assert_eq!(
            e.check(&turned, &step([-0.1, 0.0, 0.0], [0.0; 3]), &turned),
            Ok(())
        );
    }

    #[test]
    fn speeds_timing_takes_the_slower_of_translation_and_rotation() {
        let t = MotionTiming::Speeds {
            translation_m_s: 0.1,
            rotation_rad_s: 30f64.to_radians(),
        };
        // 50 mm at 100 mm/s: 0.5 s; 30° at 30°/s: 1 s.
        assert_eq!(
            t.duration_ns(&step([0.05, 0.0, 0.0], [0.0; 3])),
            500_000_000
        );
        let both = step([0.05, 0.0, 0.0], [0.0, 0.0, 30f64.to_radians()]);
        assert!((t.duration_ns(&both) as f64 - 1e9).abs() < 1e3);
    }
}
