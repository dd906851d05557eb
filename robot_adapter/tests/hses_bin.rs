//! `vs-fake-hses` as a separate process, driven by the client.
#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is a test's failure report

mod support;

use std::process::Command;

use robot_adapter::hses::{HsesError, MoveSpeed};
use support::Fake;

#[test]
fn the_binary_serves_hses_with_injected_faults() {
    let fake = Fake::spawn(&[
        "--servo-on",
        "--alarm-after",
        "0",
        "--start",
        "400,-50,300,180,0,-90",
    ]);
    let mut client = fake.client();
    let st = client.read_status().unwrap();
    assert!(st.servo_on && st.remote && !st.alarm);
    let p = client.read_cartesian_position().unwrap();
    assert_eq!(p.units, [400_000, -50_000, 300_000, 1_800_000, 0, -900_000]);
    let speed = MoveSpeed::translation_mm_per_s(10.0).unwrap();
    let err = client.move_straight_incremental_tool_units([1, 0, 0, 0, 0, 0], speed);
    assert!(matches!(err, Err(HsesError::Alarm)), "{err:?}");
}

#[test]
fn chaos_beyond_its_range_is_refused_before_binding() {
    let out = Command::new(env!("CARGO_BIN_EXE_vs-fake-hses"))
        .args(["--bind", "127.0.0.1:0", "--chaos-percent", "30"])
        .env("RUST_BACKTRACE", "0")
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(out.stdout.is_empty(), "nothing listened");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("--chaos-percent 30 is outside [0, 25]"),
        "{err}"
    );
}
