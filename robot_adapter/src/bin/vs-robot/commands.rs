//! `vs-robot jog` and `vs-robot reset`: the commissioning and recovery commands.

use std::path::Path;
use std::process::ExitCode;

use ipc_types::daemon::{self, EXIT_CONFIG, EXIT_FAILURE};
use robot_adapter::config::{self, DriverKind};
use robot_adapter::jog::{self, check_camera_increment, parse_camera_increment_mm_deg};

use crate::{NAME, make_driver};

/// `vs-robot jog`: limits first (exit 2, nothing sent), then the driver, one command, report.
pub fn jog(
    config: &Path,
    driver: Option<DriverKind>,
    address: Option<&str>,
    increment: &[f64],
) -> ExitCode {
    let settings = match config::load_jog(config, driver, address) {
        Ok(s) => s,
        Err(e) => return daemon::config_error(NAME, &e),
    };
    let Ok(values) = <[f64; 6]>::try_from(increment) else {
        eprintln!(
            "vs-robot jog: --camera-increment takes 6 values (TX TY TZ mm, RX RY RZ deg), got {}",
            increment.len()
        );
        return ExitCode::from(EXIT_CONFIG);
    };
    let inc = parse_camera_increment_mm_deg(values);
    // Before the driver even exists: nothing can be sent for a refused increment.
    if let Err(e) = check_camera_increment(&inc, &settings.limits) {
        eprintln!("vs-robot jog: {e}");
        return ExitCode::from(EXIT_CONFIG);
    }
    let mut driver = match make_driver(&settings.driver) {
        Ok(d) => d,
        Err(e) => return daemon::config_error(NAME, &format_args!("{e:#}")),
    };
    // Ctrl-C or SIGTERM while the robot moves: hold, then exit 1.
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        if let Err(e) = signal_hook::flag::register(sig, std::sync::Arc::clone(&stop)) {
            eprintln!("vs-robot jog: cannot handle signal {sig}: {e}");
            return ExitCode::from(EXIT_FAILURE);
        }
    }
    match jog::jog_in_envelope(
        driver.as_mut(),
        &settings.hand_eye,
        &inc,
        &settings.limits,
        &settings.envelope,
        &jog::JogOptions::default(),
        &stop,
    ) {
        Ok(report) => {
            print!("{report}");
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("vs-robot jog: {e}");
            ExitCode::from(if e.is_input_error() {
                EXIT_CONFIG
            } else {
                EXIT_FAILURE
            })
        }
    }
}

/// `vs-robot reset`: asks the running daemon to reset its latched fault and waits for its
/// answer in RobotState; with no daemon answering, removes the latch file.
pub fn reset(config: &Path, reason: &str, timeout_s: u64) -> ExitCode {
    let settings = match config::load_jog(config, None, None) {
        Ok(s) => s,
        Err(e) => return daemon::config_error(NAME, &e),
    };
    let timeout = std::time::Duration::from_secs(timeout_s);
    match robot_adapter::reset::request(&settings.ipc, reason, timeout) {
        Ok(outcome) => {
            println!("vs-robot reset: {outcome}");
            if outcome.unlatched() {
                ExitCode::SUCCESS
            } else {
                ExitCode::from(EXIT_FAILURE)
            }
        }
        Err(e) => {
            eprintln!("vs-robot reset: {e}");
            ExitCode::from(EXIT_FAILURE)
        }
    }
}
