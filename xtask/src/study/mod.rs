//! `cargo xtask study`: the paper's experiment in simulation, a Monte-Carlo comparison of the
//! laws, and user scenario files. Writes `results/` (see docs/STUDY.md).

mod montecarlo;
mod paper;
mod plot;
mod report;
mod scenario;

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use nalgebra::{Isometry3, Vector3};
use servo::convergence::{Convergence, FinePhase};
use servo::fov::FovGuard;
use servo::handeye::HandEye;
use servo::monitor::Monitor;
use servo::{InteractionChoice, Law, LawKind, ServoConfig, TranslationTerm};

#[derive(clap::Args)]
pub struct StudyArgs {
    /// Run the scenarios of this JSON file instead of the study.
    #[arg(long, value_name = "FILE.json")]
    pub scenarios: Option<PathBuf>,
    /// Output folder (default: results/ at the workspace root).
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
    /// Random initial poses per Monte-Carlo case.
    #[arg(long, default_value_t = 100)]
    pub runs: usize,
    /// Only the paper's experiment (no Monte-Carlo suite).
    #[arg(long)]
    pub paper_only: bool,
    /// Skip the PNG figures.
    #[arg(long)]
    pub no_figures: bool,
}

pub fn run(args: &StudyArgs) -> Result<()> {
    // The figures' font, and the same start on a fresh machine as every other command.
    crate::system::ensure_packages()?;
    let out = args
        .out
        .clone()
        .unwrap_or_else(|| crate::root().join("results"));
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    if let Some(file) = &args.scenarios {
        return scenario::run_file(file, &out);
    }
    let t0 = Instant::now();
    let paper = paper::run(&out, !args.no_figures)?;
    let mc = if args.paper_only {
        None
    } else {
        Some(montecarlo::run(args.runs)?)
    };
    let elapsed = t0.elapsed().as_secs_f64();
    if let Some(mc) = &mc {
        write_json(&out.join("study.json"), &montecarlo::to_json(mc))?;
    }
    let md = report::markdown(&paper, mc.as_ref(), elapsed);
    let path = out.join("study.md");
    std::fs::write(&path, md).with_context(|| format!("writing {}", path.display()))?;
    eprintln!("study written to {} in {elapsed:.1} s", out.display());
    Ok(())
}

pub(crate) fn write_json(path: &Path, v: &impl serde::Serialize) -> Result<()> {
    let text = serde_json::to_string_pretty(v)? + "\n";
    std::fs::write(path, text).with_context(|| format!("writing {}", path.display()))
}

/// A law variant of the study: law, monitor on/off, the issue-15 loop on/off.
#[derive(Debug, Clone, Copy)]
pub struct Variant {
    /// Stable identifier used in files, e.g. `traditional+monitor/current`.
    pub id: &'static str,
    pub law: LawKind,
    pub term: TranslationTerm,
    pub monitor: bool,
    /// The predictive field-of-view guard (paper camera, 20 px margin) and the fine phase
    /// (`law.fine_threshold_px` 0.5 px RMS): the loop the daemon ships.
    pub guarded: bool,
}

/// The four laws compared (each then with three interaction matrices in the Monte-Carlo suite).
pub const VARIANTS: [Variant; 4] = [
    Variant {
        id: "traditional",
        law: LawKind::Traditional,
        term: TranslationTerm::Full,
        monitor: false,
        guarded: false,
    },
    Variant {
        id: "traditional+monitor",
        law: LawKind::Traditional,
        term: TranslationTerm::Full,
        monitor: true,
        guarded: false,
    },
    Variant {
        id: "rc-full",
        law: LawKind::RotationalCompensation,
        term: TranslationTerm::Full,
        monitor: true,
        guarded: false,
    },
    Variant {
        id: "rc-translation-only",
        law: LawKind::RotationalCompensation,
        term: TranslationTerm::TranslationOnly,
        monitor: true,
        guarded: false,
    },
];

/// The laws of issue 15, each with the monitor, the field-of-view guard and the fine phase
/// (the current interaction matrix where a law has one); the classical law in the same loop,
/// to separate what the law does from what the loop does.
pub const GUARDED_VARIANTS: [Variant; 3] = [
    Variant {
        id: "two-half-d",
        law: LawKind::TwoHalfD,
        term: TranslationTerm::Full,
        monitor: true,
        guarded: true,
    },
    Variant {
        id: "partitioned",
        law: LawKind::Partitioned,
        term: TranslationTerm::Full,
        monitor: true,
        guarded: true,
    },
    Variant {
        id: "traditional+guard",
        law: LawKind::Traditional,
        term: TranslationTerm::Full,
        monitor: true,
        guarded: true,
    },
];

/// Every variant: the classical ones, then the guarded ones.
pub fn all_variants() -> impl Iterator<Item = Variant> {
    VARIANTS.into_iter().chain(GUARDED_VARIANTS)
}

/// The fine phase's gain in the guarded loop (and the daemon's default).
pub fn fine_phase() -> FinePhase {
    FinePhase::from_px(
        servo::convergence::DEFAULT_FINE_THRESHOLD_PX,
        servo::camera::Intrinsics::PAPER.pixel_in_normalized(),
    )
}

pub const INTERACTIONS: [InteractionChoice; 3] = [
    InteractionChoice::Current,
    InteractionChoice::Desired,
    InteractionChoice::Mean,
];

impl Variant {
    /// The servo configuration with the paper's gain, threshold and limits.
    pub fn servo(&self, interaction: InteractionChoice) -> ServoConfig {
        ServoConfig {
            law: Law {
                kind: self.law,
                translation_term: self.term,
                interaction,
                ..Law::default()
            },
            monitor: self.monitor.then_some(Monitor::PAPER),
            fov: self.guarded.then_some(FovGuard::PAPER),
            convergence: Convergence {
                fine: self.guarded.then(fine_phase),
                ..Convergence::default()
            },
            ..ServoConfig::default()
        }
    }
}

/// The calibrated hand-eye matrix of eq 15 (`M_cal`).
pub fn hand_eye_cal() -> Result<Isometry3<f64>> {
    HandEye::from_matrix(HandEye::PAPER_ROTATION, HandEye::PAPER_TRANSLATION_M, 0.1)
        .map(|h| h.m_ex)
        .map_err(|e| anyhow::anyhow!("paper hand-eye matrix: {e}"))
}

/// `M_true = M_cal · δ` with `δ` a rotation of `deg` about `axis` and a translation of `mm`
/// along `dir` (end-effector frame); returns the execution error `E = M_cal⁻¹ M_true = δ`
/// in the form `controller::sim::SimConfig::execution` expects, and `M_true`.
pub fn hand_eye_error(
    cal: &Isometry3<f64>,
    axis: Vector3<f64>,
    deg: f64,
    dir: Vector3<f64>,
    mm: f64,
) -> (Isometry3<f64>, Isometry3<f64>) {
    let delta = Isometry3::new(
        dir.normalize() * mm * 1e-3,
        axis.normalize() * deg.to_radians(),
    );
    let truth = cal * delta;
    (cal.inverse() * truth, truth)
}

/// A pose error as `[x, y, z]` mm and `[rx, ry, rz]` degrees (rotation vector).
pub fn mm_deg(p: &Isometry3<f64>) -> [f64; 6] {
    let t = p.translation.vector * 1e3;
    let r = p.rotation.scaled_axis().map(f64::to_degrees);
    [t.x, t.y, t.z, r.x, r.y, r.z]
}

/// The end-effector error for a camera pose error `e_c` (camera in the desired camera frame):
/// with `C = F · M`, `F_d⁻¹ F = M · e_c · M⁻¹`, in the desired end-effector frame.
pub fn end_effector_error(e_c: &Isometry3<f64>, m: &Isometry3<f64>) -> Isometry3<f64> {
    m * e_c * m.inverse()
}

/// Percentile (nearest rank) of sorted data; `None` when empty.
pub fn percentile(sorted: &[f64], p: f64) -> Option<f64> {
    if sorted.is_empty() {
        return None;
    }
    let rank = ((p / 100.0) * sorted.len() as f64).ceil() as usize;
    Some(sorted[rank.clamp(1, sorted.len()) - 1])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentile_is_nearest_rank() {
        let v: Vec<f64> = (1..=10).map(f64::from).collect();
        assert_eq!(percentile(&v, 50.0), Some(5.0));
        assert_eq!(percentile(&v, 90.0), Some(9.0));
        assert_eq!(percentile(&v, 100.0), Some(10.0));
        assert_eq!(percentile(&[], 50.0), None);
    }

    #[test]
    fn end_effector_error_of_a_pure_camera_rotation_keeps_the_angle() {
        let m = hand_eye_cal().unwrap_or_else(|e| panic!("{e}"));
        let e_c = Isometry3::new(Vector3::zeros(), Vector3::new(0.0, 0.0, 0.1));
        let e_e = end_effector_error(&e_c, &m);
        assert!((e_e.rotation.angle() - 0.1).abs() < 1e-12);
        // The camera sits ~165 mm from the flange: rotating it moves the flange.
        assert!(e_e.translation.vector.norm() > 1e-3);
        // Eq 15's rotation maps camera z to (roughly) flange z: rz stays rz.
        let r = e_e.rotation.scaled_axis();
        assert!(r.z > 0.09, "{r:?}");
    }
}
