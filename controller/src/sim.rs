//! The in-process closed loop: [`Machine`], the state machine `vs-controller` runs, driven
//! against the simulated plant of `servo::sim` (camera, noise, the robot's executed motion), so
//! that a simulated result — the study's, the in-process demo's, the tests' — is a result of
//! the daemon's logic: its probe, depth updates, checks, holds, convergence and `max_steps`.
//!
//! Time is a virtual clock advanced by a fixed [`CYCLE_NS`] per cycle (never the wall clock):
//! a run is reproducible and does not depend on the machine's load. One cycle is what the
//! daemon sees in step mode: the robot reports the last command executed and at rest, the
//! camera publishes a frame captured after that report, the machine decides, and the robot
//! executes its command (instantly; the next cycle's RobotState shows it).
//!
//! The machine's settings are the daemon's defaults (`controller.toml` with only `mode =
//! "step"`: timing checks, hold policy) with the run's servo configuration, depth source and
//! `max_steps`; the desired features and depths are the scene's view from the desired pose.

use ipc_types::ipc::IpcSettings;
use ipc_types::{
    ControllerState, FeatureFrame, Header, MotionState, PoseCommand, RobotState, ServoMode,
};
use nalgebra::{Isometry3, Vector3};
use servo::depth::DepthConfig;
use servo::sim::{Observation, Plant, Scene, ViewLost};
use servo::{Depths, Features, Increment, LawKind, ServoConfig, ServoError};

use crate::config::{self, Settings, TimingSection};
use crate::machine::{FaultReason, Machine, Row, Violation};

/// Virtual time per cycle (a 10 Hz step-mode loop; well inside the default timing checks).
pub const CYCLE_NS: u64 = 100_000_000;
/// Cycles in a row in which the machine commands no motion before the run is given up: the
/// plant stands still, so the daemon would wait for ever (a law that refuses every frame, a
/// hold it does not leave). Ends as [`Outcome::Refused`] with the refusal, or
/// [`Outcome::Stalled`].
pub const STALL_CYCLES: usize = 20;

/// The clock at the first cycle; sessions start before it.
const T0_NS: u64 = 1_000_000_000;
const CONTROLLER_SESSION: u64 = 3;
const CAMERA_SESSION: u64 = 2;
const ROBOT_SESSION: u64 = 1;

/// Where the law's depths come from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum DepthSource {
    /// The true depths (an oracle, [`Machine::with_depth_oracle`]; not a daemon setting).
    True,
    /// Eq 4 after the probe motion, then refined after every step (`depth = "estimated"`).
    Estimated(DepthConfig),
    /// One constant depth for every point (`depth = { constant_m = … }`).
    Constant(f64),
    /// No probe: `start_m` for every point at first, then eq 4 from every executed motion
    /// (`depth = { start_m = … }`).
    Tracked { start_m: f64, config: DepthConfig },
}

/// Settings of one simulated run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimConfig {
    pub servo: ServoConfig,
    pub depth: DepthSource,
    /// Gaussian feature noise, in pixels (each coordinate).
    pub noise_px: f64,
    /// The machine's `max_steps` (1 to 100 000, as in controller.toml): servo steps at most
    /// (the probe does not count); one more frame without convergence faults the machine
    /// ([`Outcome::StepLimit`]).
    pub max_steps: usize,
    pub seed: u64,
    /// A hand-eye calibration error `E = M_cal⁻¹ M_true`, executed as `servo::sim::executed`
    /// says; the controller (depth estimation included) still believes the commanded
    /// increment was executed. `None`: perfect calibration.
    pub execution: Option<Isometry3<f64>>,
}

impl Default for SimConfig {
    fn default() -> Self {
        Self {
            servo: ServoConfig::default(),
            depth: DepthSource::Estimated(DepthConfig::default()),
            noise_px: 0.0,
            max_steps: 200,
            seed: 0,
            execution: None,
        }
    }
}

/// One commanded motion (holds are not motions: [`SimRun::holds`]).
#[derive(Debug, Clone, PartialEq)]
pub struct StepRecord {
    /// 0 for a probe, then 1, 2, … for servo steps (the machine's step count).
    pub step: usize,
    pub probe: bool,
    /// The (noisy) features the command was computed from.
    pub features: Vec<[f64; 2]>,
    /// Max coordinate error of those features.
    pub error: f64,
    pub increment: Increment,
    pub k: f64,
    pub lambda: f64,
    pub limited: bool,
    /// The depths the law used (empty for a probe).
    pub depths: Vec<f64>,
    /// Camera pose in the desired frame after the step.
    pub pose_after: Isometry3<f64>,
}

/// How a run ended.
#[derive(Debug, Clone, PartialEq)]
pub enum Outcome {
    Converged,
    /// The machine faulted on `max_steps` steps without convergence.
    StepLimit,
    /// A feature left the image.
    LeftImage,
    /// A point went behind the camera.
    BehindCamera,
    /// The servo core refused: the settings ([`Machine::new`]), three failed depth probes (the
    /// last failure), or every frame for [`STALL_CYCLES`] cycles (the last refusal).
    Refused(ServoError),
    /// The machine faulted on a check (`violation_policy = "fault"`; the simulation's timing
    /// passes every check, and its policy is the default `hold`).
    Fault(Violation),
    /// No motion for [`STALL_CYCLES`] cycles and no refusal to name: the machine's state then.
    Stalled(ControllerState),
}

/// The trace of a run.
#[derive(Debug, Clone, PartialEq)]
pub struct SimRun {
    pub outcome: Outcome,
    /// Every commanded motion, probes included.
    pub records: Vec<StepRecord>,
    /// The machine's summary rows (one per servo step, as the daemon's `--summary` has them).
    pub rows: Vec<Row>,
    /// Motions commanded (probes included; holds not).
    pub commands: usize,
    /// Holds commanded (the one that goes with convergence included).
    pub holds: usize,
    pub features_in_view_every_step: bool,
    /// Final camera pose in the desired camera frame.
    pub final_pose: Isometry3<f64>,
    /// Final (noisy) features.
    pub final_features: Vec<[f64; 2]>,
    /// Largest mean depth of the points over the run (camera retreat).
    pub max_mean_depth: f64,
    /// RMS point error of the final (noisy) features, px (the camera's mean focal length).
    pub final_image_error_px: f64,
    /// Servo steps in the coarse phase (to the paper's threshold) and in the fine phase.
    pub coarse_steps: usize,
    pub fine_steps: usize,
}

impl SimRun {
    pub fn converged(&self) -> bool {
        self.outcome == Outcome::Converged
    }
}

fn to_vec(f: &Features) -> Vec<[f64; 2]> {
    f.points().iter().map(|p| [p.x, p.y]).collect()
}

fn ms(v: f64) -> u64 {
    (v * 1e6) as u64
}

/// The machine's settings for a run: the daemon's defaults around `cfg`.
pub fn settings(
    desired: Features,
    desired_depths: Depths,
    cfg: &SimConfig,
) -> Result<Settings, ServoError> {
    let n = desired.len();
    let (depth, desired_depths) = match cfg.depth {
        DepthSource::Estimated(d) => (config::DepthSource::Estimated(d), desired_depths),
        DepthSource::Constant(z) => {
            let d = Depths::constant("constant depth", n, z)?;
            // As in controller.toml: one depth for every point, desired ones included, except
            // for the 2½-D law, whose desired depths come from its taught plane.
            let desired_depths = if cfg.servo.law.kind == LawKind::TwoHalfD {
                config::plane_depths(&cfg.servo.law.plane, &desired)?
            } else {
                d
            };
            (config::DepthSource::Constant(d), desired_depths)
        }
        DepthSource::Tracked { start_m, config } => (
            config::DepthSource::Tracked {
                config,
                start: Depths::constant("start depth", n, start_m)?,
            },
            desired_depths,
        ),
        // The oracle's depths come with every frame; the constant is never read.
        DepthSource::True => (
            config::DepthSource::Constant(desired_depths),
            desired_depths,
        ),
    };
    // controller.toml's range: the machine reserves a summary row per step up front.
    let max_steps = u32::try_from(cfg.max_steps)
        .ok()
        .filter(|n| (1..=100_000).contains(n))
        .ok_or(ServoError::InvalidParameter {
            key: "max_steps",
            value: cfg.max_steps as f64,
            allowed: "[1, 100000]",
        })?;
    let t = TimingSection::default();
    Ok(Settings {
        mode: ServoMode::Step,
        exit_on_converged: true,
        // Never opened: the loop runs in this process.
        ipc: IpcSettings::default(),
        servo: cfg.servo,
        desired,
        desired_depths: Some(desired_depths),
        depth,
        max_steps,
        cycle_time_ns: ms(t.cycle_time_ms),
        compute_budget_ns: ms(t.compute_budget_ms),
        feature_deadline_ns: ms(t.feature_deadline_ms),
        max_frame_age_ns: ms(t.max_frame_age_ms),
        command_deadline_ns: ms(t.command_deadline_ms),
        robot_timeout_ns: ms(t.robot_timeout_ms),
        max_robot_state_age_ns: ms(t.max_robot_state_age_ms),
        status_period_ns: (1e9 / t.status_rate_hz) as u64,
        policy: t.violation_policy,
    })
}

/// The camera's frame of an observation, captured after the RobotState `state_seq`.
fn frame(scene: &Scene, o: &Observation, seq: u64, state_seq: u64, t: u64) -> FeatureFrame {
    let mut f = FeatureFrame {
        header: Header {
            seq,
            stamp_ns: t + 2_000_000,
        },
        session_ns: CAMERA_SESSION,
        frame_seq: seq,
        robot_state_seq: state_seq,
        capture_ns: t + 1_000_000,
        detect_ns: t + 2_000_000,
        publish_ns: t + 2_000_000,
        ..Default::default()
    };
    f.set_valid_points(o.features.points().iter().map(|p| {
        let px = scene.intrinsics.to_pixel(*p);
        ([p.x, p.y], [px.x, px.y])
    }));
    f
}

/// The robot's report: the last command executed and at rest (holding after a hold).
fn robot_state(seq: u64, last: Option<&PoseCommand>, t: u64) -> RobotState {
    let motion = if last.is_some_and(PoseCommand::is_hold) {
        MotionState::Holding
    } else {
        MotionState::Settled
    };
    RobotState {
        header: Header { seq, stamp_ns: t },
        session_ns: ROBOT_SESSION,
        // The flange pose is not modelled (the machine does not read it).
        rotation_xyzw: [0.0, 0.0, 0.0, 1.0],
        last_command_seq: last.map_or(0, |c| c.header.seq),
        command_session_ns: CONTROLLER_SESSION,
        settled_ns: t,
        motion_state: motion.as_u8(),
        ..Default::default()
    }
}

/// Runs the closed loop from `start_pose` (the camera in the desired frame).
pub fn run(scene: &Scene, start_pose: Isometry3<f64>, cfg: &SimConfig) -> SimRun {
    let mut out = SimRun {
        outcome: Outcome::StepLimit,
        records: Vec::new(),
        rows: Vec::new(),
        commands: 0,
        holds: 0,
        features_in_view_every_step: true,
        final_pose: start_pose,
        final_features: Vec::new(),
        max_mean_depth: 0.0,
        final_image_error_px: f64::NAN,
        coarse_steps: 0,
        fine_steps: 0,
    };
    out.outcome = simulate(scene, start_pose, cfg, &mut out);
    if matches!(out.outcome, Outcome::LeftImage | Outcome::BehindCamera) {
        out.features_in_view_every_step = false;
    }
    out
}

/// A motion the machine commanded in a cycle and the robot executed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Motion {
    pub command: PoseCommand,
    pub increment: Increment,
    /// The depth probe (else a servo step).
    pub probe: bool,
}

/// What one cycle did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Cycle {
    /// The camera's view the machine was given.
    pub observation: Observation,
    pub motion: Option<Motion>,
    /// The machine commanded a hold.
    pub held: bool,
}

/// The closed loop cycle by cycle ([`run`] records it): the machine, the plant, the clock. A
/// cycle allocates nothing (`controller/tests/sim_no_alloc.rs`).
pub struct Loop<'a> {
    machine: Machine,
    plant: Plant<'a>,
    oracle: bool,
    last: Option<PoseCommand>,
    cycle: u64,
    t: u64,
}

impl<'a> Loop<'a> {
    /// The machine for `cfg` and the plant at `start_pose`; the outcome if there is no run.
    pub fn new(
        scene: &'a Scene,
        start_pose: Isometry3<f64>,
        cfg: &SimConfig,
    ) -> Result<Self, Outcome> {
        let (desired, desired_depths) = scene
            .view(&Isometry3::identity())
            .ok_or(Outcome::BehindCamera)?;
        let s = settings(desired, desired_depths, cfg).map_err(Outcome::Refused)?;
        let oracle = cfg.depth == DepthSource::True;
        let machine = if oracle {
            Machine::with_depth_oracle(s, CONTROLLER_SESSION)
        } else {
            Machine::new(s, CONTROLLER_SESSION)
        }
        .map_err(Outcome::Refused)?;
        Ok(Self {
            machine,
            plant: Plant::new(scene, start_pose, cfg.noise_px, cfg.seed, cfg.execution),
            oracle,
            last: None,
            cycle: 0,
            t: T0_NS,
        })
    }

    pub fn machine(&self) -> &Machine {
        &self.machine
    }

    pub fn plant(&self) -> &Plant<'a> {
        &self.plant
    }

    /// One cycle: RobotState, frame, tick, decision, execution. `Err` when the plant has no
    /// view to give (the run is over).
    pub fn cycle(&mut self) -> Result<Cycle, Outcome> {
        self.cycle += 1;
        let (m, t) = (&mut self.machine, self.t);
        self.t += CYCLE_NS;
        m.on_robot_state(&robot_state(self.cycle, self.last.as_ref(), t), t);
        let o = self.plant.observe().map_err(|e| match e {
            ViewLost::LeftImage => Outcome::LeftImage,
            ViewLost::BehindCamera => Outcome::BehindCamera,
            ViewLost::Invalid(e) => Outcome::Refused(e),
        })?;
        let f = frame(self.plant.scene(), &o, self.cycle, self.cycle, t);
        let received = f.header.stamp_ns;
        if self.oracle {
            m.on_frame_with_depths(&f, &o.depths, received);
        } else {
            m.on_frame(&f, received);
        }
        let now = received + 1_000_000;
        m.on_tick(now);
        m.decide(now, || now);
        let mut out = Cycle {
            observation: o,
            motion: None,
            held: false,
        };
        if let Some(c) = m.take_command() {
            if c.is_hold() {
                out.held = true;
            } else {
                let increment = Increment::new(
                    Vector3::from(c.translation_m),
                    Vector3::from(c.rotation_rad),
                );
                self.plant.execute(&increment);
                out.motion = Some(Motion {
                    command: c,
                    increment,
                    probe: m.state() == ControllerState::DepthProbe,
                });
            }
            self.last = Some(c);
        }
        Ok(out)
    }

    /// How the machine ended the run, once it has ([`Machine::should_exit`]).
    pub fn ended(&self) -> Option<Outcome> {
        let m = &self.machine;
        if !m.should_exit() {
            return None;
        }
        Some(if m.converged() {
            Outcome::Converged
        } else {
            match m.fault_reason() {
                Some(FaultReason::MaxSteps) => Outcome::StepLimit,
                Some(FaultReason::ProbeFailed(e)) => Outcome::Refused(e.clone()),
                Some(FaultReason::Violation(v)) => Outcome::Fault(*v),
                None => Outcome::Stalled(m.state()),
            }
        })
    }
}

fn simulate(
    scene: &Scene,
    start_pose: Isometry3<f64>,
    cfg: &SimConfig,
    out: &mut SimRun,
) -> Outcome {
    let mut lp = match Loop::new(scene, start_pose, cfg) {
        Ok(l) => l,
        Err(o) => return o,
    };
    let desired = lp.machine().settings().desired;
    // The features of every frame, by frame_seq − 1 (a command names the frame it answers).
    let mut seen: Vec<Features> = Vec::new();
    let mut idle = 0;
    loop {
        let c = match lp.cycle() {
            Ok(c) => c,
            Err(o) => return o,
        };
        let o = &c.observation;
        let z = o.depths.as_slice();
        let mean = z.iter().sum::<f64>() / z.len().max(1) as f64;
        out.max_mean_depth = out.max_mean_depth.max(mean);
        out.final_features = to_vec(&o.features);
        seen.push(o.features);
        out.holds += usize::from(c.held);
        if let Some(mv) = &c.motion {
            out.commands += 1;
            let features = usize::try_from(mv.command.frame_seq)
                .ok()
                .and_then(|i| seen.get(i.wrapping_sub(1)))
                .unwrap_or(&o.features);
            let m = lp.machine();
            let st = m.status_snapshot();
            out.records.push(StepRecord {
                step: if mv.probe { 0 } else { st.step as usize },
                probe: mv.probe,
                features: to_vec(features),
                error: features.max_abs_error(&desired),
                increment: mv.increment,
                k: mv.command.k,
                lambda: mv.command.lambda,
                limited: !mv.probe && st.limit_bound != 0,
                depths: if mv.probe {
                    Vec::new()
                } else {
                    m.depths()
                        .map(|d| d.as_slice().to_vec())
                        .unwrap_or_default()
                },
                pose_after: lp.plant().pose(),
            });
        }
        let rows = lp.machine().rows();
        out.rows
            .extend_from_slice(rows.get(out.rows.len()..).unwrap_or_default());
        out.final_pose = lp.plant().pose();
        out.final_image_error_px = servo::convergence::rms_error(&o.features, &desired)
            / scene.intrinsics.pixel_in_normalized();
        let (coarse, fine) = lp.machine().phase_steps();
        (out.coarse_steps, out.fine_steps) = (coarse as usize, fine as usize);
        if let Some(end) = lp.ended() {
            return end;
        }
        idle = if c.motion.is_some() { 0 } else { idle + 1 };
        if idle >= STALL_CYCLES {
            return match lp.machine().last_refusal() {
                Some(e) => Outcome::Refused(e.clone()),
                None => Outcome::Stalled(lp.machine().state()),
            };
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_settings_are_the_daemons_defaults_around_the_run() {
        let scene = Scene::paper();
        let (d, z) = scene
            .view(&Isometry3::identity())
            .unwrap_or_else(|| panic!("in front"));
        let s = settings(d, z, &SimConfig::default()).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(s.policy, config::Policy::Hold);
        assert_eq!(s.mode, ServoMode::Step);
        assert_eq!(s.max_steps, 200);
        // Every cycle of the virtual clock passes the daemon's timing checks.
        assert!(CYCLE_NS < s.cycle_time_ns && 2 * CYCLE_NS < s.max_frame_age_ns);
        assert!(CYCLE_NS < s.feature_deadline_ns);
        for bad in [0, 100_001] {
            let cfg = SimConfig {
                max_steps: bad,
                ..SimConfig::default()
            };
            assert!(matches!(
                settings(d, z, &cfg),
                Err(ServoError::InvalidParameter {
                    key: "max_steps",
                    ..
                })
            ));
        }
    }
}
