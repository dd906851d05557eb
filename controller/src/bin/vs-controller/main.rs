//! `vs-controller`: the servoing controller daemon (`run`) and a one-shot law evaluator (`law`).

mod law_cmd;
mod run;

use std::process::ExitCode;

use clap::Subcommand;
use ipc_types::daemon::Cli;

const NAME: &str = "vs-controller";
const ABOUT: &str = "vservo IBVS controller";

/// Counts heap allocations, so the steady-state loop can show it makes none (`--alloc-report`).
#[global_allocator]
static ALLOC: ipc_types::alloc::CountingAlloc = ipc_types::alloc::CountingAlloc;

#[derive(Subcommand)]
enum Command {
    /// Read one JSON law request on stdin, print the command it gives as JSON on stdout.
    Law,
    /// Run the controller daemon.
    Run(run::RunCommand),
}

fn main() -> ExitCode {
    match Cli::<Command>::parse_as(NAME, ABOUT) {
        Command::Law => law_cmd::main(),
        Command::Run(args) => run::main(&args),
    }
}

#[cfg(test)]
mod tests {
    #[test]
    /// clap checks a command line only when it is built: a flattened `RunArgs` beside one of
    /// the same name once broke `vs-controller run` at start.
    fn the_command_line_is_consistent() {
        super::Cli::<super::Command>::definition(super::NAME, super::ABOUT).debug_assert();
    }
}
