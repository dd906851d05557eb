//! The traditional law (eq 6) against ViSP 3.5's vpServo (EYEINHAND_CAMERA, PSEUDO_INVERSE,
//! CURRENT / DESIRED / MEAN) on the same inputs, to 1e-9. The reference values were produced by
//! ViSP itself: tools/visp_reference/ (generator, build script and README).
#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is a test's failure report

use serde::Deserialize;
use servo::interaction::Interaction;
use servo::{Depths, Features, InteractionChoice, Law, LawInput, LawKind};

#[derive(Deserialize)]
struct File {
    visp_version: String,
    cases: Vec<Case>,
}

#[derive(Deserialize)]
struct Case {
    interaction_choice: InteractionChoice,
    lambda: f64,
    features: Vec<[f64; 2]>,
    desired: Vec<[f64; 2]>,
    depths: Vec<f64>,
    desired_depths: Vec<f64>,
    v: [f64; 6],
    error: Vec<f64>,
    interaction: Vec<[f64; 6]>,
}

fn load() -> File {
    let text = include_str!("data/visp_vpservo.json");
    serde_json::from_str(text).expect("fixture parses")
}

#[test]
fn traditional_law_equals_visp_vpservo() {
    let file = load();
    assert_eq!(file.visp_version, "3.5.0");
    assert!(file.cases.len() >= 40);
    let mut worst: f64 = 0.0;
    for (i, c) in file.cases.iter().enumerate() {
        let f = Features::from_slice(&c.features).unwrap();
        let d = Features::from_slice(&c.desired).unwrap();
        let z = Depths::from_slice("depths", &c.depths).unwrap();
        let dz = Depths::from_slice("desired_depths", &c.desired_depths).unwrap();
        let input = LawInput {
            features: &f,
            desired: &d,
            depths: &z,
            desired_depths: Some(&dz),
        };
        let law = Law {
            kind: LawKind::Traditional,
            interaction: c.interaction_choice,
            ..Law::default()
        };
        let unit = law.unit_command(&input).unwrap();
        let got = unit.per_unit_gain.scaled(c.lambda);
        let g = [
            got.translation.x,
            got.translation.y,
            got.translation.z,
            got.rotation.x,
            got.rotation.y,
            got.rotation.z,
        ];
        for (k, (got, visp)) in g.iter().zip(&c.v).enumerate() {
            let diff = (got - visp).abs();
            worst = worst.max(diff);
            assert!(
                diff < 1e-9,
                "case {i} ({:?}) component {k}: {got} vs ViSP {visp}",
                c.interaction_choice,
            );
        }
        // The error vector and the interaction matrix agree too.
        let e = input.error();
        for (r, ev) in c.error.iter().enumerate() {
            assert!((e[r] - ev).abs() < 1e-15, "case {i} error row {r}");
        }
        let l = match c.interaction_choice {
            InteractionChoice::Current => Interaction::new(&f, &z),
            InteractionChoice::Desired => Interaction::new(&d, &dz),
            InteractionChoice::Mean => {
                Interaction::mean(&Interaction::new(&f, &z), &Interaction::new(&d, &dz))
            }
        };
        for (r, row) in c.interaction.iter().enumerate() {
            for (k, v) in row.iter().enumerate() {
                assert!(
                    (l.matrix()[(r, k)] - v).abs() < 1e-12,
                    "case {i} L[{r},{k}]"
                );
            }
        }
    }
    eprintln!(
        "largest difference from ViSP over {} cases: {worst:.2e}",
        file.cases.len()
    );
}
