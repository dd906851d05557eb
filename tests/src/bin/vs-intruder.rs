//! `vs-intruder --ipc-prefix P --ipc-root R`: an access-control probe for the tests. It tries
//! to join a vservo system and to inject one PoseCommand (a 1 mm step) into its command
//! service, and reports how far it got in its exit code:
//!
//! | code | meaning |
//! | --- | --- |
//! | 0 | injected: the command was published |
//! | 10 | refused: could not create a node in the system |
//! | 11 | refused: could not open the command service |
//! | 12 | refused: the service opened, but no publisher slot |
//! | 1 | anything else (bad arguments, the send failed) |

use std::process::ExitCode;

use anyhow::Result;
use clap::Parser;
use ipc_types::ipc::{self, IpcError, IpcSettings, Sender, monotonic_ns};
use ipc_types::{Header, PoseCommand, services};

#[derive(Parser)]
#[command(name = "vs-intruder", about = "vservo access-control probe (tests)")]
struct Cli {
    /// The system's iceoryx2 prefix.
    #[arg(long)]
    ipc_prefix: String,
    /// The system's iceoryx2 root directory.
    #[arg(long)]
    ipc_root: String,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match probe(&cli) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("vs-intruder: {e:#}");
            ExitCode::from(1)
        }
    }
}

fn probe(cli: &Cli) -> Result<ExitCode> {
    let settings = IpcSettings {
        prefix: cli.ipc_prefix.clone(),
        root_path: Some(cli.ipc_root.clone()),
        ..IpcSettings::default()
    };
    let node = match ipc::open_node("vs-intruder", &settings) {
        Ok(n) => n,
        Err(e) => {
            eprintln!("vs-intruder: refused (node): {e}");
            return Ok(ExitCode::from(10));
        }
    };
    let commands = match Sender::<PoseCommand>::open(&node, services::COMMAND) {
        Ok(s) => s,
        Err(e @ IpcError::Service { op, .. }) if op.contains("publisher") => {
            eprintln!("vs-intruder: refused (publisher): {e}");
            return Ok(ExitCode::from(12));
        }
        Err(e) => {
            eprintln!("vs-intruder: refused (service): {e}");
            return Ok(ExitCode::from(11));
        }
    };
    let now = monotonic_ns();
    let cmd = PoseCommand {
        header: Header {
            seq: 1,
            stamp_ns: now,
        },
        session_ns: now,
        deadline_ns: now.saturating_add(1_000_000_000),
        translation_m: [0.001, 0.0, 0.0],
        ..Default::default()
    };
    commands.send(&cmd)?;
    eprintln!("vs-intruder: injected a command");
    // Stay a moment so the robot's subscriber sees the sample while the publisher exists.
    std::thread::sleep(std::time::Duration::from_millis(300));
    Ok(ExitCode::SUCCESS)
}
