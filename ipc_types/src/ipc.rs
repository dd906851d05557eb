//! The IPC plumbing the three daemons share: a node with a per-system configuration, typed
//! streams, and the monotonic clock every stamp uses. The transport is iceoryx2 shared memory
//! (the default) or, for comparison, Unix domain sockets (`[ipc] transport = "uds"`,
//! [`crate::uds`]); the daemons see the same [`Node`], [`Sender`] and [`Receiver`] either way.
//!
//! A subscriber has no file descriptor to wait on, so every stream is a publish-subscribe service
//! plus an event service of the same name: [`Sender::send`] publishes and then notifies; a
//! [`Receiver`]'s listener is what a [`crate::wait::Waiter`] waits on. Notifications coalesce,
//! so after a wake-up a receiver must drain every queued sample ([`Receiver::drain`]).
#![allow(unsafe_code)] // FFI or allocator: each block has its SAFETY comment

use core::fmt::Debug;
use std::os::fd::BorrowedFd;

use bytemuck::Pod;

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::service::attribute::{AttributeKey, AttributeValue};
use iceoryx2::service::port_factory::{event, publish_subscribe};
use iceoryx2_bb_elementary_traits::testing::abandonable::Abandonable;
use iceoryx2_cal::shm_allocator::bump_allocator::BumpAllocator;
use iceoryx2_cal::shm_allocator::pool_allocator::PoolAllocator;

use crate::services::StreamSpec;
use crate::uds::{UdsBus, UdsReceiver, UdsSender};

/// Which transport carries the streams.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Transport {
    /// iceoryx2 zero-copy shared memory.
    #[default]
    Iceoryx2,
    /// `SOCK_DGRAM` Unix domain sockets (a copy per receiver; for comparison).
    Uds,
}

/// What a stream's messages must be: fixed layout, any bit pattern valid (`Pod`, so a UDS
/// datagram can be read back safely), shareable through iceoryx2.
pub trait Message: Debug + ZeroCopySend + Copy + Pod + 'static {}
impl<T: Debug + ZeroCopySend + Copy + Pod + 'static> Message for T {}

/// The iceoryx2 service variant of `[ipc] event = "socket"`: iceoryx2's own `ipc::Service`,
/// whose notifications are Unix datagrams (what peers in other languages use by default).
pub type Svc = ipc::Service;

/// How a stream's notifications wake its listeners (`[ipc] event`). Every process of a system
/// must use the same one: a notifier of one kind cannot reach a listener of the other, so an
/// event service records its kind ([`EVENT_ATTRIBUTE`]) and a mismatch is refused at open.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum EventKind {
    /// iceoryx2's default: a Unix datagram per notification, a listener is a file descriptor.
    #[default]
    Socket,
    /// A process-shared semaphore (a futex) in the listener's shared memory: no socket, no
    /// file descriptor ([`SemSvc`]).
    Semaphore,
}

impl EventKind {
    pub fn name(self) -> &'static str {
        match self {
            EventKind::Socket => "socket",
            EventKind::Semaphore => "semaphore",
        }
    }
}

/// The event service attribute naming its [`EventKind`]; absent means `socket` (a service
/// created by a peer that sets no attributes, e.g. iceoryx2's Python binding).
pub const EVENT_ATTRIBUTE: &str = "vservo/event";

/// The iceoryx2 service variant of `[ipc] event = "semaphore"`: `ipc::Service` with the event
/// concept replaced by iceoryx2-cal's process-shared semaphore. The data path (shared memory,
/// connections, static storage) is `ipc::Service`'s, so only the event services differ.
/// Ports are mutex-protected (as in `ipc_threadsafe`) so a [`crate::wait::Waiter`] can hand a
/// listener or a notifier to its helper threads; uncontended, the lock costs tens of ns.
#[derive(Debug, Clone)]
pub struct SemSvc {}

impl iceoryx2::service::Service for SemSvc {
    type StaticStorage = iceoryx2_cal::static_storage::recommended::Ipc;
    type ConfigSerializer = iceoryx2_cal::serialize::recommended::Recommended;
    type PersistentDynamicStorage<T: Debug + Send + Sync + ZeroCopySend + 'static> =
        iceoryx2_cal::dynamic_storage::recommended::PersistentIpc<T>;
    type Bag = iceoryx2_cal::bag::recommended::Recommended;
    type DynamicStorage<T: Debug + Send + Sync + ZeroCopySend + 'static> =
        iceoryx2_cal::dynamic_storage::recommended::Ipc<T>;
    type ServiceNameHasher = iceoryx2_cal::hash::recommended::Recommended;
    type SharedMemory = iceoryx2_cal::shared_memory::recommended::Ipc<PoolAllocator>;
    type ResizableSharedMemory =
        iceoryx2_cal::resizable_shared_memory::recommended::Ipc<PoolAllocator>;
    type Connection = iceoryx2_cal::zero_copy_connection::recommended::Ipc;
    type Event = iceoryx2_cal::event::SemaphoreShmCountingBitSet;
    type Monitoring = iceoryx2_cal::monitoring::recommended::Ipc;
    type Reactor = iceoryx2_cal::reactor::recommended::Ipc;
    type ArcThreadSafetyPolicy<T: Send + Debug + Abandonable> =
        iceoryx2_cal::arc_sync_policy::mutex_protected::MutexProtected<T>;
    type BlackboardMgmt<KeyType: Send + Sync + Debug + ZeroCopySend + 'static> =
        iceoryx2_cal::dynamic_storage::recommended::Ipc<KeyType>;
    type BlackboardPayload = iceoryx2_cal::shared_memory::recommended::Ipc<BumpAllocator>;
    type UniqueId = iceoryx2::unique_id_generator::unique_system_id::UniqueSystemId;
}

impl iceoryx2::service::internal::ServiceInternal<SemSvc> for SemSvc {}

/// Environment variable overriding the configured iceoryx2 file prefix.
pub const ENV_PREFIX: &str = "VSERVO_IPC_PREFIX";
/// Environment variable overriding the configured iceoryx2 root path.
pub const ENV_ROOT: &str = "VSERVO_IPC_ROOT";
/// The prefix used when neither the config nor the environment gives one.
pub const DEFAULT_PREFIX: &str = "vservo_";

/// Why an IPC operation failed. iceoryx2's errors are kept as text: they are logged, not matched.
#[derive(Debug, thiserror::Error)]
pub enum IpcError {
    #[error("invalid iceoryx2 {what} `{value}`: {reason}")]
    InvalidName {
        what: &'static str,
        value: String,
        reason: String,
    },
    #[error("{op} `{service}` failed: {reason}")]
    Service {
        op: &'static str,
        service: &'static str,
        reason: String,
    },
    #[error("creating the iceoryx2 node `{name}` failed: {reason}")]
    Node { name: String, reason: String },
    #[error("sending on `{service}` failed: {reason}")]
    Send {
        service: &'static str,
        reason: String,
    },
    #[error("receiving on `{service}` failed: {reason}")]
    Receive {
        service: &'static str,
        reason: String,
    },
    #[error("waiting for events failed: {reason}")]
    Wait { reason: String },
    #[error(
        "refusing the IPC root directory {path}: {reason} (it must be owned by this user and \
         writable by nobody else; set [ipc] root_path or VSERVO_IPC_ROOT to a private directory)"
    )]
    UnsafeRoot { path: String, reason: String },
}

/// Which iceoryx2 instance a daemon joins: systems with different prefixes (or root paths)
/// never see each other's services, so tests and several systems on one PC cannot collide.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct IpcSettings {
    /// File prefix of every shared-memory object and file (a plain file name, e.g. `vservo_`).
    pub prefix: String,
    /// Directory for iceoryx2's service and node files (and the UDS sockets); `None`: the
    /// private default of [`default_root`].
    pub root_path: Option<String>,
    pub transport: Transport,
    /// The iceoryx2 event kind (ignored with the UDS transport).
    pub event: EventKind,
}

impl Default for IpcSettings {
    fn default() -> Self {
        Self {
            prefix: DEFAULT_PREFIX.to_owned(),
            root_path: None,
            transport: Transport::Iceoryx2,
            event: EventKind::Socket,
        }
    }
}

impl IpcSettings {
    /// The settings of a private system for a test, bench or tool named `name` (letters,
    /// digits, `_`, `-`): prefix `vs<name><pid>_` and root `<temp dir>/vservo-<name>-<pid>`,
    /// so runs side by side never meet. Creates nothing ([`open_node`] creates the root).
    pub fn scratch(name: &str) -> Self {
        let pid = std::process::id();
        let root = std::env::temp_dir().join(format!("vservo-{name}-{pid}"));
        Self {
            prefix: format!("vs{name}{pid}_"),
            root_path: Some(root.display().to_string()),
            ..Self::default()
        }
    }

    /// Applies [`ENV_PREFIX`] and [`ENV_ROOT`] over the configured values (empty means unset).
    #[must_use]
    pub fn with_env_overrides(mut self) -> Self {
        if let Ok(p) = std::env::var(ENV_PREFIX)
            && !p.is_empty()
        {
            self.prefix = p;
        }
        if let Ok(r) = std::env::var(ENV_ROOT)
            && !r.is_empty()
        {
            self.root_path = Some(r);
        }
        self
    }

    /// Checks the values are usable by iceoryx2, without creating anything.
    pub fn validate(&self) -> Result<(), IpcError> {
        self.to_config().map(|_| ())
    }

    /// The root directory in use: the configured one, or [`default_root`].
    pub fn root(&self) -> std::path::PathBuf {
        self.root_path
            .as_ref()
            .map_or_else(default_root, std::path::PathBuf::from)
    }

    /// The iceoryx2 configuration for these settings.
    pub fn to_config(&self) -> Result<Config, IpcError> {
        let mut config = Config::default();
        // `create_node` removes dead nodes itself, right after creation, and logs what it did.
        config.global.node.cleanup_dead_nodes_on_creation = false;
        config.global.prefix =
            FileName::new(self.prefix.as_bytes()).map_err(|e| IpcError::InvalidName {
                what: "prefix",
                value: self.prefix.clone(),
                reason: format!("{e:?} (a plain file name is needed)"),
            })?;
        // Never iceoryx2's shared default (/tmp/iceoryx2/): see `default_root`.
        let root = self.root().display().to_string();
        // iceoryx2 joins entries onto the root: keep exactly one trailing separator.
        let mut r = root.trim_end_matches('/').to_owned();
        r.push('/');
        let path = Path::new(r.as_bytes()).map_err(|e| IpcError::InvalidName {
            what: "root_path",
            value: root.clone(),
            reason: format!("{e:?} (an absolute directory path is needed)"),
        })?;
        config.global.set_root_path(&path);
        Ok(config)
    }
}

/// The root directory when none is configured, private to the user the process runs as:
/// `$RUNTIME_DIRECTORY` (systemd's `RuntimeDirectory=vservo` in the shipped units:
/// `/run/vservo`, 0700, owned by the service user), else `$XDG_RUNTIME_DIR/vservo` (a login
/// session's `/run/user/<uid>`), else `/tmp/vservo-<uid>`. Never a directory shared between
/// users such as iceoryx2's `/tmp/iceoryx2/`, where owner-only file modes protect nothing
/// against a user who may replace the files.
pub fn default_root() -> std::path::PathBuf {
    let env_dir = |name: &str| {
        std::env::var_os(name)
            .map(std::path::PathBuf::from)
            .filter(|p| p.is_absolute())
    };
    // systemd lists several directories separated by ':' when a unit has several.
    if let Some(dir) = std::env::var("RUNTIME_DIRECTORY")
        .ok()
        .and_then(|v| v.split(':').next().map(std::path::PathBuf::from))
        .filter(|p| p.is_absolute())
    {
        return dir;
    }
    if let Some(dir) = env_dir("XDG_RUNTIME_DIR") {
        return dir.join("vservo");
    }
    let uid = rustix::process::geteuid().as_raw();
    std::path::PathBuf::from(format!("/tmp/vservo-{uid}"))
}

/// Makes sure the root directory is private before anything is created in it: a missing one
/// is created `0700` (with any missing parents); an existing one must be a directory owned by
/// this user that neither group nor others may write (they could delete or replace the
/// system's files, or plant a socket the robot would take commands from).
pub fn prepare_root(settings: &IpcSettings) -> Result<std::path::PathBuf, IpcError> {
    use std::os::unix::fs::{DirBuilderExt, MetadataExt};
    let root = settings.root();
    let refuse = |reason: String| IpcError::UnsafeRoot {
        path: root.display().to_string(),
        reason,
    };
    if std::fs::symlink_metadata(&root).is_err() {
        std::fs::DirBuilder::new()
            .recursive(true)
            .mode(0o700)
            .create(&root)
            .map_err(|e| refuse(format!("cannot create it: {e}")))?;
    }
    let meta = std::fs::symlink_metadata(&root).map_err(|e| refuse(e.to_string()))?;
    if !meta.is_dir() {
        return Err(refuse(
            "not a directory (a symbolic link is refused too)".into(),
        ));
    }
    let me = rustix::process::geteuid().as_raw();
    if meta.uid() != me {
        return Err(refuse(format!(
            "owned by uid {}, not by this user (uid {me})",
            meta.uid()
        )));
    }
    if meta.mode() & 0o022 != 0 {
        return Err(refuse(format!(
            "mode {:o}: writable by group or others",
            meta.mode() & 0o7777
        )));
    }
    Ok(root)
}

/// A daemon's handle on its system: an iceoryx2 node, or the UDS socket directory.
pub struct Node {
    inner: NodeInner,
}

impl Node {
    /// The iceoryx2 node (`None` with the UDS transport or the semaphore event), for the
    /// loaned image stream
    /// ([`crate::image`]).
    pub(crate) fn iceoryx2(&self) -> Option<&iceoryx2::node::Node<Svc>> {
        match &self.inner {
            NodeInner::Iceoryx2(n) => Some(n),
            NodeInner::Semaphore(_) | NodeInner::Uds(_) => None,
        }
    }
}

enum NodeInner {
    Iceoryx2(iceoryx2::node::Node<Svc>),
    Semaphore(iceoryx2::node::Node<SemSvc>),
    Uds(UdsBus),
}

/// Creates a node in a private root directory ([`prepare_root`]; an unsafe one is refused
/// with [`IpcError::UnsafeRoot`]), after removing the stale resources of dead nodes of the
/// same system (see [`create_node`]). iceoryx2's own signal handling stays off: a daemon's
/// [`crate::wait::Waiter`] turns SIGINT/SIGTERM into a stop request, and a tool or test keeps
/// the process's default handling. With the UDS transport: the system's socket directory.
pub fn open_node(name: &str, settings: &IpcSettings) -> Result<Node, IpcError> {
    prepare_root(settings)?;
    // Every file and shared-memory object this process creates from now on is owner-only
    // (iceoryx2 0.10 asks for owner-only modes on its own files; the umask covers the rest).
    rustix::process::umask(rustix::fs::Mode::from_raw_mode(0o077));
    let inner = match settings.transport {
        Transport::Iceoryx2 => match settings.event {
            EventKind::Socket => {
                NodeInner::Iceoryx2(create_node(name, settings, SignalHandlingMode::Disabled)?)
            }
            EventKind::Semaphore => {
                NodeInner::Semaphore(create_node(name, settings, SignalHandlingMode::Disabled)?)
            }
        },
        Transport::Uds => NodeInner::Uds(UdsBus::open(settings)?),
    };
    owner_only_after(settings);
    Ok(Node { inner })
}

/// Access control, after the node exists. iceoryx2 0.10 creates its global management segment
/// (`/dev/shm/<prefix>…global_mgmt`, the node counter) readable and writable by everyone, on
/// purpose and regardless of the umask; every vservo process runs as one user, so it is made
/// owner-only (`0600`). Only segments of this system's prefix owned by this user are touched.
fn owner_only_after(settings: &IpcSettings) {
    use std::os::unix::fs::{MetadataExt, PermissionsExt};
    let me = rustix::process::geteuid().as_raw();
    // iceoryx2 creates its directories below the root (`services/`, `nodes/`, one per node)
    // `0750` explicitly: make the ones this user owns `0700`.
    {
        let mut dirs = vec![(settings.root(), 0)];
        while let Some((dir, depth)) = dirs.pop() {
            let Ok(entries) = std::fs::read_dir(&dir) else {
                continue;
            };
            for e in entries.flatten() {
                let Ok(meta) = e.metadata() else { continue };
                if !meta.is_dir() || meta.uid() != me {
                    continue;
                }
                if meta.mode() & 0o077 != 0 {
                    let perms = std::fs::Permissions::from_mode(0o700);
                    if let Err(err) = std::fs::set_permissions(e.path(), perms) {
                        tracing::warn!(dir = %e.path().display(), "cannot restrict: {err}");
                    }
                }
                if depth < 2 {
                    dirs.push((e.path(), depth + 1));
                }
            }
        }
    }
    let Ok(entries) = std::fs::read_dir("/dev/shm") else {
        return;
    };
    for e in entries.flatten() {
        let name = e.file_name();
        let name = name.to_string_lossy();
        if !(name.starts_with(settings.prefix.as_str()) && name.ends_with("global_mgmt")) {
            continue;
        }
        let Ok(meta) = e.metadata() else { continue };
        if meta.uid() == me && meta.mode() & 0o077 != 0 {
            let perms = std::fs::Permissions::from_mode(0o600);
            if let Err(err) = std::fs::set_permissions(e.path(), perms) {
                tracing::warn!(segment = %name, "cannot make the segment owner-only: {err}");
            }
        }
    }
}

/// An iceoryx2 node in the system `settings` (private root checked, as [`open_node`]), for
/// reading back what the services store ([`crate::interface`]).
pub(crate) fn raw_node(
    name: &str,
    settings: &IpcSettings,
) -> Result<iceoryx2::node::Node<Svc>, IpcError> {
    prepare_root(settings)?;
    create_node(name, settings, SignalHandlingMode::Disabled)
}

fn create_node<S: iceoryx2::service::Service>(
    name: &str,
    settings: &IpcSettings,
    mode: SignalHandlingMode,
) -> Result<iceoryx2::node::Node<S>, IpcError> {
    let config = settings.to_config()?;
    let node_name = NodeName::new(name).map_err(|e| IpcError::InvalidName {
        what: "node name",
        value: name.to_owned(),
        reason: format!("{e:?}"),
    })?;
    let node = NodeBuilder::new()
        .name(&node_name)
        .config(&config)
        .signal_handling_mode(mode)
        .create::<S>()
        .map_err(|e| IpcError::Node {
            name: name.to_owned(),
            reason: format!("{e:?}"),
        })?;
    // A daemon restarted after a crash (SIGKILL, power loss of the process) finds its old node
    // dead: remove its stale resources and its ports (a dead robot's RobotState publisher would
    // otherwise occupy the single publisher slot), and any service it left hanging in creation,
    // before this node opens any service. iceoryx2 would do the first on node creation by
    // default (`to_config` turns that off): doing it here makes it visible in the log.
    crate::stale::recover(&node);
    let orphans = remove_dead_nodes_without_details(&config);
    if orphans > 0 {
        tracing::info!(
            node = name,
            removed = orphans,
            "removed the files of dead iceoryx2 nodes killed before their details were written"
        );
    }
    Ok(node)
}

/// iceoryx2 0.10 cleans a dead node up with the configuration stored in its details file; a
/// node killed during start-up (before that file was written, or whose details a killed
/// cleaner had already removed) is "cleaned" with `Config::global_config()` instead, i.e. in
/// the default root path with the default prefix: nothing of it is removed, and its monitor
/// files (and any service or port tags) stay below this system's root for good. Such a node is
/// dead (its monitor lock is free) and never registered a port that its details would list, so
/// its files are removed here: its details directory, then its monitor files. Returns how many
/// nodes were removed.
fn remove_dead_nodes_without_details(config: &Config) -> usize {
    use iceoryx2::node::{NodeState, NodeView};
    let mut ids = Vec::new();
    let listed = iceoryx2::node::Node::<Svc>::list(config, |state| {
        if let NodeState::Dead(view) = &state
            && view.details().is_none()
        {
            ids.push(view.id().value());
        }
        CallbackProgression::Continue
    });
    if let Err(e) = listed {
        tracing::debug!("listing iceoryx2 nodes failed: {e:?}");
    }
    let node_dir = std::path::PathBuf::from(config.global.node_dir().to_string());
    let prefix = config.global.prefix.to_string();
    let monitor = config.global.node.monitor_suffix.to_string();
    for id in &ids {
        let details = node_dir.join(id.to_string());
        if details.exists()
            && let Err(e) = std::fs::remove_dir_all(&details)
        {
            tracing::warn!(dir = %details.display(), "cannot remove a dead node's details: {e}");
        }
        // `<prefix><id><monitor suffix>` and its `_context` / `_owner_lock` companions.
        let stem = format!("{prefix}{id}{monitor}");
        let Ok(entries) = std::fs::read_dir(&node_dir) else {
            continue;
        };
        for e in entries.flatten() {
            if e.file_name().to_string_lossy().starts_with(&stem)
                && let Err(err) = std::fs::remove_file(e.path())
                && err.kind() != std::io::ErrorKind::NotFound
            {
                tracing::warn!(file = %e.path().display(), "cannot remove a dead node's monitor: {err}");
            }
        }
    }
    ids.len() + remove_half_created_nodes(&node_dir, &prefix, &monitor)
}

/// A process killed inside `NodeBuilder::create` leaves a details directory without a monitor
/// (iceoryx2 writes the details first), or a monitor still in its initial mode (the context
/// file is `0o200` until the monitor lock is taken). iceoryx2 lists neither as dead, so they
/// would stay for good. A creation takes microseconds: such files older than
/// [`HALF_CREATED_AGE`] belong to a dead process and are removed. Returns how many nodes.
fn remove_half_created_nodes(node_dir: &std::path::Path, prefix: &str, monitor: &str) -> usize {
    use std::os::unix::fs::PermissionsExt;
    let old = |meta: &std::fs::Metadata| {
        meta.modified()
            .ok()
            .and_then(|m| m.elapsed().ok())
            .is_some_and(|age| age > HALF_CREATED_AGE)
    };
    let Ok(entries) = std::fs::read_dir(node_dir) else {
        return 0;
    };
    let names: Vec<String> = entries
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    let context = format!("{monitor}_context");
    let mut removed = 0;
    for name in &names {
        let path = node_dir.join(name);
        let Ok(meta) = std::fs::metadata(&path) else {
            continue;
        };
        if !old(&meta) {
            continue;
        }
        let id = if meta.is_dir() {
            // A details directory `<id>` whose node has no monitor at all.
            let stem = format!("{prefix}{name}{monitor}");
            if names.iter().any(|n| n.starts_with(&stem)) {
                continue;
            }
            name.clone()
        } else if let Some(id) = name
            .strip_prefix(prefix)
            .and_then(|n| n.strip_suffix(context.as_str()))
            && meta.permissions().mode() & 0o777 == 0o200
        {
            // A monitor that never left its initial mode.
            id.to_owned()
        } else {
            continue;
        };
        std::fs::remove_dir_all(node_dir.join(&id)).ok();
        let stem = format!("{prefix}{id}{monitor}");
        for n in names.iter().filter(|n| n.starts_with(&stem)) {
            std::fs::remove_file(node_dir.join(n)).ok();
        }
        removed += 1;
    }
    removed
}

/// See [`remove_half_created_nodes`].
const HALF_CREATED_AGE: std::time::Duration = std::time::Duration::from_secs(5);

fn service_name(spec: &StreamSpec) -> Result<ServiceName, IpcError> {
    ServiceName::new(spec.name).map_err(|e| IpcError::InvalidName {
        what: "service name",
        value: spec.name.to_owned(),
        reason: format!("{e:?}"),
    })
}

/// A stream's publish-subscribe and event port factories.
pub(crate) type Pair<T, S = Svc> = (
    publish_subscribe::PortFactory<S, T, ()>,
    event::PortFactory<S>,
);

/// The event kind a service variant's event services use.
pub(crate) trait EventVariant: iceoryx2::service::Service {
    const KIND: EventKind;
}
impl EventVariant for Svc {
    const KIND: EventKind = EventKind::Socket;
}
impl EventVariant for SemSvc {
    const KIND: EventKind = EventKind::Semaphore;
}

/// Opens (or creates) a stream's two services with the spec's settings. Every daemon passes the
/// same spec, so whoever comes first creates the service and the others' opens are compatible.
#[allow(private_bounds)]
pub(crate) fn open_pair<T: Message, S: EventVariant>(
    node: &iceoryx2::node::Node<S>,
    spec: &StreamSpec,
) -> Result<Pair<T, S>, IpcError> {
    let name = service_name(spec)?;
    // A peer killed while creating a service since this node started would make the open below
    // wait for it and fail (`HangsInCreation`).
    crate::stale::recover(node);
    let ps = node
        .service_builder(&name)
        .publish_subscribe::<T>()
        .max_publishers(spec.max_publishers)
        .max_subscribers(spec.max_subscribers)
        .history_size(spec.history)
        .subscriber_max_buffer_size(spec.buffer)
        .enable_safe_overflow(true)
        .open_or_create()
        .map_err(|e| {
            let mut reason = format!("{e:?}");
            if reason.contains("IncompatibleTypes") {
                // SAFETY: type_name only returns the type's pinned name.
                let ours = unsafe { <T as ZeroCopySend>::type_name() };
                reason = format!(
                    "{reason} (the existing service's payload type is not `{ours}`: a peer \
                     built with another layout or version; see docs/INTERFACE.md)"
                );
            }
            IpcError::Service {
                op: "opening publish-subscribe service",
                service: spec.name,
                reason,
            }
        })?;
    // iceoryx2 opens an existing service that offers at least what is asked: one created first
    // by another process with two publisher slots would let two controllers command the robot.
    // Exactly the configured settings, or nothing.
    let c = iceoryx2::service::port_factory::PortFactory::static_config(&ps);
    let found = [
        ("max_publishers", c.max_publishers(), spec.max_publishers),
        ("max_subscribers", c.max_subscribers(), spec.max_subscribers),
        ("history", c.history_size(), spec.history),
        ("buffer", c.subscriber_max_buffer_size(), spec.buffer),
    ];
    if let Some((key, got, want)) = found.into_iter().find(|(_, got, want)| got != want) {
        return Err(IpcError::Service {
            op: "refusing the existing service",
            service: spec.name,
            reason: format!("it was created with {key} = {got}, vservo's is {want}"),
        });
    }
    if !c.has_safe_overflow() {
        return Err(IpcError::Service {
            op: "refusing the existing service",
            service: spec.name,
            reason: "it was created without safe overflow".into(),
        });
    }
    let ev = open_event::<S>(node, &name, spec)?;
    Ok((ps, ev))
}

/// Opens (or creates) a stream's event service, refusing one of the other [`EventKind`]: its
/// notifications would never reach this process (or this process's never reach its peers).
/// A semaphore service is created with [`EVENT_ATTRIBUTE`] `= "semaphore"` and requires it on
/// open; a socket one accepts the attribute absent (peers that set none) or `"socket"`.
fn open_event<S: EventVariant>(
    node: &iceoryx2::node::Node<S>,
    name: &ServiceName,
    spec: &StreamSpec,
) -> Result<event::PortFactory<S>, IpcError> {
    let key = AttributeKey::new(EVENT_ATTRIBUTE.as_bytes()).map_err(|e| IpcError::InvalidName {
        what: "attribute key",
        value: EVENT_ATTRIBUTE.into(),
        reason: format!("{e:?}"),
    })?;
    let value =
        AttributeValue::new(S::KIND.name().as_bytes()).map_err(|e| IpcError::InvalidName {
            what: "attribute value",
            value: S::KIND.name().into(),
            reason: format!("{e:?}"),
        })?;
    let mut verifier = AttributeVerifier::new();
    if S::KIND == EventKind::Semaphore {
        verifier = verifier
            .require(&key, &value)
            .map_err(service_error("requiring the event kind of", spec.name))?;
    }
    let mismatch = |found: &str| IpcError::Service {
        op: "refusing the existing event service",
        service: spec.name,
        reason: format!(
            "it uses [ipc] event = \"{found}\", this process \"{}\": every process of a \
             system must use the same event kind (docs/DAEMONS.md)",
            S::KIND.name()
        ),
    };
    let ev = node
        .service_builder(name)
        .event()
        .open_or_create_with_attributes(&verifier)
        .map_err(|e| {
            let reason = format!("{e:?}");
            if reason.contains("IncompatibleAttributes") {
                mismatch(EventKind::Socket.name())
            } else {
                IpcError::Service {
                    op: "opening event service",
                    service: spec.name,
                    reason,
                }
            }
        })?;
    let found = iceoryx2::service::port_factory::PortFactory::attributes(&ev)
        .key_value(&key, 0)
        .map(ToString::to_string);
    let found = found.as_deref().unwrap_or(EventKind::Socket.name());
    if found != S::KIND.name() {
        return Err(mismatch(found));
    }
    Ok(ev)
}

/// The error of iceoryx2 operation `op` on the stream named `service`.
pub(crate) fn service_error<E: std::fmt::Debug>(
    op: &'static str,
    service: &'static str,
) -> impl FnOnce(E) -> IpcError {
    move |e| IpcError::Service {
        op,
        service,
        reason: format!("{e:?}"),
    }
}

/// Event ids vservo's own notifiers use inside a process ([`crate::wait::Waiter`]'s helper
/// threads): a wake-up of the loop, and a helper thread's stop. They are never counted as a
/// publisher's notification. Publishers notify with iceoryx2's default id (0).
pub(crate) const RING_EVENT_ID: usize = 255;
pub(crate) const STOP_EVENT_ID: usize = 254;

/// The sending end of a stream: an iceoryx2 publisher plus a notifier, or a UDS sender.
pub struct Sender<T: Message> {
    spec: StreamSpec,
    inner: SenderInner<T>,
}

/// An iceoryx2 stream's sending ports (the image stream's too, [`crate::image`]).
pub(crate) struct IoxSender<S: iceoryx2::service::Service, T: Message> {
    pub(crate) publisher: Publisher<S, T, ()>,
    pub(crate) notifier: Notifier<S>,
    _ps: publish_subscribe::PortFactory<S, T, ()>,
    _ev: event::PortFactory<S>,
}

// One per stream, made at start: its size does not matter, and a Box would cost an indirection
// per message.
#[allow(clippy::large_enum_variant)]
enum SenderInner<T: Message> {
    Iceoryx2(IoxSender<Svc, T>),
    Semaphore(IoxSender<SemSvc, T>),
    Uds(UdsSender<T>),
}

impl<S: EventVariant, T: Message> IoxSender<S, T> {
    /// `max_loaned_samples`: how many samples may be loaned at once (`None`: iceoryx2's
    /// default; [`Sender`] only sends copies).
    pub(crate) fn open(
        node: &iceoryx2::node::Node<S>,
        spec: &StreamSpec,
        max_loaned_samples: Option<usize>,
    ) -> Result<Self, IpcError> {
        let (ps, ev) = open_pair::<T, S>(node, spec)?;
        let mut builder = ps.publisher_builder();
        if let Some(n) = max_loaned_samples {
            builder = builder.max_loaned_samples(n);
        }
        let publisher = builder
            .create()
            .map_err(service_error("creating a publisher on", spec.name))?;
        let notifier = ev
            .notifier_builder()
            .create()
            .map_err(service_error("creating a notifier on", spec.name))?;
        Ok(Self {
            publisher,
            notifier,
            _ps: ps,
            _ev: ev,
        })
    }

    fn send(&self, msg: &T, service: &'static str) -> Result<(), IpcError> {
        crate::alloc::attribute_publish(|| self.publisher.send_copy(*msg)).map_err(|e| {
            IpcError::Send {
                service,
                reason: format!("{e:?}"),
            }
        })?;
        self.notifier.notify().map_err(|e| IpcError::Send {
            service,
            reason: format!("{e:?}"),
        })?;
        Ok(())
    }
}

impl<T: Message> Sender<T> {
    /// Opens the stream and creates the publisher. On a stream with `max_publishers = 1` a
    /// second sender fails here: that is what keeps a second controller off the robot.
    pub fn open(node: &Node, spec: StreamSpec) -> Result<Self, IpcError> {
        let inner = match &node.inner {
            NodeInner::Uds(bus) => SenderInner::Uds(UdsSender::open(bus, spec)?),
            NodeInner::Iceoryx2(node) => SenderInner::Iceoryx2(IoxSender::open(node, &spec, None)?),
            NodeInner::Semaphore(node) => {
                SenderInner::Semaphore(IoxSender::open(node, &spec, None)?)
            }
        };
        Ok(Self { spec, inner })
    }

    /// Publishes a copy of `msg`, then wakes the listeners.
    pub fn send(&self, msg: &T) -> Result<(), IpcError> {
        match &self.inner {
            SenderInner::Uds(tx) => {
                crate::alloc::attribute_publish(|| tx.send(msg))?;
                Ok(())
            }
            SenderInner::Iceoryx2(tx) => tx.send(msg, self.spec.name),
            SenderInner::Semaphore(tx) => tx.send(msg, self.spec.name),
        }
    }
}

/// The receiving end of a stream: an iceoryx2 subscriber plus the listener a Waiter waits on,
/// or a UDS socket.
pub struct Receiver<T: Message> {
    spec: StreamSpec,
    inner: ReceiverInner<T>,
    /// Samples found on a drain that consumed no notification of this stream (see
    /// [`Receiver::unnotified`]).
    unnotified: std::cell::Cell<u64>,
}

/// Unnotified samples after which a receiver warns (once) that its publisher does not notify.
pub const UNNOTIFIED_WARNING: u64 = 10;

/// An iceoryx2 stream's receiving ports (the image stream's too, [`crate::image`]).
pub(crate) struct IoxReceiver<S: iceoryx2::service::Service, T: Message> {
    subscriber: Subscriber<S, T, ()>,
    pub(crate) listener: Listener<S>,
    _ps: publish_subscribe::PortFactory<S, T, ()>,
    ev: event::PortFactory<S>,
}

// One per stream, made at start: its size does not matter, and a Box would cost an indirection
// per message.
#[allow(clippy::large_enum_variant)]
enum ReceiverInner<T: Message> {
    Iceoryx2(IoxReceiver<Svc, T>),
    Semaphore(IoxReceiver<SemSvc, T>),
    Uds(UdsReceiver<T>),
}

/// What a [`crate::wait::Waiter`] waits on for a receiver.
pub(crate) enum WaitSource<'a> {
    /// Readable when a message may be queued (a socket listener, a UDS socket).
    Fd(BorrowedFd<'a>),
    /// A semaphore stream: the Waiter makes listeners of its own on this event service.
    Semaphore(&'a event::PortFactory<SemSvc>),
}

impl<S: EventVariant, T: Message> IoxReceiver<S, T> {
    pub(crate) fn open(
        node: &iceoryx2::node::Node<S>,
        spec: &StreamSpec,
    ) -> Result<Self, IpcError> {
        let (ps, ev) = open_pair::<T, S>(node, spec)?;
        let subscriber = ps
            .subscriber_builder()
            .buffer_size(spec.buffer)
            .create()
            .map_err(service_error("creating a subscriber on", spec.name))?;
        let listener = ev
            .listener_builder()
            .create()
            .map_err(service_error("creating a listener on", spec.name))?;
        Ok(Self {
            subscriber,
            listener,
            _ps: ps,
            ev,
        })
    }

    /// Consumes pending notifications, then hands every queued sample to `f`; returns the
    /// count and whether a publisher's notification was among those consumed.
    pub(crate) fn drain(
        &self,
        service: &'static str,
        mut f: impl FnMut(&T),
    ) -> Result<(usize, bool), IpcError> {
        // Consume the notifications first: a sample sent after this point re-arms the listener,
        // so nothing is left queued without a pending wake-up.
        let mut notified = false;
        self.listener
            .try_wait(|a| notified |= a.id.as_value() < STOP_EVENT_ID)
            .map_err(|e| IpcError::Receive {
                service,
                reason: format!("{e:?}"),
            })?;
        let mut n = 0;
        loop {
            match self.subscriber.receive() {
                Ok(Some(sample)) => {
                    n += 1;
                    f(&*sample);
                }
                Ok(None) => return Ok((n, notified)),
                Err(e) => {
                    return Err(IpcError::Receive {
                        service,
                        reason: format!("{e:?}"),
                    });
                }
            }
        }
    }
}

impl<T: Message> Receiver<T> {
    pub fn open(node: &Node, spec: StreamSpec) -> Result<Self, IpcError> {
        let inner = match &node.inner {
            NodeInner::Uds(bus) => ReceiverInner::Uds(UdsReceiver::open(bus, spec)?),
            NodeInner::Iceoryx2(node) => ReceiverInner::Iceoryx2(IoxReceiver::open(node, &spec)?),
            NodeInner::Semaphore(node) => ReceiverInner::Semaphore(IoxReceiver::open(node, &spec)?),
        };
        Ok(Self {
            spec,
            inner,
            unnotified: std::cell::Cell::new(0),
        })
    }

    /// The stream's name.
    pub fn name(&self) -> &'static str {
        self.spec.name
    }

    /// Samples found queued by a drain that consumed no notification of this stream: a
    /// publisher that does not notify once per sample (docs/INTERFACE.md, "The event rule")
    /// makes it follow the sample count, since its samples wait for a timer's wake-up. A
    /// correct publisher can add one now and then (a sample drained between its publication
    /// and its notification). Always 0 over UDS, where the datagram is the notification.
    pub fn unnotified(&self) -> u64 {
        self.unnotified.get()
    }

    /// The descriptor that is readable when a message may be queued; `None` for a semaphore
    /// stream (`[ipc] event = "semaphore"`), which has none: a [`crate::wait::Waiter`] waits
    /// on its semaphore instead.
    pub fn fd(&self) -> Option<BorrowedFd<'_>> {
        match self.wait_source() {
            WaitSource::Fd(fd) => Some(fd),
            WaitSource::Semaphore(_) => None,
        }
    }

    pub(crate) fn wait_source(&self) -> WaitSource<'_> {
        match &self.inner {
            ReceiverInner::Uds(rx) => WaitSource::Fd(rx.fd()),
            ReceiverInner::Iceoryx2(rx) => {
                // SAFETY: the listener's descriptor stays open while `listener` (and so `self`)
                // lives, which bounds the returned borrow.
                WaitSource::Fd(unsafe {
                    BorrowedFd::borrow_raw(rx.listener.file_descriptor().native_handle())
                })
            }
            ReceiverInner::Semaphore(rx) => WaitSource::Semaphore(&rx.ev),
        }
    }

    /// Consumes pending notifications and hands every queued sample, oldest first, to `f`.
    /// Returns how many samples there were.
    pub fn drain(&self, f: impl FnMut(&T)) -> Result<usize, IpcError> {
        let (n, notified) = match &self.inner {
            ReceiverInner::Uds(rx) => return rx.drain(f),
            ReceiverInner::Iceoryx2(rx) => rx.drain(self.spec.name, f)?,
            ReceiverInner::Semaphore(rx) => rx.drain(self.spec.name, f)?,
        };
        if !notified && n > 0 {
            self.count_unnotified(n as u64);
        }
        Ok(n)
    }

    fn count_unnotified(&self, n: u64) {
        let before = self.unnotified.get();
        let after = before.saturating_add(n);
        self.unnotified.set(after);
        if before < UNNOTIFIED_WARNING && after >= UNNOTIFIED_WARNING {
            tracing::warn!(
                service = self.spec.name,
                unnotified = after,
                "samples keep arriving without a notification: their publisher does not notify \
                 once per sample (docs/INTERFACE.md, the event rule), so they wait for a timer"
            );
        }
    }

    /// Drains the queue and returns only the newest sample, if any.
    pub fn latest(&self) -> Result<Option<T>, IpcError> {
        let mut last = None;
        self.drain(|m| last = Some(*m))?;
        Ok(last)
    }
}

/// CLOCK_MONOTONIC in nanoseconds: the time base of every stamp, shared by all processes on
/// the machine (unlike `std::time::Instant`, whose value cannot leave the process).
pub fn monotonic_ns() -> u64 {
    let ts = rustix::time::clock_gettime(rustix::time::ClockId::Monotonic);
    let secs = u64::try_from(ts.tv_sec).unwrap_or(0);
    let nanos = u64::try_from(ts.tv_nsec).unwrap_or(0);
    secs.saturating_mul(1_000_000_000).saturating_add(nanos)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn monotonic_clock_advances() {
        let a = monotonic_ns();
        let b = monotonic_ns();
        assert!(a > 0 && b >= a);
    }

    fn scratch(name: &str) -> std::path::PathBuf {
        let d = std::env::temp_dir().join(format!("vservo-root-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    fn settings_at(root: &std::path::Path) -> IpcSettings {
        IpcSettings {
            root_path: Some(root.display().to_string()),
            ..IpcSettings::default()
        }
    }

    #[test]
    fn a_missing_root_is_created_owner_only_with_its_parents() {
        use std::os::unix::fs::PermissionsExt;
        let base = scratch("create");
        let root = base.join("a/b");
        let got = prepare_root(&settings_at(&root)).expect("created");
        assert_eq!(got, root);
        for d in [&base, &base.join("a"), &root] {
            let mode = std::fs::metadata(d).expect("exists").permissions().mode() & 0o777;
            assert_eq!(mode, 0o700, "{}", d.display());
        }
        // Again: an existing private root is accepted as it is.
        assert!(prepare_root(&settings_at(&root)).is_ok());
        std::fs::remove_dir_all(&base).ok();
    }

    #[test]
    fn a_root_others_may_write_a_file_or_a_link_is_refused() {
        use std::os::unix::fs::PermissionsExt;
        let base = scratch("refuse");
        std::fs::create_dir_all(&base).expect("dir");
        let open = base.join("open");
        std::fs::create_dir(&open).expect("dir");
        for mode in [0o777, 0o770, 0o1777, 0o702] {
            std::fs::set_permissions(&open, std::fs::Permissions::from_mode(mode)).expect("chmod");
            let e = prepare_root(&settings_at(&open)).expect_err("writable by others");
            assert!(
                matches!(&e, IpcError::UnsafeRoot { reason, .. } if reason.contains("writable")),
                "{mode:o}: {e}"
            );
        }
        // Readable by others but writable by the owner only: accepted.
        std::fs::set_permissions(&open, std::fs::Permissions::from_mode(0o755)).expect("chmod");
        assert!(prepare_root(&settings_at(&open)).is_ok());
        let file = base.join("file");
        std::fs::write(&file, b"").expect("file");
        assert!(matches!(
            prepare_root(&settings_at(&file)),
            Err(IpcError::UnsafeRoot { .. })
        ));
        let link = base.join("link");
        std::os::unix::fs::symlink(&open, &link).expect("symlink");
        assert!(matches!(
            prepare_root(&settings_at(&link)),
            Err(IpcError::UnsafeRoot { .. })
        ));
        std::fs::remove_dir_all(&base).ok();
    }

    #[test]
    fn the_default_root_is_private_to_the_user_never_iceoryx2s_shared_one() {
        let root = IpcSettings::default().root();
        assert!(root.is_absolute());
        assert!(!root.starts_with("/tmp/iceoryx2"), "{}", root.display());
        let uid = rustix::process::geteuid().as_raw();
        let expected = if let Ok(d) = std::env::var("RUNTIME_DIRECTORY") {
            std::path::PathBuf::from(d.split(':').next().unwrap_or_default())
        } else if let Some(d) = std::env::var_os("XDG_RUNTIME_DIR") {
            std::path::PathBuf::from(d).join("vservo")
        } else {
            std::path::PathBuf::from(format!("/tmp/vservo-{uid}"))
        };
        assert_eq!(root, expected);
        let config = IpcSettings::default().to_config().expect("config");
        let configured = config.global.root_path().to_string();
        assert_eq!(configured.trim_end_matches('/'), root.display().to_string());
    }

    #[test]
    fn bad_prefix_is_refused() {
        let s = IpcSettings {
            prefix: "a/b".into(),
            ..IpcSettings::default()
        };
        assert!(s.validate().is_err());
        assert!(IpcSettings::default().validate().is_ok());
    }
}
