//! The `--summary` file (docs/DAEMONS.md, "`--summary` JSON"), written by `vs-controller run`
//! on exit. Readers (`cargo xtask demo`) parse it with these same types.

use serde::{Deserialize, Serialize};
use servo::{LawKind, TranslationTerm};

use crate::machine::{Counts, Machine, Row};

/// What one run did.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    pub law: LawKind,
    pub translation_term: TranslationTerm,
    /// `"step"` or `"stream"`.
    pub mode: String,
    pub converged: bool,
    /// [`ipc_types::ControllerState::name`] at exit.
    pub final_state: String,
    pub steps: u64,
    pub final_error: f64,
    pub threshold: f64,
    /// One row per commanded step (the probe and holds are not rows).
    pub rows: Vec<Row>,
    pub messages: Counts,
    pub violations: Violations,
    pub rejected_frames: Rejected,
}

/// Limit violations and holds, as counted in `ControllerStatus`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Violations {
    pub monitor: u32,
    pub compute_budget: u32,
    pub cycle_time: u32,
    pub frame_age: u32,
    pub law_errors: u32,
    pub holds: u32,
    /// Stream-mode steps turned into a hold because the newest RobotState was older than
    /// `timing.max_robot_state_age_ms` (ControllerStatus `robot_state_age_holds`; each such
    /// hold is in `holds`).
    #[serde(default)]
    pub robot_state_age: u32,
}

/// Rejected frames by reason, as counted in `ControllerStatus`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Rejected {
    pub non_finite: u32,
    pub too_few_points: u32,
    pub sequence: u32,
    pub stamp: u32,
    pub malformed: u32,
    pub duplicate: u32,
    pub out_of_range: u32,
}

impl Summary {
    /// The summary of the machine's run so far.
    pub fn of(m: &Machine) -> Self {
        let s = m.settings();
        let st = m.status_snapshot();
        Self {
            law: s.servo.law.kind,
            translation_term: s.servo.law.translation_term,
            mode: match s.mode {
                ipc_types::ServoMode::Step => "step",
                ipc_types::ServoMode::Stream => "stream",
            }
            .into(),
            converged: m.converged(),
            final_state: m.state().name().into(),
            steps: st.step,
            final_error: st.feature_error,
            threshold: s.servo.convergence.threshold,
            rows: m.rows().to_vec(),
            messages: m.counts,
            violations: Violations {
                monitor: st.monitor_violations,
                compute_budget: st.deadline_misses,
                cycle_time: st.period_misses,
                frame_age: st.frame_age_violations,
                law_errors: st.law_errors,
                holds: st.holds,
                robot_state_age: m.robot_state_age_violations(),
            },
            rejected_frames: Rejected {
                non_finite: st.rejected_non_finite,
                too_few_points: st.rejected_too_few_points,
                sequence: st.rejected_sequence,
                stamp: st.rejected_stamp,
                malformed: st.rejected_malformed,
                duplicate: st.rejected_duplicate,
                out_of_range: st.rejected_out_of_range,
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use std::path::Path;

    use super::*;
    use crate::config::{ControllerConfig, validate};
    use crate::machine::StepPhase;

    #[test]
    fn the_summary_reads_back_as_written() {
        let c: ControllerConfig =
            toml::from_str("mode = \"stream\"\n[law]\nkind = \"rotational-compensation\"").unwrap();
        let m = Machine::new(validate(Path::new("t.toml"), &c).unwrap(), 1).unwrap();
        let mut s = Summary::of(&m);
        assert_eq!(s.law, LawKind::RotationalCompensation);
        assert_eq!(
            (s.mode.as_str(), s.final_state.as_str()),
            ("stream", "Idle")
        );
        s.rows.push(Row {
            step: 1,
            frame_seq: 6,
            command_seq: 2,
            error: 0.26,
            translation_m: [-0.02, 0.04, 0.05],
            rotation_rad: [0.02, 0.007, -0.087],
            k: 5.6,
            lambda: 0.1,
            limited: true,
            features_in_view: 4,
            mean_depth_m: 1.0,
            compute_us: 555.9,
            phase: StepPhase::Fine,
        });
        let json = serde_json::to_string_pretty(&s).unwrap();
        let v: serde_json::Value = serde_json::from_str(&json).unwrap();
        // The documented form (docs/DAEMONS.md): names in kebab-case, a count of points.
        assert_eq!(v["law"], "rotational-compensation");
        assert_eq!(v["translation_term"], "full");
        assert_eq!(v["rows"][0]["features_in_view"], 4);
        assert_eq!(v["rows"][0]["phase"], "fine");
        assert_eq!(serde_json::from_str::<Summary>(&json).unwrap(), s);
        // A summary written before `violations.robot_state_age` existed still reads.
        let mut old = v.clone();
        old["violations"]
            .as_object_mut()
            .unwrap()
            .remove("robot_state_age");
        let old: Summary = serde_json::from_value(old).unwrap();
        assert_eq!(old.violations.robot_state_age, 0);
    }
}
