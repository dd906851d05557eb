//! `controller.toml`: parsed with `deny_unknown_fields`, units in the key names, validated into
//! SI [`Settings`] with errors naming the file, the key and the allowed range.

use std::path::Path;

use ipc_types::ServoMode;
use ipc_types::config::{Check, ConfigError, IpcSection, StepLimitsSection, desired_features};
use ipc_types::daemon::DaemonConfig;
use ipc_types::ipc::IpcSettings;
use ipc_types::realtime::RealtimeSection;
use nalgebra::Vector3;
use serde::Deserialize;
use servo::camera::Intrinsics;
use servo::convergence::{Convergence, FinePhase};
use servo::depth::{DepthConfig, DepthMethod};
use servo::features::{MAX_POINTS, MIN_POINTS};
use servo::fov::FovGuard;
use servo::law::DEFAULT_MAX_CONDITION;
use servo::two_half_d::DesiredPlane;
use servo::{
    Depths, Features, Increment, InteractionChoice, Law, LawKind, Monitor, Norm, ServoConfig,
    ServoError, TranslationTerm,
};

/// Table I of the paper: the desired features (normalized coordinates).
pub use servo::sim::TABLE_I;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ModeKey {
    Step,
    Stream,
}

/// What to do when a step violates a limit (monitor, compute budget, cycle time, frame age).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Policy {
    /// Count and log, and command the step anyway: the arm moves on a step that failed its
    /// check (a stale frame, a late cycle, a blown compute budget). For experiments only.
    Warn,
    /// Count, log, command a hold instead of the step and wait for the next good frame.
    #[default]
    Hold,
    /// Count, log, command a hold and stop servoing until restarted.
    Fault,
}

/// `depth = "estimated"`, `depth = { start_m = 0.6 }` or `depth = { constant_m = 0.6 }`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(untagged)]
pub enum DepthKey {
    Named(String),
    Constant(ConstantDepth),
    Start(StartDepth),
}

/// Estimated from every executed motion, starting from this guess (no probe).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StartDepth {
    pub start_m: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ConstantDepth {
    pub constant_m: f64,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ControllerConfig {
    pub mode: ModeKey,
    #[serde(default = "yes")]
    pub exit_on_converged: bool,
    #[serde(default = "estimated")]
    pub depth: DepthKey,
    /// Absent: Table I (or the file `desired_file`).
    #[serde(default)]
    pub desired_features: Option<Vec<[f64; 2]>>,
    /// A TOML file holding `desired_features` (as `vs-camera teach` writes it), relative to
    /// this file's directory; exclusive with `desired_features`.
    #[serde(default)]
    pub desired_file: Option<String>,
    #[serde(default = "default_max_steps")]
    pub max_steps: u32,
    #[serde(default)]
    pub ipc: IpcSection,
    #[serde(default)]
    pub law: LawSection,
    #[serde(default)]
    pub monitor: MonitorSection,
    #[serde(default)]
    pub fov_guard: FovGuardSection,
    /// The camera's pinhole model (camera.toml's `[intrinsics]`, eq 13), for the field-of-view
    /// guard and the fine threshold in pixels. Absent: the paper's camera.
    #[serde(default)]
    pub intrinsics: Option<Intrinsics>,
    #[serde(default)]
    pub depth_probe: ProbeSection,
    #[serde(default)]
    pub timing: TimingSection,
    /// SCHED_FIFO, mlockall, CPU affinity (`ipc_types::realtime`), applied at start.
    #[serde(default)]
    pub realtime: RealtimeSection,
}

impl DaemonConfig for ControllerConfig {
    type Settings = Settings;

    fn realtime(&self) -> &RealtimeSection {
        &self.realtime
    }

    fn validate(&self, path: &Path) -> Result<Settings, ConfigError> {
        validate(path, self)
    }
}

fn yes() -> bool {
    true
}
fn estimated() -> DepthKey {
    DepthKey::Named("estimated".into())
}
fn default_max_steps() -> u32 {
    500
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LawSection {
    pub kind: LawKind,
    pub translation_term: TranslationTerm,
    pub interaction: InteractionChoice,
    pub lambda: f64,
    pub max_condition: f64,
    /// Convergence threshold on every |x − x*|, |y − y*| (normalized units).
    pub threshold: f64,
    /// Desired depth of every point (m), for the `desired` and `mean` interaction matrices.
    pub desired_depth_m: f64,
    /// After `threshold`, servo on (the fine phase, `servo::convergence::FinePhase`) until
    /// the averaged frames' RMS image error is below this (px) and the pose is known within
    /// the fine tolerances; 0: converged at `threshold` (the paper's single phase).
    pub fine_threshold_px: f64,
    /// The fine phase's gain on the averaged frames.
    pub fine_lambda: f64,
    /// Averaged frames before the fine phase may end (>= 2).
    pub fine_min_frames: u32,
    /// Averaged frames after which the fine phase ends whatever the estimate says.
    pub fine_max_frames: u32,
    /// The expected final translation error (mm) the fine phase ends at.
    pub fine_tolerance_mm: f64,
    /// The expected final rotation error (°) the fine phase ends at.
    pub fine_tolerance_deg: f64,
    /// The target plane's unit normal in the desired camera frame (`two-half-d`).
    pub plane_normal: [f64; 3],
    /// The desired camera's distance to the target plane, m (`two-half-d`).
    pub plane_distance_m: f64,
}

impl Default for LawSection {
    fn default() -> Self {
        Self {
            // The study's recommendation (docs/STUDY.md); the paper's law is one key away.
            kind: LawKind::SHIPPED,
            translation_term: TranslationTerm::Full,
            interaction: InteractionChoice::Current,
            lambda: servo::servo::PAPER_LAMBDA,
            max_condition: DEFAULT_MAX_CONDITION,
            threshold: servo::convergence::PAPER_THRESHOLD,
            desired_depth_m: 0.6,
            fine_threshold_px: servo::convergence::DEFAULT_FINE_THRESHOLD_PX,
            fine_lambda: servo::convergence::DEFAULT_FINE_LAMBDA,
            fine_min_frames: servo::convergence::DEFAULT_FINE_MIN_FRAMES,
            fine_max_frames: servo::convergence::DEFAULT_FINE_MAX_FRAMES,
            fine_tolerance_mm: servo::convergence::DEFAULT_FINE_TOLERANCE_M * 1e3,
            fine_tolerance_deg: servo::convergence::DEFAULT_FINE_TOLERANCE_RAD.to_degrees(),
            plane_normal: [0.0, 0.0, 1.0],
            plane_distance_m: 0.6,
        }
    }
}

/// `[fov_guard]`: the predictive field-of-view guard after the monitor (`servo::fov`).
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FovGuardSection {
    pub enabled: bool,
    /// Distance (px) from the image border the predicted features must keep.
    pub margin_px: f64,
}

impl Default for FovGuardSection {
    fn default() -> Self {
        Self {
            enabled: true,
            margin_px: FovGuard::PAPER.margin_px,
        }
    }
}

/// `[monitor]`: the step limits are the keys of the shared
/// [`ipc_types::config::StepLimitsSection`] (robot.toml's `[limits]`), written out here because
/// serde cannot flatten a section with `deny_unknown_fields`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MonitorSection {
    pub enabled: bool,
    pub max_translation_step_mm: f64,
    pub max_rotation_step_deg: f64,
    pub norm: Norm,
}

impl Default for MonitorSection {
    fn default() -> Self {
        let l = StepLimitsSection::default();
        Self {
            enabled: true,
            max_translation_step_mm: l.max_translation_step_mm,
            max_rotation_step_deg: l.max_rotation_step_deg,
            norm: Norm::PerAxis,
        }
    }
}

impl MonitorSection {
    /// The step limits, as the shared section.
    pub fn limits(&self) -> StepLimitsSection {
        StepLimitsSection {
            max_translation_step_mm: self.max_translation_step_mm,
            max_rotation_step_deg: self.max_rotation_step_deg,
        }
    }
}

/// A monitor as JSON requests give it (`vs-controller law`, the study's scenario files): the
/// shared step-limit keys ([`StepLimitsSection`], robot.toml's `[limits]`) and `norm`. serde
/// cannot flatten a `deny_unknown_fields` section, so `norm` is taken out by hand and the rest
/// must be exactly the shared section's keys.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MonitorSpec {
    pub limits: StepLimitsSection,
    pub norm: Norm,
}

impl<'de> Deserialize<'de> for MonitorSpec {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        use serde::de::Error;
        let mut map = serde_json::Map::deserialize(d)?;
        let norm = match map.remove("norm") {
            Some(v) => serde_json::from_value(v).map_err(D::Error::custom)?,
            None => Norm::default(),
        };
        let limits =
            serde_json::from_value(serde_json::Value::Object(map)).map_err(D::Error::custom)?;
        Ok(Self { limits, norm })
    }
}

impl MonitorSpec {
    /// The monitor, its limits checked like every config file's (errors name `section`'s keys).
    pub fn monitor(&self, check: &Check, section: &str) -> Result<Monitor, ConfigError> {
        let max = self.limits.validate(check, section)?;
        Ok(Monitor {
            max_translation_m: max.translation_m,
            max_rotation_rad: max.rotation_rad,
            norm: self.norm,
        })
    }
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ProbeSection {
    pub method: DepthMethod,
    /// The probe motion (camera frame).
    pub translation_mm: [f64; 3],
    pub rotation_deg: [f64; 3],
    /// Smallest translation-induced image motion accepted for an estimate (normalized units).
    pub min_parallax: f64,
}

impl Default for ProbeSection {
    fn default() -> Self {
        let d = DepthConfig::default();
        let t = d.probe.translation * 1e3;
        let r = d.probe.rotation.map(f64::to_degrees);
        Self {
            method: d.method,
            translation_mm: [t.x, t.y, t.z],
            rotation_deg: [r.x, r.y, r.z],
            min_parallax: d.min_parallax,
        }
    }
}

/// `timing.max_robot_state_age_ms` by default: ten periods of the shipped robot's 100 Hz state
/// stream (robot.toml `state.rate_hz`). A robot that stopped publishing is noticed within one
/// or two camera frames (14 Hz); a robot daemon delayed a few periods by a loaded machine, or
/// a RobotState sent on change between two ticks, is not taken for a dead one.
pub const DEFAULT_MAX_ROBOT_STATE_AGE_MS: f64 = 100.0;

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TimingSection {
    /// Largest allowed time between two consecutive steps.
    pub cycle_time_ms: f64,
    /// Largest allowed compute time of a step (frame received → command published).
    pub compute_budget_ms: f64,
    /// No valid frame for this long while servoing: command a hold.
    pub feature_deadline_ms: f64,
    /// Largest allowed age of the frame a step uses (capture → step).
    pub max_frame_age_ms: f64,
    /// Every command's deadline (the latest time the robot may start it) is its send time
    /// plus this.
    pub command_deadline_ms: f64,
    /// A command not executed within this long: hold (step mode, probe, resume).
    pub robot_timeout_ms: f64,
    /// Stream mode: no motion is commanded when the newest RobotState (by its stamp) is
    /// older than this; a step then becomes a hold (counted).
    pub max_robot_state_age_ms: f64,
    /// ControllerStatus publication rate (also published after every step).
    pub status_rate_hz: f64,
    /// What a step that fails a check does (default: hold instead of moving).
    pub violation_policy: Policy,
}

impl Default for TimingSection {
    fn default() -> Self {
        Self {
            cycle_time_ms: 1000.0,
            compute_budget_ms: 20.0,
            feature_deadline_ms: 500.0,
            max_frame_age_ms: 300.0,
            command_deadline_ms: 1000.0,
            robot_timeout_ms: 3000.0,
            max_robot_state_age_ms: DEFAULT_MAX_ROBOT_STATE_AGE_MS,
            status_rate_hz: 10.0,
            // A check that lets the arm move anyway is no check (issue 14).
            violation_policy: Policy::Hold,
        }
    }
}

/// Where the depths come from.
#[derive(Debug, Clone, Copy)]
pub enum DepthSource {
    /// A probe motion, then eq 4 from every executed motion.
    Estimated(DepthConfig),
    /// No probe: `start` at first, then eq 4 from every executed motion (`config.probe` only
    /// if the estimate is lost, e.g. on a robot restart).
    Tracked {
        config: DepthConfig,
        start: Depths,
    },
    Constant(Depths),
}

/// The validated controller settings (SI units, ns).
#[derive(Debug, Clone)]
pub struct Settings {
    pub mode: ServoMode,
    pub exit_on_converged: bool,
    pub ipc: IpcSettings,
    pub servo: ServoConfig,
    pub desired: Features,
    pub desired_depths: Option<Depths>,
    pub depth: DepthSource,
    pub max_steps: u32,
    pub cycle_time_ns: u64,
    pub compute_budget_ns: u64,
    pub feature_deadline_ns: u64,
    pub max_frame_age_ns: u64,
    pub command_deadline_ns: u64,
    pub robot_timeout_ns: u64,
    pub max_robot_state_age_ns: u64,
    pub status_period_ns: u64,
    pub policy: Policy,
}

impl Settings {
    /// The period of the machine's time-driven checks ([`crate::machine::Machine::on_tick`]):
    /// frequent enough for the status rate and to notice a missed feature deadline promptly.
    pub fn tick_ns(&self) -> u64 {
        self.status_period_ns
            .min(self.feature_deadline_ns / 5)
            .clamp(1_000_000, 100_000_000)
    }
}

fn ms_to_ns(ms: f64) -> u64 {
    // Range-checked before: finite, positive and far below u64::MAX ns.
    (ms * 1e6) as u64
}

/// `[depth_probe]`, checked: the probe motion and the estimator's settings.
fn probe_config(check: &Check, p: &ProbeSection) -> Result<DepthConfig, ConfigError> {
    check.finite("depth_probe.translation_mm", &p.translation_mm)?;
    check.finite("depth_probe.rotation_deg", &p.rotation_deg)?;
    let t_max = p.translation_mm.iter().fold(0.0_f64, |a, v| a.max(v.abs()));
    check.range_open_low(
        "depth_probe.translation_mm (largest axis)",
        t_max,
        0.0,
        100.0,
    )?;
    let r_max = p.rotation_deg.iter().fold(0.0_f64, |a, v| a.max(v.abs()));
    check.range("depth_probe.rotation_deg (largest axis)", r_max, 0.0, 5.0)?;
    let min_parallax =
        check.range_open_low("depth_probe.min_parallax", p.min_parallax, 0.0, 0.5)?;
    Ok(DepthConfig {
        method: p.method,
        min_parallax,
        probe: Increment::new(
            Vector3::from(p.translation_mm) * 1e-3,
            Vector3::from(p.rotation_deg.map(f64::to_radians)),
        ),
    })
}

/// The depth of each desired point on the taught plane: `d*/(n*ᵀ m*)`.
pub fn plane_depths(plane: &DesiredPlane, desired: &Features) -> Result<Depths, ServoError> {
    let n = plane.normal;
    let z = desired
        .points()
        .iter()
        .map(|m| plane.distance_m / (n.x * m.x + n.y * m.y + n.z));
    let mut buf = [0.0; MAX_POINTS];
    for (b, z) in buf.iter_mut().zip(z) {
        *b = z;
    }
    Depths::from_slice("desired depths", &buf[..desired.len()])
}

pub fn validate(path: &Path, c: &ControllerConfig) -> Result<Settings, ConfigError> {
    let check = Check::new(path);
    let ipc = c.ipc.settings(&check)?;
    let given = desired_features(
        &check,
        path,
        "",
        c.desired_features.as_deref(),
        c.desired_file.as_deref(),
        MIN_POINTS..=MAX_POINTS,
    )?;
    let (dkey, features): (&str, &[[f64; 2]]) = match &given {
        Some(d) => (&d.key, &d.points),
        None => ("desired_features", &TABLE_I),
    };
    let n = features.len();
    let desired =
        Features::from_slice(features).map_err(|e| check.invalid(dkey, &e, "finite points"))?;
    desired
        .check_geometry()
        .map_err(|e| check.invalid(dkey, &e, "points with no three collinear"))?;

    let l = &c.law;
    let lambda = check.range_open_low("law.lambda", l.lambda, 0.0, 1.0)?;
    let max_condition = check.range("law.max_condition", l.max_condition, 1.0 + 1e-9, 1e12)?;
    let threshold = check.range_open_low("law.threshold", l.threshold, 0.0, 1.0)?;
    let dz = check.range_open_low("law.desired_depth_m", l.desired_depth_m, 0.0, 100.0)?;
    let constant_depths = Depths::constant("desired depths", n, dz)
        .map_err(|e| check.invalid("law.desired_depth_m", &e, "> 0"))?;
    if l.kind == LawKind::Traditional && l.translation_term != TranslationTerm::Full {
        return Err(check.invalid(
            "law.translation_term",
            &"\"translation-only\"",
            "\"full\" with law.kind = \"traditional\" (the term belongs to the paper's law)",
        ));
    }
    let m = &c.monitor;
    let monitor = if m.enabled {
        let max = m.limits().validate(&check, "monitor")?;
        Some(Monitor {
            max_translation_m: max.translation_m,
            max_rotation_rad: max.rotation_rad,
            norm: m.norm,
        })
    } else {
        None
    };
    let intrinsics = c.intrinsics.unwrap_or(Intrinsics::PAPER);
    check.range_open_low("intrinsics.kx", intrinsics.kx, 0.0, 1e6)?;
    check.range_open_low("intrinsics.ky", intrinsics.ky, 0.0, 1e6)?;
    check.finite("intrinsics.u0, v0", &[intrinsics.u0, intrinsics.v0])?;
    if intrinsics.width < 16 || intrinsics.height < 16 {
        return Err(check.invalid(
            "intrinsics.width, height",
            &format!("{} x {}", intrinsics.width, intrinsics.height),
            ">= 16 px each",
        ));
    }
    let fov = if c.fov_guard.enabled {
        let half = f64::from(intrinsics.width.min(intrinsics.height)) / 2.0;
        let margin_px = check.range(
            "fov_guard.margin_px",
            c.fov_guard.margin_px,
            0.0,
            half - 1.0,
        )?;
        Some(FovGuard {
            intrinsics,
            margin_px,
        })
    } else {
        None
    };
    let fine_px = check.range("law.fine_threshold_px", l.fine_threshold_px, 0.0, 100.0)?;
    let fine_lambda = check.range_open_low("law.fine_lambda", l.fine_lambda, 0.0, 1.0)?;
    let fine_min = l.fine_min_frames;
    if !(2..=10_000).contains(&fine_min) {
        return Err(check.invalid("law.fine_min_frames", &fine_min, "[2, 10000]"));
    }
    let fine_max = l.fine_max_frames;
    if !(fine_min..=10_000).contains(&fine_max) {
        return Err(check.invalid(
            "law.fine_max_frames",
            &fine_max,
            &format!("[law.fine_min_frames = {fine_min}, 10000]"),
        ));
    }
    let tol_mm = check.range_open_low("law.fine_tolerance_mm", l.fine_tolerance_mm, 0.0, 1000.0)?;
    let tol_deg =
        check.range_open_low("law.fine_tolerance_deg", l.fine_tolerance_deg, 0.0, 90.0)?;
    let fine = (fine_px > 0.0).then(|| FinePhase {
        lambda: fine_lambda,
        min_frames: fine_min,
        max_frames: fine_max,
        tolerance_m: tol_mm * 1e-3,
        tolerance_rad: tol_deg.to_radians(),
        ..FinePhase::from_px(fine_px, intrinsics.pixel_in_normalized())
    });
    check.finite("law.plane_normal", &l.plane_normal)?;
    let normal = Vector3::from(l.plane_normal);
    let plane = DesiredPlane {
        normal: normal.try_normalize(1e-9).unwrap_or(normal),
        distance_m: check.range_open_low("law.plane_distance_m", l.plane_distance_m, 0.0, 100.0)?,
    };
    plane.validate().map_err(|e| {
        check.invalid(
            "law.plane_normal",
            &format!("{:?}", l.plane_normal),
            &format!("a non-zero vector with z > 0 ({e})"),
        )
    })?;
    // The 2½-D law's taught plane gives every desired point its depth, `d*/(n*ᵀ m*)` (the fine
    // phase carries its average with them); the other laws' is `law.desired_depth_m`.
    let desired_depths = Some(if l.kind == LawKind::TwoHalfD {
        plane_depths(&plane, &desired).map_err(|e| {
            check.invalid(
                "law.plane_normal, law.plane_distance_m",
                &e,
                "a plane in front of every desired point",
            )
        })?
    } else {
        constant_depths
    });
    let servo = ServoConfig {
        law: Law {
            kind: l.kind,
            translation_term: l.translation_term,
            interaction: l.interaction,
            max_condition,
            plane,
        },
        lambda,
        monitor,
        fov,
        convergence: Convergence { threshold, fine },
    };

    let depth = match &c.depth {
        DepthKey::Named(s) if s == "estimated" => {
            DepthSource::Estimated(probe_config(&check, &c.depth_probe)?)
        }
        DepthKey::Named(s) => {
            return Err(check.invalid(
                "depth",
                &format!("{s:?}"),
                "\"estimated\", { start_m = <m> } or { constant_m = <m> }",
            ));
        }
        DepthKey::Start(sd) => {
            let z = check.range_open_low("depth.start_m", sd.start_m, 0.0, 100.0)?;
            DepthSource::Tracked {
                config: probe_config(&check, &c.depth_probe)?,
                start: Depths::constant("start depth", n, z)
                    .map_err(|e| check.invalid("depth.start_m", &e, "> 0"))?,
            }
        }
        DepthKey::Constant(cd) => {
            let z = check.range_open_low("depth.constant_m", cd.constant_m, 0.0, 100.0)?;
            DepthSource::Constant(
                Depths::constant("constant depth", n, z)
                    .map_err(|e| check.invalid("depth.constant_m", &e, "> 0"))?,
            )
        }
    };
    if c.max_steps == 0 || c.max_steps > 100_000 {
        return Err(check.invalid("max_steps", &c.max_steps, "[1, 100000]"));
    }
    let t = &c.timing;
    let status_hz = check.range("timing.status_rate_hz", t.status_rate_hz, 0.1, 1000.0)?;
    Ok(Settings {
        mode: match c.mode {
            ModeKey::Step => ServoMode::Step,
            ModeKey::Stream => ServoMode::Stream,
        },
        exit_on_converged: c.exit_on_converged,
        ipc,
        servo,
        desired,
        desired_depths,
        depth,
        max_steps: c.max_steps,
        cycle_time_ns: ms_to_ns(check.range(
            "timing.cycle_time_ms",
            t.cycle_time_ms,
            1.0,
            60_000.0,
        )?),
        compute_budget_ns: ms_to_ns(check.range(
            "timing.compute_budget_ms",
            t.compute_budget_ms,
            0.01,
            10_000.0,
        )?),
        feature_deadline_ns: ms_to_ns(check.range(
            "timing.feature_deadline_ms",
            t.feature_deadline_ms,
            10.0,
            60_000.0,
        )?),
        max_frame_age_ns: ms_to_ns(check.range(
            "timing.max_frame_age_ms",
            t.max_frame_age_ms,
            1.0,
            60_000.0,
        )?),
        command_deadline_ns: ms_to_ns(check.range(
            "timing.command_deadline_ms",
            t.command_deadline_ms,
            1.0,
            60_000.0,
        )?),
        robot_timeout_ns: ms_to_ns(check.range(
            "timing.robot_timeout_ms",
            t.robot_timeout_ms,
            10.0,
            600_000.0,
        )?),
        max_robot_state_age_ns: ms_to_ns(check.range(
            "timing.max_robot_state_age_ms",
            t.max_robot_state_age_ms,
            1.0,
            60_000.0,
        )?),
        status_period_ns: (1e9 / status_hz) as u64,
        policy: t.violation_policy,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<Settings, String> {
        let c: ControllerConfig = toml::from_str(text).map_err(|e| e.to_string())?;
        validate(Path::new("controller.toml"), &c).map_err(|e| e.to_string())
    }

    #[test]
    fn desired_file_replaces_the_inline_features() {
        let dir = std::env::temp_dir().join(format!("vservo-desired-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let f = dir.join("desired.toml");
        let text =
            "# taught\ndesired_features = [[-0.3, -0.2], [0.3, -0.2], [0.3, 0.2], [-0.3, 0.2]]\n";
        std::fs::write(&f, text).unwrap();
        let key = format!(
            "mode = \"step\"\ndesired_file = {:?}",
            f.display().to_string()
        );
        let s = parse(&key).unwrap();
        assert_eq!(s.desired.points()[0].x, -0.3);
        let e = parse(&format!("{key}\ndesired_features = [[0.0, 0.0]]")).unwrap_err();
        assert!(e.contains("desired_file"), "{e}");
        std::fs::write(&f, "desired_features = [[0.0, 0.0]]\n").unwrap();
        let e = parse(&key).unwrap_err();
        assert!(e.contains("desired_file") && e.contains("4 to 16"), "{e}");
        std::fs::remove_dir_all(&dir).ok();
        let e = parse(&key).unwrap_err();
        assert!(e.contains("desired_file"), "{e}");
    }

    #[test]
    fn defaults_reproduce_the_paper() {
        let s = parse("mode = \"step\"").unwrap();
        assert_eq!(s.servo.lambda, 0.6);
        assert_eq!(s.servo.convergence.threshold, 0.02);
        let m = s.servo.monitor.unwrap();
        assert!((m.max_rotation_rad - 5f64.to_radians()).abs() < 1e-15);
        assert!((m.max_translation_m - 0.2).abs() < 1e-15);
        assert_eq!(s.desired.points()[0].x, -0.3442);
        assert!(matches!(s.depth, DepthSource::Estimated(_)));
    }

    /// Issue 14: the code's default and the shipped file both hold on a failed check.
    #[test]
    fn a_failed_check_holds_by_default_and_in_the_shipped_config() {
        assert_eq!(parse("mode = \"step\"").unwrap().policy, Policy::Hold);
        let shipped = Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/controller.toml");
        let c: ControllerConfig = ipc_types::config::load(&shipped).unwrap();
        assert_eq!(validate(&shipped, &c).unwrap().policy, Policy::Hold);
        let warn = "mode = \"step\"\n[timing]\nviolation_policy = \"warn\"";
        assert_eq!(parse(warn).unwrap().policy, Policy::Warn);
    }

    /// Issue 15: the shipped loop is the 2½-D law with the FOV guard and the fine phase; every
    /// part has its key, checked.
    #[test]
    fn the_shipped_loop_and_its_keys() {
        let s = parse("mode = \"step\"").unwrap();
        assert_eq!(s.servo.law.kind, LawKind::SHIPPED);
        assert_eq!(s.servo.fov, Some(FovGuard::PAPER));
        let fine = s.servo.convergence.fine.unwrap();
        assert!((fine.threshold_rms - 0.5 * Intrinsics::PAPER.pixel_in_normalized()).abs() < 1e-15);
        assert_eq!(s.servo.law.plane, DesiredPlane::default());
        assert_eq!(
            fine,
            FinePhase::from_px(0.5, Intrinsics::PAPER.pixel_in_normalized())
        );
        let s = parse(
            "mode = \"step\"\n[law]\nfine_lambda = 0.4\nfine_min_frames = 3\nfine_max_frames = 9\n\
             fine_tolerance_mm = 0.5\nfine_tolerance_deg = 0.05",
        )
        .unwrap();
        let fine = s.servo.convergence.fine.unwrap();
        assert_eq!((fine.lambda, fine.min_frames, fine.max_frames), (0.4, 3, 9));
        assert!((fine.tolerance_m - 5e-4).abs() < 1e-15);
        assert!((fine.tolerance_rad - 0.05f64.to_radians()).abs() < 1e-15);
        let s = parse(
            "mode = \"step\"\ndepth = { start_m = 1.8 }\n[law]\nkind = \"partitioned\"\n\
             fine_threshold_px = 0.0\n[fov_guard]\nenabled = false\n\
             [intrinsics]\nkx = 1000.0\nky = 1000.0\nu0 = 320.0\nv0 = 240.0\nwidth = 640\nheight = 480",
        )
        .unwrap();
        assert_eq!(s.servo.law.kind, LawKind::Partitioned);
        assert!(s.servo.fov.is_none() && s.servo.convergence.fine.is_none());
        assert!(
            matches!(s.depth, DepthSource::Tracked { start, .. } if start.as_slice()[0] == 1.8)
        );
        let s =
            parse("mode = \"step\"\n[law]\nplane_normal = [0.0, 0.6, 0.8]\nplane_distance_m = 0.7")
                .unwrap();
        assert!((s.servo.law.plane.normal - Vector3::new(0.0, 0.6, 0.8)).norm() < 1e-12);
        // The 2½-D law's desired depths are on its plane: d*/(n*ᵀ m*).
        let z = s.desired_depths.unwrap();
        for (m, z) in s.desired.points().iter().zip(z.as_slice()) {
            assert!((z - 0.7 / (0.6 * m.y + 0.8)).abs() < 1e-12, "{z}");
        }
        let s =
            parse("mode = \"step\"\n[law]\nkind = \"traditional\"\ndesired_depth_m = 0.9").unwrap();
        assert!(
            s.desired_depths
                .unwrap()
                .as_slice()
                .iter()
                .all(|&z| z == 0.9)
        );
        for (text, key) in [
            ("[law]\nplane_normal = [0.0, 0.0, -1.0]", "law.plane_normal"),
            ("[law]\nplane_distance_m = 0.0", "law.plane_distance_m"),
            ("[law]\nfine_threshold_px = -1.0", "law.fine_threshold_px"),
            (
                "[law]\nplane_normal = [0.99, 0.0, 0.1]",
                "law.plane_normal, law.plane_distance_m",
            ),
            ("[law]\nfine_lambda = 0.0", "law.fine_lambda"),
            ("[law]\nfine_lambda = 1.5", "(0, 1]"),
            ("[law]\nfine_min_frames = 1", "law.fine_min_frames"),
            (
                "[law]\nfine_min_frames = 5\nfine_max_frames = 4",
                "law.fine_max_frames",
            ),
            ("[law]\nfine_tolerance_mm = 0.0", "law.fine_tolerance_mm"),
            ("[law]\nfine_tolerance_deg = -0.1", "law.fine_tolerance_deg"),
            ("[fov_guard]\nmargin_px = 700.0", "fov_guard.margin_px"),
            ("depth = { start_m = 0.0 }", "depth.start_m"),
            (
                "[intrinsics]\nkx = 0.0\nky = 1.0\nu0 = 1.0\nv0 = 1.0\nwidth = 64\nheight = 64",
                "intrinsics.kx",
            ),
            ("[law]\nkind = \"2.5d\"", "unknown variant"),
        ] {
            let e = parse(&format!("mode = \"step\"\n{text}")).unwrap_err();
            assert!(e.contains(key), "{key} not in {e}");
        }
    }

    #[test]
    fn errors_name_the_key_and_range() {
        let e = parse("mode = \"step\"\n[law]\nlambda = 1.5").unwrap_err();
        assert!(e.contains("law.lambda") && e.contains("(0, 1]"), "{e}");
        let e = parse("mode = \"step\"\ndepth = { constant_m = -1.0 }").unwrap_err();
        assert!(e.contains("depth.constant_m"), "{e}");
        let e = parse("mode = \"step\"\ndepth = \"guess\"").unwrap_err();
        assert!(e.contains("`depth`"), "{e}");
        let e = parse("mode = \"stream\"\n[timing]\nmax_robot_state_age_ms = 0.5").unwrap_err();
        assert!(
            e.contains("timing.max_robot_state_age_ms")
                && e.contains("[1, 60000]")
                && e.contains("controller.toml"),
            "{e}"
        );
        let s = parse("mode = \"stream\"").unwrap();
        assert_eq!(s.max_robot_state_age_ns, 100_000_000);
        let e = parse("mode = \"step\"\nbogus = 1").unwrap_err();
        assert!(e.contains("bogus"), "{e}");
        assert!(matches!(
            parse("mode = \"stream\"\ndepth = { constant_m = 0.6 }")
                .unwrap()
                .depth,
            DepthSource::Constant(_)
        ));
    }
}
