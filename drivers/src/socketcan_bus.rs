//! SocketCAN backend: a CAN_RAW socket behind the [`CanBus`] trait.
//!
//! ```text
//! struct can_frame (16 bytes): can_id u32 (EFF 0x80000000 | RTR 0x40000000 | ERR 0x20000000 | id)
//!                              len u8, pad, res0, len8_dlc, data[8]
//! error frame: can_id = ERR_FLAG | class bits (0x040 bus-off, 0x004 controller, ...), len 8,
//!              data[1] controller state, data[6]/[7] TX/RX error counters
//! ```
//!
//! The socket is opened non-blocking with kernel ID filters, optional error frames and
//! SO_TIMESTAMPNS receive timestamps and SO_RXQ_OVFL drop counts; [`CanBus::recv`] waits with ppoll(2) up to an absolute
//! CLOCK_MONOTONIC deadline, with nanosecond resolution.
//!
//! What the bus does on start/stop/error: a frame sent while the interface is down fails with
//! ENETDOWN, reported as [`BusError::BusOff`]; when the controller's queue is full (no ACK, bus
//! saturated, bus-off) the kernel answers ENOBUFS at once, reported as
//! [`BusError::TxQueueFull`] with the dropped frame. Controller problems (error passive,
//! bus-off, restarted) arrive, when asked for, as error frames: they come back from `recv` as
//! ordinary [`Frame`]s with [`ERR_FLAG`](crate::frame::ERR_FLAG) set, not as `Err`, so the
//! supervisor sees them in order with the data frames.

use std::io;
use std::os::fd::AsFd;
use std::time::Duration;

use nix::errno::Errno;
use nix::poll::{PollFd, PollFlags, ppoll};
use nix::sys::time::TimeSpec;
use socketcan::{CanFilter, CanFrame, CanSocket, EmbeddedFrame, Socket, SocketOptions};

use crate::bus::{BusError, CanBus, IdFilter, Received};
use crate::clock::monotonic_now_ns;
use crate::frame::Frame;
use crate::ifname::IfName;

/// All error classes (Linux `CAN_ERR_MASK`).
const ERR_MASK_ALL: u32 = 0x1FFF_FFFF;

/// A CAN_RAW socket bound to one interface.
#[derive(Debug)]
pub struct SocketCanBus {
    sock: CanSocket,
    iface: IfName,
    /// recvmsg's control buffer (timestamp and drop count), allocated once at open.
    cmsg: Vec<u8>,
    /// The kernel's count of frames dropped from this socket's receive queue, as of the last
    /// frame read (SO_RXQ_OVFL).
    rx_dropped: u64,
}

impl SocketCanBus {
    /// Open `iface` with kernel acceptance `filters` (empty = everything) and, if
    /// `error_frames`, all error classes reported as error frames.
    pub fn open(iface: &str, filters: &[IdFilter], error_frames: bool) -> Result<SocketCanBus, BusError> {
        let name = IfName::new(iface);
        let err = |e: io::Error| error_from_io(name, &e, None);
        let sock = CanSocket::open(iface).map_err(err).map_err(kernel_first)?;
        if !filters.is_empty() {
            let kernel: Vec<CanFilter> = filters.iter().map(|f| CanFilter::new(f.id, f.mask)).collect();
            sock.set_filters(&kernel).map_err(err)?;
        }
        if error_frames {
            sock.set_error_filter(ERR_MASK_ALL).map_err(err)?;
        }
        sock.set_recv_timestamp(true).map_err(err)?;
        sock.set_nonblocking(true).map_err(err)?;
        enlarge_receive_buffer(&sock);
        {
            use nix::sys::socket::{setsockopt, sockopt};
            setsockopt(&sock.as_fd(), sockopt::RxqOvfl, &1).map_err(|e| error_from_errno(name, e as i32, None))?;
        }
        let cmsg = nix::cmsg_space!(nix::sys::time::TimeSpec, u32);
        Ok(SocketCanBus { sock, iface: name, cmsg, rx_dropped: 0 })
    }

    pub fn iface(&self) -> &str {
        self.iface.as_str()
    }

    /// One non-blocking read: `Ok(None)` when the queue is empty.
    ///
    /// recvmsg(2) by hand rather than socketcan's `read_frame_with_timestamps`, which reads
    /// only the timestamp cmsg: SO_RXQ_OVFL's count of frames the kernel dropped from this
    /// socket's full queue comes in the same control buffer, and nothing else tells the daemon
    /// that frames were lost before it read them. The control buffer was allocated at open.
    fn try_read(&mut self) -> Result<Option<Received>, BusError> {
        use std::io::IoSliceMut;

        use nix::sys::socket::{ControlMessageOwned, MsgFlags, recvmsg};
        loop {
            let mut buf = [0u8; CAN_MTU];
            let (bytes, timestamp_ns) = {
                let mut iov = [IoSliceMut::new(&mut buf)];
                let fd = std::os::fd::AsRawFd::as_raw_fd(&self.sock);
                match recvmsg::<()>(fd, &mut iov, Some(&mut self.cmsg), MsgFlags::MSG_TRUNC) {
                    Ok(msg) => {
                        let mut ts = None;
                        // Err: the control buffer was truncated (MSG_CTRUNC); the frame is
                        // still good, only without its timestamp.
                        if let Ok(cmsgs) = msg.cmsgs() {
                            for c in cmsgs {
                                match c {
                                    ControlMessageOwned::ScmTimestampns(t) => ts = timespec_ns(t),
                                    ControlMessageOwned::RxqOvfl(n) => self.rx_dropped = u64::from(n),
                                    _ => {}
                                }
                            }
                        }
                        (msg.bytes, ts)
                    }
                    Err(Errno::EAGAIN) => return Ok(None),
                    Err(Errno::EINTR) => continue,
                    Err(e) => return Err(error_from_errno(self.iface, e as i32, None)),
                }
            };
            // A datagram that is not one classic frame (cannot happen on a non-FD socket): it
            // is consumed, skip it.
            if bytes != CAN_MTU {
                continue;
            }
            return Ok(Some(Received { frame: frame_from_bytes(&buf), timestamp_ns }));
        }
    }
}

/// sizeof(struct can_frame).
const CAN_MTU: usize = 16;

/// A `struct can_frame` as the kernel gives it (native-endian can_id, len, 3 pad bytes, data)
/// as our frame; error frames keep ERR_FLAG and their 8 data bytes, remote frames their DLC.
fn frame_from_bytes(buf: &[u8; CAN_MTU]) -> Frame {
    let id = u32::from_ne_bytes([buf[0], buf[1], buf[2], buf[3]]);
    let len = buf[4].min(8);
    if id & crate::frame::RTR_FLAG != 0 {
        let mut f = Frame::from_raw(id, &[]).unwrap_or(Frame { id, len: 0, data: [0; 8] });
        f.len = len;
        return f;
    }
    Frame::from_raw(id, &buf[8..8 + usize::from(len)]).unwrap_or(Frame { id, len: 0, data: [0; 8] })
}

fn timespec_ns(t: TimeSpec) -> Option<u64> {
    let s = u64::try_from(t.tv_sec()).ok()?;
    let ns = u64::try_from(t.tv_nsec()).ok()?;
    s.checked_mul(1_000_000_000)?.checked_add(ns)
}

impl CanBus for SocketCanBus {
    fn send(&mut self, frame: &Frame) -> Result<(), BusError> {
        let cf = to_socketcan(frame);
        loop {
            match self.sock.write_frame(&cf) {
                Ok(()) => return Ok(()),
                Err(e) if e.kind() == io::ErrorKind::Interrupted => continue,
                Err(e) => return Err(error_from_io(self.iface, &e, Some(*frame))),
            }
        }
    }

    fn recv(&mut self, deadline_ns: u64) -> Result<Option<Received>, BusError> {
        loop {
            if let Some(r) = self.try_read()? {
                return Ok(Some(r));
            }
            let now = monotonic_now_ns();
            if now >= deadline_ns {
                return Ok(None);
            }
            let wait = TimeSpec::from_duration(Duration::from_nanos(deadline_ns - now));
            let mut fds = [PollFd::new(self.sock.as_fd(), PollFlags::POLLIN)];
            match ppoll(&mut fds, Some(wait), None) {
                Ok(_) | Err(Errno::EINTR) => continue,
                Err(e) => return Err(error_from_errno(self.iface, e as i32, None)),
            }
        }
    }

    fn rx_dropped(&self) -> u64 {
        self.rx_dropped
    }
}

/// Frames the kernel queues for this socket while the control thread does not read (a stall):
/// the default buffer (net.core.rmem_default, about 200 KiB) holds a few hundred CAN frames, so
/// a stall of a few hundred ms on a busy bus overflowed it and the kernel dropped frames
/// uncounted (seen in the vcan tier's loaded VM). Ask for RECEIVE_BUFFER_BYTES: forced past
/// net.core.rmem_max where permitted (CAP_NET_ADMIN), else as much as rmem_max allows. Best
/// effort: a refusal leaves the default.
const RECEIVE_BUFFER_BYTES: usize = 8 << 20;

fn enlarge_receive_buffer(sock: &CanSocket) {
    use nix::sys::socket::{setsockopt, sockopt};
    if setsockopt(&sock.as_fd(), sockopt::RcvBufForce, &RECEIVE_BUFFER_BYTES).is_err() {
        let _ = setsockopt(&sock.as_fd(), sockopt::RcvBuf, &RECEIVE_BUFFER_BYTES);
    }
}

/// Our frame as a kernel frame.
pub(crate) fn to_socketcan(f: &Frame) -> CanFrame {
    let mut raw = socketcan::frame::can_frame_default();
    raw.can_id = f.id;
    raw.can_dlc = f.len.min(8);
    raw.data = f.data;
    CanFrame::from(raw)
}

/// A kernel frame as ours; error frames keep ERR_FLAG and their 8 data bytes.
pub(crate) fn from_socketcan(cf: &CanFrame) -> Frame {
    let id = socketcan::Frame::id_word(cf);
    let mut f = Frame::from_raw(id, cf.data()).unwrap_or(Frame { id, len: 0, data: [0; 8] });
    if cf.is_remote_frame() {
        // A remote frame carries a DLC but no data; dlc() <= 8 for classic frames.
        f.len = cf.dlc().min(8) as u8;
    }
    f
}

fn error_from_io(iface: IfName, e: &io::Error, frame: Option<Frame>) -> BusError {
    error_from_errno(iface, e.raw_os_error().unwrap_or(0), frame)
}

/// Map an OS error (errno; `frame` is the one a failed send tried) to the bus error the daemon
/// reacts to. Allocation-free: this runs on the control thread. Public so that test doubles of a
/// failing SocketCAN bus give exactly what this backend gives.
pub fn error_from_errno(iface: IfName, errno: i32, frame: Option<Frame>) -> BusError {
    match (errno, frame) {
        (libc::EAFNOSUPPORT, _) => BusError::NoKernelSupport,
        (libc::ENODEV, _) => BusError::NoSuchInterface(iface),
        (libc::ENOBUFS | libc::EAGAIN, Some(f)) => BusError::TxQueueFull(f),
        (libc::ENETDOWN, _) => BusError::BusOff,
        (errno, _) => BusError::Io { iface, errno },
    }
}

/// `CanSocket::open` looks the interface name up before it makes the CAN socket, so a kernel
/// without SocketCAN reports every interface as missing. Say what is really wrong.
fn kernel_first(e: BusError) -> BusError {
    use nix::sys::socket::{AddressFamily, SockFlag, SockProtocol, SockType, socket};
    match e {
        BusError::NoSuchInterface(_)
            if socket(AddressFamily::Can, SockType::Raw, SockFlag::SOCK_CLOEXEC, SockProtocol::CanRaw).err()
                == Some(nix::errno::Errno::EAFNOSUPPORT) =>
        {
            BusError::NoKernelSupport
        }
        e => e,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::{EFF_FLAG, ERR_FLAG, RTR_FLAG};

    /// What this kernel's SocketCAN offers, asked the way `CanSocket::open` asks it:
    /// socket(PF_CAN, SOCK_RAW, CAN_RAW), which also loads the modules where it may. The answer
    /// decides the one error each `open` below must give.
    #[derive(Debug, Clone, Copy, PartialEq)]
    enum CanRaw {
        /// EAFNOSUPPORT: no AF_CAN here (a kernel without CONFIG_CAN, as on the machine this
        /// was written on, or before Linux 4.10 in a network namespace other than the first).
        NoAfCan,
        /// EPROTONOSUPPORT: AF_CAN but no CAN_RAW protocol (`can` without `can-raw`).
        NoRawProtocol,
        /// The socket opens: AF_CAN with CAN_RAW.
        Present,
    }

    fn kernel_can_raw() -> CanRaw {
        use nix::sys::socket::{AddressFamily, SockFlag, SockProtocol, SockType, socket};
        match socket(AddressFamily::Can, SockType::Raw, SockFlag::SOCK_CLOEXEC, SockProtocol::CanRaw) {
            Ok(_) => CanRaw::Present,
            Err(Errno::EAFNOSUPPORT) => CanRaw::NoAfCan,
            Err(Errno::EPROTONOSUPPORT) => CanRaw::NoRawProtocol,
            Err(e) => panic!("socket(PF_CAN, SOCK_RAW, CAN_RAW): {e}, which no kernel case here expects"),
        }
    }

    /// `open` first looks the name up (if_nametoindex: ENODEV for a name that does not exist),
    /// then makes the socket (the kernel probe above: net/can/af_can.c, can_create, answers
    /// EPROTONOSUPPORT when no CAN_RAW module loads), then binds it, which the kernel refuses
    /// with ENODEV for a device that is not ARPHRD_CAN (net/can/raw.c, raw_bind). So each kernel
    /// gives exactly one error per interface:
    ///
    /// | kernel                 | `vcan0` absent                 | `vcan0` present    | `lo`                  |
    /// |------------------------|--------------------------------|--------------------|-----------------------|
    /// | no AF_CAN              | NoKernelSupport (kernel_first) | (cannot exist)     | NoKernelSupport       |
    /// | AF_CAN without CAN_RAW | NoSuchInterface                | Io EPROTONOSUPPORT | Io EPROTONOSUPPORT    |
    /// | AF_CAN with CAN_RAW    | NoSuchInterface                | opens              | NoSuchInterface("lo") |
    #[test]
    fn open_gives_the_one_error_the_kernels_af_can_and_can_raw_support_implies() {
        let kernel = kernel_can_raw();
        let vcan0_exists = std::path::Path::new("/sys/class/net/vcan0").exists();
        let no_raw = |iface: &str| BusError::Io { iface: iface.into(), errno: libc::EPROTONOSUPPORT };
        eprintln!("kernel: {kernel:?}, vcan0 exists: {vcan0_exists}");

        let vcan0 = SocketCanBus::open("vcan0", &[IdFilter::exact(0x181)], true).map(|b| b.iface().to_string());
        let expected = match (kernel, vcan0_exists) {
            // A kernel without SocketCAN is named as such, not as a missing interface.
            (CanRaw::NoAfCan, _) => Err(BusError::NoKernelSupport),
            (CanRaw::NoRawProtocol, true) => Err(no_raw("vcan0")),
            (CanRaw::NoRawProtocol | CanRaw::Present, false) => Err(BusError::NoSuchInterface("vcan0".into())),
            (CanRaw::Present, true) => Ok("vcan0".to_string()),
        };
        assert_eq!(vcan0, expected);
        if let Err(e) = &vcan0 {
            let msg = e.to_string();
            assert!(!msg.is_empty() && !msg.contains('\n'), "{msg}");
        }

        // `lo` always exists and is never a CAN device, so it never opens.
        let lo = SocketCanBus::open("lo", &[], false).map(|b| b.iface().to_string());
        let expected = match kernel {
            CanRaw::NoAfCan => BusError::NoKernelSupport,
            CanRaw::NoRawProtocol => no_raw("lo"),
            CanRaw::Present => BusError::NoSuchInterface("lo".into()),
        };
        assert_eq!(lo, Err(expected));
    }

    #[test]
    fn errno_mapping() {
        let f = Frame::new(0x201, &[1]).unwrap();
        let can0 = IfName::new("can0");
        assert_eq!(error_from_errno(can0, 97, None), BusError::NoKernelSupport);
        assert_eq!(error_from_errno(can0, 19, None), BusError::NoSuchInterface("can0".into()));
        assert_eq!(error_from_errno(can0, 105, Some(f)), BusError::TxQueueFull(f));
        assert_eq!(error_from_errno(can0, 100, Some(f)), BusError::BusOff);
        assert_eq!(error_from_errno(can0, 1, None), BusError::Io { iface: can0, errno: 1 });
        let e = io::Error::from_raw_os_error(libc::EIO);
        assert_eq!(error_from_io(can0, &e, None), BusError::Io { iface: can0, errno: libc::EIO });
    }

    #[test]
    fn an_io_error_reads_as_before() {
        let e = BusError::Io { iface: "can0".into(), errno: libc::EIO };
        let os = io::Error::from_raw_os_error(libc::EIO);
        assert_eq!(e.to_string(), format!("CAN I/O error on 'can0': {os} (errno 5)"));
        assert_eq!(BusError::NoSuchInterface("vcan0".into()).to_string(), "CAN interface 'vcan0' does not exist");
    }

    /// `struct can_frame` bytes as the kernel lays them out.
    fn kernel_bytes(id: u32, len: u8, data: &[u8]) -> [u8; CAN_MTU] {
        let mut b = [0u8; CAN_MTU];
        b[..4].copy_from_slice(&id.to_ne_bytes());
        b[4] = len;
        b[8..8 + data.len()].copy_from_slice(data);
        b
    }

    #[test]
    fn kernel_frame_bytes_read_as_the_socketcan_crate_reads_them() {
        for f in [
            Frame::new(0x181, &[1, 2, 3, 4, 5, 6, 7, 8]).unwrap(),
            Frame::new(0x080, &[]).unwrap(),
            Frame::new(0x701, &[5]).unwrap(),
            Frame::from_raw(EFF_FLAG | 0x1234_5678, &[9]).unwrap(),
            Frame::from_raw(ERR_FLAG | 0x040, &[0, 0x20, 0, 0, 0, 0, 0x80, 0x10]).unwrap(),
        ] {
            let bytes = kernel_bytes(f.id, f.len, f.payload());
            assert_eq!(frame_from_bytes(&bytes), f, "{f:?}");
            assert_eq!(frame_from_bytes(&bytes), from_socketcan(&to_socketcan(&f)));
        }
        // A remote frame keeps its DLC and carries no data, whatever the buffer holds.
        let rtr = frame_from_bytes(&kernel_bytes(RTR_FLAG | 0x2C, 8, &[0xAA; 8]));
        assert_eq!((rtr.id, rtr.len, rtr.data), (RTR_FLAG | 0x2C, 8, [0; 8]));
        // A length past 8 is cut to 8, as the kernel never sends on a classic socket.
        assert_eq!(frame_from_bytes(&kernel_bytes(0x181, 15, &[1; 8])).len, 8);
    }

    #[test]
    fn kernel_timestamps_convert_to_ns() {
        assert_eq!(timespec_ns(TimeSpec::new(1_700_000_000, 123_456_789)), Some(1_700_000_000_123_456_789));
        assert_eq!(timespec_ns(TimeSpec::new(-1, 0)), None);
    }

    #[test]
    fn frames_convert_both_ways() {
        for f in [
            Frame::new(0x181, &[1, 2, 3, 4, 5, 6, 7, 8]).unwrap(),
            Frame::new(0x080, &[]).unwrap(),
            Frame::from_raw(EFF_FLAG | 0x1234_5678, &[9]).unwrap(),
            Frame::from_raw(ERR_FLAG | 0x040, &[0, 0x20, 0, 0, 0, 0, 0x80, 0x10]).unwrap(),
        ] {
            assert_eq!(from_socketcan(&to_socketcan(&f)), f, "{f:?}");
        }
        let mut rtr = Frame::from_raw(RTR_FLAG | 0x2C, &[]).unwrap();
        rtr.len = 8;
        assert_eq!(from_socketcan(&to_socketcan(&rtr)), rtr);
    }
}
