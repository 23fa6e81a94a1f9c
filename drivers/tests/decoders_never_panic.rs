//! Property tests: every decoder gives a value or a typed error for any payload, codecs
//! round-trip, and the drive state machine leaves Fault only on a rising edge of bit 7.

#![allow(clippy::unwrap_used)] // a panic in a test is a failing test

use proptest::prelude::*;
use tandem_drivers::cia301::{self, Emcy, NmtCommand, NmtState, SdoAbortCode, SdoRequest, SdoResponse, classify};
use tandem_drivers::cia402::{Controlword, DriveRpdo, DriveStateMachine, DriveTpdo, State402, Statusword};
use tandem_drivers::cia406::{self, EncoderTpdo};
use tandem_drivers::{EncoderCounts, Frame, NodeId, PerMille};

fn payload() -> impl Strategy<Value = Vec<u8>> {
    prop::collection::vec(any::<u8>(), 0..=8)
}

fn node() -> impl Strategy<Value = NodeId> {
    (1u8..=127).prop_map(|n| NodeId::new(n).unwrap())
}

fn nmt_command() -> impl Strategy<Value = NmtCommand> {
    prop_oneof![
        Just(NmtCommand::Start),
        Just(NmtCommand::Stop),
        Just(NmtCommand::EnterPreOperational),
        Just(NmtCommand::ResetNode),
        Just(NmtCommand::ResetCommunication),
    ]
}

fn nmt_state() -> impl Strategy<Value = NmtState> {
    prop_oneof![
        Just(NmtState::BootUp),
        Just(NmtState::Stopped),
        Just(NmtState::Operational),
        Just(NmtState::PreOperational),
    ]
}

/// Expedited data with the bytes past `len` zero, as the codecs normalise them.
fn expedited() -> impl Strategy<Value = ([u8; 4], u8)> {
    (any::<[u8; 4]>(), 1u8..=4).prop_map(|(mut d, len)| {
        for b in d.iter_mut().skip(usize::from(len)) {
            *b = 0;
        }
        (d, len)
    })
}

fn sdo_request() -> impl Strategy<Value = SdoRequest> {
    prop_oneof![
        (any::<u16>(), any::<u8>(), expedited())
            .prop_map(|(index, sub, (data, len))| { SdoRequest::Download { index, sub, data, len } }),
        (any::<u16>(), any::<u8>()).prop_map(|(index, sub)| SdoRequest::Upload { index, sub }),
        (any::<u16>(), any::<u8>(), any::<u32>()).prop_map(|(index, sub, c)| SdoRequest::Abort {
            index,
            sub,
            code: SdoAbortCode(c)
        }),
    ]
}

fn sdo_response() -> impl Strategy<Value = SdoResponse> {
    prop_oneof![
        (any::<u16>(), any::<u8>()).prop_map(|(index, sub)| SdoResponse::DownloadAck { index, sub }),
        (any::<u16>(), any::<u8>(), expedited())
            .prop_map(|(index, sub, (data, len))| { SdoResponse::Upload { index, sub, data, len } }),
        (any::<u16>(), any::<u8>(), any::<u32>()).prop_map(|(index, sub, c)| SdoResponse::Abort {
            index,
            sub,
            code: SdoAbortCode(c)
        }),
    ]
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(2000))]

    #[test]
    fn decoders_never_panic(p in payload()) {
        let _ = cia301::decode_nmt(&p);
        let _ = cia301::decode_heartbeat(&p);
        let _ = cia301::decode_sync(&p);
        let _ = cia301::decode_emcy(&p);
        let _ = cia301::decode_sdo_request(&p);
        let _ = cia301::decode_sdo_response(&p);
        let _ = DriveRpdo::decode(&p);
        let _ = DriveTpdo::decode(&p);
        let _ = EncoderTpdo::decode(&p);
        if let Ok(r) = cia301::decode_sdo_response(&p) {
            let _ = r.value_u32();
            let _ = r.value_i32();
            let _ = r.index_sub();
        }
        if let Ok(e) = cia301::decode_emcy(&p) {
            prop_assert!(!cia301::emcy_code_text(e.code).is_empty());
        }
    }

    #[test]
    fn word_decoders_never_panic(w in any::<u16>()) {
        if let Ok(s) = Statusword(w).state() {
            prop_assert!(!s.name().is_empty());
        }
        let _ = classify(w);
        let _ = Controlword(w).command();
    }

    #[test]
    fn frame_from_raw_never_panics(id in any::<u32>(), data in prop::collection::vec(any::<u8>(), 0..=16)) {
        match Frame::from_raw(id, &data) {
            Ok(f) => {
                prop_assert_eq!(f.payload(), &data[..]);
                let _ = (f.raw_id(), f.standard_id(), f.bit_length(true), format!("{f:?}"));
            }
            Err(_) => prop_assert!(data.len() > 8),
        }
    }

    #[test]
    fn nmt_round_trip(cmd in nmt_command(), n in prop::option::of(node())) {
        let f = cia301::encode_nmt(cmd, n);
        prop_assert_eq!(classify(f.standard_id().unwrap()), cia301::CobKind::Nmt);
        prop_assert_eq!(cia301::decode_nmt(f.payload()), Ok((cmd, n.map_or(0, NodeId::get))));
    }

    #[test]
    fn heartbeat_round_trip(n in node(), s in nmt_state()) {
        let f = cia301::encode_heartbeat(n, s);
        prop_assert_eq!(classify(f.standard_id().unwrap()), cia301::CobKind::Heartbeat(n.get()));
        prop_assert_eq!(cia301::decode_heartbeat(f.payload()), Ok(s));
    }

    #[test]
    fn sync_round_trip(c in prop::option::of(any::<u8>())) {
        prop_assert_eq!(cia301::decode_sync(cia301::encode_sync(c).payload()), Ok(c));
    }

    #[test]
    fn emcy_round_trip(n in node(), code in any::<u16>(), register in any::<u8>(), vendor in any::<[u8; 5]>()) {
        let e = Emcy { code, register, vendor };
        let f = cia301::encode_emcy(n, &e);
        prop_assert_eq!(classify(f.standard_id().unwrap()), cia301::CobKind::Emcy(n.get()));
        prop_assert_eq!(cia301::decode_emcy(f.payload()), Ok(e));
    }

    #[test]
    fn sdo_round_trip(n in node(), req in sdo_request(), resp in sdo_response()) {
        let f = cia301::encode_sdo_request(n, &req);
        prop_assert_eq!(f.len, 8);
        prop_assert_eq!(classify(f.standard_id().unwrap()), cia301::CobKind::SdoRx(n.get()));
        prop_assert_eq!(cia301::decode_sdo_request(f.payload()), Ok(req));
        let f = cia301::encode_sdo_response(n, &resp);
        prop_assert_eq!(f.len, 8);
        prop_assert_eq!(classify(f.standard_id().unwrap()), cia301::CobKind::SdoTx(n.get()));
        prop_assert_eq!(cia301::decode_sdo_response(f.payload()), Ok(resp));
    }

    #[test]
    fn sdo_typed_downloads_round_trip(v in any::<i32>()) {
        let node = NodeId::new(1).unwrap();
        let f = cia301::encode_sdo_request(node, &SdoRequest::download_i32(0x6064, 0, v));
        let SdoRequest::Download { data, len, .. } = cia301::decode_sdo_request(f.payload()).unwrap() else {
            return Err(TestCaseError::fail("not a download"));
        };
        prop_assert_eq!(len, 4);
        prop_assert_eq!(i32::from_le_bytes(data), v);
        let resp = SdoResponse::Upload { index: 0x6064, sub: 0, data: (v as i16).to_le_bytes().into_iter().chain([0, 0]).collect::<Vec<_>>().try_into().unwrap(), len: 2 };
        prop_assert_eq!(resp.value_i32(), i32::from(v as i16));
    }

    #[test]
    fn pdo_round_trip(n in node(), cw in any::<u16>(), t in any::<i16>(), sw in any::<u16>(), p in any::<i32>(), q in any::<i16>(), enc in any::<u32>()) {
        let r = DriveRpdo { controlword: cw, target_torque: PerMille(t) };
        let f = r.encode(n);
        prop_assert_eq!(classify(f.standard_id().unwrap()), cia301::CobKind::Rpdo { n: 1, node: n.get() });
        prop_assert_eq!(DriveRpdo::decode(f.payload()), Ok(r));
        let tp = DriveTpdo { statusword: sw, position: EncoderCounts(p), torque: PerMille(q) };
        let f = tp.encode(n);
        prop_assert_eq!(classify(f.standard_id().unwrap()), cia301::CobKind::Tpdo { n: 1, node: n.get() });
        prop_assert_eq!(DriveTpdo::decode(f.payload()), Ok(tp));
        let e = EncoderTpdo { position: enc };
        let f = e.encode(n);
        prop_assert_eq!(classify(f.standard_id().unwrap()), cia301::CobKind::Tpdo { n: 2, node: n.get() });
        prop_assert_eq!(EncoderTpdo::decode(f.payload()), Ok(e));
    }

    #[test]
    fn encoder_angles_round_trip(cpr in 1u32..=u32::MAX, p in any::<u32>(), rad in any::<f64>()) {
        let a = cia406::counts_to_rad(p, cpr);
        prop_assert!((-std::f64::consts::PI..std::f64::consts::PI).contains(&a) || cpr == 1 && a == 0.0);
        if cpr <= 1 << 24 {
            prop_assert_eq!(cia406::rad_to_counts(a, cpr), p % cpr);
        }
        prop_assert!(cia406::rad_to_counts(rad, cpr) < cpr);
    }

    #[test]
    fn per_mille_round_trip(v in any::<i16>()) {
        prop_assert_eq!(PerMille::from_ratio(PerMille(v).ratio()), PerMille(v));
    }

    #[test]
    fn drive_state_machine_leaves_fault_only_on_a_rising_edge(
        ops in prop::collection::vec((any::<u16>(), 0u8..10), 0..200)
    ) {
        let mut d = DriveStateMachine::new();
        let mut last_bit7 = false;
        for (cw, op) in ops {
            let before = d.state();
            match op {
                0 => d.raise_fault(),
                1 => d.tick(),
                2 => d.disable_voltage(),
                3 => d.quick_stop(),
                // Mostly controlwords, biased toward the ones that matter.
                4 => {
                    let cw = [0x00, 0x06, 0x07, 0x0F, 0x02, 0x80][usize::from(cw % 6)];
                    let edge = cw & 0x80 != 0 && !last_bit7;
                    last_bit7 = cw & 0x80 != 0;
                    d.on_controlword(cw);
                    if before == State402::Fault && d.state() != State402::Fault {
                        prop_assert!(edge, "left Fault without an edge");
                    }
                }
                _ => {
                    let edge = cw & 0x80 != 0 && !last_bit7;
                    last_bit7 = cw & 0x80 != 0;
                    d.on_controlword(cw);
                    if before == State402::Fault && d.state() != State402::Fault {
                        prop_assert!(edge, "left Fault without an edge");
                    }
                }
            }
            if before == State402::Fault && op < 4 {
                prop_assert_eq!(d.state(), State402::Fault, "op {} left Fault", op);
            }
            if before == State402::Fault && d.state() != State402::Fault {
                prop_assert_eq!(d.state(), State402::SwitchOnDisabled);
            }
            prop_assert_eq!(d.statusword().state(), Ok(d.state()));
            prop_assert_eq!(d.torque_enabled(), d.state() == State402::OperationEnabled);
        }
    }
}
