//! Property tests for segmented SDO: any value up to the buffer capacity goes client -> server
//! and back unchanged through the frame-by-frame exchange, a flipped toggle bit at any segment
//! is caught with abort 0x05030000, and the segmented decoders never panic.

#![allow(clippy::unwrap_used)] // a panic in a test is a failing test

use proptest::prelude::*;
use tandem_drivers::NodeId;
use tandem_drivers::cia301::SdoAbortCode;
use tandem_drivers::frame::Frame;
use tandem_drivers::sdo::{
    ClientMsg, Completed, ObjectAccess, SDO_BUF_CAPACITY, SdoBuf, SdoEvent, SdoServer, SdoSession, SdoTransferError,
    ServerMsg, decode_client, decode_server, encode_client, encode_server,
};

const INDEX: u16 = 0x1008;

/// One object, 0x1008:0, holding whatever was last written.
struct Od(SdoBuf);

impl ObjectAccess for Od {
    fn read(&mut self, index: u16, sub: u8, out: &mut SdoBuf) -> Result<(), SdoAbortCode> {
        if (index, sub) != (INDEX, 0) {
            return Err(SdoAbortCode::OBJECT_DOES_NOT_EXIST);
        }
        out.set(self.0.as_slice()).map_err(|_| SdoAbortCode::OUT_OF_MEMORY)
    }
    fn write(&mut self, index: u16, sub: u8, value: &[u8]) -> Result<(), SdoAbortCode> {
        if (index, sub) != (INDEX, 0) {
            return Err(SdoAbortCode::OBJECT_DOES_NOT_EXIST);
        }
        self.0.set(value).map_err(|_| SdoAbortCode::OUT_OF_MEMORY)
    }
}

fn node() -> NodeId {
    NodeId::new(9).unwrap()
}

/// Run a transfer to its end; `tamper` may rewrite each server answer (by its position).
fn run(
    c: &mut SdoSession,
    s: &mut SdoServer,
    od: &mut Od,
    first: Frame,
    mut tamper: impl FnMut(usize, Frame) -> Frame,
) -> (Result<Completed, SdoTransferError>, Option<Frame>, usize) {
    let mut f = first;
    for step in 0.. {
        let r = tamper(step, s.on_request(f.payload(), od).unwrap());
        match c.on_frame(&r, step as u64).unwrap() {
            SdoEvent::Send(next) => f = next,
            SdoEvent::Done(d) => return (Ok(d), None, step),
            SdoEvent::Failed { error, abort } => return (Err(error), abort, step),
        }
    }
    unreachable!()
}

proptest! {
    #[test]
    fn any_value_up_to_capacity_round_trips(value in prop::collection::vec(any::<u8>(), 0..=SDO_BUF_CAPACITY)) {
        let mut od = Od(SdoBuf::new());
        let mut c = SdoSession::new(node());
        let mut s = SdoServer::new(node());

        let first = c.start_download(INDEX, 0, &value, 0, 1_000).unwrap();
        let (done, _, steps) = run(&mut c, &mut s, &mut od, first, |_, f| f);
        prop_assert_eq!(done, Ok(Completed::Downloaded { index: INDEX, sub: 0 }));
        prop_assert_eq!(od.0.as_slice(), &value[..]);
        let expected_steps = if (1..=4).contains(&value.len()) { 0 } else { value.len().div_ceil(7).max(1) };
        prop_assert_eq!(steps, expected_steps);

        let first = c.start_upload(INDEX, 0, 0, 1_000).unwrap();
        let (done, _, _) = run(&mut c, &mut s, &mut od, first, |_, f| f);
        prop_assert_eq!(done, Ok(Completed::Uploaded { index: INDEX, sub: 0, len: value.len() }));
        prop_assert_eq!(c.value(), &value[..]);
        prop_assert!(!c.is_busy() && !s.is_busy());
    }

    /// The server's answer number `at` (1 = first segment) gets its toggle bit flipped.
    #[test]
    fn a_flipped_upload_toggle_is_caught(len in 5usize..=SDO_BUF_CAPACITY, at in 1usize..40) {
        let at = at.min(len.div_ceil(7));
        let mut od = Od(SdoBuf::from_slice(&vec![0x5A; len]).unwrap());
        let mut c = SdoSession::new(node());
        let mut s = SdoServer::new(node());
        let first = c.start_upload(INDEX, 0, 0, 1_000).unwrap();
        let (done, abort, step) = run(&mut c, &mut s, &mut od, first, |i, f| {
            if i == at {
                let mut p = [0u8; 8];
                p.copy_from_slice(f.payload());
                p[0] ^= 0x10;
                Frame::new(f.standard_id().unwrap(), &p).unwrap()
            } else {
                f
            }
        });
        prop_assert_eq!(step, at);
        prop_assert!(matches!(done, Err(SdoTransferError::Toggle { index: INDEX, sub: 0, .. })), "{done:?}");
        let abort = decode_client(abort.unwrap().payload()).unwrap();
        prop_assert_eq!(abort, ClientMsg::Abort { index: INDEX, sub: 0, code: SdoAbortCode::TOGGLE_BIT });
    }

    /// The client's segment number `at` reaches the server with its toggle bit flipped.
    #[test]
    fn a_flipped_download_toggle_is_caught(len in 5usize..=SDO_BUF_CAPACITY, at in 1usize..40) {
        let at = at.min(len.div_ceil(7));
        let value = vec![0xA5; len];
        let mut od = Od(SdoBuf::new());
        let mut c = SdoSession::new(node());
        let mut s = SdoServer::new(node());
        let mut f = c.start_download(INDEX, 0, &value, 0, 1_000).unwrap();
        for i in 0.. {
            let mut p = [0u8; 8];
            p.copy_from_slice(f.payload());
            if i == at {
                p[0] ^= 0x10;
            }
            let r = s.on_request(&p, &mut od).unwrap();
            if i == at {
                let m = decode_server(r.payload()).unwrap();
                prop_assert_eq!(m, ServerMsg::Abort { index: INDEX, sub: 0, code: SdoAbortCode::TOGGLE_BIT });
                let ended = c.on_frame(&r, 0);
                prop_assert!(matches!(ended, Some(SdoEvent::Failed { abort: None, .. })), "{ended:?}");
                break;
            }
            let Some(SdoEvent::Send(next)) = c.on_frame(&r, 0) else { panic!("ended before segment {at}") };
            f = next;
        }
        prop_assert!(od.0.is_empty(), "nothing written");
    }

    #[test]
    fn segmented_codecs_never_panic_and_round_trip(p in prop::collection::vec(any::<u8>(), 0..=8)) {
        if let Ok(m) = decode_client(&p) {
            prop_assert_eq!(decode_client(encode_client(node(), &m).payload()), Ok(m));
        }
        if let Ok(m) = decode_server(&p) {
            prop_assert_eq!(decode_server(encode_server(node(), &m).payload()), Ok(m));
        }
        let mut c = SdoSession::new(node());
        c.start_upload(INDEX, 0, 0, 10).unwrap();
        if let Ok(f) = Frame::new(0x589, &p) {
            let _ = c.on_frame(&f, 0);
        }
        let mut od = Od(SdoBuf::new());
        let _ = SdoServer::new(node()).on_request(&p, &mut od);
    }
}
