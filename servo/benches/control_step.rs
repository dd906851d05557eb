//! One full control step (interaction matrix, law, monitor) for 4 points, per law.
//! `cargo bench -p servo --bench control_step`
#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is a test's failure report

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use servo::fov::FovGuard;
use servo::{
    Depths, Features, InteractionChoice, Law, LawInput, LawKind, Servo, ServoConfig,
    TranslationTerm,
};

fn bench(c: &mut Criterion) {
    let f = Features::from_slice(&[[-0.30, -0.15], [0.35, -0.20], [0.30, 0.25], [-0.36, 0.20]])
        .unwrap();
    let d = Features::from_slice(&servo::sim::TABLE_I).unwrap();
    let z = Depths::from_slice("depths", &[0.61, 0.58, 0.63, 0.66]).unwrap();
    let dz = Depths::from_slice("desired_depths", &[0.6; 4]).unwrap();
    let mut group = c.benchmark_group("control_step_4_points");
    for (name, kind, translation_term) in [
        ("traditional", LawKind::Traditional, TranslationTerm::Full),
        (
            "rotational-compensation-full",
            LawKind::RotationalCompensation,
            TranslationTerm::Full,
        ),
        (
            "rotational-compensation-translation-only",
            LawKind::RotationalCompensation,
            TranslationTerm::TranslationOnly,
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
            ..ServoConfig::default()
        })
        .unwrap();
        group.bench_function(name, |b| {
            b.iter(|| {
                let input = LawInput {
                    features: black_box(&f),
                    desired: black_box(&d),
                    depths: black_box(&z),
                    desired_depths: Some(&dz),
                };
                black_box(servo.step(&input))
            });
        });
    }
    // The laws of issue 15 in the loop the daemon ships: monitor, then the FOV guard.
    for (name, kind) in [
        ("two-half-d+fov", LawKind::TwoHalfD),
        ("partitioned+fov", LawKind::Partitioned),
    ] {
        let servo = Servo::new(ServoConfig {
            law: Law {
                kind,
                ..Law::default()
            },
            fov: Some(FovGuard::PAPER),
            ..ServoConfig::default()
        })
        .unwrap();
        group.bench_function(name, |b| {
            b.iter(|| {
                let input = LawInput {
                    features: black_box(&f),
                    desired: black_box(&d),
                    depths: black_box(&z),
                    desired_depths: Some(&dz),
                };
                black_box(servo.step(&input))
            });
        });
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
