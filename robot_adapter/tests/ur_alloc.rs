//! The UR driver's steady state makes no heap allocation on the calling thread: reading the
//! RTDE packages that arrived, writing a command, holding (the fake controller runs on threads
//! of its own, which the per-thread counter does not see).
#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is a test's failure report

use std::time::{Duration, Instant};

use ipc_types::MotionState;
use ipc_types::ipc::monotonic_ns;
use nalgebra::{Isometry3, Vector3};
use robot_adapter::driver::RobotDriver;
use robot_adapter::ur::{FakeUr, FakeUrConfig, UrDriver, UrDriverConfig};

#[global_allocator]
static ALLOC: ipc_types::alloc::CountingAlloc = ipc_types::alloc::CountingAlloc;

fn cycle(d: &mut UrDriver, k: u32) {
    let sign = if k.is_multiple_of(2) { 1.0 } else { -1.0 };
    let m = Isometry3::new(
        Vector3::new(0.001 * sign, 0.0, 0.0),
        Vector3::new(0.0, 0.0, 0.002),
    );
    d.command(&m, monotonic_ns()).unwrap();
    if k.is_multiple_of(5) {
        d.hold(monotonic_ns()).unwrap();
        return;
    }
    let t0 = Instant::now();
    while d.read_state(monotonic_ns()).unwrap().motion != MotionState::Settled {
        assert!(
            t0.elapsed() < Duration::from_secs(5),
            "cycle {k} did not settle"
        );
        std::thread::sleep(Duration::from_millis(1));
    }
}

#[test]
fn reading_commanding_and_holding_allocate_nothing() {
    let fake = FakeUr::spawn_local(FakeUrConfig::default()).unwrap();
    let mut d = UrDriver::new(UrDriverConfig {
        frequency_hz: 500.0,
        stale_timeout_ms: 400,
        translation_speed_mm_s: 500.0,
        rotation_speed_deg_s: 180.0,
        ..fake.driver_config()
    })
    .unwrap();
    d.configure().unwrap();
    d.activate().unwrap();
    for k in 1..=50 {
        cycle(&mut d, k);
    }
    let before = ipc_types::alloc::allocations();
    for k in 51..=250 {
        cycle(&mut d, k);
    }
    let allocated = ipc_types::alloc::allocations() - before;
    assert!(
        ipc_types::alloc::counting(),
        "the counting allocator is installed"
    );
    assert_eq!(allocated, 0, "allocations in 200 steady cycles");
    assert_eq!(d.fault(), None);
    assert_eq!(fake.with_robot(|r, _| r.moves()), 250);
}
