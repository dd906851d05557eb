//! `calibration::handeye` in simulation with a known M_ex (the paper's, eq 15): 15 poses with
//! 0.3 px corner noise (target ≤ 0.3°, ≤ 2 mm); `--collect`'s driving through the sim driver and
//! the safety envelope, on rendered images; and the refusals.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::sync::atomic::AtomicBool;
use std::time::Duration;

use calibration::CalibError;
use calibration::board::Found;
use calibration::collect::{self, MonotonicClock, Robot, SimBoardCapture};
use calibration::handeye::{self, View};
use ipc_types::MotionState;
use nalgebra::{Isometry3, Point3, Vector2, Vector3};
use opencv::core::Mat;
use rand::SeedableRng;
use rand::rngs::StdRng;
use rand_distr::{Distribution, Normal};
use robot_adapter::driver::{DriverError, DriverState, Lifecycle, RobotDriver};
use robot_adapter::envelope::{Envelope, MotionTiming};
use robot_adapter::sim::{SimConfig, SimDriver};
use servo::camera::{Distortion, Intrinsics, project};

use common::{charuco, plan, start_camera, true_m_ex};

fn errors(m: &Isometry3<f64>) -> (f64, f64) {
    let t = true_m_ex();
    (
        (m.translation.vector - t.translation.vector).norm() * 1e3,
        m.rotation.angle_to(&t.rotation).to_degrees(),
    )
}

#[test]
fn fifteen_poses_with_0_3_px_noise_recover_m_ex_within_0_3_deg_and_2_mm() {
    let det = charuco();
    let board = det.render_board(0.02).unwrap();
    let cam0 = start_camera();
    let base_from_board = SimBoardCapture::board_ahead(&board, &cam0, 0.6);
    let plan = plan(15);
    let m_ex = true_m_ex();
    let (intr, dist) = (Intrinsics::PAPER, Distortion::PAPER);
    let noise = Normal::new(0.0, 0.3).unwrap();
    let mut rng = StdRng::seed_from_u64(16);
    let corners = board.inner_corners_m();
    let mut views = Vec::new();
    for m in plan.camera_moves() {
        let camera = cam0 * m;
        let flange = camera * m_ex.inverse();
        let camera_from_board = camera.inverse() * base_from_board;
        let mut found = Found {
            ids: Vec::new(),
            image_px: Vec::new(),
            object_m: Vec::new(),
        };
        for (id, p) in corners.iter().enumerate() {
            let c = camera_from_board * p;
            let px = intr.to_pixel(dist.distort(project(&c).unwrap()));
            assert!(intr.contains(px, 5.0), "corner {id} out of view: {px}");
            found.ids.push(id as i32);
            found
                .image_px
                .push(px + Vector2::new(noise.sample(&mut rng), noise.sample(&mut rng)));
            found.object_m.push([p.x, p.y, p.z]);
        }
        let (pose, rms) = handeye::board_pose(&found, &intr, &dist).unwrap();
        views.push(View {
            base_from_flange: flange,
            camera_from_board: pose,
            reprojection_rms_px: rms,
        });
    }
    let r = handeye::calibrate(&views, Vec::new()).unwrap();
    for (name, m) in &r.methods {
        let (et, er) = errors(&m.m_ex);
        eprintln!(
            "{name:>10}: error {et:.3} mm {er:.4}°, residual {:.3} mm {:.4}°",
            m.residual_mm, m.residual_deg
        );
    }
    let (et, er) = errors(&r.m_ex);
    eprintln!(
        "chosen {}: error {et:.3} mm, {er:.4}°; spread {:.3} mm {:.4}°",
        r.chosen, r.spread_mm, r.spread_deg
    );
    eprintln!("failed: {:?}", r.methods_failed);
    assert!(r.methods.len() >= 4, "{:?}", r.methods_failed);
    assert!(et <= 2.0 && er <= 0.3, "{et} mm, {er}°");
    assert!(r.max_reprojection_rms_px < 0.6);

    // All rotations about one axis: refused.
    let one_axis: Vec<View> = (0..6)
        .map(|i| {
            let m = Isometry3::rotation(Vector3::z() * (f64::from(i) * 5f64.to_radians()));
            View {
                base_from_flange: views[0].base_from_flange * m,
                ..views[i as usize]
            }
        })
        .collect();
    let e = handeye::calibrate(&one_axis, Vec::new()).unwrap_err();
    assert!(matches!(e, CalibError::Degenerate(_)), "{e}");
    let e = handeye::calibrate(&views[..3], Vec::new()).unwrap_err();
    assert!(matches!(e, CalibError::TooFewImages { used: 3, .. }), "{e}");
}

/// The sim driver, recording every pose a command leads to.
struct Recording {
    inner: SimDriver,
    envelope: Envelope,
    start: Option<Isometry3<f64>>,
    commands: usize,
    outside: usize,
}

impl RobotDriver for Recording {
    fn name(&self) -> &'static str {
        "recording-sim"
    }
    fn lifecycle(&self) -> Lifecycle {
        self.inner.lifecycle()
    }
    fn configure(&mut self) -> Result<(), DriverError> {
        self.inner.configure()
    }
    fn activate(&mut self) -> Result<(), DriverError> {
        self.inner.activate()
    }
    fn command(&mut self, motion: &Isometry3<f64>, now_ns: u64) -> Result<(), DriverError> {
        let here = self.inner.read_state(now_ns)?.pose;
        let start = *self.start.get_or_insert(here);
        self.commands += 1;
        if self.envelope.check(&here, motion, &start).is_err() {
            self.outside += 1;
        }
        self.inner.command(motion, now_ns)
    }
    fn hold(&mut self, now_ns: u64) -> Result<(), DriverError> {
        self.inner.hold(now_ns)
    }
    fn read_state(&mut self, now_ns: u64) -> Result<DriverState, DriverError> {
        self.inner.read_state(now_ns)
    }
    fn deactivate(&mut self) -> Result<(), DriverError> {
        self.inner.deactivate()
    }
}

fn envelope(workspace_min_m: Vector3<f64>) -> Envelope {
    Envelope {
        max_step_translation_m: 0.05,
        max_step_rotation_rad: 5f64.to_radians(),
        workspace_min_m,
        workspace_max_m: Vector3::new(1.2, 0.6, 1.4),
        max_distance_from_start_m: 0.5,
        max_speed_m_s: 100.0,
        timing: MotionTiming::Fixed { ns: 1_000_000 },
    }
}

type Collected = Result<(Vec<calibration::handeye::Sample>, Vec<collect::PoseOutcome>), CalibError>;

/// A collection of 15 poses with the sim driver at [`start_camera`] in `env`, the board
/// rendered; the images captured, and the driver.
fn collect_in(env: Envelope) -> (Collected, Vec<Mat>, Recording) {
    let det = charuco();
    let board = det.render_board(0.02).unwrap();
    let m_ex = true_m_ex();
    let flange0 = start_camera() * m_ex.inverse();
    let base_from_board = SimBoardCapture::board_ahead(&board, &start_camera(), 0.6);
    let mut capture = SimBoardCapture::new(
        common::paper_renderer(),
        board,
        base_from_board,
        m_ex,
        common::options(40),
    );
    let mut driver = Recording {
        inner: SimDriver::new(SimConfig {
            initial_pose: flange0,
            motion_time_ns: 1_000_000,
            noise_translation_m: 0.0,
            noise_rotation_rad: 0.0,
            seed: 1,
        }),
        envelope: env,
        start: None,
        commands: 0,
        outside: 0,
    };
    // The robot's calibrated M_ex is off by 3° and 15 mm: it only changes where the poses are.
    let guess = Isometry3::new(
        Vector3::new(0.01, -0.01, 0.005),
        Vector3::new(0.05, 0.0, 0.0),
    ) * m_ex;
    let plan = plan(15);
    let mut images = Vec::new();
    let stop = AtomicBool::new(false);
    let collected = {
        let mut robot = Robot {
            driver: &mut driver,
            envelope: env,
            hand_eye: guess,
            settle_timeout: Duration::from_secs(30),
        };
        let mut save = |i: usize, m: &Mat| {
            images.push(m.clone());
            Ok(format!("sample_{i:03}.png"))
        };
        collect::collect(
            &mut robot,
            &mut capture,
            &MonotonicClock,
            &plan,
            &mut save,
            &stop,
        )
    };
    (collected, images, driver)
}

fn collect_rendered(
    workspace_min_m: Vector3<f64>,
) -> (
    Vec<calibration::handeye::Sample>,
    Vec<collect::PoseOutcome>,
    Vec<Mat>,
    Recording,
) {
    let (collected, images, mut driver) = collect_in(envelope(workspace_min_m));
    let (samples, outcomes) = collected.unwrap();
    // Back where it started, at rest.
    let flange0 = start_camera() * true_m_ex().inverse();
    let end = driver.read_state(ipc_types::ipc::monotonic_ns()).unwrap();
    assert_eq!(end.motion, MotionState::Settled);
    assert!((end.pose.translation.vector - flange0.translation.vector).norm() < 1e-6);
    (samples, outcomes, images, driver)
}

#[test]
fn an_envelope_that_refuses_every_pose_moves_nothing_and_says_so() {
    // 0.1 mm from the start: every tilt's first step is out.
    let env = Envelope {
        max_distance_from_start_m: 1e-4,
        ..envelope(Vector3::new(0.2, -0.6, 0.2))
    };
    let (collected, images, mut driver) = collect_in(env);
    let e = collected.unwrap_err();
    assert!(
        matches!(e, CalibError::EnvelopeRefusesAll { poses: 15, .. }),
        "{e}"
    );
    assert!(e.is_input_error());
    let msg = e.to_string();
    assert!(
        msg.contains("[safety] envelope") && msg.contains("distance"),
        "{msg}"
    );
    assert_eq!(driver.commands, 0, "no command sent");
    assert!(images.is_empty(), "nothing captured");
    let end = driver.read_state(ipc_types::ipc::monotonic_ns()).unwrap();
    let flange0 = start_camera() * true_m_ex().inverse();
    assert_eq!(
        end.pose.to_homogeneous(),
        flange0.to_homogeneous(),
        "the pose unchanged to the bit"
    );
}

#[test]
fn collect_drives_the_sim_robot_in_the_envelope_and_its_samples_calibrate() {
    let (samples, outcomes, images, driver) = collect_rendered(Vector3::new(0.2, -0.6, 0.2));
    assert_eq!(samples.len(), 15, "{outcomes:?}");
    assert_eq!(driver.outside, 0);
    assert!(driver.commands > 15, "moves were split into envelope steps");
    let det = charuco();
    let mut views = Vec::new();
    for (s, img) in samples.iter().zip(&images) {
        let found = det.find(img).unwrap().expect("board in view");
        let (pose, rms) =
            handeye::board_pose(&found, &Intrinsics::PAPER, &Distortion::PAPER).unwrap();
        views.push(View {
            base_from_flange: s.flange_pose.isometry(),
            camera_from_board: pose,
            reprojection_rms_px: rms,
        });
    }
    let r = handeye::calibrate(&views, Vec::new()).unwrap();
    let (et, er) = errors(&r.m_ex);
    eprintln!(
        "rendered, collected: {} {et:.3} mm {er:.4}°, residual {:.3} mm {:.4}°, spread {:.3} mm \
         {:.4}°, max reprojection {:.3} px",
        r.chosen,
        r.residual_mm,
        r.residual_deg,
        r.spread_mm,
        r.spread_deg,
        r.max_reprojection_rms_px
    );
    assert!(et <= 2.0 && er <= 0.3, "{et} mm, {er}°");
}

#[test]
fn collect_skips_poses_whose_path_leaves_the_envelope_without_moving() {
    // The workspace floor just below the start flange: poses that lower the flange are out.
    let flange0 = start_camera() * true_m_ex().inverse();
    let floor = flange0.translation.vector.z - 0.01;
    let (samples, outcomes, _, driver) = collect_rendered(Vector3::new(0.2, -0.6, floor));
    let skipped = outcomes
        .iter()
        .filter(|o| o.outcome.starts_with("skipped"))
        .count();
    eprintln!("{skipped} of 15 skipped, {} captured", samples.len());
    assert!(skipped > 0 && skipped < 15, "{outcomes:?}");
    assert_eq!(samples.len() + skipped, 15);
    assert_eq!(driver.outside, 0, "no command left the envelope");
    for s in &samples {
        assert!(s.flange_pose.isometry().translation.vector.z >= floor);
    }
    let _ = Point3::<f64>::origin();
}
