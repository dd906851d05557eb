//! A process SIGKILLed while it creates its iceoryx2 services must not block the next start:
//! a child opens and closes every vservo stream in a loop (each open creates the services,
//! each close removes them again, so the child spends most of its time in iceoryx2's creation
//! path) and is killed at a random moment; then a fresh node (a restarted daemon) must open
//! every stream, within a bounded time, every time.
//!
//! The child is this test binary run again with [`CHILD_ENV`] set (`child_loop`).
#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is a test's failure report

use std::time::{Duration, Instant};

use ipc_types::image::ImageReceiver;
use ipc_types::ipc::{self, EventKind, IpcSettings, Node, Receiver};
use ipc_types::stale;
use ipc_types::{ControllerStatus, FeatureFrame, PoseCommand, ResetRequest, RobotState, services};

/// Set in the child's environment: `child_loop` then runs instead of returning at once.
const CHILD_ENV: &str = "VSERVO_TEST_KILLED_CREATOR_CHILD";
/// Kills per event kind, at least: and at least [`HANGS`] of them must have left a service
/// hanging in creation (most kills land elsewhere in the loop: in iceoryx2's other creation
/// steps, which its own dead-node cleanup undoes, or in a removal).
const KILLS: usize = 30;
/// Kills that left a static config in its creation mode, at least.
const HANGS: usize = 5;
/// Gives up finding [`HANGS`] hangs after this many kills (about one kill in eight leaves one).
const MAX_KILLS: usize = 600;
/// A fresh open of every stream must take less than this. iceoryx2 gives up on a service hanging
/// in creation after its `creation_timeout` (1 s) per open; a recovered system opens in
/// milliseconds, so this leaves room for two CPU burners without admitting a hang.
const OPEN_BOUND: Duration = Duration::from_secs(5);

fn settings(name: &str, event: EventKind) -> (IpcSettings, std::path::PathBuf) {
    let dir = std::env::temp_dir().join(format!("vservo-kc-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("root dir");
    let s = IpcSettings {
        prefix: format!("vskc{}{name}_", std::process::id()),
        root_path: Some(dir.display().to_string()),
        event,
        ..IpcSettings::default()
    };
    (s, dir)
}

/// Opens a receiver on every stream this event kind carries (the image stream needs sockets).
/// Holding them is what a daemon does; dropping them removes the services again.
fn open_all(node: &Node, event: EventKind) -> Result<Vec<Box<dyn std::any::Any>>, String> {
    let e = |e: ipc::IpcError| e.to_string();
    let mut held: Vec<Box<dyn std::any::Any>> = vec![
        Box::new(Receiver::<FeatureFrame>::open(node, services::FEATURES).map_err(e)?),
        Box::new(Receiver::<PoseCommand>::open(node, services::COMMAND).map_err(e)?),
        Box::new(Receiver::<RobotState>::open(node, services::ROBOT_STATE).map_err(e)?),
        Box::new(Receiver::<ControllerStatus>::open(node, services::CONTROLLER_STATUS).map_err(e)?),
        Box::new(Receiver::<ResetRequest>::open(node, services::ROBOT_RESET).map_err(e)?),
    ];
    if event == EventKind::Socket {
        held.push(Box::new(ImageReceiver::open(node).map_err(e)?));
    }
    Ok(held)
}

/// The child: opens and closes every stream until it is killed.
#[test]
fn child_loop() {
    let Ok(spec) = std::env::var(CHILD_ENV) else {
        return;
    };
    let (prefix, root, event) = {
        let mut parts = spec.splitn(3, '\n');
        (
            parts.next().expect("prefix").to_owned(),
            parts.next().expect("root").to_owned(),
            if parts.next() == Some("semaphore") {
                EventKind::Semaphore
            } else {
                EventKind::Socket
            },
        )
    };
    let s = IpcSettings {
        prefix,
        root_path: Some(root),
        event,
        ..IpcSettings::default()
    };
    let node = ipc::open_node("vs-kc-child", &s).expect("child node");
    loop {
        // An open can fail while the parent's check node holds nothing; only the loop matters.
        drop(open_all(&node, event));
    }
}

/// Files of the system `prefix` under `root` (its `nodes` directory aside) and in /dev/shm, but
/// iceoryx2's per-domain node counter (`….global_mgmt`, persistent by design).
fn leftovers(prefix: &str, root: &std::path::Path) -> Vec<String> {
    fn walk(dir: &std::path::Path, out: &mut Vec<String>) {
        for e in std::fs::read_dir(dir).into_iter().flatten().flatten() {
            let p = e.path();
            if p.is_dir() {
                if e.file_name() != "nodes" {
                    walk(&p, out);
                }
            } else {
                out.push(p.display().to_string());
            }
        }
    }
    let mut out = Vec::new();
    walk(root, &mut out);
    for e in std::fs::read_dir("/dev/shm")
        .into_iter()
        .flatten()
        .flatten()
    {
        if e.file_name().to_string_lossy().starts_with(prefix) {
            out.push(e.path().display().to_string());
        }
    }
    out.retain(|f| !f.ends_with(".global_mgmt"));
    out.sort();
    out
}

/// The services directory's files with their modes (a failure's report).
fn service_files(root: &std::path::Path) -> Vec<String> {
    use std::os::unix::fs::PermissionsExt;
    let mut out: Vec<String> = std::fs::read_dir(root.join("services"))
        .into_iter()
        .flatten()
        .flatten()
        .map(|e| {
            let mode = e.metadata().map_or(0, |m| m.permissions().mode() & 0o777);
            format!("{:o} {}", mode, e.file_name().to_string_lossy())
        })
        .collect();
    out.sort();
    out
}

/// A small deterministic generator (xorshift64*), seeded from the clock; the seed is printed.
struct Rng(u64);
impl Rng {
    fn below(&mut self, n: u64) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D) % n
    }
}

fn kill_while_creating(name: &str, event: EventKind) {
    let (s, dir) = settings(name, event);
    let seed = ipc::monotonic_ns() | 1;
    println!("{name}: seed {seed}");
    let mut rng = Rng(seed);
    let exe = std::env::current_exe().expect("test binary");
    let spec = format!(
        "{}\n{}\n{}",
        s.prefix,
        s.root_path.as_deref().expect("root"),
        event.name()
    );
    let mut hanging_seen = 0;
    let mut slowest = Duration::ZERO;
    let mut kill = 0;
    while kill < KILLS || (hanging_seen < HANGS && kill < MAX_KILLS) {
        kill += 1;
        let mut child = std::process::Command::new(&exe)
            .args(["--exact", "child_loop", "--nocapture", "--test-threads=1"])
            .env(CHILD_ENV, &spec)
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .expect("child");
        // Anywhere from its start-up to well inside its open/close loop.
        std::thread::sleep(Duration::from_micros(2_000 + rng.below(60_000)));
        // SIGKILL: no destructor runs, as after an OOM kill or a power cut of the process.
        child.kill().expect("kill");
        child.wait().expect("reap");
        hanging_seen += usize::from(stale::services_in_creation(&s) > 0);

        // The restarted daemon's open, on a thread of its own so that a hang inside iceoryx2
        // fails the test instead of blocking it (the stuck thread ends with the process).
        let (tx, rx) = std::sync::mpsc::channel();
        let (s2, dir2) = (s.clone(), dir.clone());
        std::thread::spawn(move || {
            let start = Instant::now();
            let outcome = ipc::open_node("vs-kc-check", &s2)
                .map_err(|e| format!("node: {e}"))
                .and_then(|node| {
                    let held = open_all(&node, event)
                        .map_err(|e| format!("open: {e}\n{:#?}", service_files(&dir2)))?;
                    let took = start.elapsed();
                    let in_creation = stale::services_in_creation(&s2);
                    drop(held);
                    drop(node);
                    Ok((took, in_creation))
                });
            let _ = tx.send(outcome);
        });
        let outcome = rx.recv_timeout(OPEN_BOUND * 2).unwrap_or_else(|_| {
            panic!(
                "{name} kill {kill} (seed {seed}): the open hung for {:?}\n{:#?}",
                OPEN_BOUND * 2,
                service_files(&dir)
            )
        });
        let (took, in_creation) =
            outcome.unwrap_or_else(|e| panic!("{name} kill {kill} (seed {seed}): {e}"));
        slowest = slowest.max(took);
        assert!(
            took < OPEN_BOUND,
            "{name} kill {kill} (seed {seed}): opening every stream took {took:?}"
        );
        assert_eq!(
            in_creation, 0,
            "{name} kill {kill}: a service still hangs in creation"
        );
    }
    println!(
        "{name}: {hanging_seen} of {kill} kills left a service hanging in creation; slowest \
         recovery and open of every stream {slowest:?}"
    );
    // The reproduction is real: the recovery above was needed, not just allowed.
    assert!(
        hanging_seen >= HANGS,
        "{name}: only {hanging_seen} of {kill} kills left a service in creation"
    );
    // Every node is gone and each dead child was cleaned up by the next check node: no service,
    // event or data segment is left (a listener killed inside its creation included). The node
    // directory is not checked: a child killed inside its node's creation leaves files that
    // are removed only once they are old enough to be surely dead (`ipc::open_node`).
    let left = leftovers(&s.prefix, &dir);
    assert!(
        left.is_empty(),
        "{name}: left after {kill} kills: {left:#?}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_creator_killed_at_random_never_blocks_the_next_open_socket() {
    kill_while_creating("sock", EventKind::Socket);
}

#[test]
fn a_creator_killed_at_random_never_blocks_the_next_open_semaphore() {
    kill_while_creating("sem", EventKind::Semaphore);
}

/// A service a live node is creating is never removed, however old its file: a static config in
/// its creation mode plus a live node's service tag is what a creator looks like between
/// iceoryx2's `create_locked` and its unlock; the same file with no live tag holder is removed.
/// An unsized dynamic config carries no service hash: it is kept while it gets sized within
/// iceoryx2's creation timeout (1 s) and removed once it stays unsized longer.
#[test]
fn a_service_a_live_node_is_creating_is_left_alone() {
    use ipc_types::iceoryx2::prelude::NodeBuilder;
    use std::os::unix::fs::PermissionsExt;
    let (s, dir) = settings("live", EventKind::Socket);
    let config = s.to_config().expect("config");
    let creator = NodeBuilder::new()
        .config(&config)
        .create::<ipc::Svc>()
        .expect("creator node");
    // Not one of vservo's services: only the recovery may touch it.
    let hash = "0123456789abcdef0123456789abcdef01234567";
    let tag = dir
        .join("nodes")
        .join(creator.id().value().to_string())
        .join(format!("{}{hash}.service_tag", s.prefix));
    std::fs::write(&tag, b"").expect("tag");
    std::fs::create_dir_all(dir.join("services")).expect("services dir");
    let file = dir
        .join("services")
        .join(format!("{}{hash}.service", s.prefix));
    let f = std::fs::File::create(&file).expect("static config");
    f.set_permissions(std::fs::Permissions::from_mode(0o600))
        .expect("creation mode");
    let hour_ago = std::time::SystemTime::now() - Duration::from_hours(1);
    f.set_modified(hour_ago).expect("old");
    drop(f);
    // A dynamic config as a creator has it between creating the shared memory and sizing it:
    // empty and write-only (iceoryx2 would wait for it forever). A live creator sizes it soon
    // (here after 200 ms, slower than any real one); a dead one never does.
    let unsized_segment = |n: u32| {
        let path = std::path::Path::new("/dev/shm").join(format!("{}{hash}_{n}.dynamic", s.prefix));
        let d = std::fs::File::create(&path).expect("dynamic config");
        d.set_permissions(std::fs::Permissions::from_mode(0o200))
            .expect("write-only");
        (path, d)
    };
    let (dynamic, d) = unsized_segment(1);
    let sizing = std::thread::spawn(move || {
        std::thread::sleep(Duration::from_millis(200));
        d.set_len(4096).expect("sized");
    });

    let node = ipc::open_node("vs-kc-live", &s).expect("node");
    let _reset = Receiver::<ResetRequest>::open(&node, services::ROBOT_RESET).expect("open");
    assert!(file.exists(), "a live creator's service was removed");
    sizing.join().expect("sizing thread");
    assert!(
        dynamic.exists(),
        "a dynamic config sized within the timeout was removed"
    );
    std::fs::remove_file(&dynamic).expect("remove the sized one");
    let (dynamic, d) = unsized_segment(2);
    drop(d);
    assert_eq!(stale::services_in_creation(&s), 1);

    // The creator is gone (its tag with it): the next open removes the abandoned file.
    std::fs::remove_file(&tag).expect("untag");
    let before = stale::removed_creations();
    let _state = Receiver::<RobotState>::open(&node, services::ROBOT_STATE).expect("open");
    assert!(!file.exists(), "an abandoned creation was left");
    assert!(
        !dynamic.exists(),
        "an abandoned unsized dynamic config was left"
    );
    assert_eq!(stale::services_in_creation(&s), 0);
    // Both removals counted (at least: the other tests of this binary count theirs too).
    assert!(stale::removed_creations() >= before + 2);
    drop(creator);
    std::fs::remove_dir_all(&dir).ok();
}
