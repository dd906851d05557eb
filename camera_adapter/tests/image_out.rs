//! The camera's image publisher (`[image_stream]`): a grey image the detector ran on reaches
//! the image stream unchanged, and publishing it per frame allocates nothing of its own (only
//! iceoryx2's one block per loan).
#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is a test's failure report

use camera_adapter::image_out::ImageOut;
use camera_adapter::source::ImageSink;
use ipc_types::alloc::{AllocWindow, CountingAlloc};
use ipc_types::image::{ImageReceiver, ImageSender};
use ipc_types::ipc::{IpcSettings, open_node};
use opencv::core::{CV_8UC1, Mat, Scalar};
use opencv::prelude::*;

#[global_allocator]
static ALLOC: CountingAlloc = CountingAlloc;

#[test]
fn the_camera_publishes_its_grey_image_unchanged_without_allocating() {
    let pid = std::process::id();
    let root = std::env::temp_dir().join(format!("vservo-imageout-{pid}"));
    let settings = IpcSettings {
        prefix: format!("vsimgout{pid}_"),
        root_path: Some(root.display().to_string()),
        ..IpcSettings::default()
    };
    let node = open_node("image-out-test", &settings).unwrap();
    let rx = ImageReceiver::open(&node).unwrap();
    let mut out = ImageOut::new(ImageSender::open(&node).unwrap(), 42);
    let (published, failed) = (out.published.clone(), out.failed.clone());
    // A full-size grey image with a gradient.
    let mut grey = Mat::new_rows_cols_with_default(1238, 1626, CV_8UC1, Scalar::all(0.0)).unwrap();
    for r in 0..1238 {
        for (c, p) in grey.at_row_mut::<u8>(r).unwrap().iter_mut().enumerate() {
            *p = ((r as usize + 3 * c) % 251) as u8;
        }
    }
    let mut window = AllocWindow::new(10, Some(100));
    for k in 0..110u64 {
        out.image(&grey, 1000 + k);
        window.cycle();
        let n = rx
            .drain(|img| {
                assert_eq!((img.width, img.height, img.session_ns), (1626, 1238, 42));
                assert_eq!(img.capture_ns, 1000 + k);
                assert_eq!(img.data(), grey.data_bytes().unwrap());
            })
            .unwrap();
        assert_eq!(n, 1);
    }
    let r = window.report();
    assert!(r.counting);
    assert_eq!(r.other, 0, "the camera's image publish allocated: {r:?}");
    assert!(r.in_publish <= r.published, "{r:?}");
    assert_eq!((published.get(), failed.get()), (110, 0));

    // A smaller image: its own size, packed.
    let small = Mat::new_rows_cols_with_default(10, 30, CV_8UC1, Scalar::all(9.0)).unwrap();
    out.image(&small, 7);
    rx.drain(|img| {
        assert_eq!((img.width, img.height, img.stride), (30, 10, 30));
        assert!(img.data().iter().all(|&p| p == 9));
    })
    .unwrap();
    // Not grey: counted, not published.
    let colour =
        Mat::new_rows_cols_with_default(4, 4, opencv::core::CV_8UC3, Scalar::all(1.0)).unwrap();
    out.image(&colour, 8);
    assert_eq!(failed.get(), 1);
    assert_eq!(rx.drain(|_| {}).unwrap(), 0);
    drop((out, rx, node));
    std::fs::remove_dir_all(&root).ok();
}
