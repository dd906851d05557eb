//! The Python environment of the cross-language tests: a venv at `target/pyenv` with
//! `tools/python/requirements.txt` installed. Created once and reused while the requirements
//! file is unchanged; a lock file serialises the test binaries that ask for it at once.
//! `cargo xtask test` prepares it before the tests run, so no test spends its time on pip.

use std::fs::{self, File};
use std::path::{Path, PathBuf};
use std::process::Command;

/// Why the venv could not be prepared.
#[derive(Debug, thiserror::Error)]
pub enum PythonError {
    #[error("{path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    #[error("`{command}` failed ({status}): {stderr}")]
    Command {
        command: String,
        status: String,
        stderr: String,
    },
}

/// Environment variable naming a Python interpreter to use instead of the venv (it must have
/// the requirements installed).
pub const PYTHON_ENV: &str = "VSERVO_PYTHON";

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> PythonError + '_ {
    move |source| PythonError::Io {
        path: path.display().to_string(),
        source,
    }
}

fn run(cmd: &mut Command) -> Result<(), PythonError> {
    let command = format!("{cmd:?}");
    let out = cmd.output().map_err(|source| PythonError::Io {
        path: command.clone(),
        source,
    })?;
    if out.status.success() {
        return Ok(());
    }
    Err(PythonError::Command {
        command,
        status: out.status.to_string(),
        stderr: String::from_utf8_lossy(&out.stderr).trim().to_owned(),
    })
}

/// The requirements file (`tools/python/requirements.txt`).
pub fn requirements() -> PathBuf {
    crate::workspace_root().join("tools/python/requirements.txt")
}

/// The venv's interpreter under `target_dir`, created (`python3 -m venv`, then `pip install -r`)
/// unless it exists with the current requirements. [`PYTHON_ENV`] overrides it.
pub fn ensure_venv(target_dir: &Path) -> Result<PathBuf, PythonError> {
    if let Some(p) = std::env::var_os(PYTHON_ENV) {
        return Ok(PathBuf::from(p));
    }
    fs::create_dir_all(target_dir).map_err(io(target_dir))?;
    let lock_path = target_dir.join("pyenv.lock");
    let lock = File::create(&lock_path).map_err(io(&lock_path))?;
    // Held until `lock` drops: one process builds, the others wait and then reuse it.
    rustix::fs::flock(&lock, rustix::fs::FlockOperation::LockExclusive)
        .map_err(|e| io(&lock_path)(e.into()))?;
    let req_path = requirements();
    let wanted = fs::read_to_string(&req_path).map_err(io(&req_path))?;
    let dir = target_dir.join("pyenv");
    let python = dir.join("bin/python");
    let stamp = dir.join("vservo-requirements.txt");
    if python.is_file() && fs::read_to_string(&stamp).is_ok_and(|s| s == wanted) {
        return Ok(python);
    }
    eprintln!("==> preparing {} ({})", dir.display(), req_path.display());
    run(Command::new("python3")
        .args(["-m", "venv", "--clear"])
        .arg(&dir))?;
    run(Command::new(&python)
        .args([
            "-m",
            "pip",
            "install",
            "--disable-pip-version-check",
            "-q",
            "-r",
        ])
        .arg(&req_path))?;
    fs::write(&stamp, &wanted).map_err(io(&stamp))?;
    Ok(python)
}

/// For tests: the interpreter of the venv beside the test binaries (`target/pyenv`), prepared
/// if needed; panics with the reason, as a failed test should.
pub fn interpreter() -> PathBuf {
    let target = crate::bin_dir()
        .parent()
        .map_or_else(|| PathBuf::from("target"), Path::to_path_buf);
    match ensure_venv(&target) {
        Ok(p) => p,
        Err(e) => panic!("the Python test environment: {e}"),
    }
}
