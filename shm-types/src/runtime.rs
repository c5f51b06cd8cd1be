//! iceoryx2 runtime helpers: the config every process builds the same way, node creation,
//! dead-node cleanup, and the common clock.

use std::os::unix::ffi::OsStrExt;

use iceoryx2::config::Config;
use iceoryx2::node::{NodeBuilder, NodeState};
use iceoryx2::prelude::{
    CallbackProgression, FileName, Node, NodeName, SemanticString, SignalHandlingMode,
};
use iceoryx2::service::Service;

use crate::ShmError;

/// Default iceoryx2 prefix of every shared-memory object and file of hiprehab (keeps hiprehab
/// apart from other iceoryx2 users on the host).
pub const DEFAULT_PREFIX: &str = "hiprehab_";
/// Environment variable that overrides the iceoryx2 prefix ([`config_from_env`]).
pub const ENV_PREFIX: &str = "HIPREHAB_IOX2_PREFIX";
/// Environment variable that overrides the iceoryx2 root path ([`config_from_env`]), e.g.
/// `/run/hiprehab` (systemd `RuntimeDirectory=hiprehab`).
pub const ENV_ROOT: &str = "HIPREHAB_IOX2_ROOT";

/// Longest `root path (with its trailing '/') + prefix` [`iceoryx2_config`] accepts.
///
/// iceoryx2 0.10 places each event listener's Unix datagram socket at
/// `<root>/<prefix><listener id: up to 39 digits>.event`, and a socket path is limited to
/// 107 bytes (`sun_path` is 108 with the NUL), so `107 - 39 - 6 = 62`. A longer root would
/// make every listener creation fail with `ResourceCreationFailed`.
pub const MAX_ROOT_AND_PREFIX_LEN: usize = 62;

/// The iceoryx2 [`Config`] every hiprehab process uses.
///
/// Starts from iceoryx2's built-in defaults (`Config::default()`, *not* from an
/// `iceoryx2.toml` found on the host, so every process gets identical settings), then sets
/// * `global.prefix` to `prefix` (default [`DEFAULT_PREFIX`]): prepended to every shared-memory
///   object in `/dev/shm` and every file; processes only see each other with the same prefix,
///   so tests use a unique one;
/// * `global.root_path` (via `set_root_path`) to `root` if given (default iceoryx2's
///   `/tmp/iceoryx2/`): the directory of the node and service files (`nodes/`, `services/`)
///   and of the event sockets. iceoryx2 creates it if missing. Root + prefix must not exceed
///   [`MAX_ROOT_AND_PREFIX_LEN`] bytes (Unix socket path limit).
///
/// Stale resources of crashed processes are cleaned when nodes are created and services
/// opened (`node.cleanup_dead_nodes_on_creation`, `service.cleanup_dead_nodes_on_open`,
/// both `true` by default) and explicitly by [`cleanup_dead_nodes`].
pub fn iceoryx2_config(
    prefix: Option<&str>,
    root: Option<&std::path::Path>,
) -> Result<Config, ShmError> {
    let mut config = Config::default();
    let prefix = prefix.unwrap_or(DEFAULT_PREFIX);
    config.global.prefix =
        FileName::new(prefix.as_bytes()).map_err(|_| ShmError::InvalidPrefix(prefix.to_owned()))?;
    if let Some(root) = root {
        let invalid = || ShmError::InvalidRootPath(root.to_owned());
        if !root.is_absolute() {
            return Err(invalid());
        }
        let path =
            iceoryx2::prelude::Path::new(root.as_os_str().as_bytes()).map_err(|_| invalid())?;
        config.global.set_root_path(&path);
    }
    let root = config.global.root_path().as_bytes();
    let len = root.len() + usize::from(!root.ends_with(b"/")) + prefix.len();
    if len > MAX_ROOT_AND_PREFIX_LEN {
        return Err(ShmError::PathTooLong {
            len,
            max: MAX_ROOT_AND_PREFIX_LEN,
        });
    }
    Ok(config)
}

/// [`iceoryx2_config`] with the prefix from `$HIPREHAB_IOX2_PREFIX` and the root path from
/// `$HIPREHAB_IOX2_ROOT` (unset or empty = default). What every hiprehab binary calls, so a
/// systemd unit (`Environment=HIPREHAB_IOX2_ROOT=%t/hiprehab`) or a test moves all of them
/// at once.
///
/// It also joins the domain ([`crate::domain`]): a closed one (the root has a `shm/`
/// subdirectory, as `/run/hiprehab` does) was entered before `main`; its outcome is returned
/// here, e.g. [`crate::DomainError::Unreachable`] for a user outside the group, before iceoryx2
/// is touched (no time-out, no `NodeCreationFailure`).
pub fn config_from_env() -> Result<Config, ShmError> {
    let prefix = std::env::var(ENV_PREFIX).ok().filter(|s| !s.is_empty());
    let root = std::env::var_os(ENV_ROOT)
        .filter(|s| !s.is_empty())
        .map(std::path::PathBuf::from);
    let config = iceoryx2_config(prefix.as_deref(), root.as_deref())?;
    crate::domain::enter_domain_once(&crate::domain::root_from_env())?;
    Ok(config)
}

/// Creates a node named `name` with `config`.
///
/// `signal_handling`: [`SignalHandlingMode::HandleTerminationRequests`] lets
/// `node.wait()` return `TerminationRequest` on SIGINT/SIGTERM; use
/// [`SignalHandlingMode::Disabled`] when the process installs its own handlers.
pub fn create_node<S: Service>(
    name: &str,
    config: &Config,
    signal_handling: SignalHandlingMode,
) -> Result<Node<S>, ShmError> {
    let node_name = NodeName::new(name).map_err(|_| ShmError::InvalidNodeName(name.to_owned()))?;
    NodeBuilder::new()
        .name(&node_name)
        .config(config)
        .signal_handling_mode(signal_handling)
        .create::<S>()
        .map_err(|source| ShmError::NodeCreation {
            name: name.to_owned(),
            source,
        })
}

/// Result of [`cleanup_dead_nodes`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct CleanupReport {
    /// Nodes seen alive.
    pub alive: usize,
    /// Dead nodes whose stale resources were removed (by us or concurrently by another process).
    pub cleaned: usize,
    /// Dead nodes that could not be cleaned (permissions, another process busy cleaning, …).
    pub failed: usize,
    /// Nodes that are inaccessible (permissions) or in an undefined state.
    pub other: usize,
}

/// Removes the stale resources (shared memory, files, publisher/notifier slots of
/// single-publisher services) of every dead node under `config` (its prefix and root path):
/// `Node::list` + `DeadNodeView::try_remove_stale_resources` for each
/// `NodeState::Dead`. The daemon and motor-io call it at start-up so that a crashed
/// predecessor cannot block the `max_publishers = 1` services.
pub fn cleanup_dead_nodes<S: Service>(config: &Config) -> Result<CleanupReport, ShmError> {
    let mut report = CleanupReport::default();
    Node::<S>::list(config, |state| {
        match state {
            NodeState::Alive(_) => report.alive += 1,
            NodeState::Dead(view) => match view.try_remove_stale_resources() {
                Ok(()) | Err(iceoryx2::node::NodeCleanupFailure::ResourcesAlreadyCleanedUp) => {
                    report.cleaned += 1
                }
                Err(_) => report.failed += 1,
            },
            NodeState::Inaccessible(_) | NodeState::Undefined(_) => report.other += 1,
        }
        CallbackProgression::Continue
    })?;
    Ok(report)
}

/// `CLOCK_MONOTONIC` now, ns: the clock of every `*_ns` timestamp in the protocol (shared by
/// all processes of the host, not affected by wall-clock changes); [`hiprehab_rt::now_ns`], the
/// one implementation and the one name.
pub use hiprehab_rt::now_ns;

/// Age of a protocol timestamp at `now_ns`: `None` if `stamp_ns` is unset (0) or in the future.
pub const fn age_ns(now_ns: u64, stamp_ns: u64) -> Option<u64> {
    if stamp_ns == 0 || stamp_ns > now_ns {
        None
    } else {
        Some(now_ns - stamp_ns)
    }
}
