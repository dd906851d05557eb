//! The camera image stream: an image written in place into a loaned sample arrives whole and
//! unchanged, in place at the receiver, and publishing one allocates nothing but iceoryx2's
//! one block per loan.
#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is a test's failure report

use std::time::Duration;

use ipc_types::alloc::{AllocWindow, CountingAlloc};
use ipc_types::image::{ImageMeta, ImageReceiver, ImageSender};
use ipc_types::ipc::{IpcSettings, open_node};
use ipc_types::msg::{IMAGE_MAX_BYTES, IMAGE_MAX_HEIGHT, IMAGE_MAX_WIDTH};

#[global_allocator]
static ALLOC: CountingAlloc = CountingAlloc;

/// A different byte pattern per image.
fn pixel(k: u64, i: usize) -> u8 {
    (i as u64).wrapping_mul(31).wrapping_add(k * 7) as u8
}

#[test]
fn images_arrive_whole_in_place_and_publishing_allocates_only_iceoryx2s_loan_block() {
    let s = IpcSettings::scratch("img");
    let node = open_node("image-test", &s).unwrap();
    let tx = ImageSender::open(&node).unwrap();
    let rx = ImageReceiver::open(&node).unwrap();
    let w = IMAGE_MAX_WIDTH as u32;
    let h = IMAGE_MAX_HEIGHT as u32;
    // The camera's source buffer: what a capture produced.
    let mut source = vec![0u8; IMAGE_MAX_BYTES];
    let mut window = AllocWindow::new(10, Some(200));
    let mut received = 0;
    for k in 1..=210u64 {
        for (i, b) in source.iter_mut().enumerate().step_by(997) {
            *b = pixel(k, i);
        }
        let meta = ImageMeta {
            session_ns: 5,
            capture_ns: 1000 + k,
            width: w,
            height: h,
            stride: w,
        };
        let seq = tx
            .publish(&meta, |dst| {
                dst.copy_from_slice(&source);
                source.len()
            })
            .unwrap();
        assert_eq!(seq, k);
        window.cycle();
        let got = rx
            .drain(|img| {
                assert_eq!(img.header.seq, k);
                assert_eq!((img.width, img.height, img.stride), (w, h, w));
                assert_eq!(img.capture_ns, 1000 + k);
                assert!(img.data() == source.as_slice(), "image {k} differs");
            })
            .unwrap();
        received += got;
    }
    assert_eq!(received, 210);
    let r = window.report();
    assert!(r.counting);
    assert_eq!(r.steady_cycles, 200);
    assert_eq!(r.other, 0, "allocations of the image publish's own: {r:?}");
    assert!(r.in_publish <= r.published, "{r:?}");

    // A smaller image: its bytes, the rest of the sample zero; a too-large one is refused.
    let small = ImageMeta {
        session_ns: 5,
        capture_ns: 7,
        width: 10,
        height: 3,
        stride: 12,
    };
    tx.publish(&small, |dst| {
        for (i, b) in dst.iter_mut().enumerate() {
            *b = i as u8 + 1;
        }
        dst.len()
    })
    .unwrap();
    rx.wait(Duration::from_secs(1)).unwrap();
    rx.drain(|img| {
        assert_eq!(img.data(), (1..=36u8).collect::<Vec<_>>().as_slice());
        assert!(img.pixels[36..].iter().all(|&b| b == 0));
    })
    .unwrap();
    let big = ImageMeta {
        width: w,
        height: h + 1,
        stride: w,
        ..small
    };
    assert!(tx.publish(&big, |d| d.len()).is_err());
    // A fill that writes less than the image is refused, not published half-initialised.
    let before = rx.drain(|_| {}).unwrap();
    assert_eq!(before, 0);
    assert!(tx.publish(&small, |_| 0).is_err());
    assert_eq!(rx.drain(|_| {}).unwrap(), 0);
    drop((tx, rx, node));
    std::fs::remove_dir_all(s.root()).ok();
}
