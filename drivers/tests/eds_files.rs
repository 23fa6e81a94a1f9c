//! The EDS reader on real third-party files (see data/eds/SOURCES.md): they parse, known
//! objects have the expected type and access, and the checker's one-line messages carry the
//! file's line numbers.

#![allow(clippy::unwrap_used)] // a panic in a test is a failing test

use tandem_drivers::eds::{AccessType, DataType, Eds, EdsCheckError, ObjectType, Want};

fn load(name: &str) -> Eds {
    let path = format!("{}/tests/data/eds/{name}", env!("CARGO_MANIFEST_DIR"));
    let text = std::fs::read_to_string(&path).unwrap();
    Eds::parse(&text, name).unwrap_or_else(|e| panic!("{e}"))
}

#[test]
fn ros2_canopen_cia402_drive() {
    let eds = load("ros2_canopen-cia402_slave.eds");
    assert_eq!(eds.device_info.vendor_number, Some(0x555));
    assert_eq!(eds.device_info.product_name.as_deref(), Some("CIA402VTD"));
    assert_eq!((eds.device_info.nr_of_rxpdo, eds.device_info.nr_of_txpdo), (Some(4), Some(4)));
    assert_eq!(eds.mandatory_objects, [0x1000, 0x1001, 0x1018]);

    let cw = eds.object(0x6040, 0).unwrap();
    assert_eq!((cw.data_type, cw.access, cw.pdo_mapping), (DataType::Unsigned16, AccessType::Rww, true));
    let sw = eds.object(0x6041, 0).unwrap();
    assert_eq!((sw.data_type, sw.access, sw.pdo_mapping, sw.line), (DataType::Unsigned16, AccessType::Ro, true, 1089));
    assert_eq!(eds.object(0x6064, 0).unwrap().data_type, DataType::Integer32);
    assert_eq!(eds.object(0x1008, 0).unwrap().data_type, DataType::VisibleString);
    assert_eq!(eds.objects[&0x1600].object_type, ObjectType::Record);
    let tpdo1 = eds.object(0x1A00, 1).unwrap();
    assert_eq!(tpdo1.default_value.as_ref().unwrap().integer(None), Ok(0x6041_0010));
    let cob = eds.object(0x1400, 1).unwrap().default_value.clone().unwrap();
    assert_eq!(cob.integer(Some(2)), Ok(0x4000_0202));

    assert_eq!(eds.check_access(0x6040, 0, Want::MapRx, 16), Ok(()));
    assert_eq!(eds.check_access(0x6041, 0, Want::MapTx, 16), Ok(()));
    assert_eq!(eds.check_access(0x6064, 0, Want::MapTx, 32), Ok(()));
    let msg = |i, s, w, b| eds.check_access(i, s, w, b).unwrap_err().to_string();
    assert_eq!(msg(0x6071, 0, Want::MapRx, 16), "0x6071:0 (Target torque) is not in ros2_canopen-cia402_slave.eds");
    assert_eq!(
        msg(0x6041, 0, Want::Write, 16),
        "0x6041:0 (Statusword 1) is read-only in ros2_canopen-cia402_slave.eds (line 1093), cannot be written"
    );
    assert_eq!(
        msg(0x1000, 0, Want::MapTx, 32),
        "0x1000:0 (Device Type) is not PDO-mappable in ros2_canopen-cia402_slave.eds (line 119)"
    );
    assert_eq!(
        msg(0x6041, 0, Want::MapRx, 16),
        "0x6041:0 (Statusword 1) is read-only in ros2_canopen-cia402_slave.eds (line 1093), cannot be mapped to an RPDO"
    );
    assert!(matches!(eds.check_access(0x6064, 0, Want::MapTx, 16), Err(EdsCheckError::Size { line: 1168, .. })));
}

#[test]
fn python_canopen_sample_dcf() {
    let eds = load("python-canopen-sample.eds");
    assert_eq!(eds.node_id, Some(0x10));
    assert_eq!(eds.device_info.vendor_number, Some(1));
    assert_eq!(eds.file_info.file_name.as_deref(), Some("test.dcf"));
    let vendor = eds.object(0x1018, 1).unwrap();
    assert_eq!(vendor.parameter_value.as_ref().unwrap().integer(None), Ok(1));
    assert!(eds.object(0x1018, 3).is_none(), "left out in the file on purpose");
    let rpdo1 = eds.object(0x1400, 1).unwrap();
    assert_eq!((rpdo1.data_type, rpdo1.access), (DataType::Unsigned32, AccessType::Rw), "decimal codes, `RW`");
    assert_eq!(rpdo1.default_value.as_ref().unwrap().integer(eds.node_id), Ok(512 + 0x10));
    let rpdo4 = eds.object(0x1403, 1).unwrap().default_value.clone().unwrap();
    assert_eq!(rpdo4.integer(eds.node_id), Ok(1280 + 0x10), "1280+$NODEID");
    let s = eds.object(0x2000, 0).unwrap();
    assert_eq!((s.data_type, s.access, s.name.as_str()), (DataType::VisibleString, AccessType::Rw, "Writable string"));
    assert_eq!(eds.check_access(0x2000, 0, Want::Write, 8 * 40), Ok(()), "strings take any size");
    assert_eq!(eds.object(0x2020, 0).unwrap().data_type, DataType::Other(0x40));
    assert_eq!(eds.objects[&0x3004].sub_number, Some(4), "CompactSubObj=3");
    assert_eq!(eds.object(0x3004, 2).unwrap().name, "Sensor Status 2");
    assert_eq!(eds.object(0x3006, 24).unwrap().data_type, DataType::Real32);
    assert_eq!(
        eds.check_access(0x1000, 0, Want::Write, 32).unwrap_err().to_string(),
        "0x1000:0 (Device type) is read-only in python-canopen-sample.eds (line 64), cannot be written"
    );
}

#[test]
fn canopennode_ds301_profile() {
    let eds = load("canopennode-DS301_profile.eds");
    assert_eq!(eds.file_info.file_name.as_deref(), Some("DS301_profile.eds"));
    assert!(eds.objects.len() > 30, "{}", eds.objects.len());
    let hb = eds.object(0x1017, 0).unwrap();
    assert_eq!((hb.data_type, hb.access, hb.access_line), (DataType::Unsigned16, AccessType::Rw, 566));
    let emcy = eds.object(0x1014, 0).unwrap().default_value.clone().unwrap();
    assert_eq!(emcy.integer(Some(4)), Ok(0x84));
    let rpdo1 = eds.object(0x1400, 1).unwrap().default_value.clone().unwrap();
    assert_eq!(rpdo1.integer(Some(4)), Ok(0x8000_0204));
    assert_eq!(eds.check_access(0x1017, 0, Want::Write, 16), Ok(()));
    assert_eq!(
        eds.check_access(0x6041, 0, Want::MapTx, 16).unwrap_err().to_string(),
        "0x6041:0 (Statusword) is not in canopennode-DS301_profile.eds"
    );
}

#[test]
fn pdo_mappings_against_the_cia402_drive() {
    use tandem_drivers::pdo::{MapEntry, PdoKind, cia402_default, tandem};
    let eds = load("ros2_canopen-cia402_slave.eds");
    // The predefined mappings equal the file's 0x1600.. / 0x1A00.. defaults.
    for (base, mappings) in [(0x1600u16, cia402_default::RPDO), (0x1A00, cia402_default::TPDO)] {
        for (i, m) in (0u16..).zip(mappings) {
            let count = eds.object(base + i, 0).unwrap().default_value.as_ref().unwrap().integer(None).unwrap();
            assert_eq!(count, m.entries().len() as i128, "0x{:04X}", base + i);
            for (k, e) in (1u8..).zip(m.entries()) {
                let raw = eds.object(base + i, k).unwrap().default_value.as_ref().unwrap().integer(None).unwrap();
                assert_eq!(MapEntry::from_raw(u32::try_from(raw).unwrap()), *e);
            }
        }
    }
    // This fake drive does position and velocity modes only: no torque objects at all.
    assert_eq!(
        tandem::DRIVE_TPDO1.check_against(&eds, PdoKind::Tpdo).unwrap_err().to_string(),
        "0x6077:0 (Torque actual value) is not in ros2_canopen-cia402_slave.eds"
    );
    assert_eq!(cia402_default::TPDO3.check_against(&eds, PdoKind::Tpdo), Ok(()));
    assert_eq!(
        tandem::DRIVE_RPDO1.check_against(&eds, PdoKind::Rpdo).unwrap_err().to_string(),
        "0x6071:0 (Target torque) is not in ros2_canopen-cia402_slave.eds"
    );
}
