//! An isolated iceoryx2 domain for tests (this crate's, the integration tests', any process
//! test): a unique prefix and a private root directory, so parallel tests and a developer's
//! running system never see each other, and everything is removed afterwards.
//!
//! ```no_run
//! use hiprehab_shm::testing::TestDomain;
//! let domain = TestDomain::new("my_test");
//! {
//!     let node = domain.node("daemon");
//!     let svc = hiprehab_shm::qos::open_setpoint_service(&node).unwrap();
//!     // … child processes get the same domain through `domain.env()` …
//! }
//! domain.assert_clean(); // only the persistent per-domain segment may remain
//! ```

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU32, Ordering};

use iceoryx2::config::Config;
use iceoryx2::prelude::{ipc, Node, SignalHandlingMode};

use crate::{create_node, iceoryx2_config, now_ns, ENV_PREFIX, ENV_ROOT};

const SHM_DIR: &str = "/dev/shm";

/// Suffix of the one object iceoryx2 keeps per domain on purpose (a node counter; "persistent
/// dynamic storage", not owned by any node). [`TestDomain`]'s `Drop` removes it.
pub const GLOBAL_MGMT_SUFFIX: &str = ".global_mgmt";

/// A unique iceoryx2 domain; removes its shared memory and root directory on drop.
#[derive(Debug)]
pub struct TestDomain {
    prefix: String,
    root: PathBuf,
    config: Config,
}

impl TestDomain {
    /// A new domain; `tag` (ASCII letters, digits, `_`) only helps to recognise leftovers.
    pub fn new(tag: &str) -> Self {
        static COUNTER: AtomicU32 = AtomicU32::new(0);
        // Kept short: iceoryx2 puts Unix sockets under `root/prefix…`, and a socket path is
        // limited to 107 bytes (see `MAX_ROOT_AND_PREFIX_LEN`).
        let tag: String = tag
            .chars()
            .filter(|c| c.is_ascii_alphanumeric() || *c == '_')
            .take(8)
            .collect();
        let unique = format!(
            "{}x{}x{}",
            std::process::id(),
            COUNTER.fetch_add(1, Ordering::Relaxed),
            now_ns() % 1_000_000
        );
        let prefix = format!("hrt_{tag}_{unique}_");
        let mut base = std::env::temp_dir();
        if base.as_os_str().len() > 24 {
            base = PathBuf::from("/tmp"); // a long $TMPDIR would not fit a socket path
        }
        let root = base.join(format!("hrt{unique}"));
        std::fs::create_dir_all(&root).expect("creating the test domain's root directory");
        let config = iceoryx2_config(Some(&prefix), Some(&root)).expect("test domain config");
        TestDomain {
            prefix,
            root,
            config,
        }
    }

    /// The iceoryx2 prefix of this domain.
    pub fn prefix(&self) -> &str {
        &self.prefix
    }

    /// The iceoryx2 root directory of this domain.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// The config to create nodes in this domain with.
    pub fn config(&self) -> &Config {
        &self.config
    }

    /// `(ENV_PREFIX, prefix)`, `(ENV_ROOT, root)`: pass to a child process so its
    /// [`crate::config_from_env`] joins this domain.
    pub fn env(&self) -> [(&'static str, String); 2] {
        [
            (ENV_PREFIX, self.prefix.clone()),
            (ENV_ROOT, self.root.display().to_string()),
        ]
    }

    /// A node in this domain with signal handling disabled (the test harness owns signals).
    pub fn node(&self, name: &str) -> Node<ipc::Service> {
        create_node::<ipc::Service>(name, &self.config, SignalHandlingMode::Disabled)
            .expect("creating a test node")
    }

    /// Names of this domain's objects in /dev/shm.
    pub fn shm_objects(&self) -> Vec<String> {
        let Ok(dir) = std::fs::read_dir(SHM_DIR) else {
            return Vec::new();
        };
        let mut names: Vec<String> = dir
            .filter_map(|e| e.ok())
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .filter(|n| n.starts_with(&self.prefix))
            .collect();
        names.sort();
        names
    }

    /// Panics if anything but the persistent per-domain segment is left in /dev/shm, i.e. a
    /// node, service or port leaked its resources. Call after dropping all nodes.
    pub fn assert_clean(&self) {
        let leaked: Vec<String> = self
            .shm_objects()
            .into_iter()
            .filter(|n| !n.ends_with(GLOBAL_MGMT_SUFFIX))
            .collect();
        assert!(
            leaked.is_empty(),
            "shared memory left behind by domain {}: {leaked:?}",
            self.prefix
        );
    }
}

impl Drop for TestDomain {
    fn drop(&mut self) {
        // The prefix is unique to this domain, so nothing else can own these objects.
        for name in self.shm_objects() {
            let _ = std::fs::remove_file(Path::new(SHM_DIR).join(name));
        }
        let _ = std::fs::remove_dir_all(&self.root);
    }
}
