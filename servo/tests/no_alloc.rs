//! A steady-state control step allocates nothing: counted by a global allocator, per thread
//! (the test harness's own threads allocate while a slow, loaded run of this loop goes on).
#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is a test's failure report
#![allow(unsafe_code)] // FFI or allocator: each block has its SAFETY comment

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use nalgebra::Vector3;
use servo::convergence::{Convergence, FinePhase, Frame, Phase, Tracker};
use servo::depth::{DepthConfig, DepthEstimator};
use servo::fov::FovGuard;
use servo::{
    Depths, Features, Increment, InteractionChoice, Law, LawInput, LawKind, Servo, ServoConfig,
    ServoError, TranslationTerm,
};

struct Counting;

thread_local! {
    // Const-initialized, no destructor: usable inside the allocator at any point.
    static ALLOCS: Cell<usize> = const { Cell::new(0) };
}

fn count() {
    let _ = ALLOCS.try_with(|c| c.set(c.get() + 1));
}

/// Allocations so far by the calling thread.
fn allocations() -> usize {
    ALLOCS.try_with(Cell::get).unwrap_or(0)
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        count();
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        count();
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn the_counter_sees_this_threads_allocations() {
    let before = allocations();
    let v = std::hint::black_box(vec![0u8; 16]);
    assert_eq!(allocations(), before + 1);
    drop(v);
}

fn points(n: usize) -> Vec<[f64; 2]> {
    (0..n)
        .map(|i| {
            let a = i as f64 / n as f64 * std::f64::consts::TAU;
            // Inside the image (the FOV guard refuses a point already out moving further out).
            [0.25 * a.cos() + 0.005 * i as f64, 0.2 * a.sin()]
        })
        .collect()
}

/// The step's input, the current depths standing in for the desired ones.
fn input<'a>(f: &'a Features, d: &'a Features, z: &'a Depths) -> LawInput<'a> {
    LawInput {
        features: f,
        desired: d,
        depths: z,
        desired_depths: Some(z),
    }
}

/// Every law with every interaction matrix (and, for the paper's law, both translation
/// terms), in the issue-15 loop: the monitor (if `monitored`), then the FOV guard.
fn every_law(fov: FovGuard, lambda: f64, monitored: bool) -> Vec<Servo> {
    let mut out = Vec::new();
    for kind in LawKind::ALL {
        for interaction in [
            InteractionChoice::Current,
            InteractionChoice::Desired,
            InteractionChoice::Mean,
        ] {
            let terms: &[TranslationTerm] = if kind == LawKind::RotationalCompensation {
                &[TranslationTerm::Full, TranslationTerm::TranslationOnly]
            } else {
                &[TranslationTerm::Full]
            };
            for &translation_term in terms {
                let law = Law {
                    kind,
                    translation_term,
                    interaction,
                    ..Law::default()
                };
                let mut config = ServoConfig {
                    law,
                    lambda,
                    fov: Some(fov),
                    ..ServoConfig::default()
                };
                if !monitored {
                    config.monitor = None;
                }
                out.push(Servo::new(config).unwrap());
            }
        }
    }
    out
}

/// The guard's other paths allocate nothing either: a step it halves (from every law, at full
/// gain and unmonitored, toward a view 3× as large: far forward) and one it refuses.
#[test]
fn the_fov_guard_halving_and_refusing_do_not_allocate() {
    let pts = points(4);
    let f = Features::from_slice(&pts).unwrap();
    let near: Vec<[f64; 2]> = pts.iter().map(|p| [p[0] * 3.0, p[1] * 3.0]).collect();
    let d = Features::from_slice(&near).unwrap();
    let z = Depths::from_slice("depths", &[0.6; 4]).unwrap();
    let servos = every_law(FovGuard::PAPER, 1.0, false);
    // A point on the margin's edge moving outward: no scale makes it safe.
    let g = FovGuard::PAPER;
    let x = (g.margin_px - g.intrinsics.u0) / g.intrinsics.kx;
    let edge = Features::from_slice(&[[x, -0.1], [0.1, -0.1], [0.1, 0.1], [-0.1, 0.1]]).unwrap();
    let outward = Increment::new(Vector3::new(0.05, 0.0, 0.0), Vector3::zeros());

    let input = input(&f, &d, &z);
    let before = allocations();
    let mut halved = 0;
    let mut refused = 0;
    for _ in 0..300 {
        for servo in &servos {
            match servo.step(&input) {
                Ok(step) if step.fov_scale < 1.0 => halved += 1,
                Ok(_) => {}
                Err(ServoError::FieldOfView { .. }) => refused += 1,
                Err(e) => panic!("{e}"),
            }
        }
        if g.scale(&edge, &z, &outward).is_err() {
            refused += 1;
        }
    }
    let after = allocations();
    assert_eq!(after - before, 0, "{} allocations", after - before);
    // Every law's step was halved (or refused): the guard's loop ran, not just its first try.
    assert_eq!(
        halved + refused,
        300 * (servos.len() + 1),
        "{halved} halved, {refused} refused"
    );
    assert!(halved >= 300 * servos.len() / 2, "{halved} halved");
}

#[test]
fn control_step_and_depth_update_do_not_allocate() {
    for n in [4usize, 8, 16] {
        let pts = points(n);
        let f = Features::from_slice(&pts).unwrap();
        let desired_pts: Vec<[f64; 2]> = pts
            .iter()
            .map(|p| [p[0] * 1.05 + 0.01, p[1] * 0.95])
            .collect();
        let d = Features::from_slice(&desired_pts).unwrap();
        let z = Depths::from_slice("depths", &vec![0.6; n]).unwrap();
        let mut est = DepthEstimator::new(DepthConfig::default()).unwrap();
        let motion = Increment::new(Vector3::new(0.02, 0.01, 0.0), Vector3::zeros());
        let servos = every_law(FovGuard::PAPER, servo::servo::PAPER_LAMBDA, true);
        let fine = Convergence {
            fine: Some(FinePhase::from_px(0.5, 1.0 / 1900.0)),
            ..Convergence::default()
        };
        let mut tracker = Tracker::default();
        let input = input(&f, &d, &z);
        let still = Increment::new(Vector3::new(1e-4, 0.0, 0.0), Vector3::zeros());
        let (mut ends, mut averaged) = (0u64, 0u64);

        let before = allocations();
        let mut acc = 0.0;
        // 3,000 cycles of all 15 configurations at the common size, fewer at the larger ones
        // (debug builds are slow).
        let cycles = if n == 4 { 3_000 } else { 300 };
        for _ in 0..cycles {
            for servo in &servos {
                let step = servo.step(&input).unwrap();
                acc +=
                    step.increment.translation.x + f64::from(u8::from(servo.is_converged(&input)));
                // The fine phase's average and stopping rule: the view at the goal, carried
                // through a known motion (restarted once it ends).
                let frame = Frame {
                    current: &d,
                    desired: &d,
                    depths: &z,
                    motion: Some((&still, &z)),
                };
                let phase = tracker.update(&fine, &frame).unwrap();
                averaged += u64::from(tracker.averaged_frames() > 1);
                if phase == Phase::Done {
                    tracker.reset();
                    ends += 1;
                }
            }
            let _ = est.update(&f, &d, &motion);
        }
        let after = allocations();
        assert_eq!(
            after - before,
            0,
            "{n} points: {} allocations in {cycles} cycles",
            after - before
        );
        assert!(acc.is_finite());
        assert!(ends > 0 && averaged > 0, "{ends} {averaged}");
    }
}
