//! The controller daemon (filled in by the daemons work).

use std::path::PathBuf;
use std::process::ExitCode;

#[derive(clap::Args)]
pub struct RunArgs {
    /// The controller's TOML configuration.
    #[arg(long)]
    pub config: PathBuf,
}

pub fn main(args: RunArgs) -> ExitCode {
    eprintln!(
        "vs-controller run: the daemon is not built yet ({})",
        args.config.display()
    );
    ExitCode::from(2)
}
