//! The `[api]` and `[realtime]` sections of the config: who may use the socket, and how the
//! control thread is scheduled. Parsed strictly like the rest (see `config.rs`).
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
//!
//! This module also holds the SIGHUP reload rules ([`reload_plan`]): which keys may change
//! while the axis runs.

use std::collections::BTreeMap;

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

// ---------------------------------------------------------------------------------------------
// SIGHUP reload
// ---------------------------------------------------------------------------------------------

/// Keys that may change while the axis runs: gains, motion limits, alarm thresholds. A prefix
/// ending in `.` covers a whole table. Everything else (the bus, node ids, gear ratios, eps,
/// the socket, the period, access rules, real-time set-up, the plant) needs a restart.
pub const RELOADABLE_KEYS: &[&str] = &[
    "control.",
    "axis.velocity_limit_deg_s",
    "axis.accel_limit_deg_s2",
    "axis.position_min_deg",
    "axis.position_max_deg",
    "axis.in_position_counts",
    "supervision.following_error_limit_deg",
    "supervision.torque_difference_limit_nm",
];

/// What a reload would do: one `key: old -> new` line per changed key.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ReloadPlan {
    /// Changed keys that are safe to apply in motion.
    pub apply: Vec<String>,
    /// Changed keys that need a restart; the reload leaves them as they were.
    pub refused: Vec<String>,
}

impl ReloadPlan {
    pub fn is_empty(&self) -> bool {
        self.apply.is_empty() && self.refused.is_empty()
    }
}

fn reloadable(key: &str) -> bool {
    RELOADABLE_KEYS.iter().any(|k| if k.ends_with('.') { key.starts_with(k) } else { key == *k })
}

fn flatten(prefix: &str, v: &toml::Value, out: &mut BTreeMap<String, String>) {
    match v {
        toml::Value::Table(t) => {
            for (k, v) in t {
                let key = if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") };
                flatten(&key, v, out);
            }
        }
        // Arrays of tables (the drives) are keyed by index: axis.drives[1].eps_deg.
        toml::Value::Array(a) if a.iter().all(toml::Value::is_table) && !a.is_empty() => {
            for (i, v) in a.iter().enumerate() {
                flatten(&format!("{prefix}[{i}]"), v, out);
            }
        }
        other => {
            out.insert(prefix.to_owned(), other.to_string());
        }
    }
}

/// Compares two config texts key by key. Both must already parse as TOML; the new one should
/// also have passed full validation before its plan is used.
pub fn reload_plan(old_text: &str, new_text: &str) -> Result<ReloadPlan, String> {
    let parse = |t: &str| t.parse::<toml::Table>().map_err(|e| e.to_string());
    let (old, new) = (parse(old_text)?, parse(new_text)?);
    let (mut a, mut b) = (BTreeMap::new(), BTreeMap::new());
    flatten("", &toml::Value::Table(old), &mut a);
    flatten("", &toml::Value::Table(new), &mut b);
    let mut plan = ReloadPlan::default();
    let keys: std::collections::BTreeSet<&String> = a.keys().chain(b.keys()).collect();
    for key in keys {
        let (x, y) = (a.get(key), b.get(key));
        if x == y {
            continue;
        }
        let show = |v: Option<&String>| v.map_or("(absent)".to_owned(), Clone::clone);
        let line = format!("{key}: {} -> {}", show(x), show(y));
        if reloadable(key) && x.is_some() && y.is_some() {
            plan.apply.push(line);
        } else {
            plan.refused.push(line);
        }
    }
    Ok(plan)
}

/// The config in force after a reload of `new_text` over `old_text` (the config in force
/// before it): `old_text` with the keys the plan applies (reloadable, present in both) taken
/// from `new_text`, and every refused key as it was. The next reload is compared against this,
/// not against the startup file, so a change and then its revert both take effect, and a
/// refused change stays refused until a restart.
pub fn applied_text(old_text: &str, new_text: &str) -> Result<String, String> {
    let parse = |t: &str| t.parse::<toml::Table>().map_err(|e| e.to_string());
    let (old, new) = (parse(old_text)?, parse(new_text)?);
    let mut merged = toml::Value::Table(old);
    take_reloadable("", &mut merged, &toml::Value::Table(new));
    toml::to_string(&merged).map_err(|e| e.to_string())
}

/// Copies into `old` the values of `new` that `reload_plan` puts in `apply`, walking the keys
/// the way `flatten` names them.
fn take_reloadable(prefix: &str, old: &mut toml::Value, new: &toml::Value) {
    let tables = |a: &[toml::Value]| a.iter().all(toml::Value::is_table) && !a.is_empty();
    match (old, new) {
        (toml::Value::Table(o), toml::Value::Table(n)) => {
            for (k, v) in o.iter_mut() {
                if let Some(nv) = n.get(k) {
                    let key = if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") };
                    take_reloadable(&key, v, nv);
                }
            }
        }
        (toml::Value::Array(o), toml::Value::Array(n)) if tables(o) && tables(n) => {
            for (i, (v, nv)) in o.iter_mut().zip(n).enumerate() {
                take_reloadable(&format!("{prefix}[{i}]"), v, nv);
            }
        }
        (o, n) => {
            let leaf = |v: &toml::Value| !v.is_table() && !v.as_array().is_some_and(|a| tables(a));
            if leaf(o) && leaf(n) && reloadable(prefix) {
                *o = n.clone();
            }
        }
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

    #[test]
    fn reload_plan_sorts_keys_into_apply_and_refused() {
        let old = "[daemon]\nperiod_us = 1000\n[control]\nkp = 1.0\n[axis]\nvelocity_limit_deg_s = 180.0\n\
                   [[axis.drives]]\neps_deg = 1.0\n[[axis.drives]]\neps_deg = -1.0\n";
        let new = "[daemon]\nperiod_us = 500\n[control]\nkp = 2.0\n[axis]\nvelocity_limit_deg_s = 90.0\n\
                   [[axis.drives]]\neps_deg = 1.0\n[[axis.drives]]\neps_deg = -0.5\n";
        let plan = reload_plan(old, new).unwrap();
        assert_eq!(plan.apply, vec!["axis.velocity_limit_deg_s: 180.0 -> 90.0", "control.kp: 1.0 -> 2.0"]);
        assert_eq!(plan.refused, vec!["axis.drives[1].eps_deg: -1.0 -> -0.5", "daemon.period_us: 1000 -> 500"]);
        assert!(reload_plan(old, old).unwrap().is_empty());
        assert!(reload_plan(old, "[x").is_err());
    }

    /// Issue 16, item 7: the plan used to be made against the startup text, so reverting a
    /// change that had been applied found "no changes" and left the changed gain in force.
    #[test]
    fn a_change_and_its_revert_both_apply_and_a_refused_key_stays_refused() {
        let start = "[daemon]\nperiod_us = 1000\n[control]\nkp = 1.0\n\
                     [[axis.drives]]\neps_deg = 1.0\n[[axis.drives]]\neps_deg = -1.0\n";
        let changed = "[daemon]\nperiod_us = 500\n[control]\nkp = 2.0\n\
                       [[axis.drives]]\neps_deg = 1.0\n[[axis.drives]]\neps_deg = -0.5\n";
        let plan = reload_plan(start, changed).unwrap();
        assert_eq!(plan.apply, vec!["control.kp: 1.0 -> 2.0"]);
        let in_force = applied_text(start, changed).unwrap();
        // kp is in force; the period and eps stay as they were (they need a restart).
        let again = reload_plan(&in_force, changed).unwrap();
        assert!(again.apply.is_empty(), "{again:?}");
        assert_eq!(again.refused, vec!["axis.drives[1].eps_deg: -1.0 -> -0.5", "daemon.period_us: 1000 -> 500"]);
        // The revert is a change against what is in force.
        let revert = reload_plan(&in_force, start).unwrap();
        assert_eq!(revert.apply, vec!["control.kp: 2.0 -> 1.0"]);
        assert!(revert.refused.is_empty(), "{revert:?}");
        let back = applied_text(&in_force, start).unwrap();
        assert!(reload_plan(&back, start).unwrap().is_empty());
        assert_eq!(reload_plan(start, &back).unwrap(), ReloadPlan::default());
    }
}
