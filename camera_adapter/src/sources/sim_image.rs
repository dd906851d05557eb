//! `sim-image`: a simulated camera that renders the pattern and runs the real detector on it.
//!
//! The scene is the `sim-points` one (the same target corners in the base frame and the same
//! TRUE hand-eye transform), so both simulated sources see the same thing. For every frame
//! the camera pose is the end-effector pose of the latest RobotState composed with the true
//! `M_ex`; [`Renderer`] draws the dark quadrilateral on a white plane through the paper's lens
//! model (eq 14) with Gaussian optics blur and sensor noise, and the [`ImagePipeline`] finds
//! the corners exactly as for a real camera image. Nothing about the points is taken from the
//! simulation: validity and status are the detector's.

use ipc_types::{FeatureFrame, RobotState};
use nalgebra::{Isometry3, Point3, Vector2};
use opencv::core::{Mat, MatTraitConst};
use servo::camera::{Distortion, Intrinsics};
use tracing::{debug, debug_span};

use super::{DetectorKind, ImagePipeline};
use crate::detector::DetectorConfig;
use crate::detector::aruco::{Dictionary, MarkerConfig};
use crate::render::marker::{Marker, MarkerScene};
use crate::render::{RenderError, RenderOptions, RenderScratch, Renderer, Target};
use crate::sim_points::SimPoints;
use crate::source::{FrameSource, SourceError};

/// Settings of the image simulation.
#[derive(Debug, Clone, PartialEq)]
pub struct SimImageConfig {
    pub intrinsics: Intrinsics,
    pub distortion: Distortion,
    /// The true `M_ex`: camera frame in the end-effector frame.
    pub hand_eye: Isometry3<f64>,
    /// The pattern's four corners in the robot base frame, in feature order (a marker's: its
    /// TL, TR, BR, BL as printed).
    pub targets: [Point3<f64>; 4],
    /// Render this marker (dictionary, id) on the target corners instead of the rectangle.
    pub marker: Option<(Dictionary, u32)>,
    /// Optics blur, Gaussian σ (px), 0 = none.
    pub blur_sigma_px: f64,
    /// Sensor noise, Gaussian σ (grey levels), 0 = none.
    pub noise_sigma_grey: f64,
    /// Samples per pixel side on edges.
    pub supersample: u32,
    /// Seeds the noise; frame k uses `seed + k`.
    pub seed: u64,
    pub detector: DetectorConfig,
    /// `kind = "aruco"`: the marker detector (else the rectangle's `detector`).
    pub markers: Option<MarkerConfig>,
    /// Pixels the detector's output order follows (the desired features).
    pub order_reference: Option<[Vector2<f64>; 4]>,
}

/// The rendering camera.
#[derive(Debug)]
pub struct SimImage {
    config: SimImageConfig,
    renderer: Renderer,
    /// The renderer's buffers, reused from frame to frame.
    scratch: RenderScratch,
    pipeline: ImagePipeline,
    frames: u64,
}

impl SimImage {
    pub fn new(config: SimImageConfig) -> Result<Self, SourceError> {
        let renderer = Renderer::new(config.intrinsics, config.distortion)
            .map_err(|e| SourceError::Device(format!("renderer: {e}")))?;
        let kind = config.markers.map_or(
            DetectorKind::Rectangle(config.detector),
            DetectorKind::Aruco,
        );
        let pipeline = ImagePipeline::new(
            config.intrinsics,
            config.distortion,
            kind,
            config.order_reference,
        )?;
        Ok(Self {
            config,
            renderer,
            scratch: RenderScratch::default(),
            pipeline,
            frames: 0,
        })
    }

    /// Renders what a camera at `camera_pose` (base frame) sees, as a new `Mat`
    /// (`vs-camera teach`; the daemon renders in place, [`FrameSource::next_frame`]).
    pub fn render(&mut self, camera_pose: &Isometry3<f64>) -> Result<Mat, SourceError> {
        let i = &self.config.intrinsics;
        let (w, h) = (i.width as i32, i.height as i32);
        let mut data = vec![0; i.width as usize * i.height as usize];
        render_into(
            &self.config,
            &self.renderer,
            &mut self.scratch,
            self.frames,
            camera_pose,
            &mut data,
        )?;
        self.frames += 1;
        Mat::new_rows_cols_with_data(h, w, &data)
            .and_then(|m| m.try_clone())
            .map_err(|e| SourceError::Device(format!("image buffer: {e}")))
    }

    /// The image at a given end-effector pose (for `vs-camera teach` at a configured pose).
    pub fn render_at_ee(&mut self, ee: &Isometry3<f64>) -> Result<Mat, SourceError> {
        let pose = ee * self.config.hand_eye;
        self.render(&pose)
    }
}

impl FrameSource for SimImage {
    fn name(&self) -> &'static str {
        "sim-image"
    }

    fn next_frame(
        &mut self,
        latest: Option<&RobotState>,
        now_ns: u64,
    ) -> Result<FeatureFrame, SourceError> {
        let (_, ee) = SimPoints::latest_pose(latest)?;
        let pose = ee * self.config.hand_eye;
        let frame = self.frames;
        self.frames += 1;
        // Rendered straight into the image sink's memory (the loaned sample of the image
        // stream), and detected there.
        self.pipeline.capture_frame(latest, |out| {
            let _span = debug_span!("capture", source = "sim-image").entered();
            render_into(
                &self.config,
                &self.renderer,
                &mut self.scratch,
                frame,
                &pose,
                out,
            )?;
            Ok(now_ns)
        })
    }

    fn pipeline(&self) -> Option<&ImagePipeline> {
        Some(&self.pipeline)
    }

    fn pipeline_mut(&mut self) -> Option<&mut ImagePipeline> {
        Some(&mut self.pipeline)
    }
}

/// Renders frame number `frame` as seen by a camera at `camera_pose` (base frame) into `out`
/// (the intrinsics' `width × height` grey bytes). A pattern corner behind the camera gives a
/// plain white frame (the detector then reports `Lost`). The rectangle renders with the
/// reused buffers of `scratch` (allocation-free); a marker through `render_markers`, which
/// allocates its picture, then copied into `out`.
fn render_into(
    c: &SimImageConfig,
    renderer: &Renderer,
    scratch: &mut RenderScratch,
    frame: u64,
    camera_pose: &Isometry3<f64>,
    out: &mut [u8],
) -> Result<(), SourceError> {
    let corners = c.targets.map(|p| camera_pose.inverse_transform_point(&p));
    let opts = RenderOptions {
        supersample: c.supersample,
        ..RenderOptions::camera(
            c.blur_sigma_px,
            c.noise_sigma_grey,
            c.seed.wrapping_add(frame),
        )
    };
    let rendered: Result<(), RenderError> = match c.marker {
        None => {
            let target = Target {
                pattern: corners,
                board: None,
            };
            renderer
                .render_into(&target, &opts, scratch, out)
                .map(|_| ())
        }
        Some((dictionary, id)) => {
            let scene = MarkerScene {
                markers: vec![Marker {
                    dictionary,
                    id,
                    corners,
                }],
                board: None,
            };
            renderer.render_markers(&scene, &opts).and_then(|r| {
                if r.image.data.len() == out.len() {
                    out.copy_from_slice(&r.image.data);
                    Ok(())
                } else {
                    Err(RenderError::BadSize {
                        width: r.image.width,
                        height: r.image.height,
                    })
                }
            })
        }
    };
    match rendered {
        Ok(()) => Ok(()),
        Err(RenderError::BehindCamera { index, z }) => {
            debug!(index, z, "pattern corner behind the camera: blank frame");
            out.fill(opts.board_level.round().clamp(0.0, 255.0) as u8);
            Ok(())
        }
        Err(e) => Err(SourceError::Device(format!("render: {e}"))),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ipc_types::FrameStatus;
    use nalgebra::{Translation3, UnitQuaternion, Vector3};

    /// A 0.3 × 0.2 m rectangle 0.6 m in front of an identity camera.
    fn config(order_reference: Option<[Vector2<f64>; 4]>) -> SimImageConfig {
        SimImageConfig {
            intrinsics: Intrinsics::PAPER,
            distortion: Distortion::PAPER,
            hand_eye: Isometry3::identity(),
            targets: [
                Point3::new(-0.15, -0.1, 0.6),
                Point3::new(0.15, -0.1, 0.6),
                Point3::new(0.15, 0.1, 0.6),
                Point3::new(-0.15, 0.1, 0.6),
            ],
            blur_sigma_px: 1.5,
            noise_sigma_grey: 3.0,
            supersample: 4,
            seed: 1,
            marker: None,
            detector: DetectorConfig::default(),
            markers: None,
            order_reference,
        }
    }

    fn state(seq: u64, ee: &Isometry3<f64>) -> RobotState {
        let q = ee.rotation.quaternion();
        let mut s = RobotState {
            translation_m: ee.translation.vector.into(),
            rotation_xyzw: [q.i, q.j, q.k, q.w],
            ..Default::default()
        };
        s.header.seq = seq;
        s
    }

    #[test]
    fn detected_corners_match_the_projection_and_follow_the_reference_order() {
        let c = config(None);
        let truth: Vec<Vector2<f64>> = c
            .targets
            .iter()
            .map(|p| {
                let xy = servo::camera::project(p).unwrap_or_default();
                Vector2::new(xy.x, xy.y)
            })
            .collect();
        // Reference = the true corners rotated by one: the output must follow it.
        let px = |n: &Vector2<f64>| c.intrinsics.to_pixel(c.distortion.distort(*n));
        let reference = [px(&truth[1]), px(&truth[2]), px(&truth[3]), px(&truth[0])];
        let mut s = SimImage::new(config(Some(reference))).expect("source");
        let f = s
            .next_frame(Some(&state(9, &Isometry3::identity())), 5)
            .expect("frame");
        assert_eq!(f.status(), Some(FrameStatus::Ok));
        assert_eq!(f.robot_state_seq, 9);
        assert_eq!(f.capture_ns, 5);
        assert!(f.detect_ns > 0);
        for k in 0..4 {
            let t = truth[(k + 1) % 4];
            let n = f.normalized[k];
            let err = ((n[0] - t.x).powi(2) + (n[1] - t.y).powi(2)).sqrt();
            assert!(err < 2e-4, "corner {k}: {n:?} vs {t:?} ({err})");
        }
        assert!(s.frame_period().is_none());
        assert_eq!(
            s.next_frame(None, 0).map(|_| ()),
            Err(SourceError::NoRobotState)
        );
    }

    #[test]
    fn pattern_out_of_view_or_behind_is_lost() {
        let mut s = SimImage::new(config(None)).expect("source");
        // Looking away: 90° about x.
        let away = Isometry3::from_parts(
            Translation3::identity(),
            UnitQuaternion::from_axis_angle(&Vector3::x_axis(), 1.6),
        );
        let f = s.next_frame(Some(&state(1, &away)), 1).expect("frame");
        assert_eq!(f.status(), Some(FrameStatus::Lost));
        assert_eq!(f.valid_count(), 0);
        // Shifted sideways so the pattern leaves the image: nothing valid either.
        let side = Isometry3::translation(1.0, 0.0, 0.0);
        let f = s.next_frame(Some(&state(2, &side)), 2).expect("frame");
        assert_eq!(f.status(), Some(FrameStatus::Lost));
    }

    #[test]
    fn a_marker_gives_the_same_physical_corners_whatever_the_rotation() {
        use crate::detector::aruco::{Dictionary, MarkerConfig};
        let d = Dictionary::APRILTAG_36H11;
        let mut c = config(None);
        c.marker = Some((d, 0));
        c.markers = Some(MarkerConfig::new(d, &[0], DetectorConfig::default()).expect("config"));
        let truth: Vec<Vector2<f64>> = c
            .targets
            .iter()
            .map(|p| servo::camera::project(p).unwrap_or_default())
            .collect();
        let mut s = SimImage::new(c).expect("source");
        for (seq, angle) in [(1, 0.0), (2, 90.0f64), (3, 180.0)] {
            // The camera rolled about its optical axis: the image turns, the corners keep their
            // identity (the rectangle would reorder them by position).
            let ee = Isometry3::from_parts(
                Translation3::identity(),
                UnitQuaternion::from_axis_angle(&Vector3::z_axis(), angle.to_radians()),
            );
            let f = s.next_frame(Some(&state(seq, &ee)), seq).expect("frame");
            assert_eq!(f.status(), Some(FrameStatus::Ok), "{angle}°");
            for (k, t) in truth.iter().enumerate() {
                let t = ee.inverse_transform_point(&nalgebra::Point3::new(t.x, t.y, 1.0));
                let (x, y) = (t.x / t.z, t.y / t.z);
                let n = f.normalized[k];
                let err = ((n[0] - x).powi(2) + (n[1] - y).powi(2)).sqrt();
                assert!(err < 2e-4, "{angle}° corner {k}: {n:?} vs ({x}, {y})");
            }
        }
    }
}
