//! Drive-native units.
//!
//! Drives speak in encoder increments and in per mille of rated torque; the rest of tandem speaks
//! SI. Each native unit gets a newtype here so that every conversion lives in exactly one place
//! and a raw `i16` can never be mistaken for newton-metres.
//!
//! On the wire (CiA 402, little endian):
//!
//! ```text
//! 0x6064 position actual  I32  -> EncoderCounts
//! 0x6071 target torque    I16  -> PerMille   (1000 = 100 % of 0x6076 rated torque)
//! 0x6077 torque actual    I16  -> PerMille
//! ```
//!
//! A [`NodeId`] is a CANopen node id, 1..=127; node 0 only ever appears on the wire as the
//! NMT "all nodes" address, which the NMT codec models as `Option<NodeId>`.

use std::fmt;

use thiserror::Error;

/// A position in encoder increments, as the drive reports it (0x6064, signed 32 bit).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Default)]
pub struct EncoderCounts(pub i32);

/// Torque in per mille (0.1 %) of the motor rated torque 0x6076; 1000 ‰ = rated torque.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Default)]
pub struct PerMille(pub i16);

impl PerMille {
    /// Rated torque, 100 %.
    pub const RATED: PerMille = PerMille(1000);
    pub const ZERO: PerMille = PerMille(0);

    /// From a fraction of rated torque (1.0 = rated), rounded to the nearest per mille and
    /// saturated to the i16 range. NaN maps to zero.
    pub fn from_ratio(ratio: f64) -> PerMille {
        // `as` from f64 to i16 saturates and maps NaN to 0, which is exactly the wanted policy.
        PerMille((ratio * 1000.0).round() as i16)
    }

    /// As a fraction of rated torque (1000 ‰ = 1.0).
    pub fn ratio(self) -> f64 {
        f64::from(self.0) / 1000.0
    }

    /// In newton-metres, given the rated torque 0x6076 in mNm.
    pub fn to_nm(self, rated_torque_mnm: u32) -> f64 {
        self.ratio() * f64::from(rated_torque_mnm) / 1000.0
    }

    /// From newton-metres, given the rated torque 0x6076 in mNm (saturating; zero rated torque
    /// gives zero).
    pub fn from_nm(torque_nm: f64, rated_torque_mnm: u32) -> PerMille {
        if rated_torque_mnm == 0 {
            return PerMille::ZERO;
        }
        PerMille::from_ratio(torque_nm * 1000.0 / f64::from(rated_torque_mnm))
    }
}

/// A CANopen node id, always in 1..=127.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct NodeId(u8);

/// A node id outside 1..=127.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Error)]
#[error("CANopen node id {0} is out of range 1..=127")]
pub struct NodeIdError(pub u8);

impl NodeId {
    pub const MIN: u8 = 1;
    pub const MAX: u8 = 127;

    pub fn new(id: u8) -> Result<NodeId, NodeIdError> {
        if (Self::MIN..=Self::MAX).contains(&id) { Ok(NodeId(id)) } else { Err(NodeIdError(id)) }
    }

    pub fn get(self) -> u8 {
        self.0
    }

    /// The node id widened for adding to a COB-ID base.
    pub(crate) fn cob(self) -> u16 {
        u16::from(self.0)
    }
}

impl TryFrom<u8> for NodeId {
    type Error = NodeIdError;
    fn try_from(id: u8) -> Result<Self, Self::Error> {
        NodeId::new(id)
    }
}

impl fmt::Display for NodeId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn per_mille_rounds_and_saturates() {
        assert_eq!(PerMille::from_ratio(1.0), PerMille(1000));
        assert_eq!(PerMille::from_ratio(-0.1234), PerMille(-123));
        assert_eq!(PerMille::from_ratio(0.0005), PerMille(1));
        assert_eq!(PerMille::from_ratio(1e9), PerMille(i16::MAX));
        assert_eq!(PerMille::from_ratio(-1e9), PerMille(i16::MIN));
        assert_eq!(PerMille::from_ratio(f64::NAN), PerMille(0));
        assert_eq!(PerMille(500).ratio(), 0.5);
        assert_eq!(PerMille::from_nm(1.5, 3000), PerMille(500));
        assert!((PerMille(500).to_nm(3000) - 1.5).abs() < 1e-12);
        assert_eq!(PerMille::from_nm(1.0, 0), PerMille(0));
    }

    #[test]
    fn node_ids_are_1_to_127() {
        assert_eq!(NodeId::new(0), Err(NodeIdError(0)));
        assert_eq!(NodeId::new(128), Err(NodeIdError(128)));
        assert_eq!(NodeId::new(1).map(NodeId::get), Ok(1));
        assert_eq!(NodeId::new(127).map(|n| n.to_string()), Ok("127".to_string()));
        assert_eq!(NodeIdError(200).to_string(), "CANopen node id 200 is out of range 1..=127");
    }
}
