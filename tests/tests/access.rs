//! Access control: a vservo system's iceoryx2 resources belong to the user the daemons run as,
//! and nobody else can read, write or inject into them.
#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is a test's failure report
#![allow(unsafe_code)] // FFI or allocator: each block has its SAFETY comment

use std::os::unix::fs::{MetadataExt, PermissionsExt};
use std::path::Path;
use std::process::Command;
use std::time::Duration;

use vservo_tests::System;

const INTRUDER: &str = "vservo-intruder-test";

/// The system's iceoryx2 root directory.
fn root_of(sys: &System) -> std::path::PathBuf {
    sys.ipc().root_path.expect("the harness sets a root").into()
}

/// Every file and directory below `dir`, with its mode.
fn walk(dir: &Path, out: &mut Vec<(String, u32)>) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for e in entries.flatten() {
        let Ok(meta) = e.metadata() else { continue };
        out.push((e.path().display().to_string(), meta.mode()));
        if meta.is_dir() {
            walk(&e.path(), out);
        }
    }
}

#[test]
fn iceoryx2_resources_are_owner_only() {
    let mut sys = System::new("ownonly");
    let _obs = sys.start_robot_and_controller();
    let mut found = Vec::new();
    walk(&root_of(&sys), &mut found);
    let shm_before = found.len();
    for e in std::fs::read_dir("/dev/shm").expect("/dev/shm").flatten() {
        if e.file_name().to_string_lossy().starts_with(&sys.prefix) {
            let mode = e.metadata().expect("metadata").mode();
            found.push((e.path().display().to_string(), mode));
        }
    }
    assert!(
        shm_before > 5,
        "no iceoryx2 files below the root: {found:?}"
    );
    assert!(found.len() > shm_before, "no shared memory with the prefix");
    let open: Vec<_> = found
        .iter()
        .filter(|(_, m)| m & 0o077 != 0)
        .map(|(p, m)| format!("{:o} {p}", m & 0o7777))
        .collect();
    assert!(
        open.is_empty(),
        "group/other may access:\n{}",
        open.join("\n")
    );
}

/// Removes the test user on drop (also when the test fails).
struct TestUser;

impl Drop for TestUser {
    fn drop(&mut self) {
        Command::new("userdel").arg(INTRUDER).status().ok();
    }
}

fn id_of(flag: &str) -> Option<String> {
    let out = Command::new("id").args([flag, INTRUDER]).output().ok()?;
    out.status
        .success()
        .then(|| String::from_utf8_lossy(&out.stdout).trim().to_owned())
}

#[test]
fn another_user_can_neither_open_nor_inject_commands() {
    // SAFETY: geteuid(2) cannot fail.
    if unsafe { libc::geteuid() } != 0 {
        eprintln!("skipped: creating the intruder user needs root");
        return;
    }
    let have = |tool: &str| {
        Command::new("sh")
            .args(["-c", &format!("command -v {tool}")])
            .output()
            .is_ok_and(|o| o.status.success())
    };
    if !(have("useradd") && have("userdel") && have("setpriv")) {
        eprintln!("skipped: useradd, userdel or setpriv is missing");
        return;
    }
    let mut sys = System::new("intruder");
    let mut obs = sys.start_robot_and_controller();
    // Only iceoryx2's own modes may protect the system: the test's directories are open to
    // everyone to traverse, and the probe binary is a world-executable copy.
    let root = root_of(&sys);
    for d in [sys.dir.as_path(), root.as_path()] {
        std::fs::set_permissions(d, std::fs::Permissions::from_mode(0o755)).expect("chmod");
    }
    let probe = sys.dir.join("vs-intruder");
    std::fs::copy(env!("CARGO_BIN_EXE_vs-intruder"), &probe).expect("copying the probe");
    std::fs::set_permissions(&probe, std::fs::Permissions::from_mode(0o755)).expect("chmod");

    let added = Command::new("useradd")
        .args([
            "--system",
            "--no-create-home",
            "--shell",
            "/usr/sbin/nologin",
            INTRUDER,
        ])
        .status()
        .expect("running useradd");
    // 9: the user exists (left by an earlier, killed run); it is removed at the end either way.
    assert!(
        added.success() || added.code() == Some(9),
        "useradd: {added:?}"
    );
    let _user = TestUser;
    let (uid, gid) = (id_of("-u").expect("uid"), id_of("-g").expect("gid"));
    let root = root.display().to_string();
    let prefix = sys.prefix.clone();
    let run_probe = |as_intruder: bool| {
        let mut cmd = if as_intruder {
            let mut c = Command::new("setpriv");
            c.args([
                &format!("--reuid={uid}"),
                &format!("--regid={gid}"),
                "--clear-groups",
                "--",
            ])
            .arg(&probe);
            c
        } else {
            Command::new(&probe)
        };
        let out = cmd
            .args(["--ipc-prefix", &prefix, "--ipc-root", &root])
            .output()
            .expect("running the probe");
        (
            out.status.code(),
            String::from_utf8_lossy(&out.stderr).into_owned(),
        )
    };

    obs.poll();
    let executed = obs.robot.expect("robot state").executed;
    let (code, err) = run_probe(true);
    assert!(
        matches!(code, Some(10 | 11)),
        "the intruder must not open the system or the command service: {code:?} {err}"
    );
    std::thread::sleep(Duration::from_millis(300));
    obs.poll();
    assert_eq!(
        obs.robot.expect("robot state").executed,
        executed,
        "the robot executed a command"
    );

    // Control: the same probe as the daemons' user gets through to the service (the single
    // publisher slot is the controller's), so the refusal above is the permissions'.
    let (code, err) = run_probe(false);
    assert_eq!(code, Some(12), "owner probe: {err}");
    // And with the controller gone, the owner can inject: the probe does reach the robot.
    sys.terminate("controller");
    assert!(
        sys.wait_exit("controller", Duration::from_secs(5))
            .is_some()
    );
    let executed = {
        obs.poll();
        obs.robot.expect("robot state").executed
    };
    let (code, err) = run_probe(false);
    assert_eq!(code, Some(0), "owner probe: {err}");
    sys.wait_until(
        &mut obs,
        Duration::from_secs(3),
        "the owner's command was not executed",
        |o| o.robot.is_some_and(|r| r.executed > executed),
    );
    // The intruder still cannot, with the slot free.
    let executed = obs.robot.expect("robot state").executed;
    let (code, err) = run_probe(true);
    assert!(matches!(code, Some(10 | 11)), "intruder: {code:?} {err}");
    std::thread::sleep(Duration::from_millis(300));
    obs.poll();
    assert_eq!(obs.robot.expect("robot state").executed, executed);
}
