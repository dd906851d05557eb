//! A cycle of the simulated loop (the machine, the plant, the messages between them) allocates
//! nothing once running, whatever the depth source: the machine's zero-allocation guarantee
//! holds on the paths the simulation adds (the depth oracle, the fault and refusal records).

use controller::sim::{DepthSource, Loop, SimConfig};
use ipc_types::ControllerState;
use nalgebra::Vector3;
use servo::convergence::{FinePhase, Phase};
use servo::depth::DepthConfig;
use servo::sim::{Scene, offset_pose};

#[global_allocator]
static ALLOC: ipc_types::alloc::CountingAlloc = ipc_types::alloc::CountingAlloc;

#[test]
fn a_steady_state_cycle_does_not_allocate() {
    assert!(
        ipc_types::alloc::counting(),
        "the counting allocator is not installed"
    );
    let scene = Scene::rectangle(0.2, 0.14, 0.6);
    let start = offset_pose(
        Vector3::new(0.1, -0.2, 0.4),
        Vector3::new(0.02, 0.0, -0.1),
        0.6,
    );
    for depth in [
        DepthSource::True,
        DepthSource::Estimated(DepthConfig::default()),
        DepthSource::Constant(0.6),
    ] {
        let mut cfg = SimConfig {
            depth,
            noise_px: 0.3,
            max_steps: 1000,
            seed: 4,
            ..SimConfig::default()
        };
        // A small gain: 60 steps and still far from converged.
        cfg.servo.lambda = 0.01;
        let mut lp = Loop::new(&scene, start, &cfg).unwrap_or_else(|o| panic!("{o:?}"));
        let mut motions = 0;
        for _ in 0..10 {
            let c = lp.cycle().unwrap_or_else(|o| panic!("{depth:?}: {o:?}"));
            motions += usize::from(c.motion.is_some());
        }
        assert_eq!(lp.machine().state(), ControllerState::Servoing, "{depth:?}");
        let before = ipc_types::alloc::allocations();
        for _ in 0..50 {
            let c = lp.cycle().unwrap_or_else(|o| panic!("{depth:?}: {o:?}"));
            motions += usize::from(c.motion.is_some());
            assert!(lp.ended().is_none(), "{depth:?}");
        }
        let allocations = ipc_types::alloc::allocations() - before;
        assert_eq!(lp.machine().state(), ControllerState::Servoing, "{depth:?}");
        assert!(motions >= 59, "{depth:?}: {motions} motions in 60 cycles");
        assert_eq!(allocations, 0, "{depth:?}: heap allocations in 50 cycles");
    }
}

/// The fine phase's average and stopping rule (`servo::convergence::Tracker`) allocate
/// nothing either: 50 cycles at the goal, averaging, with a tolerance never met.
#[test]
fn a_fine_phase_cycle_does_not_allocate() {
    let scene = Scene::rectangle(0.2, 0.14, 0.6);
    let start = offset_pose(Vector3::zeros(), Vector3::new(0.001, 0.0, 0.0), 0.6);
    let mut cfg = SimConfig {
        depth: DepthSource::Estimated(DepthConfig::default()),
        noise_px: 0.3,
        max_steps: 1000,
        seed: 4,
        ..SimConfig::default()
    };
    cfg.servo.convergence.fine = Some(FinePhase {
        tolerance_m: 1e-12,
        max_frames: 10_000,
        ..FinePhase::from_px(0.5, 1.0 / 1900.0)
    });
    let mut lp = Loop::new(&scene, start, &cfg).unwrap_or_else(|o| panic!("{o:?}"));
    for _ in 0..10 {
        lp.cycle().unwrap_or_else(|o| panic!("{o:?}"));
    }
    assert_eq!(lp.machine().phase(), Phase::Fine);
    let before = ipc_types::alloc::allocations();
    for _ in 0..50 {
        lp.cycle().unwrap_or_else(|o| panic!("{o:?}"));
    }
    let allocations = ipc_types::alloc::allocations() - before;
    assert_eq!(lp.machine().phase(), Phase::Fine);
    assert!(lp.machine().phase_steps().1 >= 50);
    assert!(lp.machine().averaged_frames() >= 50);
    assert_eq!(allocations, 0, "heap allocations in 50 fine-phase cycles");
}
