//! The SIGHUP reload rules: which keys may change while the axis runs ([`RELOADABLE_KEYS`]), what
//! a reload would change ([`reload_plan`]) and the config text in force after it ([`applied_text`]).
//! Works on TOML text alone; depends on nothing in the daemon.

use std::collections::BTreeMap;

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
