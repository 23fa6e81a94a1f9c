//! CiA 406 encoder profile: the shared output encoder in synchronous mode.
//!
//! ```text
//! TPDO2 280+id  DLC 4   | position value 0x6004 u32 (LE, increments) |
//! ```
//!
//! What the encoder does. After boot-up it sits in pre-operational; configured for synchronous
//! mode (TPDO2 transmission type 1) and started by NMT, it samples its position on every SYNC
//! and answers with one TPDO2 frame, so its time base lines up with the drives' TPDOs. NMT stop
//! silences it. Errors (e.g. a failed sensor) arrive as EMCY, commonly 0x7320 position sensor;
//! the encoder keeps sending whatever position it holds. tandemd only records an encoder's EMCY
//! (an `emcy` event) and does not act on it: a frozen or wrong position is caught by comparing
//! the encoder with the actuators (`supervision.encoder_mismatch_limit_deg`, docs/faults.md).
//!
//! Angles: a single-turn position in 0..counts_per_rev is read as a signed angle around zero,
//! so that a small motion across the zero mark gives a small angle rather than a jump of one
//! turn: positions in the upper half are negative.

use std::f64::consts::TAU;

use crate::cia301::{DecodeError, cob, expect_len, take};
use crate::frame::Frame;
use crate::units::NodeId;

/// 0x1000 device type tandem's encoder reports: profile 406 in the low word, encoder type in
/// the high word (the value the emulator and the daemon agree on for the single-turn absolute
/// encoder; the standard's high-word table is not verified here).
pub const DEVICE_TYPE_ENCODER: u32 = 0x0002_0196;
/// Low word of 0x1000 for any CiA 406 device.
pub const DEVICE_PROFILE_ENCODER: u16 = 0x0196;

/// True if a 0x1000 value names a CiA 406 device, whatever its encoder type.
pub fn is_encoder_device_type(device_type: u32) -> bool {
    device_type & 0xFFFF == u32::from(DEVICE_PROFILE_ENCODER)
}

/// The position TPDO of a CiA 406 encoder in synchronous mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct EncoderTpdo {
    /// 0x6004 position value, increments.
    pub position: u32,
}

impl EncoderTpdo {
    pub fn encode(&self, node: NodeId) -> Frame {
        Frame::with_data(cob::TPDO2 + node.cob(), self.position.to_le_bytes())
    }

    pub fn decode(payload: &[u8]) -> Result<EncoderTpdo, DecodeError> {
        expect_len(payload, "encoder TPDO2", "4", |n| n == 4)?;
        Ok(EncoderTpdo { position: u32::from_le_bytes(take::<4>(payload, 0)) })
    }
}

/// A position in increments as an angle in radians in [-π, π): the position is taken modulo
/// `counts_per_rev`, and the upper half of the turn is negative. Zero resolution gives 0.
pub fn counts_to_rad(position: u32, counts_per_rev: u32) -> f64 {
    if counts_per_rev == 0 {
        return 0.0;
    }
    let cpr = i64::from(counts_per_rev);
    let p = i64::from(position) % cpr;
    let signed = if 2 * p >= cpr { p - cpr } else { p };
    // |signed| < 2^32, exactly representable in f64.
    signed as f64 * TAU / cpr as f64
}

/// The inverse of [`counts_to_rad`]: round to the nearest increment and wrap into
/// 0..counts_per_rev. Non-finite angles and zero resolution give 0.
pub fn rad_to_counts(rad: f64, counts_per_rev: u32) -> u32 {
    if counts_per_rev == 0 || !rad.is_finite() {
        return 0;
    }
    let cpr = f64::from(counts_per_rev);
    let wrapped = (rad / TAU * cpr).round().rem_euclid(cpr);
    if wrapped >= cpr {
        0
    } else {
        // 0 <= wrapped < cpr <= u32::MAX, an integer value, so the cast is exact.
        wrapped as u32
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    #[test]
    fn tpdo2_bytes() {
        let n = NodeId::new(0x10).unwrap();
        let t = EncoderTpdo { position: 0x0001_2345 };
        let f = t.encode(n);
        assert_eq!(format!("{f:?}"), "290#45230100");
        assert_eq!(EncoderTpdo::decode(f.payload()), Ok(t));
        assert!(EncoderTpdo::decode(&[1, 2, 3]).is_err());
        assert!(EncoderTpdo::decode(&[0; 8]).is_err());
    }

    #[test]
    fn angles_wrap_around_zero() {
        let cpr = 4096;
        assert_eq!(counts_to_rad(0, cpr), 0.0);
        assert!((counts_to_rad(1024, cpr) - PI / 2.0).abs() < 1e-12);
        assert!((counts_to_rad(4095, cpr) + TAU / 4096.0).abs() < 1e-12);
        assert!((counts_to_rad(2048, cpr) + PI).abs() < 1e-12, "half a turn is -π");
        assert!((counts_to_rad(4096 + 1024, cpr) - PI / 2.0).abs() < 1e-12, "modulo the turn");
        assert_eq!(rad_to_counts(-TAU / 4096.0, cpr), 4095);
        assert_eq!(rad_to_counts(PI / 2.0, cpr), 1024);
        assert_eq!(rad_to_counts(TAU, cpr), 0);
        assert_eq!(rad_to_counts(f64::NAN, cpr), 0);
        assert_eq!(counts_to_rad(5, 0), 0.0);
        assert_eq!(rad_to_counts(1.0, 0), 0);
        for p in [0, 1, 2047, 2048, 2049, 4095] {
            assert_eq!(rad_to_counts(counts_to_rad(p, cpr), cpr), p);
        }
        assert_eq!(rad_to_counts(counts_to_rad(u32::MAX, u32::MAX), u32::MAX), 0);
        assert_eq!(rad_to_counts(counts_to_rad(u32::MAX - 1, u32::MAX), u32::MAX), u32::MAX - 1);
        assert!(is_encoder_device_type(DEVICE_TYPE_ENCODER));
        assert!(!is_encoder_device_type(0x0002_0192));
    }
}
