//! `move_together`, planned (pure): every named axis's target checked as its own `move` would
//! be, the slowest axis's time at its own limits, and each axis's share, a `move_at` whose
//! trapezoid is slowed to that time, starting at one deadline.

use std::collections::BTreeMap;

use serde_json::Value;
use tandem_proto::reply::{MoveShare, MoveTogetherReply};
use tandem_proto::request::Refusal;
use tandem_proto::{Unit, code};

use super::request::{ApiLimits, ConfigView, RequestContext, handle_request};
use crate::config::service::Access;
use crate::control::Profile;
use crate::telemetry::{Command, StatusSnapshot};

/// An axis as a coordinated move sees it.
#[derive(Debug, Clone, Copy)]
pub struct AxisNow<'a> {
    pub name: &'a str,
    pub status: &'a StatusSnapshot,
    pub limits: &'a ApiLimits,
    pub config: &'a ConfigView,
    /// A calibration job is moving it.
    pub calibrating: bool,
    /// Its command ring has room for one more.
    pub room: bool,
}

/// How far ahead of the latest published deadline the move starts: every control thread must
/// have taken its share by then.
pub fn lead_ns(period_ns: u64) -> u64 {
    (20 * period_ns).max(20_000_000)
}

/// The reply and each axis's share (its index in `axes`, its command), or the refusal naming the
/// axis that refused. Every axis must accept its target as a `move`, be at rest (its profile
/// done), not be calibrating and have room for the command.
pub fn plan(
    targets: &BTreeMap<String, f64>,
    unit: Unit,
    axes: &[AxisNow<'_>],
    period_ns: u64,
) -> Result<(MoveTogetherReply, Vec<(usize, Command)>), Refusal> {
    if targets.is_empty() {
        return Err(Refusal::bad_request("move_together: `targets` names no axis"));
    }
    let names = || axes.iter().map(|a| a.name).collect::<Vec<_>>().join(", ");
    let mut plan = Vec::with_capacity(targets.len());
    for (name, &position) in targets {
        let Some(i) = axes.iter().position(|a| a.name == name) else {
            return Err(Refusal::bad_request(format!(
                "move_together: no axis named {name:?}; this daemon runs {}",
                names()
            )));
        };
        let a = axes[i];
        let target_rad = unit.to_rad(position);
        let ctx = RequestContext {
            status: a.status,
            limits: a.limits,
            access: Access::Command,
            max_rate_hz: 1.0,
            config: a.config,
            axis_name: Some(a.name),
        };
        let line = serde_json::json!({"cmd": "move", "position": target_rad, "unit": "rad"}).to_string();
        let (reply, _) = handle_request(&line, &ctx);
        if reply.get("ok") != Some(&Value::Bool(true)) {
            let message = reply.pointer("/error/message").and_then(Value::as_str).unwrap_or("refused");
            let refused = reply.pointer("/error/code").and_then(Value::as_str).unwrap_or(code::BAD_REQUEST);
            let refused = code::ALL.iter().find(|c| **c == refused).copied().unwrap_or(code::BAD_REQUEST);
            return Err(Refusal::new(refused, format!("move_together: axis {name}: {message}")));
        }
        if a.status.setpoint_rad != a.status.target_position_rad {
            return Err(Refusal::new(
                code::BAD_STATE,
                format!("move_together: axis {name} is still moving; a coordinated move starts from rest"),
            ));
        }
        if a.calibrating {
            return Err(Refusal::new(
                code::BAD_STATE,
                format!("move_together: a calibration job is moving axis {name}"),
            ));
        }
        if !a.room {
            return Err(Refusal::new(
                code::BUSY,
                format!("move_together: axis {name}'s command queue is full; try again"),
            ));
        }
        let distance = target_rad - a.status.setpoint_rad;
        let own_s = Profile::rest_to_rest_s(distance, a.limits.velocity_limit_rad_s, a.limits.accel_limit_rad_s2);
        plan.push((i, target_rad, distance, own_s));
    }
    let duration_s = plan.iter().map(|p| p.3).fold(0.0, f64::max);
    let latest = plan.iter().map(|p| axes[p.0].status.timing.next_deadline_ns).max().unwrap_or(0);
    let start_ns = latest + lead_ns(period_ns);
    let mut shares = BTreeMap::new();
    let mut commands = Vec::with_capacity(plan.len());
    for (i, target_rad, distance, own_s) in plan {
        let l = axes[i].limits;
        let (v, acc) = Profile::time_scaled(distance, l.velocity_limit_rad_s, l.accel_limit_rad_s2, duration_s);
        commands.push((i, Command::MoveAt { target_rad, velocity_limit_rad_s: v, accel_limit_rad_s2: acc, start_ns }));
        let share = MoveShare { target_rad, velocity_limit_rad_s: v, accel_limit_rad_s2: acc, own_duration_s: own_s };
        shares.insert(axes[i].name.to_owned(), share);
    }
    Ok((MoveTogetherReply { start_ns, duration_s, axes: shares }, commands))
}
