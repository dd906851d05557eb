//! An audit of what the robot daemon actually hands to its driver, from what the gate did not
//! compute: the command as it was received (its stamp, deadline and increment as the sender
//! wrote them, not the gate's capped deadline or its decoded increment) and the flange motion
//! passed to the driver (not the camera increment the gate checked). A move started after the
//! command's own deadline or `max_command_age_ms` after its own stamp is late; a command whose
//! increment as sent breaks the per-axis `[limits]`, or a flange motion beyond the envelope's
//! step bounds, is over the limit. Both counts are published in `RobotState` and must stay 0.
//!
//! It is still the robot daemon judging itself. The fault-injection tests judge the same two
//! things from outside the robot (`tests/tests/faults.rs`: the commands from their own
//! subscriber, the motion from the poses in consecutive RobotStates).

use ipc_types::PoseCommand;
use nalgebra::Isometry3;

use crate::driver::{LIMIT_SLACK, StepLimits};
use crate::envelope::Envelope;

/// Counts of moves that should never have been executed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ExecutionAudit {
    /// Started after the command's deadline or its maximum age.
    pub late: u32,
    /// Beyond the per-axis limits (as sent) or the envelope's step (as executed).
    pub over_limit: u32,
}

/// What the audit judges against: the robot's configuration, not the gate's state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AuditLimits {
    pub limits: StepLimits,
    pub max_step_translation_m: f64,
    pub max_step_rotation_rad: f64,
    pub max_command_age_ns: u64,
}

impl AuditLimits {
    pub fn new(limits: StepLimits, envelope: &Envelope, max_command_age_ns: u64) -> Self {
        Self {
            limits,
            max_step_translation_m: envelope.max_step_translation_m,
            max_step_rotation_rad: envelope.max_step_rotation_rad,
            max_command_age_ns,
        }
    }
}

impl ExecutionAudit {
    /// Records one move: `received` is the command exactly as it was read, `sent` the flange
    /// motion handed to the driver at `exec_ns` (the stamp passed to the driver).
    pub fn record(
        &mut self,
        received: &PoseCommand,
        sent: &Isometry3<f64>,
        a: &AuditLimits,
        exec_ns: u64,
    ) {
        let stamp = received.header.stamp_ns;
        if exec_ns > received.deadline_ns || exec_ns.saturating_sub(stamp) > a.max_command_age_ns {
            self.late = self.late.saturating_add(1);
        }
        let axis_ok = |v: &[f64; 3], limit: f64| {
            v.iter()
                .all(|x| x.is_finite() && x.abs() <= limit * LIMIT_SLACK)
        };
        let t = sent.translation.vector;
        let q = sent.rotation.coords;
        let sent_ok = t.iter().chain(q.iter()).all(|x| x.is_finite())
            && t.norm() <= a.max_step_translation_m * LIMIT_SLACK
            && sent.rotation.angle() <= a.max_step_rotation_rad * LIMIT_SLACK;
        if !(axis_ok(&received.translation_m, a.limits.max_translation_m)
            && axis_ok(&received.rotation_rad, a.limits.max_rotation_rad)
            && sent_ok)
        {
            self.over_limit = self.over_limit.saturating_add(1);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ipc_types::Header;
    use nalgebra::{Translation3, UnitQuaternion, Vector3};

    fn limits() -> AuditLimits {
        AuditLimits {
            limits: StepLimits {
                max_translation_m: 0.2,
                max_rotation_rad: 0.1,
            },
            max_step_translation_m: 0.2,
            max_step_rotation_rad: 0.15,
            max_command_age_ns: 1_000,
        }
    }

    fn cmd(stamp: u64, deadline: u64, t: [f64; 3], r: [f64; 3]) -> PoseCommand {
        PoseCommand {
            header: Header {
                seq: 1,
                stamp_ns: stamp,
            },
            deadline_ns: deadline,
            translation_m: t,
            rotation_rad: r,
            ..Default::default()
        }
    }

    fn motion(t: [f64; 3], angle: f64) -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::from(Vector3::from(t)),
            UnitQuaternion::from_scaled_axis(Vector3::z() * angle),
        )
    }

    #[test]
    fn late_and_oversized_moves_are_counted_from_the_command_as_sent_and_the_motion() {
        let a = limits();
        let mut audit = ExecutionAudit::default();
        let ok = cmd(100, 500, [0.1, -0.2, 0.0], [0.0, 0.0, -0.1]);
        let small = motion([0.1, 0.1, 0.0], 0.1);
        audit.record(&ok, &small, &a, 500);
        assert_eq!(audit, ExecutionAudit::default());
        // After its own deadline; after its stamp + the maximum age (a far deadline).
        audit.record(&ok, &small, &a, 501);
        audit.record(&cmd(100, u64::MAX, [0.0; 3], [0.0; 3]), &small, &a, 1_101);
        assert_eq!(audit.late, 2);
        // An axis of the command beyond [limits]; NaN; a flange motion beyond the step
        // (0.2 m per axis is 0.28 m of norm; 0.16 rad > 0.15) though the command is within.
        audit.record(&cmd(100, 500, [0.0; 3], [0.0, 0.11, 0.0]), &small, &a, 200);
        audit.record(
            &cmd(100, 500, [f64::NAN, 0.0, 0.0], [0.0; 3]),
            &small,
            &a,
            200,
        );
        audit.record(&ok, &motion([0.2, 0.2, 0.0], 0.0), &a, 200);
        audit.record(&ok, &motion([0.0; 3], 0.16), &a, 200);
        assert_eq!(
            audit,
            ExecutionAudit {
                late: 2,
                over_limit: 4
            }
        );
    }
}
