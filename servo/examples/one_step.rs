//! One control step of the paper's law: the four corners of Table I seen slightly off, their
//! depths known, the traditional law (eq 6) with the paper's monitor (eq 11–12).
//!
//! `cargo run -p servo --example one_step`

use servo::{Depths, Features, LawInput, Servo, ServoConfig, ServoError};

fn main() -> Result<(), ServoError> {
    // Table I: the desired corners in normalized image coordinates (eq 1).
    let desired = Features::from_slice(&servo::sim::TABLE_I)?;
    // The current view: shifted right and rotated a little about the optical axis.
    let current =
        Features::from_slice(&[[-0.30, -0.20], [0.37, -0.17], [0.36, 0.24], [-0.31, 0.21]])?;
    let depths = Depths::from_slice("depths", &[0.6; 4])?;

    let servo = Servo::new(ServoConfig::default())?;
    let input = LawInput {
        features: &current,
        desired: &desired,
        depths: &depths,
        desired_depths: None,
    };
    let step = servo.step(&input)?;
    let t = step.increment.translation * 1e3;
    let r = step.increment.rotation.map(f64::to_degrees);
    println!(
        "camera increment: translation ({:.2}, {:.2}, {:.2}) mm",
        t.x, t.y, t.z
    );
    println!(
        "                  rotation    ({:.3}, {:.3}, {:.3}) deg",
        r.x, r.y, r.z
    );
    println!(
        "monitor: k = {:.3}, lambda = {:.3} (limited: {}), condition {:.1}",
        step.k, step.lambda, step.limited, step.condition
    );
    println!("converged: {}", servo.is_converged(&input));
    Ok(())
}
