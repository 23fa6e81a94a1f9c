//! A classic CAN frame as plain data.
//!
//! The codecs, the in-memory bus and the recorder all pass this `Copy` type around, so the
//! control cycle never touches a kernel struct or allocates. The SocketCAN backend converts at
//! the edge.

use thiserror::Error;

/// Flag in [`Frame::id`] marking a 29-bit identifier (same bit as Linux `CAN_EFF_FLAG`).
pub const EFF_FLAG: u32 = 0x8000_0000;
/// Flag in [`Frame::id`] marking a remote frame (Linux `CAN_RTR_FLAG`).
pub const RTR_FLAG: u32 = 0x4000_0000;
/// Flag in [`Frame::id`] marking an error frame (Linux `CAN_ERR_FLAG`).
pub const ERR_FLAG: u32 = 0x2000_0000;
/// Mask of an 11-bit identifier.
pub const SFF_MASK: u32 = 0x7FF;
/// Mask of a 29-bit identifier.
pub const EFF_MASK: u32 = 0x1FFF_FFFF;

/// One classic CAN frame: identifier word (with Linux-style flags), length, data.
#[derive(Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct Frame {
    /// Identifier plus [`EFF_FLAG`] / [`RTR_FLAG`] / [`ERR_FLAG`], as in Linux `canid_t`.
    pub id: u32,
    /// Number of data bytes, 0..=8.
    pub len: u8,
    /// Data; bytes past `len` are zero.
    pub data: [u8; 8],
}

/// A frame that cannot exist on a classic CAN bus.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Error)]
pub enum FrameError {
    #[error("CAN data length {0} is more than 8 bytes")]
    TooLong(usize),
    #[error("11-bit CAN identifier 0x{0:X} is above 0x7FF")]
    BadStandardId(u32),
}

impl Frame {
    /// A data frame with an 11-bit identifier.
    pub fn new(id: u16, data: &[u8]) -> Result<Self, FrameError> {
        if u32::from(id) > SFF_MASK {
            return Err(FrameError::BadStandardId(u32::from(id)));
        }
        Self::from_raw(u32::from(id), data)
    }

    /// A frame from a raw Linux-style identifier word (flags included).
    pub fn from_raw(id: u32, data: &[u8]) -> Result<Self, FrameError> {
        if data.len() > 8 {
            return Err(FrameError::TooLong(data.len()));
        }
        let mut d = [0u8; 8];
        d[..data.len()].copy_from_slice(data);
        // The length check above proves the cast is lossless.
        Ok(Self { id, len: data.len() as u8, data: d })
    }

    /// A frame whose data is known at compile time to fit (used by the codecs).
    pub(crate) fn with_data<const N: usize>(id: u16, data: [u8; N]) -> Self {
        const { assert!(N <= 8) };
        let mut d = [0u8; 8];
        d[..N].copy_from_slice(&data);
        Self { id: u32::from(id) & SFF_MASK, len: N as u8, data: d }
    }

    /// The identifier without flags.
    pub fn raw_id(&self) -> u32 {
        if self.is_extended() { self.id & EFF_MASK } else { self.id & SFF_MASK }
    }

    /// The 11-bit identifier if this is a standard data frame.
    pub fn standard_id(&self) -> Option<u16> {
        if self.id & (EFF_FLAG | RTR_FLAG | ERR_FLAG) == 0 && self.id <= SFF_MASK {
            // id <= 0x7FF so it fits in u16.
            Some(self.id as u16)
        } else {
            None
        }
    }

    pub fn is_extended(&self) -> bool {
        self.id & EFF_FLAG != 0
    }

    pub fn is_remote(&self) -> bool {
        self.id & RTR_FLAG != 0
    }

    pub fn is_error(&self) -> bool {
        self.id & ERR_FLAG != 0
    }

    /// The data bytes actually carried.
    pub fn payload(&self) -> &[u8] {
        &self.data[..usize::from(self.len.min(8))]
    }

    /// Number of bits on the wire: worst case with bit stuffing if `worst`, else unstuffed.
    /// Includes the 3-bit intermission, as the bus-budget tables do.
    pub fn bit_length(&self, worst: bool) -> u32 {
        let n = u32::from(self.len.min(8));
        let data_bits = if self.is_remote() { 0 } else { 8 * n };
        let g = if self.is_extended() { 54 } else { 34 };
        let stuffed = g + data_bits;
        let stuff = if worst { (stuffed - 1) / 4 } else { 0 };
        // stuffed region + CRC delimiter, ACK slot, ACK delimiter, EOF (7), IFS (3)
        stuffed + stuff + 13
    }
}

impl std::fmt::Debug for Frame {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        if self.is_extended() {
            write!(f, "{:08X}#", self.raw_id())?;
        } else {
            write!(f, "{:03X}#", self.raw_id())?;
        }
        if self.is_remote() {
            return write!(f, "R{}", self.len);
        }
        for b in self.payload() {
            write!(f, "{b:02X}")?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bit_lengths_match_the_budget_table() {
        // can-protocols.md §5.1: 8-byte 11-bit frame 111 min / 135 worst; SYNC 47 / 55.
        let f8 = Frame::new(0x181, &[0; 8]).unwrap();
        assert_eq!(f8.bit_length(false), 111);
        assert_eq!(f8.bit_length(true), 135);
        let sync = Frame::new(0x80, &[]).unwrap();
        assert_eq!(sync.bit_length(false), 47);
        assert_eq!(sync.bit_length(true), 55);
        let f4 = Frame::new(0x201, &[0; 4]).unwrap();
        assert_eq!(f4.bit_length(false), 79);
        assert_eq!(f4.bit_length(true), 95);
    }

    #[test]
    fn rejects_long_data_and_wide_ids() {
        assert_eq!(Frame::new(0x1, &[0; 9]), Err(FrameError::TooLong(9)));
        assert_eq!(Frame::new(0x800, &[]), Err(FrameError::BadStandardId(0x800)));
    }
}
