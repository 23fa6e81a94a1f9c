//! The recording in other formats: a candump log of its frames ([`export_candump`], which
//! can-utils' `canplayer` plays back) and a CSV of its cycle records ([`export_csv`]).

use std::io::{self, Write};

use serde_json::Value;
use tandem_drivers::candump;

use crate::recording::{RecordedFrame, Recording};

/// Writes every frame as a candump log line, `(secs.micros) IFACE ID#DATA`, which can-utils'
/// `canplayer` plays back. Times are the daemon clock. 11-bit ids have 3 hex digits, 29-bit ids
/// and error frames 8 (error frames with the CAN_ERR_FLAG bit), remote frames `ID#R` and their
/// length. Returns the number of lines.
pub fn export_candump(rec: &Recording, iface: &str, out: &mut dyn Write) -> io::Result<u64> {
    let mut n = 0;
    for f in &rec.frames {
        writeln!(out, "{}", candump_line(f, iface))?;
        n += 1;
    }
    Ok(n)
}

/// One candump log line (without the newline), in socketcan's spelling
/// ([`tandem_drivers::candump`]); the time stamp is the daemon clock, in µs.
pub fn candump_line(f: &RecordedFrame, iface: &str) -> String {
    candump::line(f.t_ns / 1000, iface, &f.frame)
}

fn csv_num(v: &Value) -> String {
    match v {
        Value::Null => String::new(),
        Value::String(s) => s.clone(),
        other => other.to_string(),
    }
}

const DRIVE_FIELDS: [&str; 7] =
    ["position_rad", "reference_rad", "eps_rad", "torque_cmd_nm", "torque_actual_nm", "state", "fresh"];
const CYCLE_FIELDS: [&str; 17] = [
    "cycle",
    "t_ns",
    "wake_late_ns",
    "compute_ns",
    "mode",
    "axis_state",
    "target_rad",
    "setpoint_rad",
    "output_rad",
    "delta_rad",
    "missed_frames",
    "torque_difference_nm",
    "backlash_crossings",
    "preload_torque_nm",
    "preload_loss_w",
    "preload_energy_j",
    "ramping",
];

/// Writes one CSV row per cycle record: the cycle fields, then `d0_position_rad`.. per drive.
/// Numbers are written as recorded (exact), a non-finite number as an empty cell. Returns rows.
pub fn export_csv(rec: &Recording, out: &mut dyn Write) -> io::Result<u64> {
    let n_drives = rec.cycles.iter().map(|c| c["drives"].as_array().map_or(0, Vec::len)).max().unwrap_or(0);
    let mut header: Vec<String> = CYCLE_FIELDS.iter().map(|s| (*s).to_owned()).collect();
    for i in 0..n_drives {
        header.extend(DRIVE_FIELDS.iter().map(|f| format!("d{i}_{f}")));
    }
    writeln!(out, "{}", header.join(","))?;
    let mut rows = 0;
    let mut line = String::new();
    for c in &rec.cycles {
        line.clear();
        for (k, f) in CYCLE_FIELDS.iter().enumerate() {
            if k > 0 {
                line.push(',');
            }
            line.push_str(&csv_num(&c[*f]));
        }
        for i in 0..n_drives {
            for f in DRIVE_FIELDS {
                line.push(',');
                line.push_str(&csv_num(&c["drives"][i][f]));
            }
        }
        writeln!(out, "{line}")?;
        rows += 1;
    }
    Ok(rows)
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use crate::telemetry::Direction;
    use tandem_drivers::Frame;

    #[test]
    fn candump_lines_have_six_fractional_digits() {
        let f = RecordedFrame {
            t_ns: 12_000_345_678,
            direction: Direction::Tx,
            frame: Frame::new(0x123, &[0xDE, 0xAD, 0xBE, 0xEF]).unwrap(),
            kernel_ts_ns: None,
        };
        assert_eq!(candump_line(&f, "can0"), "(12.000345) can0 123#DEADBEEF");
        let sync = RecordedFrame { frame: Frame::new(0x80, &[]).unwrap(), ..f };
        assert_eq!(candump_line(&sync, "vcan0"), "(12.000345) vcan0 080#");
        let ext =
            RecordedFrame { frame: Frame::from_raw(tandem_drivers::frame::EFF_FLAG | 0x1234567, &[1]).unwrap(), ..f };
        assert_eq!(candump_line(&ext, "can0"), "(12.000345) can0 01234567#01");
    }

    #[test]
    fn csv_has_a_row_per_cycle_with_exact_numbers_and_empty_non_finite_cells() {
        let cycle = |k: u64, out: Option<f64>| {
            serde_json::json!({
                "cycle": k, "t_ns": k * 1000, "mode": "preload", "output_rad": out, "ramping": false,
                "drives": [{"position_rad": 0.1, "state": "operation_enabled", "fresh": true}],
            })
        };
        let rec = Recording { cycles: vec![cycle(0, Some(1.0 / 3.0)), cycle(1, None)], ..Recording::default() };
        let mut out = Vec::new();
        assert_eq!(export_csv(&rec, &mut out).unwrap(), 2);
        let text = String::from_utf8(out).unwrap();
        let rows: Vec<Vec<&str>> = text.lines().map(|l| l.split(',').collect()).collect();
        assert_eq!(rows.len(), 3);
        assert_eq!(rows[0].len(), CYCLE_FIELDS.len() + DRIVE_FIELDS.len());
        assert!(rows.iter().all(|r| r.len() == rows[0].len()));
        let col = |name: &str| rows[0].iter().position(|h| *h == name).unwrap();
        assert_eq!(rows[1][col("output_rad")], "0.3333333333333333");
        assert_eq!(rows[2][col("output_rad")], "");
        assert_eq!(rows[1][col("mode")], "preload");
        assert_eq!(rows[2][col("d0_state")], "operation_enabled");
        assert_eq!(rows[1][col("d0_fresh")], "true");
    }
}
