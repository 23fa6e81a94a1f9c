//! `config/eds/` describes the emulated devices truthfully: both files parse with the drivers'
//! CiA 306 reader, every object the out_of_box emulator serves passes `Eds::check_access` with
//! its access, and tandem's PDO mappings (and the CiA 402 defaults the drive starts with) are
//! allowed by the drive's file, the encoder's position TPDO by the encoder's.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use tandem_drivers::cia301::od;
use tandem_drivers::eds::{AccessType, Eds, Want};
use tandem_drivers::pdo::{self, MapEntry, PdoKind, PdoMapping};
use tandem_sim::config::plant_from_file_text;
use tandem_sim::emulator::Emulator;
use tandem_sim::od::{DRIVE_EDS, ENCODER_EDS, ObjectDictionary};

fn drive() -> Eds {
    Eds::parse(DRIVE_EDS, "tandem-sim-drive.eds").unwrap_or_else(|e| panic!("{e}"))
}

fn encoder() -> Eds {
    Eds::parse(ENCODER_EDS, "tandem-sim-encoder.eds").unwrap_or_else(|e| panic!("{e}"))
}

fn emulator() -> Emulator {
    let text = include_str!("../../config/sim.toml")
        .replace("[plant]\nseed = 1\n", "[plant]\nprofile = \"out_of_box\"\nseed = 1\n")
        .replace("heartbeat_ms = 100\n\n[plant.actuator]", "\n[plant.actuator]");
    Emulator::new(&plant_from_file_text(&text).map_err(|e| e.message).unwrap()).unwrap()
}

/// Every served object, read (and written, and mapped, where its access says so) per the file.
fn check_served(eds: &Eds, dict: &ObjectDictionary) -> usize {
    let mut n = 0;
    for (index, sub, access, bits, mappable) in dict.entries() {
        let ok = |want| eds.check_access(index, sub, want, bits).unwrap_or_else(|e| panic!("{e}"));
        ok(Want::Read);
        if access.writable() {
            ok(Want::Write);
        } else {
            assert!(eds.check_access(index, sub, Want::Write, bits).is_err(), "0x{index:04X}:{sub}");
        }
        if mappable {
            match access {
                AccessType::Rww => ok(Want::MapRx),
                AccessType::Ro | AccessType::Const | AccessType::Rwr => ok(Want::MapTx),
                _ => {
                    ok(Want::MapRx);
                    ok(Want::MapTx);
                }
            }
        }
        n += 1;
    }
    n
}

#[test]
fn every_served_object_is_in_the_files_with_its_access() {
    let emu = emulator();
    let served = check_served(&drive(), emu.drive_od(0).unwrap());
    assert!(served > 100, "{served} drive objects");
    let served = check_served(&encoder(), emu.encoder_od().unwrap());
    assert!(served > 20, "{served} encoder objects");
}

#[test]
fn tandems_mappings_and_the_cia402_defaults_are_allowed() {
    let eds = drive();
    pdo::tandem::DRIVE_RPDO1.check_against(&eds, PdoKind::Rpdo).unwrap_or_else(|e| panic!("{e}"));
    pdo::tandem::DRIVE_TPDO1.check_against(&eds, PdoKind::Tpdo).unwrap_or_else(|e| panic!("{e}"));
    let emu = emulator();
    let dict = emu.drive_od(0).unwrap();
    for (k, (rx, tx)) in pdo::cia402_default::RPDO.iter().zip(&pdo::cia402_default::TPDO).enumerate() {
        rx.check_against(&eds, PdoKind::Rpdo).unwrap_or_else(|e| panic!("{e}"));
        tx.check_against(&eds, PdoKind::Tpdo).unwrap_or_else(|e| panic!("{e}"));
        // The drive starts with exactly these.
        for (kind, want) in [(PdoKind::Rpdo, rx), (PdoKind::Tpdo, tx)] {
            let map = kind.map_index(k as u16 + 1);
            let entries: Vec<MapEntry> =
                (1..=dict.get(map, 0) as u8).map(|s| MapEntry::from_raw(dict.get(map, s) as u32)).collect();
            assert_eq!(PdoMapping::new(&entries).unwrap(), *want, "0x{map:04X}");
        }
    }
    // The encoder's synchronous position TPDO (cia406::EncoderTpdo): 0x6004, 32 bits.
    let position = PdoMapping::new(&[MapEntry::new(od::ENCODER_POSITION, 0, 32)]).unwrap();
    position.check_against(&encoder(), PdoKind::Tpdo).unwrap_or_else(|e| panic!("{e}"));
    let enc = emu.encoder_od().unwrap();
    assert_eq!(enc.get(0x1A01, 0), 1);
    assert_eq!(enc.get(0x1A01, 1), u64::from(position.entries()[0].raw()));
}

#[test]
fn what_the_daemon_reads_and_writes_is_allowed() {
    let eds = drive();
    let ok = |index, sub, want, bits| eds.check_access(index, sub, want, bits).unwrap_or_else(|e| panic!("{e}"));
    ok(od::DEVICE_TYPE, 0, Want::Read, 32);
    ok(0x1008, 0, Want::Read, 0);
    for sub in 1..=4 {
        ok(od::IDENTITY, sub, Want::Read, 32);
    }
    ok(od::SUPPORTED_MODES, 0, Want::Read, 32);
    ok(od::RATED_TORQUE, 0, Want::Read, 32);
    ok(od::POSITION_ENCODER_RESOLUTION, 1, Want::Read, 32);
    ok(od::POSITION_ENCODER_RESOLUTION, 2, Want::Read, 32);
    ok(od::MODES_OF_OPERATION, 0, Want::Write, 8);
    ok(od::MODES_DISPLAY, 0, Want::Read, 8);
    ok(od::HEARTBEAT_CONSUMER, 1, Want::Write, 32);
    ok(od::HEARTBEAT_PRODUCER, 0, Want::Write, 16);
    ok(od::ABORT_CONNECTION, 0, Want::Write, 16);
    for index in [0x6091, 0x6092] {
        ok(index, 1, Want::Write, 32);
        ok(index, 2, Want::Write, 32);
    }
    for n in 1..=4 {
        for kind in [PdoKind::Rpdo, PdoKind::Tpdo] {
            ok(kind.comm_index(n), od::PDO_SUB_COB_ID, Want::Write, 32);
            ok(kind.comm_index(n), od::PDO_SUB_TRANSMISSION_TYPE, Want::Write, 8);
            ok(kind.map_index(n), 0, Want::Write, 8);
            for sub in 1..=8 {
                ok(kind.map_index(n), sub, Want::Write, 32);
            }
        }
    }
    let msg = eds.check_access(od::MAX_TORQUE, 0, Want::MapRx, 16).unwrap_err().to_string();
    assert!(msg.contains("is not PDO-mappable in tandem-sim-drive.eds"), "{msg}");
    let enc = encoder();
    enc.check_access(od::DEVICE_TYPE, 0, Want::Read, 32).unwrap();
    enc.check_access(od::HEARTBEAT_PRODUCER, 0, Want::Write, 16).unwrap();
    enc.check_access(0x1801, 1, Want::Write, 32).unwrap();
}

#[test]
fn device_info_matches_the_identity_object() {
    for eds in [drive(), encoder()] {
        let d = &eds.device_info;
        let default =
            |sub| eds.object(od::IDENTITY, sub).unwrap().default_value.as_ref().unwrap().integer(None).unwrap();
        assert_eq!(d.vendor_number.map(i128::from), Some(default(1)), "{}", eds.origin);
        assert_eq!(d.product_number.map(i128::from), Some(default(2)), "{}", eds.origin);
        assert_eq!(d.revision_number.map(i128::from), Some(default(3)), "{}", eds.origin);
        let listed: Vec<u16> = eds.mandatory_objects.iter().chain(&eds.optional_objects).copied().collect();
        let mut objects: Vec<u16> = eds.objects.keys().copied().collect();
        let mut sorted = listed.clone();
        sorted.sort_unstable();
        objects.sort_unstable();
        assert_eq!(sorted, objects, "{}: the object lists name every object once", eds.origin);
    }
}
