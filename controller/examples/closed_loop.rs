//! A closed loop in simulation: the controller's state machine (the daemon's logic) against the
//! simulated plant, the paper's scene, a start 20° about a tilted axis and 0.2 m back, depths
//! estimated from a probe motion (eq 4), the default law and monitor; prints every step's gain
//! and the final pose error.
//!
//! `cargo run -p controller --example closed_loop`

use controller::sim::{self, SimConfig};
use nalgebra::Vector3;
use servo::sim::{Scene, offset_pose};

fn main() {
    let scene = Scene::paper();
    let start = offset_pose(
        Vector3::new(0.1, -0.1, 1.0).normalize() * 20f64.to_radians(),
        Vector3::new(0.02, -0.01, -0.2),
        0.6,
    );
    let run = sim::run(&scene, start, &SimConfig::default());
    for r in &run.records {
        let kind = if r.probe { "probe" } else { "step" };
        println!(
            "{kind:>5} {:>3}: k = {:.3}, lambda = {:.3}",
            r.step, r.k, r.lambda
        );
    }
    let t = run.final_pose.translation.vector * 1e3;
    println!(
        "{:?} after {} commands; final camera pose error ({:.2}, {:.2}, {:.2}) mm, {:.3} deg",
        run.outcome,
        run.commands,
        t.x,
        t.y,
        t.z,
        run.final_pose.rotation.angle().to_degrees()
    );
}
