//! `vs-calibrate hand-eye --collect`: drive the robot through generated poses around the
//! current one, take an image at each, and write samples.json.
//!
//! The poses tilt the camera about a point `board_distance_m` ahead of it (where the board
//! is) about varied axes, and turn it about its optical axis, so the flange rotations between
//! samples are about different axes (what hand-eye calibration needs). Every motion goes to
//! the robot through its driver in steps, each judged by vs-robot's `[safety]` envelope
//! ([`Envelope::check`], the session starting where the collection starts) before it is sent:
//! a pose whose path would leave the envelope anywhere is skipped before anything moves, and
//! a step the envelope refuses on the way (the robot drifted) holds the robot and ends the run.

use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use std::cell::RefCell;
use std::rc::Rc;

use camera_adapter::source::{FrameSource, ImageSink, SourceError};
use ipc_types::MotionState;
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use opencv::core::{Mat, MatTraitConst};
use robot_adapter::driver::{Lifecycle, RobotDriver};
use robot_adapter::envelope::Envelope;

use crate::CalibError;
use crate::handeye::{PoseMmDeg, Sample};

/// What poses to generate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CollectPlan {
    pub poses: usize,
    /// Distance from the camera to the board: the pivot of the tilts (m).
    pub board_distance_m: f64,
    pub max_tilt_rad: f64,
    pub max_roll_rad: f64,
}

impl CollectPlan {
    pub fn validate(&self) -> Result<(), CalibError> {
        let bad = |option, value: f64, allowed| {
            Err(CalibError::BadOption {
                option,
                value: format!("{value}"),
                allowed,
            })
        };
        if !(4..=200).contains(&self.poses) {
            return bad("--poses", self.poses as f64, "4..=200");
        }
        if !(self.board_distance_m > 0.05 && self.board_distance_m < 5.0) {
            return bad(
                "--board-distance-mm",
                self.board_distance_m * 1e3,
                "(50, 5000) mm",
            );
        }
        if !(self.max_tilt_rad > 1f64.to_radians() && self.max_tilt_rad <= 45f64.to_radians()) {
            return bad(
                "--max-tilt-deg",
                self.max_tilt_rad.to_degrees(),
                "(1, 45] deg",
            );
        }
        if !(0.0..=90f64.to_radians()).contains(&self.max_roll_rad) {
            return bad(
                "--max-roll-deg",
                self.max_roll_rad.to_degrees(),
                "[0, 90] deg",
            );
        }
        Ok(())
    }

    /// The camera poses, each relative to the start camera frame: tilts about axes spread
    /// round the optical axis (golden angle), of varied size, through the point
    /// `board_distance_m` ahead; and a roll about the optical axis.
    pub fn camera_moves(&self) -> Vec<Isometry3<f64>> {
        let pivot = Vector3::new(0.0, 0.0, self.board_distance_m);
        let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
        (0..self.poses)
            .map(|i| {
                let k = i as f64;
                let phi = k * golden;
                let frac = (k * 0.618_034).fract();
                let tilt = self.max_tilt_rad * (0.35 + 0.65 * frac);
                let axis = Vector3::new(phi.cos(), phi.sin(), 0.0);
                let roll = self.max_roll_rad * (k * 2.4).sin();
                let r = UnitQuaternion::from_scaled_axis(axis * tilt)
                    * UnitQuaternion::from_scaled_axis(Vector3::z() * roll);
                // Rotate about the pivot: x ↦ pivot + R·(x − pivot).
                Isometry3::from_parts(Translation3::from(pivot - r * pivot), r)
            })
            .collect()
    }
}

/// Time, passed in: the real clock in the binary, the same in tests (the sim driver's motion
/// time is on it).
pub trait Clock {
    fn now_ns(&self) -> u64;
    fn sleep(&self, d: Duration);
}

/// CLOCK_MONOTONIC.
#[derive(Debug, Default, Clone, Copy)]
pub struct MonotonicClock;

impl Clock for MonotonicClock {
    fn now_ns(&self) -> u64 {
        ipc_types::ipc::monotonic_ns()
    }
    fn sleep(&self, d: Duration) {
        std::thread::sleep(d);
    }
}

/// Takes an image at the flange pose the robot reports once it has settled there at
/// `settled_ns` (a real camera ignores the pose but must not hand over a frame exposed before
/// `settled_ns`; the simulated one renders the board from the pose).
pub trait Capture {
    fn capture(
        &mut self,
        base_from_flange: &Isometry3<f64>,
        settled_ns: u64,
        clock: &dyn Clock,
    ) -> Result<Mat, CalibError>;
}

/// Where each generated pose ended.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct PoseOutcome {
    pub index: usize,
    /// `"captured"` or why not (`"skipped: …"`: the envelope refused its path, nothing moved).
    pub outcome: String,
}

/// What `--collect` did.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct CollectReport {
    pub samples: Vec<Sample>,
    pub poses: Vec<PoseOutcome>,
    pub samples_file: String,
}

/// Steps are kept to this fraction of the envelope's per-step bounds.
const STEP_FRACTION: f64 = 0.8;

/// The driver's and the envelope's settings a collection needs.
pub struct Robot<'a> {
    pub driver: &'a mut dyn RobotDriver,
    pub envelope: Envelope,
    /// The calibrated (or nominal) M_ex from robot.toml: where to put the flange so that the
    /// camera tilts about the board point. Its error only changes the poses, not the samples.
    pub hand_eye: Isometry3<f64>,
    pub settle_timeout: Duration,
}

fn steps_to(envelope: &Envelope, from: &Isometry3<f64>, to: &Isometry3<f64>) -> usize {
    let m = from.inverse() * to;
    let t = m.translation.vector.norm() / (envelope.max_step_translation_m * STEP_FRACTION);
    let r = m.rotation.angle() / (envelope.max_step_rotation_rad * STEP_FRACTION);
    (t.max(r).ceil() as usize).max(1)
}

/// The interpolated path from `from` to `to` as flange motions (each in the flange frame it
/// starts from), and the first envelope breach on it, if any.
fn path(
    envelope: &Envelope,
    from: &Isometry3<f64>,
    to: &Isometry3<f64>,
    start: &Isometry3<f64>,
) -> Result<(), String> {
    let n = steps_to(envelope, from, to);
    let mut cur = *from;
    for k in 1..=n {
        let next = from.lerp_slerp(to, k as f64 / n as f64);
        let step = cur.inverse() * next;
        envelope
            .check(&cur, &step, start)
            .map_err(|b| format!("{} ({b:?})", b.name()))?;
        cur = next;
    }
    Ok(())
}

/// Moves the flange to `to` in envelope-checked steps; returns the pose the robot reports.
fn move_to(
    robot: &mut Robot<'_>,
    clock: &dyn Clock,
    to: &Isometry3<f64>,
    start: &Isometry3<f64>,
    stop: &AtomicBool,
) -> Result<Isometry3<f64>, CalibError> {
    let mut cur = read_settled(robot, clock)?;
    let n = steps_to(&robot.envelope, &cur, to);
    for k in 0..n {
        if stop.load(Ordering::Relaxed) {
            return Err(CalibError::Robot("interrupted".to_owned()));
        }
        // Re-planned from where the robot is: each step goes 1/(steps left) of the way.
        let next = cur.lerp_slerp(to, 1.0 / (n - k) as f64);
        let step = cur.inverse() * next;
        robot.envelope.check(&cur, &step, start).map_err(|b| {
            let _ = robot.driver.hold(clock.now_ns());
            CalibError::Robot(format!(
                "the envelope refused a step on the way: {}",
                b.name()
            ))
        })?;
        robot
            .driver
            .command(&step, clock.now_ns())
            .map_err(|e| CalibError::Robot(e.to_string()))?;
        cur = wait_settled(robot, clock, stop)?;
    }
    Ok(cur)
}

fn read_settled(robot: &mut Robot<'_>, clock: &dyn Clock) -> Result<Isometry3<f64>, CalibError> {
    let st = robot
        .driver
        .read_state(clock.now_ns())
        .map_err(|e| CalibError::Robot(e.to_string()))?;
    match st.motion {
        MotionState::Settled | MotionState::Holding => Ok(st.pose),
        other => Err(CalibError::Robot(format!(
            "the robot is not at rest ({other:?})"
        ))),
    }
}

fn wait_settled(
    robot: &mut Robot<'_>,
    clock: &dyn Clock,
    stop: &AtomicBool,
) -> Result<Isometry3<f64>, CalibError> {
    let t0 = clock.now_ns();
    loop {
        let st = robot
            .driver
            .read_state(clock.now_ns())
            .map_err(|e| CalibError::Robot(e.to_string()))?;
        match st.motion {
            MotionState::Settled => return Ok(st.pose),
            MotionState::Moving => {}
            other => return Err(CalibError::Robot(format!("the motion stopped: {other:?}"))),
        }
        if stop.load(Ordering::Relaxed) {
            let _ = robot.driver.hold(clock.now_ns());
            return Err(CalibError::Robot("interrupted".to_owned()));
        }
        if clock.now_ns().saturating_sub(t0) > robot.settle_timeout.as_nanos() as u64 {
            let _ = robot.driver.hold(clock.now_ns());
            return Err(CalibError::Robot(format!(
                "the robot did not settle within {:?}",
                robot.settle_timeout
            )));
        }
        clock.sleep(Duration::from_millis(2));
    }
}

/// Runs a collection: each planned pose whose path stays in the envelope is visited and
/// captured (`save(index, image)` stores the image and returns the path samples.json names);
/// at the end the robot goes back to where it started (not after an error).
pub fn collect(
    robot: &mut Robot<'_>,
    camera: &mut dyn Capture,
    clock: &dyn Clock,
    plan: &CollectPlan,
    save: &mut dyn FnMut(usize, &Mat) -> Result<String, CalibError>,
    stop: &AtomicBool,
) -> Result<(Vec<Sample>, Vec<PoseOutcome>), CalibError> {
    plan.validate()?;
    let drv = |e: robot_adapter::driver::DriverError| CalibError::Robot(e.to_string());
    if robot.driver.lifecycle() == Lifecycle::Unconfigured {
        robot.driver.configure().map_err(drv)?;
    }
    if robot.driver.lifecycle() == Lifecycle::Inactive {
        robot.driver.activate().map_err(drv)?;
    }
    let start = read_settled(robot, clock)?;
    let start_camera = start * robot.hand_eye;
    let mut samples = Vec::new();
    let mut outcomes = Vec::new();
    let result = (|| {
        for (i, m) in plan.camera_moves().iter().enumerate() {
            let target = start_camera * m * robot.hand_eye.inverse();
            let here = read_settled(robot, clock)?;
            if let Err(why) = path(&robot.envelope, &here, &target, &start) {
                tracing::warn!(pose = i, "skipped: {why}");
                outcomes.push(PoseOutcome {
                    index: i,
                    outcome: format!("skipped: {why}"),
                });
                continue;
            }
            let at = move_to(robot, clock, &target, &start, stop)?;
            let image = camera.capture(&at, clock.now_ns(), clock)?;
            let file = save(i, &image)?;
            samples.push(Sample {
                flange_pose: PoseMmDeg::from_isometry(&at),
                image: file,
            });
            outcomes.push(PoseOutcome {
                index: i,
                outcome: "captured".to_owned(),
            });
            tracing::info!(pose = i, "captured");
        }
        Ok::<(), CalibError>(())
    })();
    // Back to the start after a complete run; after an error the robot stays where it
    // stopped (held), for a person to look at.
    result?;
    if samples.is_empty() {
        // Nothing was commanded (every pose was skipped before it moved): no move back either.
        return Err(CalibError::EnvelopeRefusesAll {
            poses: outcomes.len(),
            first: outcomes
                .first()
                .map(|o| o.outcome.trim_start_matches("skipped: ").to_owned())
                .unwrap_or_default(),
        });
    }
    move_to(robot, clock, &start, &start, stop)?;
    Ok((samples, outcomes))
}

/// A simulated camera on the flange looking at a board fixed in the base frame, rendered with
/// exact ground truth (the true M_ex may differ from the robot's calibrated one).
pub struct SimBoardCapture {
    pub renderer: camera_adapter::render::Renderer,
    pub board: camera_adapter::render::board::Board,
    pub base_from_board: Isometry3<f64>,
    /// The true camera frame in the flange frame.
    pub m_ex: Isometry3<f64>,
    pub options: camera_adapter::render::RenderOptions,
    frames: u64,
}

impl SimBoardCapture {
    pub fn new(
        renderer: camera_adapter::render::Renderer,
        board: camera_adapter::render::board::Board,
        base_from_board: Isometry3<f64>,
        m_ex: Isometry3<f64>,
        options: camera_adapter::render::RenderOptions,
    ) -> Self {
        Self {
            renderer,
            board,
            base_from_board,
            m_ex,
            options,
            frames: 0,
        }
    }

    /// camera.toml's `sim-image` camera (its lens, blur, noise and true M_ex) looking at the
    /// calibration board placed `plan.board_distance_m` ahead of the camera at the start flange
    /// pose `start`.
    pub fn from_config(
        sim: &camera_adapter::sources::sim_image::SimImageConfig,
        detector: &crate::board::BoardDetector,
        start: &Isometry3<f64>,
        plan: &CollectPlan,
    ) -> Result<Self, CalibError> {
        let board = detector.render_board(0.02)?;
        let renderer = camera_adapter::render::Renderer::new(sim.intrinsics, sim.distortion)
            .map_err(|e| CalibError::Camera(format!("sim camera: {e}")))?;
        let base_from_board =
            Self::board_ahead(&board, &(start * sim.hand_eye), plan.board_distance_m);
        Ok(Self::new(
            renderer,
            board,
            base_from_board,
            sim.hand_eye,
            camera_adapter::render::RenderOptions {
                supersample: sim.supersample,
                // Seeded per frame at capture.
                ..camera_adapter::render::RenderOptions::camera(
                    sim.blur_sigma_px,
                    sim.noise_sigma_grey,
                    0,
                )
            },
        ))
    }

    /// The board centred `distance_m` ahead of the camera at `base_from_camera`, facing it.
    pub fn board_ahead(
        board: &camera_adapter::render::board::Board,
        base_from_camera: &Isometry3<f64>,
        distance_m: f64,
    ) -> Isometry3<f64> {
        let (w, h) = (
            board.cols as f64 * board.square_m,
            board.rows as f64 * board.square_m,
        );
        base_from_camera * Isometry3::translation(-w / 2.0, -h / 2.0, distance_m)
    }
}

impl Capture for SimBoardCapture {
    fn capture(
        &mut self,
        base_from_flange: &Isometry3<f64>,
        _settled_ns: u64,
        _clock: &dyn Clock,
    ) -> Result<Mat, CalibError> {
        let camera_from_board = (base_from_flange * self.m_ex).inverse() * self.base_from_board;
        let opts = camera_adapter::render::RenderOptions {
            seed: self.options.seed.wrapping_add(self.frames),
            ..self.options.clone()
        };
        self.frames += 1;
        let out = self
            .renderer
            .render_board(&self.board, &camera_from_board, &opts)
            .map_err(|e| CalibError::Camera(format!("sim camera: {e}")))?;
        Ok(out.image.as_mat()?.try_clone()?)
    }
}

/// Frames a camera may hand over from before the robot settled (a streaming camera's queued
/// buffers) before the capture gives up.
pub const MAX_STALE_FRAMES: usize = 16;

/// A camera.toml image source (`files`, `video`, `v4l2`, `genicam`), built as vs-camera builds
/// it ([`camera_adapter::config::open_source`]): its detector runs as in the daemon and every
/// captured grey image comes back through [`FrameSource::set_image_sink`].
pub struct SourceCapture {
    source: Box<dyn FrameSource>,
    grabbed: Rc<RefCell<Option<(Mat, u64)>>>,
}

/// Keeps the last image the source captured, with its exposure stamp: the source captures
/// into `buf`, and a filled image is kept as a `Mat` of its own (the source reuses the buffer).
struct Grab {
    buf: Vec<u8>,
    size: (u32, u32),
    out: Rc<RefCell<Option<(Mat, u64)>>>,
}

impl ImageSink for Grab {
    fn buffer(&mut self, width: u32, height: u32) -> Option<&mut [u8]> {
        self.buf.resize(width as usize * height as usize, 0);
        self.size = (width, height);
        Some(&mut self.buf)
    }

    fn filled(&mut self, capture_ns: u64) {
        let (w, h) = self.size;
        // A failed copy keeps nothing: the capture then reports a frame without its image.
        let copy = i32::try_from(h)
            .ok()
            .zip(i32::try_from(w).ok())
            .and_then(|(rows, cols)| Mat::new_rows_cols_with_data(rows, cols, &self.buf).ok())
            .and_then(|m| m.try_clone().ok())
            .map(|m| (m, capture_ns));
        *self.out.borrow_mut() = copy;
    }
}

impl SourceCapture {
    /// `source`: an image source (`sim-points` has no images and is refused).
    pub fn new(mut source: Box<dyn FrameSource>) -> Result<Self, CalibError> {
        let grabbed = Rc::new(RefCell::new(None));
        let grab = Grab {
            buf: Vec::new(),
            size: (0, 0),
            out: Rc::clone(&grabbed),
        };
        if !source.set_image_sink(Box::new(grab)) {
            return Err(CalibError::Camera(format!(
                "source `{}` produces no images",
                source.name()
            )));
        }
        Ok(Self { source, grabbed })
    }
}

impl Capture for SourceCapture {
    fn capture(
        &mut self,
        _base_from_flange: &Isometry3<f64>,
        settled_ns: u64,
        clock: &dyn Clock,
    ) -> Result<Mat, CalibError> {
        let name = self.source.name();
        for _ in 0..MAX_STALE_FRAMES {
            self.grabbed.borrow_mut().take();
            // The frame's detection is the daemon's (the servo target's), not used here.
            let frame = self
                .source
                .next_frame(None, clock.now_ns())
                .map_err(|e| match e {
                    SourceError::EndOfStream => CalibError::Camera(format!(
                        "source `{name}` ran out of images (fewer than the poses)"
                    )),
                    e => CalibError::Camera(format!("source `{name}`: {e}")),
                })?;
            let Some((image, capture_ns)) = self.grabbed.borrow_mut().take() else {
                return Err(CalibError::Camera(format!(
                    "source `{name}` gave a frame without its image"
                )));
            };
            if capture_ns >= settled_ns && frame.capture_ns >= settled_ns {
                return Ok(image);
            }
        }
        Err(CalibError::Camera(format!(
            "source `{name}` gave no frame exposed after the robot settled in {MAX_STALE_FRAMES} \
             frames"
        )))
    }
}

/// `--collect` from the config files: robot.toml's driver and envelope, camera.toml's source.
/// `sim-image` renders the calibration board (not the servo target), placed `board_distance_m`
/// ahead of the start camera and seen through `[sim_points.hand_eye]` as the true M_ex; every
/// other image source (`files`, `video`, `v4l2`, `genicam`) is captured as vs-camera captures
/// it, after the robot has settled at each pose. Images go to `image_dir`, the samples to
/// `samples` (not written when the collection fails).
pub fn run_from_configs(
    robot_toml: &Path,
    camera_toml: &Path,
    detector: &crate::board::BoardDetector,
    plan: &CollectPlan,
    image_dir: &Path,
    samples: &Path,
    stop: &AtomicBool,
) -> Result<CollectReport, CalibError> {
    use camera_adapter::config::SourceSettings;
    let robot_settings = robot_adapter::config::load_jog(robot_toml, None, None)?;
    let camera = camera_adapter::config::load_settings(camera_toml)?;
    let camera_err = |reason: String| CalibError::File {
        file: camera_toml.display().to_string(),
        reason,
    };
    if matches!(camera.source, SourceSettings::SimPoints(_)) {
        return Err(camera_err(
            "`source = \"sim-points\"` has no images to calibrate from: use an image source \
             (sim-image, files, video, v4l2, genicam)"
                .to_owned(),
        ));
    }
    // A latched robot fault waits for a person (`vs-robot reset`), here as in vs-robot.
    let latch = robot_adapter::latch::LatchFile::for_system(&robot_settings.ipc);
    let latched = latch.load().map_err(|e| CalibError::File {
        file: latch.path().display().to_string(),
        reason: format!("cannot read the robot's fault latch: {e}"),
    })?;
    if let Some(cause) = latched {
        return Err(CalibError::Robot(format!(
            "a robot fault is latched in {} ({}); reset it with `vs-robot reset` first",
            latch.path().display(),
            cause.trim()
        )));
    }
    // The camera opens before the robot is touched: a camera that cannot start moves nothing.
    let real = if matches!(camera.source, SourceSettings::SimImage(_)) {
        None
    } else {
        let source = camera_adapter::config::open_source(&camera, None)
            .map_err(|e| camera_err(format!("cannot open the camera: {e}")))?;
        Some(SourceCapture::new(source).map_err(|e| camera_err(e.to_string()))?)
    };
    let mut driver = robot_adapter::config::make_driver(&robot_settings.driver)
        .map_err(|e| CalibError::Robot(e.to_string()))?;
    let clock = MonotonicClock;
    let start = driver
        .configure()
        .and_then(|()| driver.activate())
        .and_then(|()| driver.read_state(clock.now_ns()))
        .map_err(|e| CalibError::Robot(e.to_string()))?
        .pose;
    let mut capture: Box<dyn Capture> = match (real, &camera.source) {
        (Some(real), _) => Box::new(real),
        (None, SourceSettings::SimImage(sim)) => {
            Box::new(SimBoardCapture::from_config(sim, detector, &start, plan)?)
        }
        (None, _) => return Err(camera_err("no image source".to_owned())),
    };
    let mut robot = Robot {
        driver: driver.as_mut(),
        envelope: robot_settings.envelope,
        hand_eye: robot_settings.hand_eye.m_ex,
        settle_timeout: Duration::from_secs(30),
    };
    let samples_dir = samples.parent().unwrap_or(Path::new("."));
    let mut save = |i: usize, image: &Mat| -> Result<String, CalibError> {
        let path = image_dir.join(format!("sample_{i:03}.png"));
        let name = path.display().to_string();
        opencv::imgcodecs::imwrite(&name, image, &opencv::core::Vector::new())?;
        // samples.json names images relative to its own directory when it can.
        Ok(path
            .strip_prefix(samples_dir)
            .map_or(name.clone(), |p| p.display().to_string()))
    };
    let collected =
        collect(&mut robot, capture.as_mut(), &clock, plan, &mut save, stop).map_err(|e| match e {
            e @ CalibError::EnvelopeRefusesAll { .. } => CalibError::File {
                file: robot_toml.display().to_string(),
                reason: e.to_string(),
            },
            e => e,
        });
    if collected.is_err()
        && robot
            .driver
            .read_state(clock.now_ns())
            .is_ok_and(|st| st.motion == MotionState::Fault)
    {
        // The robot faulted: latch it as vs-robot would, for `vs-robot reset`.
        if let Err(e) = latch.store("robot fault during vs-calibrate --collect", clock.now_ns()) {
            tracing::error!(file = %latch.path().display(), "cannot write the fault latch: {e}");
        }
    }
    let _ = robot.driver.deactivate();
    let (list, poses) = collected?;
    let text = serde_json::to_string_pretty(&list).map_err(|e| CalibError::File {
        file: samples.display().to_string(),
        reason: e.to_string(),
    })?;
    std::fs::write(samples, text).map_err(|e| CalibError::File {
        file: samples.display().to_string(),
        reason: format!("cannot write: {e}"),
    })?;
    Ok(CollectReport {
        samples: list,
        poses,
        samples_file: samples.display().to_string(),
    })
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use ipc_types::{FeatureFrame, RobotState};

    /// A camera whose frames carry these exposure stamps; frame k's pixels are all k.
    struct Stamped {
        stamps: Vec<u64>,
        next: usize,
        sink: Option<Box<dyn ImageSink>>,
        images: bool,
    }

    impl FrameSource for Stamped {
        fn name(&self) -> &'static str {
            "stamped"
        }
        fn next_frame(
            &mut self,
            _latest: Option<&RobotState>,
            _now_ns: u64,
        ) -> Result<FeatureFrame, SourceError> {
            let k = self.next;
            let capture_ns = *self.stamps.get(k).ok_or(SourceError::EndOfStream)?;
            self.next += 1;
            if let Some(s) = self.sink.as_mut()
                && let Some(buf) = s.buffer(4, 4)
            {
                buf.fill(k as u8);
                s.filled(capture_ns);
            }
            Ok(FeatureFrame {
                capture_ns,
                ..FeatureFrame::default()
            })
        }
        fn set_image_sink(&mut self, sink: Box<dyn ImageSink>) -> bool {
            self.sink = Some(sink);
            self.images
        }
    }

    fn camera(stamps: Vec<u64>) -> SourceCapture {
        SourceCapture::new(Box::new(Stamped {
            stamps,
            next: 0,
            sink: None,
            images: true,
        }))
        .unwrap()
    }

    fn level(m: &Mat) -> u8 {
        *m.at_2d::<u8>(0, 0).unwrap()
    }

    #[test]
    fn a_frame_exposed_before_the_robot_settled_is_never_taken() {
        let mut c = camera(vec![1, 4, 9, 12, 30]);
        let pose = Isometry3::identity();
        // Settled at 5: frames 0 and 1 (stamps 1, 4) are stale, frame 2 is taken.
        assert_eq!(level(&c.capture(&pose, 5, &MonotonicClock).unwrap()), 2);
        assert_eq!(level(&c.capture(&pose, 12, &MonotonicClock).unwrap()), 3);
        // Out of frames.
        let e = c.capture(&pose, 100, &MonotonicClock).unwrap_err();
        assert!(e.to_string().contains("ran out of images"), "{e}");
        // Only stale frames: refused after MAX_STALE_FRAMES, none taken.
        let mut c = camera(vec![1; MAX_STALE_FRAMES + 1]);
        let e = c.capture(&pose, 5, &MonotonicClock).unwrap_err();
        assert!(e.to_string().contains("after the robot settled"), "{e}");
    }

    #[test]
    fn a_source_without_images_is_refused() {
        let e = SourceCapture::new(Box::new(Stamped {
            stamps: vec![],
            next: 0,
            sink: None,
            images: false,
        }))
        .err()
        .unwrap();
        assert!(e.to_string().contains("produces no images"), "{e}");
    }
}
