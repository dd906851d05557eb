//! The camera's image publisher (`[image_stream]`): an image captured into the memory it lends
//! (a loaned sample) reaches the image stream unchanged once its frame is published, and that
//! allocates nothing of its own per frame (only iceoryx2's one block per loan).
#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is a test's failure report

use camera_adapter::image_out::ImageOut;
use camera_adapter::source::ImageSink;
use ipc_types::alloc::{AllocWindow, CountingAlloc};
use ipc_types::image::{ImageReceiver, ImageSender};
use ipc_types::ipc::{IpcSettings, open_node};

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
    // A full-size grey image with a gradient, captured straight into the lent sample.
    let fill = |buf: &mut [u8], k: u64| {
        for (i, p) in buf.iter_mut().enumerate() {
            *p = ((i / 1626 + 3 * (i % 1626) + k as usize) % 251) as u8;
        }
    };
    let mut expected = vec![0u8; 1626 * 1238];
    let mut window = AllocWindow::new(10, Some(100));
    for k in 0..110u64 {
        let buf = out.buffer(1626, 1238).expect("a loaned sample");
        assert_eq!(buf.len(), 1626 * 1238);
        fill(buf, k);
        out.filled(1000 + k);
        // Sent only once its frame is out.
        assert_eq!(rx.drain(|_| {}).unwrap(), 0);
        out.frame_published();
        window.cycle();
        if k % 37 == 0 {
            fill(&mut expected, k);
        }
        let n = rx
            .drain(|img| {
                assert_eq!((img.width, img.height, img.session_ns), (1626, 1238, 42));
                assert_eq!(img.capture_ns, 1000 + k);
                if k % 37 == 0 {
                    assert!(img.data() == expected.as_slice(), "image {k} differs");
                }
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
    out.buffer(30, 10).expect("loan").fill(9);
    out.filled(7);
    out.frame_published();
    rx.drain(|img| {
        assert_eq!((img.width, img.height, img.stride), (30, 10, 30));
        assert!(img.data().iter().all(|&p| p == 9));
    })
    .unwrap();
    // Filled but its frame never published: dropped at the next capture, never sent.
    out.buffer(30, 10).expect("loan").fill(1);
    out.filled(8);
    // Not filled (the capture failed): lent again for the next one.
    out.buffer(30, 10).expect("loan");
    out.buffer(30, 10).expect("the same loan").fill(2);
    out.filled(9);
    out.frame_published();
    let mut got = Vec::new();
    rx.drain(|img| got.push((img.capture_ns, img.data()[0])))
        .unwrap();
    assert_eq!(got, [(9, 2)]);
    // Too large for the stream: counted, no memory lent.
    assert!(out.buffer(1627, 1238).is_none());
    assert_eq!(failed.get(), 1);
    assert_eq!(published.get(), 112);
    drop((out, rx, node));
    std::fs::remove_dir_all(&root).ok();
}
