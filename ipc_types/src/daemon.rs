//! The skeleton every vservo daemon shares, so each binary keeps only its own wiring.
//!
//! A daemon's `main` is [`run`] ([`run_command`] for a `run` subcommand of [`RunArgs`];
//! [`exit`] for a tool without a configuration file):
//!
//! 1. the configuration is loaded and validated ([`DaemonConfig`]); any error is printed as
//!    `NAME: configuration error: …` on stderr and the process exits 2 ([`EXIT_CONFIG`]);
//! 2. its `[realtime]` section is applied ([`crate::realtime::apply`]) before any service or
//!    thread exists, so everything created later inherits it;
//! 3. the daemon's own `run` goes; its error is logged (`NAME: …` with the cause chain) and the
//!    process exits 1 ([`EXIT_FAILURE`]), its success gives its own exit code (0, or what it
//!    returns as an [`ExitCode`]).
//!
//! Inside `run`, a [`Lifecycle`] carries what every loop repeats, in the order of the states
//! of a ROS 2 managed node: created at start (the latency log's buffer is reserved then),
//! [`Lifecycle::ready`] once the services are open (`READY=1`), [`Lifecycle::cycle`] at the end
//! of every loop iteration (the watchdog ping and status line, the allocation window; a clocked
//! loop is `while let Some(tick) = waiter.wait_ticked(clock)?`),
//! [`Lifecycle::stopping`] as soon as the loop ends (the allocation count is taken before
//! anything at exit allocates; `STOPPING=1`), the daemon's own teardown, then
//! [`Lifecycle::finish`]: the spin statistics, the latency log and the allocation report.

use std::fmt::Display;
use std::path::{Path, PathBuf};
use std::process::{ExitCode, Termination};

use serde::de::DeserializeOwned;

use crate::alloc::{AllocArgs, AllocReport, AllocWindow};
use crate::config::{Check, ConfigError, load};
use crate::latency::{self, LatencyLog};
use crate::notify::SdNotify;
use crate::realtime::{self, RealtimeSection};
use crate::wait::Waiter;

/// A runtime failure: the daemon's error is logged, systemd's `Restart=on-failure` restarts it.
pub const EXIT_FAILURE: u8 = 1;
/// A bad configuration (or command line input): nothing was started; restarting cannot help.
pub const EXIT_CONFIG: u8 = 2;

/// A daemon's configuration file: parsed with `deny_unknown_fields`, validated into the
/// settings its loop runs on, with a `[realtime]` section.
pub trait DaemonConfig: DeserializeOwned {
    /// The validated settings (SI units).
    type Settings;
    /// The `[realtime]` section, validated and applied before the rest starts.
    fn realtime(&self) -> &RealtimeSection;
    /// Range checks; errors name `path`, the key and the allowed range.
    fn validate(&self, path: &Path) -> Result<Self::Settings, ConfigError>;
}

/// Loads `path`, checks its `[realtime]` section first, then validates the rest.
pub fn load_config<C: DaemonConfig>(
    path: &Path,
) -> Result<(C::Settings, RealtimeSection), ConfigError> {
    let c = load::<C>(path)?;
    c.realtime().validate(&Check::new(path))?;
    Ok((c.validate(path)?, c.realtime().clone()))
}

/// `NAME: configuration error: …` on stderr, and the exit code for it.
pub fn config_error(name: &str, e: &dyn Display) -> ExitCode {
    eprintln!("{name}: configuration error: {e}");
    ExitCode::from(EXIT_CONFIG)
}

/// The process exit code of a run: its own on success, [`EXIT_FAILURE`] with the error logged
/// (`{:#}`: anyhow's cause chain) otherwise.
pub fn exit<R: Termination, E: Display>(name: &str, result: Result<R, E>) -> ExitCode {
    match result {
        Ok(r) => r.report(),
        Err(e) => {
            tracing::error!("{name}: {e:#}");
            ExitCode::from(EXIT_FAILURE)
        }
    }
}

/// A daemon's `main` after its command line: configuration (exit 2), realtime settings, then
/// `run` (exit 0 or its own code, 1 on an error). Logging must be initialised before.
pub fn run<C, R, E>(
    name: &'static str,
    config: &Path,
    run: impl FnOnce(C::Settings) -> Result<R, E>,
) -> ExitCode
where
    C: DaemonConfig,
    R: Termination,
    E: Display,
{
    let (settings, rt) = match load_config::<C>(config) {
        Ok(s) => s,
        Err(e) => return config_error(name, &e),
    };
    realtime::apply(name, &rt);
    exit(name, run(settings))
}

/// [`run`] for a daemon's `run` command: the configuration of `args`, then `run` with the
/// settings and the command's options.
pub fn run_command<C, R, E>(
    name: &'static str,
    args: &RunArgs,
    run: impl FnOnce(&C::Settings, &RunArgs) -> Result<R, E>,
) -> ExitCode
where
    C: DaemonConfig,
    R: Termination,
    E: Display,
{
    self::run::<C, R, E>(name, &args.config, |s| run(&s, args))
}

/// A daemon's command line: one of its subcommands `C` (`run` and the daemon's own tools).
#[derive(Debug, clap::Parser)]
#[command(version)]
pub struct Cli<C: clap::Subcommand> {
    #[command(subcommand)]
    pub command: C,
}

impl<C: clap::Subcommand> Cli<C> {
    /// The command line's definition, under the binary's `name` and with its `about` line.
    pub fn definition(name: &'static str, about: &'static str) -> clap::Command {
        <Self as clap::CommandFactory>::command()
            .name(name)
            .bin_name(name)
            .about(about)
    }

    /// The subcommand of the process's arguments; `--help`, `--version` and a bad command
    /// line end the process as clap does (exit 0, or 2 with its message).
    pub fn parse_as(name: &'static str, about: &'static str) -> C {
        let matches = Self::definition(name, about).get_matches();
        match <Self as clap::FromArgMatches>::from_arg_matches(&matches) {
            Ok(cli) => cli.command,
            Err(e) => e.exit(),
        }
    }
}

/// The options of every daemon's `run` command (`#[command(flatten)]`).
#[derive(Debug, Clone, clap::Args)]
pub struct RunArgs {
    /// The daemon's TOML configuration.
    #[arg(long)]
    pub config: PathBuf,
    /// Benchmarks: record the timing of every message of the daemon's main stream
    /// (CLOCK_MONOTONIC ns; each daemon's columns: docs/BENCHMARKS.md) into a buffer reserved
    /// at start, written to this JSON file on exit (`ipc_types::latency`, read by
    /// `cargo xtask bench`).
    #[arg(long)]
    pub latency_out: Option<PathBuf>,
    #[command(flatten)]
    pub alloc: AllocArgs,
}

/// Writing a file at exit failed.
#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    #[error("writing the latency log {path}: {source}")]
    Latency {
        path: String,
        source: std::io::Error,
    },
    #[error("writing the allocation report: {0}")]
    Alloc(std::io::Error),
}

/// What a daemon's loop shares with every other: systemd notifications, the allocation window
/// and report, the latency log. See the module documentation for the order of the calls.
pub struct Lifecycle {
    name: &'static str,
    sd: SdNotify,
    allocs: AllocWindow,
    alloc_report: Option<PathBuf>,
    /// Taken by [`Lifecycle::stopping`]: the report of an unbounded window.
    unpublished: Option<AllocReport>,
    latency: Option<(PathBuf, LatencyLog)>,
    /// What one latency row is, for the log line at exit (`"frames"`, `"commands"`).
    latency_rows: &'static str,
}

impl Lifecycle {
    /// `--latency-out` reserves a log of [`latency::DEFAULT_CAPACITY`] rows with `columns`;
    /// `rows` names what a row is in the log line at exit.
    pub fn new(
        name: &'static str,
        args: &RunArgs,
        columns: [&'static str; latency::WIDTH],
        rows: &'static str,
    ) -> Self {
        Self {
            name,
            sd: SdNotify::from_env(),
            allocs: args.alloc.window(),
            alloc_report: args.alloc.alloc_report.clone(),
            unpublished: None,
            latency: args.latency_out.as_deref().map(|p| {
                (
                    p.to_path_buf(),
                    LatencyLog::new(columns, latency::DEFAULT_CAPACITY),
                )
            }),
            latency_rows: rows,
        }
    }

    pub fn name(&self) -> &'static str {
        self.name
    }

    /// The latency log, when `--latency-out` asked for one (recording never allocates).
    #[inline]
    pub fn latency(&mut self) -> Option<&mut LatencyLog> {
        self.latency.as_mut().map(|(_, log)| log)
    }

    /// `READY=1` with a first status line: the services are open, the loop starts.
    pub fn ready(&mut self, status: &str, now_ns: u64) {
        self.sd.ready(status, now_ns);
    }

    /// The end of one loop iteration: the watchdog ping (only if `healthy`) and the status line
    /// `status` writes ([`SdNotify::tick`]), and the allocation window, whose report goes out
    /// in the cycle that completes it, while the daemon still runs. Allocation-free.
    #[inline]
    pub fn cycle(
        &mut self,
        now_ns: u64,
        healthy: bool,
        status: impl FnOnce(&mut String),
    ) -> Result<(), ReportError> {
        self.sd.tick(now_ns, healthy, status);
        self.allocs
            .cycle_and_report(self.name, self.alloc_report.as_deref())
            .map_err(ReportError::Alloc)
    }

    /// The loop has ended: the allocation count is read first (before anything at exit
    /// allocates), then `STOPPING=1` with a last status line.
    pub fn stopping(&mut self, status: &str) {
        self.unpublished = self.allocs.finish();
        self.sd.stopping(status);
    }

    /// After the daemon's own teardown: logs the spin windows' outcome, writes the latency log
    /// and publishes the allocation report (unless the window published it already).
    pub fn finish(self, waiter: &Waiter) -> Result<(), ReportError> {
        waiter.log_spin_stats(self.name);
        if let Some((path, log)) = &self.latency {
            log.write(path).map_err(|source| ReportError::Latency {
                path: path.display().to_string(),
                source,
            })?;
            tracing::info!(
                path = %path.display(),
                rows = self.latency_rows,
                count = log.len(),
                dropped = log.dropped(),
                "latency log written"
            );
        }
        if let Some(r) = self.unpublished {
            r.publish(self.name, self.alloc_report.as_deref())
                .map_err(ReportError::Alloc)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(serde::Deserialize)]
    #[serde(deny_unknown_fields)]
    struct Cfg {
        x: f64,
        #[serde(default)]
        realtime: RealtimeSection,
    }

    impl DaemonConfig for Cfg {
        type Settings = f64;
        fn realtime(&self) -> &RealtimeSection {
            &self.realtime
        }
        fn validate(&self, path: &Path) -> Result<f64, ConfigError> {
            crate::config::Check::new(path).range("x", self.x, 0.0, 1.0)
        }
    }

    /// One directory per test: they run in parallel.
    fn dir(test: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("vs-daemon-{}-{test}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    /// The error `load_config` must give for `path`.
    fn config_error_text(path: &Path) -> String {
        load_config::<Cfg>(path)
            .map(|_| ())
            .expect_err("a configuration error")
            .to_string()
    }

    #[test]
    fn a_bad_configuration_exits_2_before_run_and_realtime_is_checked_first() {
        let d = dir("bad");
        let bad = d.join("bad.toml");
        std::fs::write(&bad, "x = 2.0\n").unwrap();
        let mut ran = false;
        let code = run::<Cfg, (), String>("test", &bad, |_| {
            ran = true;
            Ok(())
        });
        assert_eq!(code, ExitCode::from(EXIT_CONFIG));
        assert!(!ran, "run must not start on a bad configuration");
        let e = config_error_text(&bad);
        assert!(
            e.contains("bad.toml") && e.contains("`x`") && e.contains("[0, 1]"),
            "{e}"
        );
        // Both bad: the realtime section is reported (it is checked before the rest).
        std::fs::write(&bad, "x = 2.0\n[realtime]\nsched_fifo_priority = 100\n").unwrap();
        let e = config_error_text(&bad);
        assert!(e.contains("realtime.sched_fifo_priority"), "{e}");
        let e = config_error_text(&d.join("missing.toml"));
        assert!(e.contains("missing.toml"), "{e}");
        std::fs::remove_dir_all(&d).ok();
    }

    #[test]
    fn run_gives_its_own_code_or_1_on_an_error() {
        let d = dir("good");
        let good = d.join("good.toml");
        std::fs::write(&good, "x = 0.5\n").unwrap();
        let code = run::<Cfg, _, String>("test", &good, |x| {
            assert_eq!(x, 0.5);
            Ok(ExitCode::from(7))
        });
        assert_eq!(code, ExitCode::from(7));
        let code = run::<Cfg, (), _>("test", &good, |_| Err("broken"));
        assert_eq!(code, ExitCode::from(EXIT_FAILURE));
        assert_eq!(exit::<(), String>("test", Ok(())), ExitCode::SUCCESS);
        std::fs::remove_dir_all(&d).ok();
    }

    #[test]
    fn the_latency_log_is_written_at_finish() {
        let d = dir("latency");
        let path = d.join("lat.json");
        let args = |latency_out| RunArgs {
            config: PathBuf::from("x.toml"),
            latency_out,
            alloc: AllocArgs::default(),
        };
        let mut lc = Lifecycle::new(
            "test",
            &args(Some(path.clone())),
            ["a", "b", "c", "d"],
            "rows",
        );
        lc.ready("up", 1);
        lc.latency().expect("asked for").record([1, 2, 3, 4]);
        lc.cycle(2, true, |_| {}).unwrap();
        lc.stopping("bye");
        lc.finish(&Waiter::new().unwrap()).unwrap();
        let file = crate::latency::LatencyFile::read(&path, ["a", "b", "c", "d"]).unwrap();
        assert_eq!((file.rows, file.dropped), (vec![[1, 2, 3, 4]], 0));
        let mut none = Lifecycle::new("test", &args(None), ["a"; 4], "rows");
        assert!(none.latency().is_none());
        std::fs::remove_dir_all(&d).ok();
    }

    #[derive(Debug, clap::Subcommand)]
    enum Tool {
        /// Runs.
        Run(RunArgs),
        /// Another.
        Other {
            #[arg(long)]
            out: PathBuf,
        },
    }

    #[test]
    fn a_daemon_command_line_carries_the_binarys_name_and_its_subcommands() {
        let def = Cli::<Tool>::definition("vs-test", "a test daemon");
        def.clone().debug_assert();
        let help = def.clone().render_help().to_string();
        assert!(
            help.contains("a test daemon") && help.contains("vs-test"),
            "{help}"
        );
        let m = def
            .clone()
            .try_get_matches_from(["vs-test", "run", "--config", "c.toml"])
            .expect("a run command line");
        let cli = <Cli<Tool> as clap::FromArgMatches>::from_arg_matches(&m).expect("parsed");
        let Tool::Run(args) = cli.command else {
            panic!("{:?}", cli.command)
        };
        assert_eq!(args.config, PathBuf::from("c.toml"));
        let e = def
            .try_get_matches_from(["vs-test", "other"])
            .expect_err("--out is required");
        assert_eq!(e.exit_code(), 2);
    }
}
