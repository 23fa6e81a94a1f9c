//! candump log lines, both ways: `(secs.micros) IFACE ID#DATA`, the form `candump -L` writes and
//! `canplayer` plays. Reading and writing both go through socketcan's `dump` module (its
//! `CanDumpRecord` parses a line and prints one back), with our [`Frame`] converted at the edge,
//! so the format is defined once.
//!
//! 11-bit ids have 3 hex digits, 29-bit ids and error frames 8 (error frames with the
//! CAN_ERR_FLAG bit), remote frames `ID#R` and their length. An error frame is always written
//! with the 8 bytes it carries (CAN_ERR_DLC), as SocketCAN delivers them. CAN FD lines are
//! refused: tandem sends and records classic frames only.

use socketcan::dump::{CanDumpRecord, ParseError, Reader};
use socketcan::{CanAnyFrame, CanFrame};

use crate::frame::Frame;
use crate::socketcan_bus::{from_socketcan, to_socketcan};

/// One candump log line, read back.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Line {
    /// The time stamp, µs (candump writes six fractional digits).
    pub t_us: u64,
    pub iface: String,
    pub frame: Frame,
}

/// Why a line is not a candump line of a classic frame.
#[derive(Debug, thiserror::Error)]
pub enum LineError {
    #[error("an empty line")]
    Empty,
    #[error("a CAN FD frame (only classic frames are expected)")]
    Fd,
    #[error(transparent)]
    Parse(#[from] ParseError),
}

/// `ID#DATA`, the frame as candump prints it (`181#2700A00F`, `080#`, `12345678#01`, `701#R`).
pub fn frame_text(frame: &Frame) -> String {
    format!("{:X}", to_socketcan(frame))
}

/// The line of `frame` at `t_us` on `iface`, without the newline.
pub fn line(t_us: u64, iface: &str, frame: &Frame) -> String {
    let record = CanDumpRecord {
        t_us,
        device: iface.to_owned(),
        frame: CanAnyFrame::from(to_socketcan(frame)),
        direction: None,
    };
    record.to_string()
}

/// Parses one line (surrounding white space is ignored; `candump -x`'s direction field is
/// accepted and dropped).
pub fn parse_line(text: &str) -> Result<Line, LineError> {
    let record = Reader::from_reader(text.trim().as_bytes()).next_record()?.ok_or(LineError::Empty)?;
    let frame: CanFrame = match record.frame {
        CanAnyFrame::Normal(f) => f.into(),
        CanAnyFrame::Remote(f) => f.into(),
        CanAnyFrame::Error(f) => f.into(),
        CanAnyFrame::Fd(_) => return Err(LineError::Fd),
    };
    Ok(Line { t_us: record.t_us, iface: record.device, frame: from_socketcan(&frame) })
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)]
    use super::*;
    use crate::frame::{EFF_FLAG, ERR_FLAG, RTR_FLAG};

    #[test]
    fn every_kind_of_frame_prints_as_candump_does_and_reads_back() {
        let cases = [
            (Frame::new(0x123, &[0xDE, 0xAD, 0xBE, 0xEF]).unwrap(), "123#DEADBEEF"),
            (Frame::new(0x80, &[]).unwrap(), "080#"),
            (Frame::from_raw(EFF_FLAG | 0x123_4567, &[1]).unwrap(), "01234567#01"),
            (Frame::from_raw(EFF_FLAG | 0x12, &[]).unwrap(), "00000012#"),
            (Frame { id: RTR_FLAG | 0x701, len: 0, data: [0; 8] }, "701#R"),
            (Frame { id: RTR_FLAG | 0x701, len: 4, data: [0; 8] }, "701#R4"),
            (Frame { id: RTR_FLAG | EFF_FLAG | 0x1_0000, len: 8, data: [0; 8] }, "00010000#R8"),
            (
                Frame::from_raw(ERR_FLAG | 0x040, &[0, 0x20, 0, 0, 0, 0, 0x80, 0x10]).unwrap(),
                "20000040#0020000000008010",
            ),
        ];
        for (frame, text) in cases {
            assert_eq!(frame_text(&frame), text);
            let l = line(12_000_345, "can0", &frame);
            assert_eq!(l, format!("(12.000345) can0 {text}"));
            assert_eq!(parse_line(&l).unwrap(), Line { t_us: 12_000_345, iface: "can0".into(), frame });
        }
        assert_eq!(line(0, "vcan0", &Frame::new(0x80, &[]).unwrap()), "(0.000000) vcan0 080#");
    }

    #[test]
    fn rejects_what_is_not_a_classic_frame_line() {
        for bad in [
            "",
            "(1.0) vcan0 181#00",
            "(1.000000) vcan0 1811#00",
            "(1.000000) vcan0 181#0",
            "(1.000000) vcan0 181##100",
            "(1.000000) vcan0 181#001122334455667788",
            "(1.000000) vcan0 181",
            "(1.000000) vcan0 800#01",
        ] {
            assert!(parse_line(bad).is_err(), "{bad:?}");
        }
    }
}
