//! The daemon's state as the protocol's types: a [`StatusSnapshot`] as a
//! [`tandem_proto::Status`], the [`Config`] as a [`tandem_proto::ConfigJson`], and the events
//! between two snapshots. Pure; no sockets, no threads.

use serde_json::Value;
use tandem_proto::config_view::{
    ApiView, AxisView, BusView, ConfigJson, ControlView, DaemonView, DriveView, EncoderView, RealtimeView,
    SupervisionView,
};
use tandem_proto::status::{Drive, Encoder, Fault, Health, Identity, Recording, Timing};
use tandem_proto::{Event, EventKind, Status};

use crate::config::Config;
use crate::telemetry::{DeviceIdentity, FaultCode, MAX_DRIVES, RecordingStatus, StatusSnapshot};

/// The recorder's health: `ok` false while an I/O error keeps it from writing.
fn recording(r: &RecordingStatus) -> Recording {
    let error = (r.failures > 0).then(|| match r.last_errno {
        0 => "not an OS error".to_string(),
        e => std::io::Error::from_raw_os_error(e).to_string(),
    });
    Recording {
        enabled: r.enabled,
        ok: r.ok || !r.enabled,
        error: if r.ok { None } else { error.clone() },
        last_error: error,
        dropped: r.dropped,
        lost: r.lost,
        files: r.files,
        failures: r.failures,
    }
}

fn fault(fault: Option<(u8, FaultCode)>) -> Option<Fault> {
    fault.map(|(node_id, fault)| Fault {
        node_id,
        code: fault.name().to_owned(),
        emcy_code: match fault {
            FaultCode::DriveFault { emcy_code } => Some(emcy_code),
            _ => None,
        },
    })
}

/// A device's identity as the protocol shows it: the name decoded (lossily) here.
pub fn identity(id: &DeviceIdentity) -> Identity {
    Identity {
        device_type: id.device_type,
        vendor_id: id.vendor_id,
        product_code: id.product_code,
        serial_number: id.serial_number,
        device_name: id.name.text(),
    }
}

/// The `status` object.
pub fn status(s: &StatusSnapshot) -> Status {
    let n = usize::from(s.n_drives).min(MAX_DRIVES);
    let drives = s.drives[..n]
        .iter()
        .enumerate()
        .map(|(i, d)| Drive {
            node_id: d.node_id,
            position_rad: d.position_rad,
            torque_nm: d.torque_nm,
            state: d.state.name().to_owned(),
            active: s.active_drives & (1u8 << i) != 0,
            last_emcy: d.last_emcy,
            identity: d.identity.as_ref().map(identity),
        })
        .collect();
    let h = &s.health;
    let t = &s.timing;
    Status {
        axis: None,
        cycle: s.cycle,
        t_ns: s.t_ns,
        axis_state: s.axis_state.name().to_owned(),
        accepts_moves: s.axis_state.accepts_moves(),
        mode: s.mode.name().to_owned(),
        policy: s.policy.name().to_owned(),
        output_position_rad: s.output_position_rad,
        target_position_rad: s.target_position_rad,
        setpoint_rad: s.setpoint_rad,
        delta_rad: s.delta_rad,
        in_position: s.in_position,
        last_fault: fault(s.last_fault),
        missed_frames_total: s.missed_frames_total,
        late_frames_total: s.late_frames_total,
        recorder_dropped: s.recorder_dropped,
        recording: recording(&s.recording),
        unexpected_frames: s.unexpected_frames,
        tx_queue_full: s.tx_queue_full,
        rx_dropped: s.rx_dropped,
        rx_errors: s.rx_errors,
        health: Health {
            torque_difference_nm: h.torque_difference_nm,
            backlash_crossings: h.backlash_crossings,
            preload_torque_nm: h.preload_torque_nm,
            preload_loss_w: h.preload_loss_w,
            preload_energy_j: h.preload_energy_j,
        },
        encoder_ok: s.encoder_ok,
        encoder: Some(Encoder { node_id: s.encoder_node_id, identity: s.encoder_identity.as_ref().map(identity) }),
        timing: Timing {
            wake_late_ns: t.wake_late_ns,
            wake_late_max_ns: t.wake_late_max_ns,
            compute_ns: t.compute_ns,
            compute_max_ns: t.compute_max_ns,
            overruns: t.overruns,
            skipped_deadlines: t.skipped_deadlines,
            next_deadline_ns: t.next_deadline_ns,
        },
        drives,
    }
}

/// The `status` object as JSON. Non-finite floats become null; the keys come out sorted, as
/// they always have (serde_json's map).
pub fn status_json(s: &StatusSnapshot) -> Value {
    serde_json::to_value(status(s)).unwrap_or(Value::Null)
}

/// The effective config in the protocol's terms: SI units and radians, as the daemon uses it.
pub fn config_view(cfg: &Config) -> ConfigJson {
    let c = &cfg.control;
    let s = &cfg.supervision;
    let rt = &cfg.realtime;
    let api = &cfg.api;
    ConfigJson {
        source: cfg.source.clone(),
        daemon: DaemonView {
            socket: cfg.daemon.socket_path.display().to_string(),
            period_ns: cfg.daemon.period_ns,
            recording_dir: cfg.daemon.recording_dir.as_ref().map(|p| p.display().to_string()),
            node_id: cfg.daemon.node_id,
            heartbeat_ms: cfg.daemon.heartbeat_ms,
        },
        bus: cfg.bus.as_ref().map(|b| BusView { interface: b.interface.clone(), bitrate: b.bitrate }),
        axis: AxisView {
            name: cfg.axis.name.clone(),
            mode: cfg.axis.mode.name().to_owned(),
            position_min_rad: cfg.axis.position_min_rad,
            position_max_rad: cfg.axis.position_max_rad,
            velocity_limit_rad_s: cfg.axis.velocity_limit_rad_s,
            accel_limit_rad_s2: cfg.axis.accel_limit_rad_s2,
            in_position_counts: cfg.axis.in_position_counts,
            output_encoder: EncoderView {
                node_id: cfg.axis.output_encoder.node_id,
                counts_per_rev: cfg.axis.output_encoder.counts_per_rev,
            },
            drives: cfg
                .axis
                .drives
                .iter()
                .map(|d| DriveView {
                    node_id: d.node_id,
                    gear_ratio: d.gear_ratio,
                    eps_rad: d.eps_rad,
                    torque_limit_nm: d.torque_limit_nm,
                    motor_torque_constant_nm_per_a: d.motor_torque_constant_nm_per_a,
                    motor_resistance_ohm: d.motor_resistance_ohm,
                })
                .collect(),
        },
        control: ControlView {
            kp_nm_per_rad: c.kp_nm_per_rad,
            kd_nms_per_rad: c.kd_nms_per_rad,
            ki_single_nm_per_rad_s: c.ki_single_nm_per_rad_s,
            velocity_filter_hz: c.velocity_filter_hz,
            alpha_per_s: c.alpha_per_s,
            delta_limit_rad: c.delta_limit_rad,
            delta_kp: c.delta_kp,
            delta_kd_s: c.delta_kd_s,
        },
        supervision: SupervisionView {
            missed_cycles_limit: s.missed_cycles_limit,
            receive_window_ns: s.receive_window_ns,
            drive_heartbeat_timeout_ms: s.drive_heartbeat_timeout_ms,
            abort_connection_option: s.abort_connection_option,
            bringup_timeout_ns: s.bringup_timeout_ns,
            policy: s.policy.name().to_owned(),
            preload_ramp_ns: s.preload_ramp_ns,
            following_error_limit_rad: s.following_error_limit_rad,
            torque_difference_limit_nm: s.torque_difference_limit_nm,
            device_heartbeat_timeout_ns: s.device_heartbeat_timeout_ns,
        },
        api: ApiView {
            socket_group: api.socket_group,
            command_uids: api.command.uids.clone(),
            command_gids: api.command.gids.clone(),
            read_only_uids: api.read_only.uids.clone(),
            read_only_gids: api.read_only.gids.clone(),
            max_clients: api.max_clients,
            subscriber_queue: api.subscriber_queue,
        },
        realtime: RealtimeView {
            priority: rt.priority,
            cpus: rt.cpus.clone(),
            lock_memory: rt.lock_memory,
            prefault_stack_kib: rt.prefault_stack_kib,
        },
        embedded_plant: cfg.bus.is_none() && cfg.has_plant,
    }
}

/// The effective config as JSON (`config`, format `json`).
pub fn config_json(cfg: &Config) -> Value {
    serde_json::to_value(config_view(cfg)).unwrap_or(Value::Null)
}

/// Events found by comparing two successive snapshots.
pub fn events(prev: &StatusSnapshot, now: &StatusSnapshot) -> Vec<Event> {
    let mut out = Vec::new();
    let mut push = |kind: EventKind| out.push(Event { cycle: now.cycle, t_ns: now.t_ns, kind });
    if prev.axis_state != now.axis_state {
        push(EventKind::AxisState { from: prev.axis_state.name().into(), to: now.axis_state.name().into() });
    }
    if prev.mode != now.mode {
        push(EventKind::Mode { from: prev.mode.name().into(), to: now.mode.name().into() });
    }
    if prev.last_fault != now.last_fault
        && let Some(f) = fault(now.last_fault)
    {
        push(EventKind::Fault { fault: f, policy: now.policy.name().into() });
    }
    if prev.target_position_rad.to_bits() != now.target_position_rad.to_bits() {
        push(EventKind::Target { target_rad: now.target_position_rad });
    }
    if now.in_position && !prev.in_position {
        push(EventKind::InPosition { target_rad: now.target_position_rad, output_rad: now.output_position_rad });
    }
    let n = usize::from(now.n_drives).min(MAX_DRIVES);
    for i in 0..n {
        let (a, b) = (&prev.drives[i], &now.drives[i]);
        if b.last_emcy != a.last_emcy && b.last_emcy != 0 {
            push(EventKind::Emcy { node_id: b.node_id, code: b.last_emcy });
        }
        let bit = 1u8 << i;
        if prev.active_drives & bit != now.active_drives & bit {
            let node_id = b.node_id;
            push(if now.active_drives & bit != 0 {
                EventKind::DriveActive { node_id }
            } else {
                EventKind::DriveLost { node_id }
            });
        }
    }
    out
}

/// [`events`] as `event` objects.
pub fn events_between(prev: &StatusSnapshot, now: &StatusSnapshot) -> Vec<Value> {
    events(prev, now).iter().map(|e| serde_json::to_value(e).unwrap_or(Value::Null)).collect()
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::api::request::tests::enabled;
    use serde_json::json;
    use tandem_drivers::cia402::State402;
    use tandem_proto::status;

    #[test]
    fn events_from_snapshot_changes() {
        let a = enabled();
        let mut b = a;
        b.cycle += 1;
        assert!(events_between(&a, &b).is_empty());
        b.axis_state = crate::telemetry::AxisState::Degraded;
        b.last_fault = Some((2, FaultCode::TpdoTimeout));
        b.active_drives = 0b01;
        b.target_position_rad = 1.0;
        b.drives[1].last_emcy = 0x8130;
        let kinds: Vec<String> =
            events_between(&a, &b).iter().map(|e| e["kind"].as_str().unwrap().to_owned()).collect();
        assert_eq!(kinds, ["axis_state", "fault", "target", "emcy", "drive_lost"]);
        let e = &events_between(&a, &b)[0];
        assert_eq!((e["from"].as_str(), e["to"].as_str()), (Some("enabled"), Some("degraded")));
        assert_eq!((e["cycle"].as_u64(), e["t_ns"].as_u64()), (Some(b.cycle), Some(b.t_ns)));
        assert_eq!(events_between(&a, &b)[1]["fault"], json!({"node_id": 2, "code": "tpdo_timeout"}));
    }

    #[test]
    fn status_json_fault_and_odd_values() {
        let mut s = enabled();
        s.last_fault = Some((2, FaultCode::DriveFault { emcy_code: 0x2310 }));
        s.n_drives = 200; // more than MAX_DRIVES: clamped, not a panic
        s.delta_rad = f64::NAN;
        let j = status_json(&s);
        assert_eq!(j["last_fault"], json!({"node_id": 2, "code": "drive_fault", "emcy_code": 0x2310}));
        assert_eq!(j["drives"].as_array().unwrap().len(), MAX_DRIVES);
        assert_eq!(j["delta_rad"], Value::Null);
        s.last_fault = Some((0, FaultCode::EncoderTimeout));
        assert_eq!(status_json(&s)["last_fault"], json!({"node_id": 0, "code": "encoder_timeout"}));
        // And back: null is NaN, the rest as sent.
        let back: Status = serde_json::from_value(status_json(&s)).unwrap();
        assert!(back.delta_rad.is_nan());
        assert_eq!(back.drives[0].state, State402::default().name());
    }

    #[test]
    fn config_view_reads_back() {
        let cfg = Config::embedded().unwrap();
        let j = config_json(&cfg);
        assert_eq!(j["axis"]["output_encoder"]["counts_per_rev"], cfg.axis.output_encoder.counts_per_rev);
        let back: ConfigJson = serde_json::from_value(j).unwrap();
        assert_eq!(back, config_view(&cfg));
        assert!(status::nan(json!(null)).unwrap().is_nan());
    }
}
