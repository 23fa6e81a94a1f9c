//! CiA 301 §7.2.4.3 SDO with segmented transfers: the full frame codec, a sans-IO client
//! ([`SdoSession`]) and a sans-IO server ([`SdoServer`]) for values up to [`SDO_BUF_CAPACITY`]
//! bytes, such as 0x1008 Manufacturer device name (VISIBLE_STRING).
//!
//! Every SDO frame is DLC 8; client -> server on 0x600+id, server -> client on 0x580+id. The
//! command byte's top three bits are the command specifier (ccs for the client, scs for the
//! server); `t` is the toggle bit, `n` the number of bytes that carry no data, `e` expedited,
//! `s` size indicated, `c` last segment:
//!
//! ```text
//! client -> server                              server -> client
//! initiate download  001- nnes iiii ss dddddddd  initiate download ack  0110 0000 iiii ss 00000000
//! download segment   000t nnnc dddddddddddddd    download segment ack   001t 0000 00000000000000
//! initiate upload    0100 0000 iiii ss 00000000  initiate upload        010- nnes iiii ss dddddddd
//! upload segment     011t 0000 00000000000000    upload segment         000t nnnc dddddddddddddd
//! abort              1000 0000 iiii ss aaaaaaaa  abort                  1000 0000 iiii ss aaaaaaaa
//! ```
//!
//! With `e=1, s=1` bytes 4..8 hold the value and `n` (bits 3..2) the unused bytes of those
//! four; with `e=0, s=1` bytes 4..8 hold the value's size (u32 LE) and segments follow, seven
//! data bytes each, the first with `t=0`, each next one with `t` flipped; the segment with
//! `c=1` ends the transfer. A side that sees the wrong toggle aborts with 0x05030000.
//!
//! A segmented upload of "tandem" (6 bytes) from node 5:
//!
//! ```text
//! 605#4008100000000000   initiate upload 0x1008:0
//! 585#4108100006000000   segmented, 6 bytes follow
//! 605#6000000000000000   upload segment t=0
//! 585#0374616E64656D00   t=0, n=1, c=1: "tandem"
//! ```
//!
//! The `cia301` codecs ([`crate::cia301::decode_sdo_request`] and friends) stay expedited-only:
//! their enums are matched exhaustively by the daemon and the emulator, so the segmented
//! frames live in this module's own [`ClientMsg`] / [`ServerMsg`].
//!
//! What the two sides do: a transfer lasts from the initiate request to the last segment's
//! answer, one at a time per client/server pair. An abort from either side ends it at once
//! and is not answered. The client gives up after `timeout_ns` without an answer and then
//! sends abort 0x05040000.

use thiserror::Error;

use crate::cia301::{DecodeError, SdoAbortCode, SdoError, cob, expect_len, take};
use crate::frame::Frame;
use crate::units::NodeId;

/// The largest value a session or server holds. 255 bytes covers the VISIBLE_STRING objects
/// of CiA 301 (0x1008..0x100A) on every drive seen so far, and keeps the buffer on the stack.
pub const SDO_BUF_CAPACITY: usize = 255;

const CCS_DOWNLOAD_SEGMENT: u8 = 0;
const CCS_INITIATE_DOWNLOAD: u8 = 1;
const CCS_INITIATE_UPLOAD: u8 = 2;
const CCS_UPLOAD_SEGMENT: u8 = 3;
const CS_ABORT: u8 = 4;
const CS_BLOCK_A: u8 = 5;
const CS_BLOCK_B: u8 = 6;
const SCS_UPLOAD_SEGMENT: u8 = 0;
const SCS_DOWNLOAD_SEGMENT: u8 = 1;
const SCS_INITIATE_UPLOAD: u8 = 2;
const SCS_INITIATE_DOWNLOAD: u8 = 3;
const BIT_TOGGLE: u8 = 0x10;
const BIT_EXPEDITED: u8 = 0x02;
const BIT_SIZE: u8 = 0x01;
const BIT_LAST: u8 = 0x01;

/// Data bytes in one segment.
pub const SEGMENT_DATA: usize = 7;

/// A value of up to [`SDO_BUF_CAPACITY`] bytes, stored inline so that no transfer allocates.
#[derive(Clone, Copy, PartialEq, Eq)]
pub struct SdoBuf {
    data: [u8; SDO_BUF_CAPACITY],
    len: usize,
}

/// A value did not fit an [`SdoBuf`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Error)]
#[error("value of {len} bytes exceeds the {SDO_BUF_CAPACITY}-byte SDO buffer")]
pub struct ValueTooLong {
    pub len: usize,
}

impl Default for SdoBuf {
    fn default() -> Self {
        Self { data: [0; SDO_BUF_CAPACITY], len: 0 }
    }
}

impl std::fmt::Debug for SdoBuf {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_tuple("SdoBuf").field(&self.as_slice()).finish()
    }
}

impl SdoBuf {
    pub fn new() -> Self {
        Self::default()
    }

    pub fn from_slice(value: &[u8]) -> Result<Self, ValueTooLong> {
        let mut b = Self::new();
        b.extend(value)?;
        Ok(b)
    }

    pub fn as_slice(&self) -> &[u8] {
        self.data.get(..self.len).unwrap_or(&[])
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    pub fn clear(&mut self) {
        self.len = 0;
    }

    /// Append `bytes`, or leave the buffer unchanged if they do not fit.
    pub fn extend(&mut self, bytes: &[u8]) -> Result<(), ValueTooLong> {
        let end = self.len + bytes.len();
        match self.data.get_mut(self.len..end) {
            Some(dst) => {
                dst.copy_from_slice(bytes);
                self.len = end;
                Ok(())
            }
            None => Err(ValueTooLong { len: end }),
        }
    }

    /// Replace the contents with `value`.
    pub fn set(&mut self, value: &[u8]) -> Result<(), ValueTooLong> {
        self.clear();
        self.extend(value)
    }
}

// ---------------------------------------------------------------------------------------------
// Frame codec

/// What an initiate frame carries: the value itself (1..=4 bytes), or the announcement that
/// segments follow, with the size when the sender gives it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Initiate {
    /// `len` is 1..=4; bytes past `len` are zero.
    Expedited {
        data: [u8; 4],
        len: u8,
    },
    Segmented {
        size: Option<u32>,
    },
}

/// One segment of a segmented transfer: up to seven data bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Segment {
    pub toggle: bool,
    /// Bytes past `len` are zero.
    pub data: [u8; SEGMENT_DATA],
    /// 0..=7.
    pub len: u8,
    /// `c`: no more segments follow.
    pub last: bool,
}

impl Segment {
    /// Take up to seven bytes of `rest`; the segment is the last one when nothing is left.
    pub fn from_chunk(toggle: bool, rest: &[u8]) -> Self {
        let n = rest.len().min(SEGMENT_DATA);
        let mut data = [0u8; SEGMENT_DATA];
        data[..n].copy_from_slice(&rest[..n]);
        // n <= 7.
        Self { toggle, data, len: n as u8, last: rest.len() <= SEGMENT_DATA }
    }

    pub fn bytes(&self) -> &[u8] {
        self.data.get(..usize::from(self.len)).unwrap_or(&[])
    }
}

/// Any SDO frame a client sends (ccs 0..=4; block transfers are not supported).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ClientMsg {
    InitiateDownload { index: u16, sub: u8, initiate: Initiate },
    DownloadSegment(Segment),
    InitiateUpload { index: u16, sub: u8 },
    UploadSegment { toggle: bool },
    Abort { index: u16, sub: u8, code: SdoAbortCode },
}

/// Any SDO frame a server sends (scs 0..=4; block transfers are not supported).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ServerMsg {
    DownloadAck { index: u16, sub: u8 },
    DownloadSegmentAck { toggle: bool },
    InitiateUpload { index: u16, sub: u8, initiate: Initiate },
    UploadSegment(Segment),
    Abort { index: u16, sub: u8, code: SdoAbortCode },
}

fn toggle_bit(t: bool) -> u8 {
    if t { BIT_TOGGLE } else { 0 }
}

fn addressed(id: u16, cmd: u8, index: u16, sub: u8, data: [u8; 4]) -> Frame {
    let [i0, i1] = index.to_le_bytes();
    Frame::with_data(id, [cmd, i0, i1, sub, data[0], data[1], data[2], data[3]])
}

fn initiate_frame(id: u16, spec: u8, index: u16, sub: u8, initiate: &Initiate) -> Frame {
    match *initiate {
        Initiate::Expedited { data, len } => {
            let len = len.clamp(1, 4);
            let mut d = data;
            d.iter_mut().skip(usize::from(len)).for_each(|b| *b = 0);
            addressed(id, (spec << 5) | ((4 - len) << 2) | BIT_EXPEDITED | BIT_SIZE, index, sub, d)
        }
        Initiate::Segmented { size: Some(size) } => {
            addressed(id, (spec << 5) | BIT_SIZE, index, sub, size.to_le_bytes())
        }
        Initiate::Segmented { size: None } => addressed(id, spec << 5, index, sub, [0; 4]),
    }
}

fn segment_frame(id: u16, spec: u8, s: &Segment) -> Frame {
    let len = s.len.min(SEGMENT_DATA as u8);
    let unused = SEGMENT_DATA as u8 - len;
    let cmd = (spec << 5) | toggle_bit(s.toggle) | (unused << 1) | if s.last { BIT_LAST } else { 0 };
    let mut d = [0u8; 8];
    d[0] = cmd;
    d[1..1 + usize::from(len)].copy_from_slice(&s.data[..usize::from(len)]);
    Frame::with_data(id, d)
}

fn decode_initiate(cmd: u8, data: [u8; 4]) -> Initiate {
    if cmd & BIT_EXPEDITED != 0 {
        // With s=0 the size is not given; read all four bytes, as CiA 301 allows.
        let len = if cmd & BIT_SIZE != 0 { 4 - ((cmd >> 2) & 0x03) } else { 4 };
        let mut d = data;
        d.iter_mut().skip(usize::from(len)).for_each(|b| *b = 0);
        Initiate::Expedited { data: d, len }
    } else if cmd & BIT_SIZE != 0 {
        Initiate::Segmented { size: Some(u32::from_le_bytes(data)) }
    } else {
        Initiate::Segmented { size: None }
    }
}

fn decode_segment(payload: &[u8]) -> Segment {
    let cmd = take::<1>(payload, 0)[0];
    let len = SEGMENT_DATA as u8 - ((cmd >> 1) & 0x07);
    let mut data = take::<SEGMENT_DATA>(payload, 1);
    data.iter_mut().skip(usize::from(len)).for_each(|b| *b = 0);
    Segment { toggle: cmd & BIT_TOGGLE != 0, data, len, last: cmd & BIT_LAST != 0 }
}

struct Head {
    cmd: u8,
    index: u16,
    sub: u8,
    data: [u8; 4],
}

fn head(payload: &[u8], what: &'static str) -> Result<Head, DecodeError> {
    expect_len(payload, what, "8", |n| n == 8)?;
    Ok(Head {
        cmd: take::<1>(payload, 0)[0],
        index: u16::from_le_bytes(take::<2>(payload, 1)),
        sub: take::<1>(payload, 3)[0],
        data: take::<4>(payload, 4),
    })
}

/// A client frame to `node` on 0x600+id.
pub fn encode_client(node: NodeId, m: &ClientMsg) -> Frame {
    let id = cob::SDO_RX + node.cob();
    match m {
        ClientMsg::InitiateDownload { index, sub, initiate } => {
            initiate_frame(id, CCS_INITIATE_DOWNLOAD, *index, *sub, initiate)
        }
        ClientMsg::DownloadSegment(s) => segment_frame(id, CCS_DOWNLOAD_SEGMENT, s),
        ClientMsg::InitiateUpload { index, sub } => addressed(id, CCS_INITIATE_UPLOAD << 5, *index, *sub, [0; 4]),
        ClientMsg::UploadSegment { toggle } => {
            Frame::with_data(id, [(CCS_UPLOAD_SEGMENT << 5) | toggle_bit(*toggle), 0, 0, 0, 0, 0, 0, 0])
        }
        ClientMsg::Abort { index, sub, code } => addressed(id, CS_ABORT << 5, *index, *sub, code.0.to_le_bytes()),
    }
}

/// Decode what a server receives on 0x600+id.
pub fn decode_client(payload: &[u8]) -> Result<ClientMsg, DecodeError> {
    let Head { cmd, index, sub, data } = head(payload, "SDO request")?;
    Ok(match cmd >> 5 {
        CCS_INITIATE_DOWNLOAD => ClientMsg::InitiateDownload { index, sub, initiate: decode_initiate(cmd, data) },
        CCS_DOWNLOAD_SEGMENT => ClientMsg::DownloadSegment(decode_segment(payload)),
        CCS_INITIATE_UPLOAD => ClientMsg::InitiateUpload { index, sub },
        CCS_UPLOAD_SEGMENT => ClientMsg::UploadSegment { toggle: cmd & BIT_TOGGLE != 0 },
        CS_ABORT => ClientMsg::Abort { index, sub, code: SdoAbortCode(u32::from_le_bytes(data)) },
        CS_BLOCK_A | CS_BLOCK_B => return Err(DecodeError::Unsupported("SDO block transfer")),
        _ => return Err(DecodeError::UnknownCommand { what: "SDO request", value: cmd }),
    })
}

/// A server frame from `node` on 0x580+id.
pub fn encode_server(node: NodeId, m: &ServerMsg) -> Frame {
    let id = cob::SDO_TX + node.cob();
    match m {
        ServerMsg::DownloadAck { index, sub } => addressed(id, SCS_INITIATE_DOWNLOAD << 5, *index, *sub, [0; 4]),
        ServerMsg::DownloadSegmentAck { toggle } => {
            Frame::with_data(id, [(SCS_DOWNLOAD_SEGMENT << 5) | toggle_bit(*toggle), 0, 0, 0, 0, 0, 0, 0])
        }
        ServerMsg::InitiateUpload { index, sub, initiate } => {
            initiate_frame(id, SCS_INITIATE_UPLOAD, *index, *sub, initiate)
        }
        ServerMsg::UploadSegment(s) => segment_frame(id, SCS_UPLOAD_SEGMENT, s),
        ServerMsg::Abort { index, sub, code } => addressed(id, CS_ABORT << 5, *index, *sub, code.0.to_le_bytes()),
    }
}

/// Decode what a client receives on 0x580+id.
pub fn decode_server(payload: &[u8]) -> Result<ServerMsg, DecodeError> {
    let Head { cmd, index, sub, data } = head(payload, "SDO response")?;
    Ok(match cmd >> 5 {
        SCS_INITIATE_DOWNLOAD => ServerMsg::DownloadAck { index, sub },
        SCS_DOWNLOAD_SEGMENT => ServerMsg::DownloadSegmentAck { toggle: cmd & BIT_TOGGLE != 0 },
        SCS_INITIATE_UPLOAD => ServerMsg::InitiateUpload { index, sub, initiate: decode_initiate(cmd, data) },
        SCS_UPLOAD_SEGMENT => ServerMsg::UploadSegment(decode_segment(payload)),
        CS_ABORT => ServerMsg::Abort { index, sub, code: SdoAbortCode(u32::from_le_bytes(data)) },
        CS_BLOCK_A | CS_BLOCK_B => return Err(DecodeError::Unsupported("SDO block transfer")),
        _ => return Err(DecodeError::UnknownCommand { what: "SDO response", value: cmd }),
    })
}

// ---------------------------------------------------------------------------------------------
// Client

/// Why a transfer of a [`SdoSession`] failed, or could not start.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Error)]
pub enum SdoTransferError {
    /// Aborted by the server, timed out, an answer that does not fit, or an undecodable one.
    #[error(transparent)]
    Sdo(#[from] SdoError),
    #[error("SDO 0x{index:04X}:{sub}: toggle bit not alternated (expected {expected})")]
    Toggle { index: u16, sub: u8, expected: u8 },
    #[error("SDO 0x{index:04X}:{sub}: value of {len} bytes exceeds the {SDO_BUF_CAPACITY}-byte SDO buffer")]
    TooLong { index: u16, sub: u8, len: u64 },
    #[error("SDO 0x{index:04X}:{sub}: the server announced {announced} bytes but sent {got}")]
    SizeMismatch { index: u16, sub: u8, announced: u32, got: usize },
    #[error("SDO 0x{index:04X}:{sub} cannot start: a transfer on 0x{busy_index:04X}:{busy_sub} is in flight")]
    Busy { index: u16, sub: u8, busy_index: u16, busy_sub: u8 },
}

/// A finished transfer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Completed {
    Downloaded {
        index: u16,
        sub: u8,
    },
    /// The value is in [`SdoSession::value`] until the next transfer starts.
    Uploaded {
        index: u16,
        sub: u8,
        len: usize,
    },
}

/// What the caller does after a frame or a timeout check.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SdoEvent {
    /// Send this frame; the transfer goes on.
    Send(Frame),
    Done(Completed),
    /// The transfer ended in an error. Send `abort` when given, so the server stops too (an
    /// abort received from the server is never answered).
    Failed {
        error: SdoTransferError,
        abort: Option<Frame>,
    },
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum ClientState {
    Idle,
    InitUpload,
    /// Waiting for the upload segment with `toggle`.
    UploadSegments {
        toggle: bool,
        size: Option<u32>,
    },
    InitDownload {
        segmented: bool,
    },
    /// Waiting for the ack of the segment sent with `toggle`, which carried bytes up to `sent`.
    DownloadSegments {
        toggle: bool,
        sent: usize,
        last: bool,
    },
}

/// A sans-IO SDO client for one server, expedited and segmented, one transfer in flight.
///
/// `start_upload` / `start_download` give the first frame to send. Feed every received frame
/// to [`on_frame`](Self::on_frame), which says what to send next or how the transfer ended,
/// and call [`poll_timeout`](Self::poll_timeout) each cycle. Time is passed in (monotonic
/// ns); the timeout applies to each answer, not to the whole transfer. Values live in an
/// inline [`SdoBuf`], so nothing allocates per frame.
#[derive(Debug, Clone)]
pub struct SdoSession {
    node: NodeId,
    state: ClientState,
    index: u16,
    sub: u8,
    timeout_ns: u64,
    deadline_ns: u64,
    buf: SdoBuf,
}

impl SdoSession {
    pub fn new(node: NodeId) -> Self {
        Self { node, state: ClientState::Idle, index: 0, sub: 0, timeout_ns: 0, deadline_ns: 0, buf: SdoBuf::new() }
    }

    pub fn node(&self) -> NodeId {
        self.node
    }

    pub fn is_busy(&self) -> bool {
        self.state != ClientState::Idle
    }

    /// The object of the transfer in flight.
    pub fn pending(&self) -> Option<(u16, u8)> {
        self.is_busy().then_some((self.index, self.sub))
    }

    /// The value of the last finished upload (empty before one).
    pub fn value(&self) -> &[u8] {
        self.buf.as_slice()
    }

    fn begin(&mut self, index: u16, sub: u8, now_ns: u64, timeout_ns: u64) -> Result<(), SdoTransferError> {
        if self.is_busy() {
            return Err(SdoTransferError::Busy { index, sub, busy_index: self.index, busy_sub: self.sub });
        }
        self.index = index;
        self.sub = sub;
        self.timeout_ns = timeout_ns;
        self.deadline_ns = now_ns.saturating_add(timeout_ns);
        Ok(())
    }

    /// Start reading `index:sub` and return the frame to send.
    pub fn start_upload(
        &mut self,
        index: u16,
        sub: u8,
        now_ns: u64,
        timeout_ns: u64,
    ) -> Result<Frame, SdoTransferError> {
        self.begin(index, sub, now_ns, timeout_ns)?;
        self.buf.clear();
        self.state = ClientState::InitUpload;
        Ok(encode_client(self.node, &ClientMsg::InitiateUpload { index, sub }))
    }

    /// Start writing `value` to `index:sub` and return the frame to send: expedited for 1..=4
    /// bytes, otherwise segmented with the size given (an empty value is one empty segment).
    pub fn start_download(
        &mut self,
        index: u16,
        sub: u8,
        value: &[u8],
        now_ns: u64,
        timeout_ns: u64,
    ) -> Result<Frame, SdoTransferError> {
        if value.len() > SDO_BUF_CAPACITY {
            return Err(SdoTransferError::TooLong { index, sub, len: value.len() as u64 });
        }
        self.begin(index, sub, now_ns, timeout_ns)?;
        self.buf.set(value).map_err(|e| SdoTransferError::TooLong { index, sub, len: e.len as u64 })?;
        let initiate = if (1..=4).contains(&value.len()) {
            let mut data = [0u8; 4];
            data[..value.len()].copy_from_slice(value);
            // len <= 4.
            Initiate::Expedited { data, len: value.len() as u8 }
        } else {
            // len <= SDO_BUF_CAPACITY, so it fits a u32.
            Initiate::Segmented { size: Some(value.len() as u32) }
        };
        self.state = ClientState::InitDownload { segmented: matches!(initiate, Initiate::Segmented { .. }) };
        Ok(encode_client(self.node, &ClientMsg::InitiateDownload { index, sub, initiate }))
    }

    fn abort_frame(&self, code: SdoAbortCode) -> Frame {
        encode_client(self.node, &ClientMsg::Abort { index: self.index, sub: self.sub, code })
    }

    fn fail(&mut self, error: SdoTransferError, abort: Option<SdoAbortCode>) -> SdoEvent {
        self.state = ClientState::Idle;
        SdoEvent::Failed { error, abort: abort.map(|c| self.abort_frame(c)) }
    }

    fn unexpected(&mut self) -> SdoEvent {
        let (index, sub) = (self.index, self.sub);
        self.fail(SdoError::UnexpectedResponse { index, sub }.into(), Some(SdoAbortCode::UNKNOWN_COMMAND))
    }

    fn send(&mut self, now_ns: u64, m: ClientMsg) -> SdoEvent {
        self.deadline_ns = now_ns.saturating_add(self.timeout_ns);
        SdoEvent::Send(encode_client(self.node, &m))
    }

    fn next_download_segment(&mut self, now_ns: u64, toggle: bool, from: usize) -> SdoEvent {
        let rest = self.buf.as_slice().get(from..).unwrap_or(&[]);
        let seg = Segment::from_chunk(toggle, rest);
        self.state = ClientState::DownloadSegments { toggle, sent: from + usize::from(seg.len), last: seg.last };
        self.send(now_ns, ClientMsg::DownloadSegment(seg))
    }

    /// Give the session a received frame. `None` means it is not for this transfer: another
    /// node, another object, or no transfer in flight.
    pub fn on_frame(&mut self, frame: &Frame, now_ns: u64) -> Option<SdoEvent> {
        if self.state == ClientState::Idle || frame.standard_id() != Some(cob::SDO_TX + self.node.cob()) {
            return None;
        }
        let (index, sub) = (self.index, self.sub);
        let msg = match decode_server(frame.payload()) {
            Ok(m) => m,
            Err(error) => {
                // Segments carry no index, so during segments any frame on our COB-ID is ours;
                // before that only one naming our object is.
                let p = frame.payload();
                let named = p.len() >= 4 && u16::from_le_bytes(take::<2>(p, 1)) == index && take::<1>(p, 3)[0] == sub;
                let in_segments =
                    matches!(self.state, ClientState::UploadSegments { .. } | ClientState::DownloadSegments { .. });
                if !named && !in_segments {
                    return None;
                }
                return Some(
                    self.fail(SdoError::Decode { index, sub, error }.into(), Some(SdoAbortCode::UNKNOWN_COMMAND)),
                );
            }
        };
        match msg {
            ServerMsg::Abort { index: i, sub: s, code } if (i, s) == (index, sub) => {
                return Some(self.fail(SdoError::Aborted { index, sub, code }.into(), None));
            }
            ServerMsg::Abort { .. } => return None,
            ServerMsg::DownloadAck { index: i, sub: s } | ServerMsg::InitiateUpload { index: i, sub: s, .. }
                if (i, s) != (index, sub) =>
            {
                return None;
            }
            _ => {}
        }
        Some(match (self.state, msg) {
            (ClientState::InitUpload, ServerMsg::InitiateUpload { initiate, .. }) => match initiate {
                Initiate::Expedited { data, len } => {
                    let n = usize::from(len.min(4));
                    // At most 4 bytes into an empty 255-byte buffer.
                    if self.buf.set(&data[..n]).is_err() {
                        return Some(self.unexpected());
                    }
                    self.state = ClientState::Idle;
                    SdoEvent::Done(Completed::Uploaded { index, sub, len: n })
                }
                Initiate::Segmented { size } => {
                    if let Some(size) = size
                        && size as usize > SDO_BUF_CAPACITY
                    {
                        let e = SdoTransferError::TooLong { index, sub, len: u64::from(size) };
                        return Some(self.fail(e, Some(SdoAbortCode::OUT_OF_MEMORY)));
                    }
                    self.state = ClientState::UploadSegments { toggle: false, size };
                    self.send(now_ns, ClientMsg::UploadSegment { toggle: false })
                }
            },
            (ClientState::UploadSegments { toggle, size }, ServerMsg::UploadSegment(seg)) => {
                if seg.toggle != toggle {
                    let e = SdoTransferError::Toggle { index, sub, expected: u8::from(toggle) };
                    return Some(self.fail(e, Some(SdoAbortCode::TOGGLE_BIT)));
                }
                if let Err(e) = self.buf.extend(seg.bytes()) {
                    let e = SdoTransferError::TooLong { index, sub, len: e.len as u64 };
                    return Some(self.fail(e, Some(SdoAbortCode::OUT_OF_MEMORY)));
                }
                if !seg.last {
                    self.state = ClientState::UploadSegments { toggle: !toggle, size };
                    return Some(self.send(now_ns, ClientMsg::UploadSegment { toggle: !toggle }));
                }
                let got = self.buf.len();
                if let Some(announced) = size
                    && announced as usize != got
                {
                    let e = SdoTransferError::SizeMismatch { index, sub, announced, got };
                    return Some(self.fail(e, Some(SdoAbortCode::TYPE_MISMATCH)));
                }
                self.state = ClientState::Idle;
                SdoEvent::Done(Completed::Uploaded { index, sub, len: got })
            }
            (ClientState::InitDownload { segmented: false }, ServerMsg::DownloadAck { .. }) => {
                self.state = ClientState::Idle;
                SdoEvent::Done(Completed::Downloaded { index, sub })
            }
            (ClientState::InitDownload { segmented: true }, ServerMsg::DownloadAck { .. }) => {
                self.next_download_segment(now_ns, false, 0)
            }
            (ClientState::DownloadSegments { toggle, sent, last }, ServerMsg::DownloadSegmentAck { toggle: t }) => {
                if t != toggle {
                    let e = SdoTransferError::Toggle { index, sub, expected: u8::from(toggle) };
                    return Some(self.fail(e, Some(SdoAbortCode::TOGGLE_BIT)));
                }
                if last {
                    self.state = ClientState::Idle;
                    SdoEvent::Done(Completed::Downloaded { index, sub })
                } else {
                    self.next_download_segment(now_ns, !toggle, sent)
                }
            }
            _ => self.unexpected(),
        })
    }

    /// Once the answer is overdue: the timeout, with abort 0x05040000 to send. Reported once.
    pub fn poll_timeout(&mut self, now_ns: u64) -> Option<SdoEvent> {
        if !self.is_busy() || now_ns < self.deadline_ns {
            return None;
        }
        let (index, sub) = (self.index, self.sub);
        Some(self.fail(SdoError::Timeout { index, sub }.into(), Some(SdoAbortCode::TIMEOUT)))
    }

    /// Drop the transfer in flight; returns the abort frame to send if there was one.
    pub fn cancel(&mut self, code: SdoAbortCode) -> Option<Frame> {
        if !self.is_busy() {
            return None;
        }
        self.state = ClientState::Idle;
        Some(self.abort_frame(code))
    }
}

// ---------------------------------------------------------------------------------------------
// Server

/// The server's view of an object dictionary: whole values in and out. The server splits and
/// joins segments; the dictionary only sees complete values.
pub trait ObjectAccess {
    /// Put the value of `index:sub` into `out` (which is empty), or say why not.
    fn read(&mut self, index: u16, sub: u8, out: &mut SdoBuf) -> Result<(), SdoAbortCode>;
    /// Store a complete value written by the client, or say why not.
    fn write(&mut self, index: u16, sub: u8, value: &[u8]) -> Result<(), SdoAbortCode>;
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum ServerState {
    Idle,
    /// The next upload segment request must carry `toggle`; bytes before `pos` are sent.
    Uploading {
        toggle: bool,
        pos: usize,
    },
    Downloading {
        toggle: bool,
        size: Option<u32>,
    },
}

/// A sans-IO SDO server for one node: expedited and segmented, upload and download.
///
/// Give it each request payload received on 0x600+id; it returns the answer to send on
/// 0x580+id, if any (aborts from the client are not answered). Values of 1..=4 bytes go
/// expedited, others (including empty ones) segmented. There is no server-side timeout: a
/// client that stops half-way leaves the transfer open until its next initiate or abort.
#[derive(Debug, Clone)]
pub struct SdoServer {
    node: NodeId,
    state: ServerState,
    index: u16,
    sub: u8,
    buf: SdoBuf,
}

impl SdoServer {
    pub fn new(node: NodeId) -> Self {
        Self { node, state: ServerState::Idle, index: 0, sub: 0, buf: SdoBuf::new() }
    }

    pub fn node(&self) -> NodeId {
        self.node
    }

    pub fn is_busy(&self) -> bool {
        self.state != ServerState::Idle
    }

    fn abort(&mut self, code: SdoAbortCode) -> ServerMsg {
        self.state = ServerState::Idle;
        ServerMsg::Abort { index: self.index, sub: self.sub, code }
    }

    /// Answer one request payload, reading and writing through `od`.
    pub fn on_request(&mut self, payload: &[u8], od: &mut impl ObjectAccess) -> Option<Frame> {
        self.answer(payload, od).map(|m| encode_server(self.node, &m))
    }

    /// As [`on_request`](Self::on_request), but the answer as a message.
    pub fn answer(&mut self, payload: &[u8], od: &mut impl ObjectAccess) -> Option<ServerMsg> {
        let msg = match decode_client(payload) {
            Ok(m) => m,
            Err(_) => {
                if payload.len() == 8 && !self.is_busy() {
                    // An initiate-style frame names its object; answer on it.
                    self.index = u16::from_le_bytes(take::<2>(payload, 1));
                    self.sub = take::<1>(payload, 3)[0];
                }
                return Some(self.abort(SdoAbortCode::UNKNOWN_COMMAND));
            }
        };
        Some(match (self.state, msg) {
            (_, ClientMsg::Abort { .. }) => {
                self.state = ServerState::Idle;
                return None;
            }
            (_, ClientMsg::InitiateUpload { index, sub }) => {
                self.index = index;
                self.sub = sub;
                self.buf.clear();
                if let Err(code) = od.read(index, sub, &mut self.buf) {
                    return Some(self.abort(code));
                }
                let value = self.buf.as_slice();
                if (1..=4).contains(&value.len()) {
                    let mut data = [0u8; 4];
                    data[..value.len()].copy_from_slice(value);
                    self.state = ServerState::Idle;
                    // len <= 4.
                    let initiate = Initiate::Expedited { data, len: value.len() as u8 };
                    ServerMsg::InitiateUpload { index, sub, initiate }
                } else {
                    self.state = ServerState::Uploading { toggle: false, pos: 0 };
                    // len <= SDO_BUF_CAPACITY.
                    ServerMsg::InitiateUpload {
                        index,
                        sub,
                        initiate: Initiate::Segmented { size: Some(value.len() as u32) },
                    }
                }
            }
            (ServerState::Uploading { toggle, pos }, ClientMsg::UploadSegment { toggle: t }) => {
                if t != toggle {
                    return Some(self.abort(SdoAbortCode::TOGGLE_BIT));
                }
                let seg = Segment::from_chunk(toggle, self.buf.as_slice().get(pos..).unwrap_or(&[]));
                self.state = if seg.last {
                    ServerState::Idle
                } else {
                    ServerState::Uploading { toggle: !toggle, pos: pos + usize::from(seg.len) }
                };
                ServerMsg::UploadSegment(seg)
            }
            (_, ClientMsg::InitiateDownload { index, sub, initiate }) => {
                self.index = index;
                self.sub = sub;
                match initiate {
                    Initiate::Expedited { data, len } => {
                        self.state = ServerState::Idle;
                        if let Err(code) = od.write(index, sub, &data[..usize::from(len.min(4))]) {
                            return Some(self.abort(code));
                        }
                    }
                    Initiate::Segmented { size } => {
                        if size.is_some_and(|s| s as usize > SDO_BUF_CAPACITY) {
                            return Some(self.abort(SdoAbortCode::OUT_OF_MEMORY));
                        }
                        self.buf.clear();
                        self.state = ServerState::Downloading { toggle: false, size };
                    }
                }
                ServerMsg::DownloadAck { index, sub }
            }
            (ServerState::Downloading { toggle, size }, ClientMsg::DownloadSegment(seg)) => {
                if seg.toggle != toggle {
                    return Some(self.abort(SdoAbortCode::TOGGLE_BIT));
                }
                if self.buf.extend(seg.bytes()).is_err() {
                    return Some(self.abort(SdoAbortCode::OUT_OF_MEMORY));
                }
                if !seg.last {
                    self.state = ServerState::Downloading { toggle: !toggle, size };
                    return Some(ServerMsg::DownloadSegmentAck { toggle });
                }
                if size.is_some_and(|s| s as usize != self.buf.len()) {
                    return Some(self.abort(SdoAbortCode::TYPE_MISMATCH));
                }
                self.state = ServerState::Idle;
                if let Err(code) = od.write(self.index, self.sub, self.buf.as_slice()) {
                    return Some(self.abort(code));
                }
                ServerMsg::DownloadSegmentAck { toggle }
            }
            // A segment with no transfer open, or of the other direction.
            _ => self.abort(SdoAbortCode::UNKNOWN_COMMAND),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn node(n: u8) -> NodeId {
        NodeId::new(n).unwrap()
    }

    fn hex(f: &Frame) -> String {
        let data: String = f.payload().iter().map(|b| format!("{b:02X}")).collect();
        format!("{:03X}#{data}", f.raw_id())
    }

    /// A dictionary holding one object, 0x1008:0.
    struct One(SdoBuf);

    impl ObjectAccess for One {
        fn read(&mut self, index: u16, sub: u8, out: &mut SdoBuf) -> Result<(), SdoAbortCode> {
            if (index, sub) != (0x1008, 0) {
                return Err(SdoAbortCode::OBJECT_DOES_NOT_EXIST);
            }
            out.set(self.0.as_slice()).map_err(|_| SdoAbortCode::OUT_OF_MEMORY)
        }
        fn write(&mut self, index: u16, sub: u8, value: &[u8]) -> Result<(), SdoAbortCode> {
            if (index, sub) != (0x1008, 0) {
                return Err(SdoAbortCode::OBJECT_DOES_NOT_EXIST);
            }
            self.0.set(value).map_err(|_| SdoAbortCode::OUT_OF_MEMORY)
        }
    }

    #[test]
    fn segmented_upload_of_a_device_name_frame_by_frame() {
        let mut od = One(SdoBuf::from_slice(b"tandem").unwrap());
        let mut c = SdoSession::new(node(5));
        let mut s = SdoServer::new(node(5));
        let f = c.start_upload(0x1008, 0, 0, 100).unwrap();
        assert_eq!(hex(&f), "605#4008100000000000");
        let r = s.on_request(f.payload(), &mut od).unwrap();
        assert_eq!(hex(&r), "585#4108100006000000");
        let Some(SdoEvent::Send(f)) = c.on_frame(&r, 1) else { panic!() };
        assert_eq!(hex(&f), "605#6000000000000000");
        let r = s.on_request(f.payload(), &mut od).unwrap();
        assert_eq!(hex(&r), "585#0374616E64656D00");
        assert_eq!(c.on_frame(&r, 2), Some(SdoEvent::Done(Completed::Uploaded { index: 0x1008, sub: 0, len: 6 })));
        assert_eq!(c.value(), b"tandem");
        assert!(!c.is_busy() && !s.is_busy());
    }

    #[test]
    fn segmented_download_frames() {
        let mut od = One(SdoBuf::new());
        let mut c = SdoSession::new(node(1));
        let mut s = SdoServer::new(node(1));
        let mut f = c.start_download(0x1008, 0, b"0123456789", 0, 100).unwrap();
        assert_eq!(hex(&f), "601#210810000A000000");
        let mut seen = vec![];
        loop {
            let r = s.on_request(f.payload(), &mut od).unwrap();
            seen.push(hex(&f));
            seen.push(hex(&r));
            match c.on_frame(&r, 0).unwrap() {
                SdoEvent::Send(next) => f = next,
                SdoEvent::Done(d) => {
                    assert_eq!(d, Completed::Downloaded { index: 0x1008, sub: 0 });
                    break;
                }
                e @ SdoEvent::Failed { .. } => panic!("{e:?}"),
            }
        }
        assert_eq!(
            seen,
            [
                "601#210810000A000000",
                "581#6008100000000000",
                "601#0030313233343536",
                "581#2000000000000000",
                "601#1937383900000000",
                "581#3000000000000000",
            ]
        );
        assert_eq!(od.0.as_slice(), b"0123456789");
    }

    #[test]
    fn expedited_goes_through_the_session_too() {
        let mut od = One(SdoBuf::from_slice(&[1, 2]).unwrap());
        let mut c = SdoSession::new(node(1));
        let mut s = SdoServer::new(node(1));
        let f = c.start_upload(0x1008, 0, 0, 100).unwrap();
        let r = s.on_request(f.payload(), &mut od).unwrap();
        assert_eq!(hex(&r), "581#4B08100001020000");
        assert!(matches!(c.on_frame(&r, 0), Some(SdoEvent::Done(Completed::Uploaded { len: 2, .. }))));
        assert_eq!(c.value(), [1, 2]);
        let f = c.start_download(0x1008, 0, &[9, 8, 7], 0, 100).unwrap();
        assert_eq!(hex(&f), "601#2708100009080700");
        let r = s.on_request(f.payload(), &mut od).unwrap();
        assert_eq!(c.on_frame(&r, 0), Some(SdoEvent::Done(Completed::Downloaded { index: 0x1008, sub: 0 })));
        assert_eq!(od.0.as_slice(), [9, 8, 7]);
    }

    #[test]
    fn abort_timeout_busy_and_too_long() {
        let mut od = One(SdoBuf::new());
        let mut c = SdoSession::new(node(1));
        let mut s = SdoServer::new(node(1));
        let f = c.start_upload(0x2000, 0, 0, 100).unwrap();
        let r = s.on_request(f.payload(), &mut od).unwrap();
        assert_eq!(hex(&r), "581#8000200000000206");
        let Some(SdoEvent::Failed { error, abort: None }) = c.on_frame(&r, 0) else { panic!() };
        assert_eq!(
            error.to_string(),
            "SDO 0x2000:0 aborted by the server: 0x06020000 (object does not exist in the object dictionary)"
        );

        c.start_upload(0x1008, 0, 1_000, 100).unwrap();
        assert!(matches!(
            c.start_upload(0x1000, 0, 1_000, 100),
            Err(SdoTransferError::Busy { busy_index: 0x1008, .. })
        ));
        assert_eq!(c.poll_timeout(1_099), None);
        let Some(SdoEvent::Failed { error, abort: Some(a) }) = c.poll_timeout(1_100) else { panic!() };
        assert_eq!(error, SdoTransferError::Sdo(SdoError::Timeout { index: 0x1008, sub: 0 }));
        assert_eq!(hex(&a), "601#8008100000000405");
        assert_eq!(c.poll_timeout(2_000), None, "reported once");

        let long = [b'x'; SDO_BUF_CAPACITY + 1];
        assert!(matches!(c.start_download(0x1008, 0, &long, 0, 1), Err(SdoTransferError::TooLong { len: 256, .. })));
        c.start_upload(0x1008, 0, 0, 100).unwrap();
        let r = encode_server(
            node(1),
            &ServerMsg::InitiateUpload { index: 0x1008, sub: 0, initiate: Initiate::Segmented { size: Some(300) } },
        );
        let Some(SdoEvent::Failed { error, abort: Some(a) }) = c.on_frame(&r, 0) else { panic!() };
        assert_eq!(error.to_string(), "SDO 0x1008:0: value of 300 bytes exceeds the 255-byte SDO buffer");
        assert_eq!(hex(&a), "601#8008100005000405");
    }

    #[test]
    fn wrong_toggle_aborts_on_both_sides() {
        let mut c = SdoSession::new(node(1));
        c.start_upload(0x1008, 0, 0, 100).unwrap();
        let init = ServerMsg::InitiateUpload { index: 0x1008, sub: 0, initiate: Initiate::Segmented { size: None } };
        assert!(matches!(c.on_frame(&encode_server(node(1), &init), 0), Some(SdoEvent::Send(_))));
        let seg = Segment::from_chunk(true, b"abc");
        let Some(SdoEvent::Failed { error, abort: Some(a) }) =
            c.on_frame(&encode_server(node(1), &ServerMsg::UploadSegment(seg)), 0)
        else {
            panic!()
        };
        assert_eq!(error, SdoTransferError::Toggle { index: 0x1008, sub: 0, expected: 0 });
        assert_eq!(hex(&a), "601#8008100000000305");

        let mut od = One(SdoBuf::from_slice(b"a longer name").unwrap());
        let mut s = SdoServer::new(node(1));
        s.on_request(encode_client(node(1), &ClientMsg::InitiateUpload { index: 0x1008, sub: 0 }).payload(), &mut od);
        let r = s.on_request(encode_client(node(1), &ClientMsg::UploadSegment { toggle: true }).payload(), &mut od);
        assert_eq!(hex(&r.unwrap()), "581#8008100000000305");
        assert!(!s.is_busy());
    }

    #[test]
    fn codec_round_trips_and_ignores_other_frames() {
        let msgs = [
            ClientMsg::InitiateDownload { index: 1, sub: 2, initiate: Initiate::Segmented { size: None } },
            ClientMsg::DownloadSegment(Segment::from_chunk(true, b"")),
            ClientMsg::UploadSegment { toggle: true },
        ];
        for m in msgs {
            assert_eq!(decode_client(encode_client(node(3), &m).payload()), Ok(m));
        }
        let empty = Segment::from_chunk(false, b"");
        assert_eq!(empty, Segment { toggle: false, data: [0; 7], len: 0, last: true });
        assert_eq!(hex(&encode_server(node(3), &ServerMsg::UploadSegment(empty))), "583#0F00000000000000");

        let mut c = SdoSession::new(node(1));
        assert_eq!(c.on_frame(&encode_server(node(1), &ServerMsg::DownloadAck { index: 1, sub: 0 }), 0), None);
        c.start_upload(0x1008, 0, 0, 100).unwrap();
        let other = ServerMsg::InitiateUpload {
            index: 0x1009,
            sub: 0,
            initiate: Initiate::Expedited { data: [1, 0, 0, 0], len: 1 },
        };
        assert_eq!(c.on_frame(&encode_server(node(1), &other), 0), None, "other object");
        assert_eq!(c.on_frame(&encode_server(node(2), &other), 0), None, "other node");
        assert_eq!(c.cancel(SdoAbortCode::GENERAL).map(|f| hex(&f)), Some("601#8008100000000008".to_string()));
    }
}
