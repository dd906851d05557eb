//! Recovery from a process killed inside iceoryx2's service creation, so that a daemon
//! SIGKILLed (OOM-killed, power-cut) while it creates a service does not block every later
//! start of itself or of its peers.
//!
//! iceoryx2 0.10 creates a service in this order (`service/builder/mod.rs`, `create`): the
//! creator's service tag (`nodes/<node id>/<prefix><hash>.service_tag`); the static config
//! (`services/<prefix><hash>.service`, created exclusively, `0600` and empty: "locked"); its
//! contents, then mode `0400` ("unlocked"); the service's resources; the dynamic config (shared
//! memory with the creator registered in it). An open waits while the static config is `0600`
//! or the dynamic config is missing, and gives up after `creation_timeout` (1 s) with
//! `HangsInCreation`; `open_or_create` then does not try to create it either.
//!
//! What a killed creator leaves, and who removes it:
//! - killed after the unlock: a finalised static config, no or an unfinished dynamic config,
//!   and a dead node whose tag names the service. iceoryx2's dead-node cleanup
//!   (`Node::try_cleanup_dead_nodes`) removes such a service whole, as corrupted
//!   (`__internal_remove_node_from_service`, "Found corrupted service"); [`recover`] runs it.
//! - killed before the unlock: a `0600` static config. iceoryx2 never removes it: its dead-node
//!   cleanup reads a static config in creation as "no service" (`read_static_service_config`
//!   maps `InitializationNotYetFinalized` to `None`) and removes only the dead node's tag, and
//!   nothing else ever unlinks a locked static config. [`recover`] removes it when no live node
//!   can be its creator (below); nothing else of the service exists yet at that point.
//!
//! Why that is safe: a creator's tag exists before its static config does, and stays while it
//! creates. So a `0600` static config observed first, then found with no tag of a live node
//! naming its service (only tags of dead nodes, or none), has a dead creator. The file is
//! removed only if it is still the same file (device and inode) in the same mode, and only
//! while holding an exclusive lock on the services directory, so two recovering vservo
//! processes cannot interleave. A node whose liveness cannot be read (another user's, or in an
//! undefined state) counts as live: its service is left alone and the open fails as before.
//! File age plays no part: a live creator is protected by its tag however slow it is.
//!
//! A listener killed in its own creation leaks too: iceoryx2 0.10 creates the port tag, then
//! the listener's event resource, then registers the listener in the service's dynamic config
//! (`port/listener.rs`, `Listener::new`), but its dead-node cleanup removes a listener's event
//! only through that registration (`__internal_remove_node_from_service`); the port tag's own
//! cleanup (`remove_stale_port_resources`) removes data segments and connections, not events.
//! Killed between the two steps, the listener's event files (`<prefix><port id>.event…`) stay
//! forever. [`recover`] removes the event named by every port tag of a dead node before
//! iceoryx2's cleanup deletes the tags: port ids are unique, so no live listener has that name.

use std::os::unix::fs::{MetadataExt, PermissionsExt};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use iceoryx2::config::Config;
use iceoryx2::node::{NodeState, NodeView};
use iceoryx2::prelude::CallbackProgression;

use crate::ipc::{IpcSettings, Svc};

/// The mode iceoryx2 0.10 creates a static config in (`static_storage::file`,
/// `INIT_PERMISSIONS`) and keeps until its creation is finished (then `0400`).
const IN_CREATION_MODE: u32 = 0o600;

/// Abandoned services this process removed (see [`recover`]).
static REMOVED: AtomicU64 = AtomicU64::new(0);

/// How many abandoned services (left in creation, or in removal) this process has removed
/// since it started.
pub fn removed_creations() -> u64 {
    REMOVED.load(Ordering::Relaxed)
}

/// Static configs of the system `settings` still in their creation mode: services being
/// created right now, or whose creator was killed (for tests and diagnostics; removes nothing).
pub fn services_in_creation(settings: &IpcSettings) -> usize {
    let Ok(config) = settings.to_config() else {
        return 0;
    };
    static_configs(&config)
        .into_iter()
        .filter(|(path, _)| in_creation(path).is_some())
        .count()
}

/// Removes what dead nodes left in the system of `node` (iceoryx2's dead-node cleanup), then
/// every service hanging in creation whose creator is provably dead (see the module
/// documentation). Logs each removal at warn level and counts it ([`removed_creations`]).
/// Returns how many abandoned creations and removals it removed.
pub(crate) fn recover<S: iceoryx2::service::Service>(node: &iceoryx2::node::Node<S>) -> usize {
    // iceoryx2 lets one thread per process clean dead nodes at a time and makes a concurrent
    // call skip its cleanup (`AnotherInstanceIsCleaningUpTheNode`): a second thread opening a
    // service meanwhile would find the dead node's services uncleaned. One recovery at a time.
    static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let _one = ONE_AT_A_TIME
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    let node_name = node.name().as_str();
    let unsized_removed = remove_unsized_dynamic_configs(node.config(), node_name);
    remove_events_of_dead_ports::<S>(node.config(), node_name);
    let cleanup = node.try_cleanup_dead_nodes();
    if cleanup.cleanups > 0 || cleanup.failed_cleanups > 0 {
        tracing::warn!(
            node = node_name,
            cleaned = cleanup.cleanups,
            failed = cleanup.failed_cleanups,
            "removed the resources of dead iceoryx2 nodes"
        );
    }
    unsized_removed
        + remove_abandoned_creations(node.config(), node_name)
        + remove_abandoned_removals::<S>(node.config(), node_name)
}

/// Removes every finished service that no node owns and no live node holds a tag for: what a
/// process killed inside iceoryx2's service removal leaves. iceoryx2 0.10 removes a service
/// whose last owner leaves in this order: the owner deregisters from the dynamic config, its
/// service tag is removed, then the dynamic and the static config are deleted
/// (`ServiceState::drop`). Killed after the tag, it leaves a static config with a dynamic
/// config nobody owns (later opens fail `IsMarkedForDestruction`) or with none (`HangsInCreation`),
/// and no dead node's tag names the service, so the dead-node cleanup never finds it. A live
/// creator or opener is protected as above: it holds its tag from before it touches the files.
/// Returns how many services were removed.
fn remove_abandoned_removals<S: iceoryx2::service::Service>(
    config: &Config,
    node_name: &str,
) -> usize {
    let mut candidates = Vec::new();
    let listed = S::list(config, |d| {
        if d.dynamic_details
            .as_ref()
            .is_none_or(|dd| dd.nodes.is_empty())
        {
            candidates.push(d.static_details);
        }
        CallbackProgression::Continue
    });
    if listed.is_err() || candidates.is_empty() {
        return 0;
    }
    let dir = PathBuf::from(config.global.service_dir().to_string());
    let Some(_lock) = lock_dir(&dir) else {
        return 0;
    };
    let mut removed = 0;
    for service in candidates {
        let hash = service.service_hash().as_str().to_owned();
        if a_live_node_holds_a_tag(config, &hash) {
            continue;
        }
        #[allow(unsafe_code)] // iceoryx2's removal of a whole service is unsafe
        // SAFETY: no node owns the service and no live node holds a tag for it (checked under
        // the services directory's lock), so no process uses it.
        match unsafe { S::__internal_remove_service(&service, config) } {
            Ok(()) => count_removal(
                &mut removed,
                node_name,
                Some(&hash),
                "removed an iceoryx2 service its last owner was killed while removing",
                &service.name(),
            ),
            Err(e) => tracing::warn!(
                service = %service.name(),
                "cannot remove an abandoned iceoryx2 service: {e:?}"
            ),
        }
    }
    removed
}

/// How long a dynamic config may stay unsized before it counts as abandoned: iceoryx2's own
/// `creation_timeout`, after which it reports a service still in creation as hanging. A live
/// creator sizes the segment microseconds after creating it.
const UNSIZED_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(1);

/// Removes every dynamic config (`/dev/shm/<prefix><root hash>_<unique service id>.dynamic`) that
/// has stayed of size zero and in its write-only creation mode for [`UNSIZED_TIMEOUT`]: a
/// creator killed between creating the shared memory and sizing it. iceoryx2 0.10 waits for
/// such a segment to be sized without a timeout (`dynamic_storage::posix_shared_memory`, `open_impl`,
/// `MappingSizeIsZero`), so its own dead-node cleanup, and every open of the service, would
/// hang forever. The name carries no service hash (no tag can vouch for its creator), so the
/// rule is its age: a younger one is waited for, then checked again. Returns how many were
/// removed.
fn remove_unsized_dynamic_configs(config: &Config, node_name: &str) -> usize {
    let g = &config.global;
    let (prefix, suffix) = (
        g.prefix.to_string(),
        g.service.dynamic_config_storage_suffix.to_string(),
    );
    let me = rustix::process::geteuid().as_raw();
    // Its age if it is an unsized segment of this user in the creation mode.
    let unsized_age = |path: &Path| {
        let m = std::fs::symlink_metadata(path).ok()?;
        (m.is_file() && m.uid() == me && m.len() == 0 && m.permissions().mode() & 0o777 == 0o200)
            .then(|| {
                m.modified()
                    .ok()
                    .and_then(|t| t.elapsed().ok())
                    .unwrap_or_default()
            })
    };
    let Ok(entries) = std::fs::read_dir("/dev/shm") else {
        return 0;
    };
    let candidates: Vec<PathBuf> = entries
        .flatten()
        .filter(|e| {
            let name = e.file_name().to_string_lossy().into_owned();
            name.strip_prefix(&prefix)
                .and_then(|n| n.strip_suffix(&suffix))
                // `<hash of the root path>_<unique service id>`
                .and_then(|n| n.rsplit_once('_'))
                .is_some_and(|(root, id)| {
                    root.bytes().all(|b| b.is_ascii_hexdigit())
                        && !id.is_empty()
                        && id.bytes().all(|b| b.is_ascii_digit())
                })
        })
        .map(|e| e.path())
        .collect();
    let mut removed = 0;
    for path in candidates {
        let Some(age) = unsized_age(&path) else {
            continue;
        };
        if let Some(left) = UNSIZED_TIMEOUT.checked_sub(age) {
            std::thread::sleep(left);
        }
        // Still unsized after the timeout: its creator is gone.
        if unsized_age(&path).is_some_and(|a| a >= UNSIZED_TIMEOUT)
            && std::fs::remove_file(&path).is_ok()
        {
            count_removal(
                &mut removed,
                node_name,
                None,
                "removed an iceoryx2 dynamic config its creator was killed before sizing",
                &path.display(),
            );
        }
    }
    removed
}

/// Removes the event resource named by each port tag of each dead node (see the module
/// documentation); for a port that is no listener, or whose event is already gone, there is
/// nothing to remove. Returns how many events were removed.
fn remove_events_of_dead_ports<S: iceoryx2::service::Service>(
    config: &Config,
    node_name: &str,
) -> usize {
    use iceoryx2::prelude::{FileName, SemanticString};
    use iceoryx2_cal::named_concept::{NamedConceptConfiguration, NamedConceptMgmt};

    let mut dead = Vec::new();
    let listed = iceoryx2::node::Node::<S>::list(config, |state| {
        if let NodeState::Dead(v) = &state {
            dead.push(v.id().value());
        }
        CallbackProgression::Continue
    });
    if listed.is_err() || dead.is_empty() {
        return 0;
    }
    let g = &config.global;
    let event_config = <<S::Event as NamedConceptMgmt>::Configuration>::default()
        .prefix(&g.prefix)
        .suffix(&g.service.event_connection_suffix)
        .path_hint(g.root_path());
    let (prefix, tag_suffix) = (g.prefix.to_string(), g.node.port_tag_suffix.to_string());
    let node_dir = PathBuf::from(g.node_dir().to_string());
    let mut removed = 0;
    for id in dead {
        let Ok(entries) = std::fs::read_dir(node_dir.join(id.to_string())) else {
            continue;
        };
        for e in entries.flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            let Some(port) = name
                .strip_prefix(&prefix)
                .and_then(|n| n.strip_suffix(&tag_suffix))
                .and_then(|n| n.parse::<u128>().ok())
            else {
                continue;
            };
            let Ok(event) = FileName::new(port.to_string().as_bytes()) else {
                continue;
            };
            #[allow(unsafe_code)] // iceoryx2's removal of a named concept is unsafe
            // SAFETY: the event is named by a dead node's port id; port ids are unique, so no
            // live process uses it (iceoryx2's own cleanup removes it the same way).
            match unsafe { <S::Event as NamedConceptMgmt>::remove_cfg(&event, &event_config) } {
                Ok(true) => {
                    removed += 1;
                    tracing::warn!(
                        node = node_name,
                        dead_node = %id,
                        port = %port,
                        "removed the event of a listener killed while it was being created"
                    );
                }
                Ok(false) => {}
                Err(e) => {
                    tracing::warn!(port = %port, "cannot remove a dead listener's event: {e:?}");
                }
            }
        }
    }
    removed
}

/// The static configs (`<prefix><hash><suffix>` in the services directory) of the system of
/// `config`, with their service hashes.
fn static_configs(config: &Config) -> Vec<(PathBuf, String)> {
    let dir = PathBuf::from(config.global.service_dir().to_string());
    let prefix = config.global.prefix.to_string();
    let suffix = config
        .global
        .service
        .static_config_storage_suffix
        .to_string();
    let Ok(entries) = std::fs::read_dir(&dir) else {
        return Vec::new();
    };
    entries
        .flatten()
        .filter_map(|e| {
            let name = e.file_name().to_string_lossy().into_owned();
            let hash = name.strip_prefix(&prefix)?.strip_suffix(&suffix)?;
            (!hash.is_empty()).then(|| (e.path(), hash.to_owned()))
        })
        .collect()
}

/// The file's (device, inode) if it is a regular file of this user in the creation mode.
fn in_creation(path: &Path) -> Option<(u64, u64)> {
    let meta = std::fs::symlink_metadata(path).ok()?;
    let me = rustix::process::geteuid().as_raw();
    (meta.is_file() && meta.uid() == me && meta.permissions().mode() & 0o777 == IN_CREATION_MODE)
        .then(|| (meta.dev(), meta.ino()))
}

/// Whether a node that may be creating service `hash` is alive, or its liveness unknown:
/// the nodes holding a tag for it, each checked against iceoryx2's node list. A node with a tag
/// but no entry in the list has no monitor: it is gone (a node's monitor exists from its
/// creation, before any tag, until its cleanup).
fn a_live_node_holds_a_tag(config: &Config, hash: &str) -> bool {
    let node_dir = PathBuf::from(config.global.node_dir().to_string());
    let tag = format!(
        "{}{hash}{}",
        config.global.prefix, config.global.node.service_tag_suffix
    );
    let Ok(entries) = std::fs::read_dir(&node_dir) else {
        // Not readable: liveness unknown.
        return node_dir.exists();
    };
    let holders: Vec<u128> = entries
        .flatten()
        .filter(|e| e.path().join(&tag).exists())
        .filter_map(|e| e.file_name().to_str().and_then(|n| n.parse().ok()))
        .collect();
    if holders.is_empty() {
        return false;
    }
    let mut not_dead = false;
    // The monitors are the same for every service variant of a system.
    let listed = iceoryx2::node::Node::<Svc>::list(config, |state| {
        let (id, dead) = match &state {
            NodeState::Alive(v) => (v.id().value(), false),
            NodeState::Dead(v) => (v.id().value(), true),
            NodeState::Inaccessible(id) | NodeState::Undefined(id) => (id.value(), false),
        };
        if !dead && holders.contains(&id) {
            not_dead = true;
            return CallbackProgression::Stop;
        }
        CallbackProgression::Continue
    });
    // A list that could not be read proves nothing.
    not_dead || listed.is_err()
}

/// Removes every static config left in its creation mode by a dead creator (see the module
/// documentation). Returns how many were removed.
fn remove_abandoned_creations(config: &Config, node_name: &str) -> usize {
    let candidates: Vec<(PathBuf, String, (u64, u64))> = static_configs(config)
        .into_iter()
        .filter_map(|(path, hash)| in_creation(&path).map(|id| (path, hash, id)))
        .collect();
    if candidates.is_empty() {
        return 0;
    }
    let dir = PathBuf::from(config.global.service_dir().to_string());
    let Some(_lock) = lock_dir(&dir) else {
        return 0;
    };
    let mut removed = 0;
    for (path, hash, id) in candidates {
        // Observed in creation (above) before the tags are read: its creator's tag, created
        // first, is visible now if that creator lives.
        if a_live_node_holds_a_tag(config, &hash) {
            tracing::debug!(file = %path.display(), "a service in creation by a live node");
            continue;
        }
        if in_creation(&path) != Some(id) {
            // Finished or replaced meanwhile: not the abandoned file any more.
            continue;
        }
        match std::fs::remove_file(&path) {
            Ok(()) => count_removal(
                &mut removed,
                node_name,
                Some(&hash),
                "removed an iceoryx2 service hanging in creation: its creator was killed while \
                 creating it (no live node holds it)",
                &path.display(),
            ),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => tracing::warn!(
                file = %path.display(),
                "cannot remove an iceoryx2 service hanging in creation: {e}"
            ),
        }
    }
    removed
}

/// One more abandoned service removed: this call's count and the process's, and the warning
/// an operator sees (`why` it was abandoned, then the service or file it was; the service's
/// hash where it is known).
fn count_removal(
    removed: &mut usize,
    node: &str,
    service_hash: Option<&str>,
    why: &str,
    what: &dyn std::fmt::Display,
) {
    *removed += 1;
    let removed_total = REMOVED.fetch_add(1, Ordering::Relaxed) + 1;
    let service_hash = service_hash.unwrap_or("unknown");
    tracing::warn!(node, service_hash, removed_total, "{why}: {what}");
}

/// An exclusive `flock` on `dir`, released when the returned descriptor is dropped.
fn lock_dir(dir: &Path) -> Option<rustix::fd::OwnedFd> {
    use rustix::fs::{FlockOperation, Mode, OFlags};
    let fd = rustix::fs::open(
        dir,
        OFlags::RDONLY | OFlags::DIRECTORY | OFlags::CLOEXEC,
        Mode::empty(),
    )
    .map_err(|e| tracing::warn!(dir = %dir.display(), "cannot open to lock: {e}"))
    .ok()?;
    rustix::fs::flock(&fd, FlockOperation::LockExclusive)
        .map_err(|e| tracing::warn!(dir = %dir.display(), "cannot lock: {e}"))
        .ok()?;
    Some(fd)
}
