//! One full control step (law, monitor and, for the laws of issue 15, the FOV guard) for 4
//! points, per law; then the parts of the 2½-D and partitioned steps, to see where it goes.
//! `cargo bench -p servo --bench control_step`
#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is a test's failure report

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use servo::fov::FovGuard;
use servo::homography;
use servo::{
    Depths, Features, InteractionChoice, Law, LawInput, LawKind, Servo, ServoConfig,
    TranslationTerm,
};

/// A start about 0.6 m from the paper's target (Table I), seen displaced and turned a little.
struct Scene {
    f: Features,
    d: Features,
    z: Depths,
    dz: Depths,
}

impl Scene {
    fn new() -> Self {
        Self {
            f: Features::from_slice(&[[-0.30, -0.15], [0.35, -0.20], [0.30, 0.25], [-0.36, 0.20]])
                .unwrap(),
            d: Features::from_slice(&servo::sim::TABLE_I).unwrap(),
            z: Depths::from_slice("depths", &[0.61, 0.58, 0.63, 0.66]).unwrap(),
            dz: Depths::from_slice("desired_depths", &[0.6; 4]).unwrap(),
        }
    }

    fn input(&self) -> LawInput<'_> {
        LawInput {
            features: black_box(&self.f),
            desired: black_box(&self.d),
            depths: black_box(&self.z),
            desired_depths: Some(black_box(&self.dz)),
        }
    }
}

fn steps(c: &mut Criterion) {
    let scene = Scene::new();
    let mut group = c.benchmark_group("control_step_4_points");
    // The paper's laws unguarded; the laws of issue 15 in the loop the daemon ships: the
    // monitor, then the FOV guard.
    for (name, kind, translation_term, fov) in [
        (
            "traditional",
            LawKind::Traditional,
            TranslationTerm::Full,
            None,
        ),
        (
            "rotational-compensation-full",
            LawKind::RotationalCompensation,
            TranslationTerm::Full,
            None,
        ),
        (
            "rotational-compensation-translation-only",
            LawKind::RotationalCompensation,
            TranslationTerm::TranslationOnly,
            None,
        ),
        (
            "two-half-d+fov",
            LawKind::TwoHalfD,
            TranslationTerm::Full,
            Some(FovGuard::PAPER),
        ),
        (
            "partitioned+fov",
            LawKind::Partitioned,
            TranslationTerm::Full,
            Some(FovGuard::PAPER),
        ),
    ] {
        let law = Law {
            kind,
            translation_term,
            interaction: InteractionChoice::Current,
            ..Law::default()
        };
        let servo = Servo::new(ServoConfig {
            law,
            fov,
            ..ServoConfig::default()
        })
        .unwrap();
        group.bench_function(name, |b| b.iter(|| black_box(servo.step(&scene.input()))));
    }
    group.finish();
}

fn parts(c: &mut Criterion) {
    let scene = Scene::new();
    let plane = servo::two_half_d::DesiredPlane::default();
    let max_condition = Law::default().max_condition;
    let mut group = c.benchmark_group("step_parts_4_points");
    group.bench_function("homography-estimate", |b| {
        b.iter(|| homography::estimate(black_box(&scene.d), black_box(&scene.f), max_condition));
    });
    let h = homography::estimate(&scene.d, &scene.f, max_condition).unwrap();
    group.bench_function("decompose-with-normal", |b| {
        b.iter(|| homography::decompose_with_normal(black_box(&h), &plane.normal));
    });
    // The general decomposition, off the control path: what the closed form replaced.
    group.bench_function("decompose-general", |b| {
        b.iter(|| {
            let e = black_box(&h).euclidean()?;
            homography::decompose(&e, &scene.d, &plane.normal)
        });
    });
    for (name, kind) in [
        ("two-half-d-law", LawKind::TwoHalfD),
        ("partitioned-law", LawKind::Partitioned),
    ] {
        let law = Law {
            kind,
            ..Law::default()
        };
        group.bench_function(name, |b| b.iter(|| law.unit_command(&scene.input())));
    }
    // The guard's worst case that still passes: 77 m forward through a target 0.6 m away,
    // which it must halve all 10 times (to 75 mm).
    let guard = FovGuard::PAPER;
    let step = servo::Increment::new(
        nalgebra::Vector3::new(0.0, 0.0, 128.0 * 0.6),
        nalgebra::Vector3::zeros(),
    );
    assert_eq!(
        guard.scale(&scene.f, &scene.z, &step),
        Ok(2f64.powi(-(servo::fov::MAX_HALVINGS as i32)))
    );
    let small = servo::Increment::new(
        nalgebra::Vector3::new(0.001, 0.0, 0.002),
        nalgebra::Vector3::new(0.0, 0.0, 0.01),
    );
    assert_eq!(guard.scale(&scene.f, &scene.z, &small), Ok(1.0));
    group.bench_function("fov-guard-pass", |b| {
        b.iter(|| guard.scale(black_box(&scene.f), black_box(&scene.z), black_box(&small)));
    });
    group.bench_function("fov-guard-10-halvings", |b| {
        b.iter(|| guard.scale(black_box(&scene.f), black_box(&scene.z), black_box(&step)));
    });
    group.finish();
}

criterion_group!(benches, steps, parts);
criterion_main!(benches);
