//! The camera image hop: one grey 1626×1238 image (2,012,988 bytes) from the camera to a
//! viewer, over the zero-copy image stream (`ipc_types::image`: the publisher copies the
//! captured image into a loaned shared-memory sample, the subscriber reads it in place) and
//! over a Unix-domain stream socket (the sender writes the same bytes, the receiver reads them
//! into its own buffer: two kernel copies), in the same run, one after the other.
//!
//! Latency: from just before the publisher starts writing the image to when the subscriber
//! holds all of it (CLOCK_MONOTONIC, one machine); for the image stream also from the moment
//! the image is written into the sample (its `header.stamp_ns`, taken just before the send)
//! to the subscriber: the IPC hop alone, which a capture straight into the loan would leave. Publisher and subscriber are two threads
//! of this process (the shared-memory path is the same as between processes; so is the
//! socket's), at 50 images/s so no queue builds up; the first 20 images are not measured.
//! This runs in the xtask binary (the dev profile): iceoryx2's own code is unoptimised there,
//! the copies (libc `memcpy`, the kernel's) are not.

use std::io::{Read, Write};
use std::os::unix::net::UnixStream;
use std::time::Duration;

use anyhow::{Context, Result, anyhow};
use hdrhistogram::Histogram;
use ipc_types::image::{ImageMeta, ImageReceiver, ImageSender};
use ipc_types::ipc::{IpcSettings, monotonic_ns, open_node};
use ipc_types::msg::{IMAGE_MAX_BYTES, IMAGE_MAX_HEIGHT, IMAGE_MAX_WIDTH};
use serde::{Deserialize, Serialize};

use super::histogram;
use super::report::Percentiles;

const WARMUP: usize = 20;
const PERIOD: Duration = Duration::from_millis(20);

/// One transport's hop.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Hop {
    pub transport: String,
    pub images: u64,
    pub bytes_per_image: u64,
    pub hop_us: Percentiles,
}

/// Both transports, and the ratios UDS / iceoryx2 at p50, p99, p99.9 (> 1: the image stream
/// is faster), with and without the copy into the loan.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ImageHop {
    /// Writing the image into the loan included (what vs-camera does: one copy).
    pub iceoryx2: Hop,
    /// The image already in the loan: send, notify, wake, receive.
    pub iceoryx2_after_write: Hop,
    pub uds: Hop,
    pub uds_over_iceoryx2: [f64; 3],
    pub uds_over_iceoryx2_after_write: [f64; 3],
}

/// The captured image the camera would hold: a fixed pattern.
fn source() -> Vec<u8> {
    (0..IMAGE_MAX_BYTES)
        .map(|i| (i.wrapping_mul(31) % 251) as u8)
        .collect()
}

fn hop(transport: &str, h: &Histogram<u64>) -> Hop {
    Hop {
        transport: transport.to_owned(),
        images: h.len(),
        bytes_per_image: IMAGE_MAX_BYTES as u64,
        hop_us: Percentiles::of(h),
    }
}

fn iceoryx2(images: usize) -> Result<(Histogram<u64>, Histogram<u64>)> {
    let settings = IpcSettings::scratch("benchimage");
    let root = settings.root();
    let img = source();
    let node = open_node("bench-image-pub", &settings)?;
    let tx = ImageSender::open(&node)?;
    let sub_settings = settings.clone();
    let (ready_tx, ready_rx) = std::sync::mpsc::channel();
    let subscriber = std::thread::spawn(move || -> Result<(Histogram<u64>, Histogram<u64>)> {
        let node = open_node("bench-image-sub", &sub_settings)?;
        let rx = ImageReceiver::open(&node)?;
        ready_tx.send(()).ok();
        let mut h = histogram()?;
        let mut after_write = histogram()?;
        let mut seen = 0;
        let mut checksum = 0u64;
        while seen < images {
            rx.wait(Duration::from_secs(2))?;
            rx.drain(|m| {
                // Holding it is enough: it is in place. Read its last byte as a viewer would.
                checksum = checksum.wrapping_add(u64::from(m.pixels[IMAGE_MAX_BYTES - 1]));
                let t = monotonic_ns();
                seen += 1;
                if seen > WARMUP {
                    h.record(t.saturating_sub(m.capture_ns).max(1)).ok();
                    after_write
                        .record(t.saturating_sub(m.header.stamp_ns).max(1))
                        .ok();
                }
            })?;
        }
        std::hint::black_box(checksum);
        Ok((h, after_write))
    });
    ready_rx
        .recv_timeout(Duration::from_secs(10))
        .context("the image subscriber did not start")?;
    let (w, ht) = (IMAGE_MAX_WIDTH as u32, IMAGE_MAX_HEIGHT as u32);
    for _ in 0..images {
        std::thread::sleep(PERIOD);
        let t0 = monotonic_ns();
        let meta = ImageMeta {
            session_ns: 1,
            capture_ns: t0,
            width: w,
            height: ht,
            stride: w,
        };
        tx.publish(&meta, |dst| {
            dst.copy_from_slice(&img);
            img.len()
        })?;
    }
    let h = subscriber
        .join()
        .map_err(|_| anyhow!("the image subscriber panicked"))??;
    drop(tx);
    drop(node);
    std::fs::remove_dir_all(&root).ok();
    Ok(h)
}

fn uds(images: usize) -> Result<Histogram<u64>> {
    let img = source();
    let (mut tx, mut rx) = UnixStream::pair().context("a socket pair")?;
    let subscriber = std::thread::spawn(move || -> Result<Histogram<u64>> {
        let mut h = histogram()?;
        let mut stamp = [0u8; 8];
        let mut buf = vec![0u8; IMAGE_MAX_BYTES];
        for i in 0..images {
            rx.read_exact(&mut stamp)?;
            rx.read_exact(&mut buf)?;
            let t = monotonic_ns();
            std::hint::black_box(buf[IMAGE_MAX_BYTES - 1]);
            if i >= WARMUP {
                h.record(t.saturating_sub(u64::from_le_bytes(stamp)).max(1))
                    .ok();
            }
        }
        Ok(h)
    });
    for _ in 0..images {
        std::thread::sleep(PERIOD);
        let t0 = monotonic_ns();
        tx.write_all(&t0.to_le_bytes())?;
        tx.write_all(&img)?;
    }
    subscriber
        .join()
        .map_err(|_| anyhow!("the UDS subscriber panicked"))?
}

/// Runs both hops with `images` images each (the first 20 not measured).
pub fn run(images: usize) -> Result<ImageHop> {
    let (ice, after) = iceoryx2(images + WARMUP).context("the image stream hop")?;
    let u = uds(images + WARMUP).context("the UDS hop")?;
    let ratios = |ice: &Histogram<u64>| {
        [0.5, 0.99, 0.999].map(|q| {
            let a = ice.value_at_quantile(q) as f64;
            let b = u.value_at_quantile(q) as f64;
            if a > 0.0 { b / a } else { f64::NAN }
        })
    };
    Ok(ImageHop {
        iceoryx2: hop("iceoryx2: copy into the loan + hop", &ice),
        iceoryx2_after_write: hop("iceoryx2: hop, image already in the loan", &after),
        uds: hop("UDS stream socket: write + read", &u),
        uds_over_iceoryx2: ratios(&ice),
        uds_over_iceoryx2_after_write: ratios(&after),
    })
}

pub fn print(r: &ImageHop) {
    println!(
        "\n== camera image hop: {} bytes per image, {} images each ==",
        r.iceoryx2.bytes_per_image, r.iceoryx2.images
    );
    println!(
        "  {:<44} {:>10} {:>10} {:>10} {:>10}",
        "transport", "p50 us", "p99 us", "p99.9 us", "max us"
    );
    for h in [&r.iceoryx2, &r.iceoryx2_after_write, &r.uds] {
        let q = &h.hop_us.quantiles;
        let f = |v: Option<f64>| v.map_or_else(|| "-".to_owned(), |v| format!("{v:.1}"));
        println!(
            "  {:<44} {:>10} {:>10} {:>10} {:>10}",
            h.transport,
            f(q.p50),
            f(q.p99),
            f(q.p999),
            f(q.max)
        );
    }
    let [a, b, c] = r.uds_over_iceoryx2;
    println!(
        "  UDS / iceoryx2 with the copy into the loan: p50 {a:.1}x, p99 {b:.1}x, p99.9 {c:.1}x"
    );
    let [a, b, c] = r.uds_over_iceoryx2_after_write;
    println!("  UDS / iceoryx2 hop alone: p50 {a:.1}x, p99 {b:.1}x, p99.9 {c:.1}x");
}
