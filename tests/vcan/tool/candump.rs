//! Reads `candump -L` logs: one frame a line, `(seconds.micros) iface ID#DATA`.
//!
//! ```text
//! (1700000000.123456) vcan0 181#2700A00F00000000   standard frame, 3 hex digits
//! (1700000000.123457) vcan0 12345678#01            extended frame, 8 hex digits
//! (1700000000.123458) vcan0 20000040#0000000000000000   error frame (ERR flag in the id)
//! (1700000000.123459) vcan0 181#R                  remote frame (optionally #R<dlc>)
//! ```
//!
//! The timestamp is the kernel's receive timestamp (CLOCK_REALTIME), which SocketCAN gives
//! every socket that receives the same frame: the daemon's recording carries it too.

use tandem_drivers::Frame;
use tandem_drivers::candump;

/// One frame of the log.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct WireFrame {
    /// Kernel receive timestamp, ns since the epoch (microsecond resolution).
    pub t_ns: u64,
    pub frame: Frame,
}

/// Parses a whole log. Lines that are not frames are errors naming the line.
pub fn parse(text: &str) -> Result<Vec<WireFrame>, String> {
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() {
            continue;
        }
        if line.starts_with("DROPCOUNT") {
            return Err(format!("candump lost frames (line {}): {line}", i + 1));
        }
        out.push(parse_line(line).map_err(|e| format!("candump line {}: {e}: {line:?}", i + 1))?);
    }
    Ok(out)
}

/// Parses one `(ts) iface ID#DATA` line, through socketcan's candump reader.
pub fn parse_line(line: &str) -> Result<WireFrame, String> {
    let l = candump::parse_line(line).map_err(|e| e.to_string())?;
    Ok(WireFrame { t_ns: l.t_us * 1000, frame: l.frame })
}

/// `ID#DATA` as candump prints it, for messages.
pub fn show(f: &Frame) -> String {
    candump::frame_text(f)
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)]
    use super::*;
    use tandem_drivers::frame::{EFF_FLAG, ERR_FLAG};

    #[test]
    fn parses_every_kind_of_line() {
        let log = "(1700000000.123456) vcan0 181#2700A00F00000000\n\
                   (1700000000.000001) vcan0 080#\n\
                   (1700000000.000002) vcan0 12345678#01\n\
                   (1700000000.000003) vcan0 20000040#0000000000000000\n\
                   (1700000000.000004) vcan0 7FF#R\n";
        let f = parse(log).unwrap();
        assert_eq!(f.len(), 5);
        assert_eq!(f[0].t_ns, 1_700_000_000_123_456_000);
        assert_eq!(f[0].frame, Frame::new(0x181, &[0x27, 0, 0xA0, 0x0F, 0, 0, 0, 0]).unwrap());
        assert_eq!(f[1].frame, Frame::new(0x080, &[]).unwrap());
        assert_eq!(f[2].frame, Frame::from_raw(EFF_FLAG | 0x1234_5678, &[1]).unwrap());
        assert!(f[3].frame.is_error() && !f[3].frame.is_extended());
        assert_eq!(f[3].frame.id, ERR_FLAG | 0x40);
        assert!(f[4].frame.is_remote());
        for w in &f {
            assert_eq!(parse_line(&format!("(1.000000) vcan0 {}", show(&w.frame))).unwrap().frame, w.frame);
        }
    }
}
