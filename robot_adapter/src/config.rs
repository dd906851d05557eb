//! `robot.toml`: parsed with `deny_unknown_fields`, units in the key names, validated into
//! [`Settings`] with errors naming the file, the key and the allowed range
//! (`ipc_types::config::ConfigError`; `vs-robot` exits with code 2 on any of them).
//! [`make_driver`] builds the configured driver, [`Settings::executor`] the executor's part
//! (docs/DAEMONS.md, "robot.toml").

use std::path::Path;
use std::time::Duration;

use ipc_types::config::{Check, ConfigError, HandEyeSection, IpcSection, StepLimitsSection, load};
use ipc_types::daemon::DaemonConfig;
use ipc_types::ipc::IpcSettings;
use ipc_types::realtime::RealtimeSection;
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use serde::Deserialize;
use servo::handeye::HandEye;

use crate::driver::{RobotDriver, StepLimits};
use crate::envelope::{Envelope, MotionTiming};
use crate::executor::ExecutorSettings;
use crate::hses::{HsesDriver, HsesDriverConfig};
use crate::section::{DriverSection, SectionError};
use crate::sim::{SimConfig, SimDriver};
use crate::ur::{UrDriver, UrDriverConfig};

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobotConfig {
    pub driver: DriverKind,
    #[serde(default)]
    pub ipc: IpcSection,
    /// The robot's own per-step limits on the camera increment.
    #[serde(default)]
    pub limits: StepLimitsSection,
    #[serde(default)]
    pub hand_eye: HandEyeSection,
    #[serde(default)]
    pub state: StateSection,
    #[serde(default)]
    pub sim: SimSection,
    /// Required, every key: the robot's own envelope (`crate::envelope`) and time bounds.
    pub safety: SafetySection,
    /// SCHED_FIFO, mlockall, CPU affinity (`ipc_types::realtime`), applied at start.
    #[serde(default)]
    pub realtime: RealtimeSection,
    /// Settings of the HSES driver (`HsesDriverConfig::from_table`), used with `driver = "hses"`.
    #[serde(default)]
    pub hses: Option<toml::Table>,
    /// Settings of the UR driver (`UrDriverConfig::from_table`), used with `driver = "ur"`.
    #[serde(default)]
    pub ur: Option<toml::Table>,
}

/// `driver = "sim"` (the built-in simulated arm), `"hses"` (a Yaskawa controller over UDP,
/// docs/HSES.md) or `"ur"` (a Universal Robots controller over RTDE, docs/UR.md); also
/// `vs-robot jog --driver`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum DriverKind {
    Sim,
    Hses,
    Ur,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StateSection {
    /// RobotState publication rate (also the motion and watchdog update rate).
    pub rate_hz: f64,
}

impl Default for StateSection {
    fn default() -> Self {
        Self { rate_hz: 100.0 }
    }
}

/// `[safety]`: no defaults, every key is required (a cell's envelope is a decision of its
/// integrator, not of this program).
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SafetySection {
    /// A moving robot holds when its controller has sent no status and no command for this
    /// long (`robot_adapter::watch`).
    pub controller_timeout_ms: f64,
    /// Largest flange translation of one step (norm of the end-effector increment sent).
    pub max_step_translation_mm: f64,
    /// Largest flange rotation of one step (its rotation angle).
    pub max_step_rotation_deg: f64,
    /// The box, in the robot's base frame, the flange position must stay in.
    pub workspace_min_mm: [f64; 3],
    pub workspace_max_mm: [f64; 3],
    /// Largest distance of the flange from its position when the robot session started.
    pub max_distance_from_start_mm: f64,
    /// Largest flange speed: a step's translation over the driver's time for it.
    pub max_speed_mm_s: f64,
    /// Largest hand-eye offset `|hand_eye.translation_mm|` accepted (a config error beyond).
    pub max_hand_eye_translation_mm: f64,
    /// A move must start within this long of its stamp, by the robot's clock: older on
    /// arrival is refused, and the sender's deadline is capped at stamp + this.
    pub max_command_age_ms: f64,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimSection {
    pub motion_time_ms: f64,
    /// Initial end-effector position in the base frame.
    pub initial_translation_mm: [f64; 3],
    /// Initial end-effector orientation: roll, pitch, yaw about the base x, y, z axes
    /// (R = Rz(yaw)·Ry(pitch)·Rx(roll)).
    pub initial_rpy_deg: [f64; 3],
    pub noise_translation_mm: f64,
    pub noise_rotation_deg: f64,
    pub seed: u64,
}

impl Default for SimSection {
    fn default() -> Self {
        // The scenario of config/robot.toml: 30° from the desired pose, all points in view.
        Self {
            motion_time_ms: 50.0,
            initial_translation_mm: [725.440, 68.346, 936.153],
            initial_rpy_deg: [-174.0019, 6.4271, 62.0714],
            noise_translation_mm: 0.0,
            noise_rotation_deg: 0.0,
            seed: 1,
        }
    }
}

/// Everything the daemon needs, validated.
#[derive(Debug, Clone)]
pub struct Settings {
    pub ipc: IpcSettings,
    pub limits: StepLimits,
    pub hand_eye: HandEye,
    pub state_period: Duration,
    pub controller_timeout_ns: u64,
    pub envelope: Envelope,
    pub max_command_age_ns: u64,
    pub driver: DriverSettings,
}

/// The validated settings of the configured driver.
#[derive(Debug, Clone)]
pub enum DriverSettings {
    Sim(SimConfig),
    Hses(HsesDriverConfig),
    Ur(UrDriverConfig),
}

/// A driver's own section (`[hses]`, `[ur]`), with `address` replaced by the `--address`
/// override if any, parsed and validated by the driver's rules
/// ([`DriverSection::from_table`]); errors name `<section>.<key>` and the allowed range.
/// `address_hint` says what the missing address must be, `keys` lists the section's keys for
/// a parse error.
fn driver_section<T: DriverSection>(
    check: &Check,
    (table, address): (Option<&toml::Table>, Option<&str>),
    address_hint: &str,
    keys: &str,
) -> Result<T, ConfigError> {
    let section = T::NAME;
    let mut t = table.cloned().unwrap_or_default();
    if let Some(a) = address {
        t.insert("address".into(), toml::Value::String(a.into()));
    }
    if !t.contains_key("address") {
        return Err(check.invalid(&format!("{section}.address"), &"(missing)", address_hint));
    }
    T::from_table(&t).map_err(|e| match e {
        SectionError::Invalid {
            section,
            key,
            value,
            allowed,
        } => check.invalid(&format!("{section}.{key}"), &value, &allowed),
        SectionError::Parse { section, reason } => check.invalid(section, &reason, keys),
    })
}

/// Validates `c`; `address` is the `--address` override of `hses.address` or `ur.address`
/// (jog only).
pub fn validate(
    path: &Path,
    c: &RobotConfig,
    address: Option<&str>,
) -> Result<Settings, ConfigError> {
    let check = Check::new(path);
    if let Some(a) = address
        && c.driver == DriverKind::Sim
    {
        return Err(check.invalid(
            "--address",
            &format!("{a:?}"),
            "only with driver = \"hses\" or \"ur\" (or --driver hses|ur)",
        ));
    }
    let ipc = c.ipc.settings(&check)?;
    let max = c.limits.validate(&check, "limits")?;
    let limits = StepLimits {
        max_translation_m: max.translation_m,
        max_rotation_rad: max.rotation_rad,
    };
    let hand_eye = c.hand_eye.validate(&check, "hand_eye")?;
    let max_offset_mm = check.range_open_low(
        "safety.max_hand_eye_translation_mm",
        c.safety.max_hand_eye_translation_mm,
        0.0,
        2000.0,
    )?;
    let he = &c.hand_eye;
    let offset_mm = Vector3::from(he.translation_mm).norm();
    if offset_mm > max_offset_mm {
        // A lever arm this long turns each allowed camera rotation into a large flange move.
        return Err(check.invalid(
            "hand_eye.translation_mm",
            &format!("{:?} (|t| = {offset_mm:.1} mm)", he.translation_mm),
            &format!("|t| up to safety.max_hand_eye_translation_mm = {max_offset_mm} mm"),
        ));
    }
    let rate = check.range("state.rate_hz", c.state.rate_hz, 1.0, 1000.0)?;
    let controller_timeout_ms = check.range(
        "safety.controller_timeout_ms",
        c.safety.controller_timeout_ms,
        10.0,
        60_000.0,
    )?;
    let sf = &c.safety;
    let max_step_translation_m = check.range_open_low(
        "safety.max_step_translation_mm",
        sf.max_step_translation_mm,
        0.0,
        1000.0,
    )? * 1e-3;
    let max_step_rotation_rad = check
        .range_open_low(
            "safety.max_step_rotation_deg",
            sf.max_step_rotation_deg,
            0.0,
            45.0,
        )?
        .to_radians();
    check.finite("safety.workspace_min_mm", &sf.workspace_min_mm)?;
    check.finite("safety.workspace_max_mm", &sf.workspace_max_mm)?;
    if (0..3).any(|i| sf.workspace_min_mm[i] >= sf.workspace_max_mm[i]) {
        return Err(check.invalid(
            "safety.workspace_max_mm",
            &format!("{:?}", sf.workspace_max_mm),
            &format!(
                "every axis above safety.workspace_min_mm = {:?}",
                sf.workspace_min_mm
            ),
        ));
    }
    let max_distance_from_start_m = check.range_open_low(
        "safety.max_distance_from_start_mm",
        sf.max_distance_from_start_mm,
        0.0,
        5000.0,
    )? * 1e-3;
    let max_speed_mm_s =
        check.range_open_low("safety.max_speed_mm_s", sf.max_speed_mm_s, 0.0, 10_000.0)?;
    let max_command_age_ms = check.range(
        "safety.max_command_age_ms",
        sf.max_command_age_ms,
        1.0,
        60_000.0,
    )?;
    let s = &c.sim;
    let motion_ms = check.range("sim.motion_time_ms", s.motion_time_ms, 1.0, 60_000.0)?;
    check.finite("sim.initial_translation_mm", &s.initial_translation_mm)?;
    check.finite("sim.initial_rpy_deg", &s.initial_rpy_deg)?;
    let nt = check.range(
        "sim.noise_translation_mm",
        s.noise_translation_mm,
        0.0,
        10.0,
    )?;
    let nr = check.range("sim.noise_rotation_deg", s.noise_rotation_deg, 0.0, 5.0)?;
    let [r, p, y] = s.initial_rpy_deg.map(f64::to_radians);
    let initial_pose = Isometry3::from_parts(
        Translation3::from(Vector3::from(s.initial_translation_mm.map(|v| v * 1e-3))),
        UnitQuaternion::from_euler_angles(r, p, y),
    );
    // A driver's own speed may not exceed the envelope's bound on flange speed.
    let within_speed = |section: &str, speed_mm_s: f64| {
        if speed_mm_s > max_speed_mm_s {
            return Err(check.invalid(
                &format!("{section}.translation_speed_mm_s"),
                &speed_mm_s,
                &format!("up to safety.max_speed_mm_s = {max_speed_mm_s}"),
            ));
        }
        Ok(())
    };
    let driver = if c.driver == DriverKind::Hses {
        let h: HsesDriverConfig = driver_section(
            &check,
            (c.hses.as_ref(), address),
            "\"HOST:PORT\" of the controller (required with driver = \"hses\"; port 10040)",
            "the keys address, timeout_ms, read_retries, translation_speed_mm_s, \
             rotation_speed_deg_s, settle_timeout_ms, poll_interval_ms (docs/HSES.md)",
        )?;
        within_speed("hses", h.translation_speed_mm_s)?;
        DriverSettings::Hses(h)
    } else if c.driver == DriverKind::Ur {
        let u: UrDriverConfig = driver_section(
            &check,
            (c.ur.as_ref(), address),
            "the controller's host name or IP address (required with driver = \"ur\")",
            "the keys address, rtde_port, script_port, frequency_hz, connect_timeout_ms, \
             stale_timeout_ms, translation_speed_mm_s, rotation_speed_deg_s, \
             acceleration_mm_s2, stop_deceleration_mm_s2, settle_timeout_ms (docs/UR.md)",
        )?;
        within_speed("ur", u.translation_speed_mm_s)?;
        DriverSettings::Ur(u)
    } else {
        DriverSettings::Sim(SimConfig {
            initial_pose,
            motion_time_ns: (motion_ms * 1e6) as u64,
            noise_translation_m: nt * 1e-3,
            noise_rotation_rad: nr.to_radians(),
            seed: s.seed,
        })
    };
    let envelope = Envelope {
        max_step_translation_m,
        max_step_rotation_rad,
        workspace_min_m: Vector3::from(sf.workspace_min_mm) * 1e-3,
        workspace_max_m: Vector3::from(sf.workspace_max_mm) * 1e-3,
        max_distance_from_start_m,
        max_speed_m_s: max_speed_mm_s * 1e-3,
        timing: driver.timing(),
    };
    Ok(Settings {
        ipc,
        limits,
        hand_eye,
        state_period: Duration::from_secs_f64(1.0 / rate),
        controller_timeout_ns: (controller_timeout_ms * 1e6) as u64,
        envelope,
        max_command_age_ns: (max_command_age_ms * 1e6) as u64,
        driver,
    })
}

impl DriverSettings {
    /// How long the driver takes for a motion (the envelope's speed bound).
    pub fn timing(&self) -> MotionTiming {
        match self {
            Self::Sim(c) => MotionTiming::Fixed {
                ns: c.motion_time_ns,
            },
            Self::Hses(c) => MotionTiming::Speeds {
                translation_m_s: c.translation_speed_mm_s * 1e-3,
                rotation_rad_s: c.rotation_speed_deg_s.to_radians(),
            },
            Self::Ur(c) => c.timing(),
        }
    }
}

/// The configured driver, not yet configured or activated (nothing is sent here).
/// A driver's settings are validated again when it is built (`new`), so settings made in code
/// get the same checks.
pub fn make_driver(d: &DriverSettings) -> Result<Box<dyn RobotDriver>, SectionError> {
    Ok(match d {
        DriverSettings::Sim(c) => Box::new(SimDriver::new(*c)),
        DriverSettings::Hses(c) => Box::new(HsesDriver::new(c.clone())?),
        DriverSettings::Ur(c) => Box::new(UrDriver::new(c.clone())?),
    })
}

impl DaemonConfig for RobotConfig {
    type Settings = Settings;

    fn realtime(&self) -> &RealtimeSection {
        &self.realtime
    }

    fn validate(&self, path: &Path) -> Result<Settings, ConfigError> {
        validate(path, self, None)
    }
}

/// `vs-robot run`'s loading: `path` with its `[realtime]` section checked first, then the rest.
pub fn load_run(path: &Path) -> Result<(Settings, RealtimeSection), ConfigError> {
    ipc_types::daemon::load_config::<RobotConfig>(path)
}

/// `vs-robot jog` and `reset`: `path` loaded with the command line's `--driver` and
/// `--address` overrides (`[realtime]` is not used, and not checked).
pub fn load_jog(
    path: &Path,
    driver: Option<DriverKind>,
    address: Option<&str>,
) -> Result<Settings, ConfigError> {
    let mut c = load::<RobotConfig>(path)?;
    if let Some(d) = driver {
        c.driver = d;
    }
    validate(path, &c, address)
}

impl Settings {
    /// What the executor needs of these settings.
    pub fn executor(&self) -> ExecutorSettings {
        ExecutorSettings {
            limits: self.limits,
            hand_eye: self.hand_eye,
            controller_timeout_ns: self.controller_timeout_ns,
            envelope: self.envelope,
            max_command_age_ns: self.max_command_age_ns,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn shipped() -> String {
        let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/robot.toml");
        std::fs::read_to_string(p).unwrap()
    }

    fn parse(text: &str) -> Result<Settings, String> {
        let c: RobotConfig = toml::from_str(text).map_err(|e| e.to_string())?;
        validate(Path::new("robot.toml"), &c, None).map_err(|e| e.to_string())
    }

    #[test]
    fn an_unknown_driver_is_a_parse_error_naming_the_key_and_the_choices() {
        let s = parse(&shipped()).unwrap();
        assert!(matches!(s.driver, DriverSettings::Sim(_)));
        let text = shipped().replacen("driver = \"sim\"", "driver = \"abb\"", 1);
        let e = parse(&text).unwrap_err();
        assert!(
            e.contains("driver = \"abb\"")
                && e.contains("`sim`")
                && e.contains("`hses`")
                && e.contains("`ur`"),
            "{e}"
        );
    }

    #[test]
    fn the_shared_sections_keep_their_keys_in_robot_toml() {
        let text = shipped().replacen(
            "max_rotation_step_deg = 5.0",
            "max_rotation_step_deg = 46.0",
            1,
        );
        let e = parse(&text).unwrap_err();
        assert!(
            e.contains("`limits.max_rotation_step_deg`") && e.contains("(0, 45]"),
            "{e}"
        );
        let text = shipped().replacen(
            "orthonormal_tolerance = 0.1",
            "orthonormal_tolerance = 0.001",
            1,
        );
        let e = parse(&text).unwrap_err();
        assert!(e.contains("`hand_eye.rotation`"), "{e}");
    }
}
