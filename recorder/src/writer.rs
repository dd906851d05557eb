//! Writing a recording: the four vservo channels, the well-known channels derived from them
//! ([`crate::wellknown`]), wall-clock log times, and chunks closed at least every
//! `chunk_interval_ns` so that a killed recorder loses at most that much.
//!
//! - MCAP `log_time` is wall-clock (CLOCK_REALTIME) ns, so Foxglove shows the date and time of
//!   the run: the publisher's monotonic `header.stamp_ns` moved by one offset (realtime −
//!   monotonic) taken when the writer starts, so spacing and order stay the stamps'.
//!   `publish_time` is `header.stamp_ns` itself (CLOCK_MONOTONIC), which replay uses; the
//!   offset is also in the `vservo.clock` metadata record.
//! - Chunks are buffered whole in memory and written in one piece when closed (the writer does
//!   not seek back to patch a chunk header), so the file on disk always ends with complete
//!   records or a cut one: never a half-written chunk that claims to be whole.

use std::collections::BTreeMap;
use std::io::{Seek, Write};

use ipc_types::{CameraImage, ControllerStatus, FeatureFrame, PoseCommand, RobotState, services};
use mcap::McapResult;
use nalgebra::Isometry3;
use serde_json::Value;

use crate::wellknown::{self, Overlay};
use crate::{Recordable, Recorded};

/// Topics of the well-known channels.
pub const TOPIC_CORNERS: &str = "/vservo/corners";
pub const TOPIC_FLANGE_POSE: &str = "/vservo/flange_pose";
pub const TOPIC_CAMERA_POSE: &str = "/vservo/camera_pose";
pub const TOPIC_TF: &str = "/tf";
pub const TOPIC_IMAGE: &str = "/vservo/image";

/// The default for `--chunk-interval-ms`.
pub const DEFAULT_CHUNK_INTERVAL_NS: u64 = 1_000_000_000;
/// A chunk is also closed at this size (the mcap crate's default).
pub const CHUNK_SIZE: u64 = 1024 * 1024;

#[derive(Debug, Clone)]
pub struct Options {
    /// Longest a chunk stays open (CLOCK_MONOTONIC ns since its first record).
    pub chunk_interval_ns: u64,
    pub overlay: Overlay,
    /// realtime − monotonic (ns): log_time = stamp + this.
    pub wall_offset_ns: i128,
    /// Record the camera images (`/vservo/image`, foxglove.RawImage).
    pub images: bool,
}

impl Default for Options {
    fn default() -> Self {
        Self {
            chunk_interval_ns: DEFAULT_CHUNK_INTERVAL_NS,
            overlay: Overlay::default(),
            wall_offset_ns: wall_offset_ns(),
            images: false,
        }
    }
}

/// CLOCK_REALTIME − CLOCK_MONOTONIC now (ns).
pub fn wall_offset_ns() -> i128 {
    let rt = rustix::time::clock_gettime(rustix::time::ClockId::Realtime);
    let mono = ipc_types::ipc::monotonic_ns();
    let rt_ns = i128::from(rt.tv_sec) * 1_000_000_000 + i128::from(rt.tv_nsec);
    rt_ns - i128::from(mono)
}

/// One channel and its message counter.
#[derive(Debug, Clone, Copy)]
struct Chan {
    id: u16,
    sequence: u32,
}

impl Chan {
    fn next(&mut self) -> u32 {
        self.sequence = self.sequence.wrapping_add(1);
        self.sequence
    }
}

/// A recording being written.
pub struct RecordingWriter<W: Write + Seek> {
    w: mcap::Writer<W>,
    core: [Chan; 4],
    corners: Chan,
    flange_pose: Chan,
    camera_pose: Option<Chan>,
    tf: Chan,
    image: Option<Chan>,
    opts: Options,
    /// When the open chunk got its first record (CLOCK_MONOTONIC), if one is open.
    chunk_since: Option<u64>,
}

impl<W: Write + Seek> RecordingWriter<W> {
    /// Starts the file: header, the `vservo.clock` metadata, every schema and channel.
    pub fn new(out: W, opts: Options) -> McapResult<Self> {
        let mut w = mcap::WriteOptions::new()
            .compression(None)
            .profile("")
            .chunk_size(Some(CHUNK_SIZE))
            // Chunks are buffered and written whole (see the module docs).
            .disable_seeking(true)
            .create(out)?;
        w.write_metadata(&mcap::records::Metadata {
            name: "vservo.clock".into(),
            metadata: BTreeMap::from([
                (
                    "wall_minus_monotonic_ns".to_owned(),
                    opts.wall_offset_ns.to_string(),
                ),
                (
                    "log_time".to_owned(),
                    "CLOCK_REALTIME ns (header.stamp_ns + wall_minus_monotonic_ns)".to_owned(),
                ),
                (
                    "publish_time".to_owned(),
                    "header.stamp_ns (CLOCK_MONOTONIC ns)".to_owned(),
                ),
            ]),
        })?;
        let core = [
            crate::add_channel::<FeatureFrame, _>(&mut w, services::FEATURES.name)?,
            crate::add_channel::<PoseCommand, _>(&mut w, services::COMMAND.name)?,
            crate::add_channel::<RobotState, _>(&mut w, services::ROBOT_STATE.name)?,
            crate::add_channel::<ControllerStatus, _>(&mut w, services::CONTROLLER_STATUS.name)?,
        ]
        .map(|id| Chan { id, sequence: 0 });
        let mut known = |topic: &str, name: &str| -> McapResult<Chan> {
            let data = wellknown::schema(name).unwrap_or_default();
            let schema = w.add_schema(name, crate::SCHEMA_ENCODING, data)?;
            let id = w.add_channel(schema, topic, crate::MESSAGE_ENCODING, &BTreeMap::new())?;
            Ok(Chan { id, sequence: 0 })
        };
        let corners = known(TOPIC_CORNERS, wellknown::IMAGE_ANNOTATIONS)?;
        let flange_pose = known(TOPIC_FLANGE_POSE, wellknown::POSE_IN_FRAME)?;
        let camera_pose = match opts.overlay.camera_in_flange {
            Some(_) => Some(known(TOPIC_CAMERA_POSE, wellknown::POSE_IN_FRAME)?),
            None => None,
        };
        let tf = known(TOPIC_TF, wellknown::FRAME_TRANSFORM)?;
        let image = if opts.images {
            Some(known(TOPIC_IMAGE, wellknown::RAW_IMAGE)?)
        } else {
            None
        };
        Ok(Self {
            w,
            core,
            corners,
            flange_pose,
            camera_pose,
            tf,
            image,
            opts,
            chunk_since: None,
        })
    }

    /// The wall-clock time of a monotonic stamp.
    pub fn wall_ns(&self, stamp_ns: u64) -> u64 {
        u64::try_from((i128::from(stamp_ns) + self.opts.wall_offset_ns).max(0)).unwrap_or(0)
    }

    fn put(&mut self, chan: Chan, stamp_ns: u64, json: &Value, now_ns: u64) -> McapResult<()> {
        let header = mcap::records::MessageHeader {
            channel_id: chan.id,
            sequence: chan.sequence,
            log_time: self.wall_ns(stamp_ns),
            publish_time: stamp_ns,
        };
        self.w
            .write_to_known_channel(&header, json.to_string().as_bytes())?;
        self.chunk_since.get_or_insert(now_ns);
        Ok(())
    }

    /// Writes `pose` (in the base frame) on `chan` and `tf` (child in parent, parent, child) on
    /// `/tf`; returns `chan` with its sequence advanced.
    fn put_pose_and_tf(
        &mut self,
        mut chan: Chan,
        pose: &Isometry3<f64>,
        (tf, parent, child): (&Isometry3<f64>, &str, &str),
        stamp_ns: u64,
        now_ns: u64,
    ) -> McapResult<Chan> {
        let wall = self.wall_ns(stamp_ns);
        let p = wellknown::pose_in_frame(pose, wellknown::FRAME_BASE, wall);
        chan.next();
        self.put(chan, stamp_ns, &p, now_ns)?;
        let t = wellknown::frame_transform(tf, parent, child, wall);
        self.tf.next();
        self.put(self.tf, stamp_ns, &t, now_ns)?;
        Ok(chan)
    }

    /// Writes one vservo message, published at `stamp_ns` (its `header.stamp_ns` as recorded;
    /// CLOCK_MONOTONIC), and the well-known messages derived from it. `now_ns`: the
    /// recorder's clock, for closing chunks.
    pub fn write(&mut self, msg: &Recorded, stamp_ns: u64, now_ns: u64) -> McapResult<()> {
        let (i, json) = match msg {
            Recorded::Frame(m) => (0, m.to_json()),
            Recorded::Command(m) => (1, m.to_json()),
            Recorded::State(m) => (2, m.to_json()),
            Recorded::Status(m) => (3, m.to_json()),
        };
        self.core[i].next();
        self.put(self.core[i], stamp_ns, &json, now_ns)?;
        match msg {
            Recorded::Frame(f) => {
                // At the capture time, as the image it was detected in.
                let captured = self.wall_ns(if f.capture_ns == 0 {
                    stamp_ns
                } else {
                    f.capture_ns
                });
                let a = wellknown::image_annotations(f, captured, &self.opts.overlay);
                self.corners.next();
                self.put(self.corners, stamp_ns, &a, now_ns)?;
            }
            Recorded::State(s) => {
                if let Some(flange) = wellknown::flange_in_base(s) {
                    let tf = (&flange, wellknown::FRAME_BASE, wellknown::FRAME_FLANGE);
                    self.flange_pose =
                        self.put_pose_and_tf(self.flange_pose, &flange, tf, stamp_ns, now_ns)?;
                    if let (Some(m_ex), Some(chan)) =
                        (self.opts.overlay.camera_in_flange, self.camera_pose)
                    {
                        let tf = (&m_ex, wellknown::FRAME_FLANGE, wellknown::FRAME_CAMERA);
                        let chan =
                            self.put_pose_and_tf(chan, &(flange * m_ex), tf, stamp_ns, now_ns)?;
                        self.camera_pose = Some(chan);
                    }
                }
            }
            _ => {}
        }
        Ok(())
    }

    /// Writes a camera image (`/vservo/image`; nothing unless [`Options::images`]), published
    /// at its `header.stamp_ns`.
    pub fn write_image(&mut self, img: &CameraImage, now_ns: u64) -> McapResult<()> {
        let Some(mut chan) = self.image else {
            return Ok(());
        };
        let json = wellknown::raw_image(img, self.wall_ns(img.capture_ns));
        chan.next();
        self.image = Some(chan);
        self.put(chan, img.header.stamp_ns, &json, now_ns)
    }

    /// Closes the open chunk (and hands it to the file) if it has been open for the chunk
    /// interval at `now_ns`. Returns whether it did.
    pub fn tick(&mut self, now_ns: u64) -> McapResult<bool> {
        match self.chunk_since {
            Some(t) if now_ns.saturating_sub(t) >= self.opts.chunk_interval_ns => {
                self.w.flush()?;
                self.chunk_since = None;
                Ok(true)
            }
            _ => Ok(false),
        }
    }

    /// Closes the last chunk and writes the summary and footer.
    pub fn finish(self) -> McapResult<()> {
        self.finish_into().map(|_| ())
    }

    /// [`Self::finish`], handing the output back.
    pub fn finish_into(mut self) -> McapResult<W> {
        self.w.finish()?;
        Ok(self.w.into_inner())
    }
}
