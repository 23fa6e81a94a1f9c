//! The `[api]` and `[realtime]` sections of the config: who may use the socket, and how the
//! control thread is scheduled. Parsed strictly like the rest of
//! the config (see the parent module); depends on nothing in the daemon.
//!
//! ```toml
//! [api]
//! socket_group = "tandem"          # group of the socket file (mode 0660); name or gid
//! command_users = ["robot"]        # may command motion; names or uids
//! command_groups = ["tandem"]
//! read_only_users = []             # status, subscribe, config and version only
//! read_only_groups = ["adm"]
//! max_clients = 32
//! subscriber_queue = 256           # messages per subscriber before drops are counted
//!
//! [realtime]
//! priority = 80                    # SCHED_FIFO for the control thread; absent = normal
//! cpus = [1]                       # CPU affinity of the control thread; empty = any
//! lock_memory = true               # mlockall(MCL_CURRENT | MCL_FUTURE)
//! prefault_stack_kib = 256
//! ```
//!
//! Root and the daemon's own uid may always command: they can stop or replace the daemon
//! anyway, and it keeps the embedded default (no `[api]`) usable by the user who started it.

use serde::Deserialize;
use tandem_drivers::config_text::SpannedError;

/// A user or group, by name or by number.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(untagged)]
pub enum RawPrincipal {
    Id(u32),
    Name(String),
}

/// `[api]`.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawApi {
    socket_group: Option<toml::Spanned<RawPrincipal>>,
    #[serde(default)]
    command_users: Vec<toml::Spanned<RawPrincipal>>,
    #[serde(default)]
    command_groups: Vec<toml::Spanned<RawPrincipal>>,
    #[serde(default)]
    read_only_users: Vec<toml::Spanned<RawPrincipal>>,
    #[serde(default)]
    read_only_groups: Vec<toml::Spanned<RawPrincipal>>,
    max_clients: Option<toml::Spanned<i64>>,
    subscriber_queue: Option<toml::Spanned<i64>>,
}

/// `[realtime]`.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawRealtime {
    priority: Option<toml::Spanned<i64>>,
    cpus: Option<toml::Spanned<Vec<i64>>>,
    #[serde(default)]
    lock_memory: bool,
    prefault_stack_kib: Option<toml::Spanned<i64>>,
}

/// Users and groups, resolved to numbers.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Principals {
    pub uids: Vec<u32>,
    pub gids: Vec<u32>,
}

impl Principals {
    /// Whether a peer with this uid and these groups (primary first) is listed.
    pub fn contains(&self, uid: u32, gids: &[u32]) -> bool {
        self.uids.contains(&uid) || gids.iter().any(|g| self.gids.contains(g))
    }
}

/// What a connection may do.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Access {
    /// Everything, motion included.
    Command,
    /// `status`, `subscribe`, `unsubscribe`, `config` and `version`.
    ReadOnly,
}

impl Access {
    pub fn name(self) -> &'static str {
        match self {
            Self::Command => "command",
            Self::ReadOnly => "read_only",
        }
    }
}

pub const DEFAULT_MAX_CLIENTS: usize = 32;
pub const DEFAULT_SUBSCRIBER_QUEUE: usize = 256;
pub const DEFAULT_PREFAULT_STACK_KIB: u32 = 256;
/// The control thread's stack; the prefault must stay well inside it.
pub const CONTROL_STACK_KIB: u32 = 4096;

/// `[api]`, validated.
#[derive(Debug, Clone, PartialEq)]
pub struct ApiConfig {
    /// Group given to the socket file; `None` keeps the daemon's own group.
    pub socket_group: Option<u32>,
    pub command: Principals,
    pub read_only: Principals,
    pub max_clients: usize,
    pub subscriber_queue: usize,
}

impl Default for ApiConfig {
    fn default() -> Self {
        Self {
            socket_group: None,
            command: Principals::default(),
            read_only: Principals::default(),
            max_clients: DEFAULT_MAX_CLIENTS,
            subscriber_queue: DEFAULT_SUBSCRIBER_QUEUE,
        }
    }
}

impl ApiConfig {
    /// The access of a peer (`gids`: primary group first, then supplementary ones), or `None`
    /// when it may not use the socket at all. `own_uid` is the daemon's uid.
    pub fn access(&self, uid: u32, gids: &[u32], own_uid: u32) -> Option<Access> {
        if uid == 0 || uid == own_uid || self.command.contains(uid, gids) {
            Some(Access::Command)
        } else if self.read_only.contains(uid, gids) {
            Some(Access::ReadOnly)
        } else {
            None
        }
    }

    /// Whether any group list is set, so a peer's supplementary groups are worth looking up.
    pub fn uses_groups(&self) -> bool {
        !self.command.gids.is_empty() || !self.read_only.gids.is_empty()
    }
}

/// `[realtime]`, validated.
#[derive(Debug, Clone, PartialEq)]
pub struct RealtimeConfig {
    /// SCHED_FIFO priority 1..=99 of the control thread; `None` = normal scheduling.
    pub priority: Option<u8>,
    /// CPUs the control thread may run on; empty = any.
    pub cpus: Vec<usize>,
    /// `mlockall(MCL_CURRENT | MCL_FUTURE)` before the control thread starts.
    pub lock_memory: bool,
    /// Stack touched by the control thread before its first cycle.
    pub prefault_stack_kib: u32,
}

impl Default for RealtimeConfig {
    fn default() -> Self {
        Self { priority: None, cpus: Vec::new(), lock_memory: false, prefault_stack_kib: DEFAULT_PREFAULT_STACK_KIB }
    }
}

fn resolve_user(key: &str, p: &toml::Spanned<RawPrincipal>) -> Result<u32, SpannedError> {
    match p.get_ref() {
        RawPrincipal::Id(uid) => Ok(*uid),
        RawPrincipal::Name(name) => match nix::unistd::User::from_name(name) {
            Ok(Some(u)) => Ok(u.uid.as_raw()),
            Ok(None) => Err(SpannedError::new(format!("{key}: no user named {name:?}"), Some(p.span()))),
            Err(e) => Err(SpannedError::new(format!("{key}: cannot look up user {name:?}: {e}"), Some(p.span()))),
        },
    }
}

fn resolve_group(key: &str, p: &toml::Spanned<RawPrincipal>) -> Result<u32, SpannedError> {
    match p.get_ref() {
        RawPrincipal::Id(gid) => Ok(*gid),
        RawPrincipal::Name(name) => match nix::unistd::Group::from_name(name) {
            Ok(Some(g)) => Ok(g.gid.as_raw()),
            Ok(None) => Err(SpannedError::new(format!("{key}: no group named {name:?}"), Some(p.span()))),
            Err(e) => Err(SpannedError::new(format!("{key}: cannot look up group {name:?}: {e}"), Some(p.span()))),
        },
    }
}

fn in_range(key: &str, v: &toml::Spanned<i64>, range: std::ops::RangeInclusive<i64>) -> Result<i64, SpannedError> {
    let x = *v.get_ref();
    if range.contains(&x) {
        Ok(x)
    } else {
        Err(SpannedError::new(format!("{key} must be in {}..={}, got {x}", range.start(), range.end()), Some(v.span())))
    }
}

impl RawApi {
    pub fn validate(&self) -> Result<ApiConfig, SpannedError> {
        let users = |key: &str, list: &[toml::Spanned<RawPrincipal>]| -> Result<Vec<u32>, SpannedError> {
            list.iter().map(|p| resolve_user(key, p)).collect()
        };
        let groups = |key: &str, list: &[toml::Spanned<RawPrincipal>]| -> Result<Vec<u32>, SpannedError> {
            list.iter().map(|p| resolve_group(key, p)).collect()
        };
        let socket_group = self.socket_group.as_ref().map(|g| resolve_group("api.socket_group", g)).transpose()?;
        let max_clients = match &self.max_clients {
            Some(v) => in_range("api.max_clients", v, 1..=1024)? as usize,
            None => DEFAULT_MAX_CLIENTS,
        };
        let subscriber_queue = match &self.subscriber_queue {
            Some(v) => in_range("api.subscriber_queue", v, 8..=65536)? as usize,
            None => DEFAULT_SUBSCRIBER_QUEUE,
        };
        Ok(ApiConfig {
            socket_group,
            command: Principals {
                uids: users("api.command_users", &self.command_users)?,
                gids: groups("api.command_groups", &self.command_groups)?,
            },
            read_only: Principals {
                uids: users("api.read_only_users", &self.read_only_users)?,
                gids: groups("api.read_only_groups", &self.read_only_groups)?,
            },
            max_clients,
            subscriber_queue,
        })
    }
}

impl RawRealtime {
    pub fn validate(&self) -> Result<RealtimeConfig, SpannedError> {
        let priority = match &self.priority {
            Some(v) => Some(in_range("realtime.priority", v, 1..=99)? as u8),
            None => None,
        };
        let mut cpus = Vec::new();
        if let Some(list) = &self.cpus {
            for &c in list.get_ref() {
                if !(0..1024).contains(&c) {
                    return Err(SpannedError::new(
                        format!("realtime.cpus: CPU {c} is out of range 0..=1023"),
                        Some(list.span()),
                    ));
                }
                cpus.push(c as usize);
            }
        }
        let max_kib = i64::from(CONTROL_STACK_KIB / 2);
        let prefault_stack_kib = match &self.prefault_stack_kib {
            Some(v) => in_range("realtime.prefault_stack_kib", v, 0..=max_kib)? as u32,
            None => DEFAULT_PREFAULT_STACK_KIB,
        };
        Ok(RealtimeConfig { priority, cpus, lock_memory: self.lock_memory, prefault_stack_kib })
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn api(text: &str) -> Result<ApiConfig, SpannedError> {
        toml::from_str::<RawApi>(text).map_err(|e| SpannedError::new(e.to_string(), None))?.validate()
    }

    fn rt(text: &str) -> Result<RealtimeConfig, SpannedError> {
        toml::from_str::<RawRealtime>(text).map_err(|e| SpannedError::new(e.to_string(), None))?.validate()
    }

    #[test]
    fn empty_sections_are_the_defaults() {
        assert_eq!(api("").unwrap(), ApiConfig::default());
        assert_eq!(rt("").unwrap(), RealtimeConfig::default());
    }

    #[test]
    fn api_resolves_names_and_numbers() {
        let c = api(
            "socket_group = 0\ncommand_users = [\"root\", 1234]\nread_only_groups = [\"root\", 77]\nmax_clients = 4",
        )
        .unwrap();
        assert_eq!(c.socket_group, Some(0));
        assert_eq!(c.command.uids, vec![0, 1234]);
        assert_eq!(c.read_only.gids, vec![0, 77]);
        assert_eq!(c.max_clients, 4);
        assert!(c.uses_groups());
    }

    #[test]
    fn api_refusals_name_the_key() {
        let e = api("command_users = [\"no-such-user-tandem\"]").unwrap_err();
        assert!(e.message.contains("api.command_users") && e.message.contains("no-such-user-tandem"), "{e:?}");
        let e = api("socket_group = \"no-such-group-tandem\"").unwrap_err();
        assert!(e.message.contains("api.socket_group"), "{e:?}");
        let e = api("max_clients = 0").unwrap_err();
        assert!(e.message.contains("api.max_clients must be in 1..=1024"), "{e:?}");
        assert!(api("colour = 1").is_err());
    }

    #[test]
    fn access_rules() {
        let c = ApiConfig {
            command: Principals { uids: vec![1000], gids: vec![50] },
            read_only: Principals { uids: vec![2000], gids: vec![60] },
            ..ApiConfig::default()
        };
        let own = 999;
        assert_eq!(c.access(0, &[0], own), Some(Access::Command));
        assert_eq!(c.access(own, &[own], own), Some(Access::Command));
        assert_eq!(c.access(1000, &[1000], own), Some(Access::Command));
        assert_eq!(c.access(3000, &[3000, 50], own), Some(Access::Command));
        assert_eq!(c.access(2000, &[2000], own), Some(Access::ReadOnly));
        assert_eq!(c.access(3000, &[60], own), Some(Access::ReadOnly));
        assert_eq!(c.access(3000, &[3000], own), None);
        // The default lets only root and the daemon's own user in.
        assert_eq!(ApiConfig::default().access(3000, &[3000], own), None);
    }

    #[test]
    fn realtime_ranges() {
        let c = rt("priority = 80\ncpus = [1, 3]\nlock_memory = true\nprefault_stack_kib = 512").unwrap();
        assert_eq!(
            c,
            RealtimeConfig { priority: Some(80), cpus: vec![1, 3], lock_memory: true, prefault_stack_kib: 512 }
        );
        assert!(rt("priority = 0").unwrap_err().message.contains("realtime.priority must be in 1..=99"));
        assert!(rt("priority = 100").is_err());
        assert!(rt("cpus = [-1]").unwrap_err().message.contains("realtime.cpus"));
        assert!(rt("prefault_stack_kib = 100000").unwrap_err().message.contains("realtime.prefault_stack_kib"));
    }
}
