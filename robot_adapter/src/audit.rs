//! An audit of what the robot daemon actually hands to its driver, independent of the
//! [`CommandGate`](crate::driver::CommandGate): a move started after its deadline, or beyond the
//! per-step limits, is counted. Both counts are published in `RobotState` and must stay 0; the
//! fault-injection tests assert it while processes are stopped and killed at random.

use servo::pose::Increment;

use crate::driver::StepLimits;

/// Counts of moves that should never have been executed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ExecutionAudit {
    /// Started after the command's deadline.
    pub late: u32,
    /// An axis of the camera increment beyond the limits.
    pub over_limit: u32,
}

impl ExecutionAudit {
    /// Records one move handed to the driver at `exec_ns` (the stamp passed to the driver).
    pub fn record(&mut self, inc: &Increment, limits: &StepLimits, deadline_ns: u64, exec_ns: u64) {
        if exec_ns > deadline_ns {
            self.late = self.late.saturating_add(1);
        }
        // The same relative slack as the gate: a command scaled exactly to the limit is fine.
        let slack = 1.0 + 1e-9;
        let t = inc.translation.amax();
        let r = inc.rotation.amax();
        // amax skips NaN, so a non-finite increment is checked separately.
        let within = t <= limits.max_translation_m * slack && r <= limits.max_rotation_rad * slack;
        if !(inc.is_finite() && within) {
            self.over_limit = self.over_limit.saturating_add(1);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    #[test]
    fn late_and_oversized_moves_are_counted() {
        let limits = StepLimits {
            max_translation_m: 0.2,
            max_rotation_rad: 0.1,
        };
        let mut a = ExecutionAudit::default();
        let ok = Increment::new(Vector3::new(0.1, -0.2, 0.0), Vector3::new(0.0, 0.0, -0.1));
        a.record(&ok, &limits, 100, 100);
        assert_eq!(a, ExecutionAudit::default());
        a.record(&ok, &limits, 100, 101);
        assert_eq!(a.late, 1);
        let big = Increment::new(Vector3::new(0.0, 0.0, 0.0), Vector3::new(0.0, 0.11, 0.0));
        a.record(&big, &limits, 100, 50);
        let nan = Increment::new(Vector3::new(f64::NAN, 0.0, 0.0), Vector3::zeros());
        a.record(&nan, &limits, 100, 50);
        assert_eq!(
            a,
            ExecutionAudit {
                late: 1,
                over_limit: 2
            }
        );
    }
}
