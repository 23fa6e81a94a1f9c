//! CiA 301 PDO configuration: mappings, and the ordered SDO writes that put one on a device.
//!
//! Objects (n = 1..=512):
//!
//! ```text
//! RPDO n communication  0x1400+n-1  sub1 COB-ID u32, sub2 transmission type u8
//! RPDO n mapping        0x1600+n-1  sub0 count u8, sub1..=8 entries u32
//! TPDO n communication  0x1800+n-1  (as RPDO; sub3 inhibit, sub5 event timer)
//! TPDO n mapping        0x1A00+n-1
//!
//! COB-ID   bit 31 = PDO not valid (disabled) | bit 30 = no RTR | bit 29 = 29-bit id | id
//! entry    index << 16 | sub << 8 | bits       e.g. 0x60410010 = 0x6041:0, 16 bits
//! ```
//!
//! The mapped objects fill the frame from byte 0 in entry order, little endian, so the
//! mapping 0x6041:0/16, 0x6064:0/32, 0x6077:0/16 gives `ss ss pp pp pp pp tt tt`.
//!
//! Changing a mapping takes six steps, because a device must not run a PDO whose mapping is
//! half written: disable (COB-ID with bit 31) -> count = 0 -> entries 1..=k -> count = k ->
//! transmission type -> enable (COB-ID without bit 31). This is the order CANopenNode
//! documents for its PDOs (`301/CO_PDO.h` @ 9b8beed8, "Configure PDO by writing to the OD
//! variables in the following procedure") and can-protocols.md §1.7 gives; the transmission
//! type goes last before enabling so a device that checks it against the mapping sees the
//! final mapping. Many drives accept mapping writes only in NMT pre-operational (abort
//! 0x08000022 otherwise).

use thiserror::Error;

use crate::cia301::{SdoRequest, od};
use crate::eds::{Eds, EdsCheckError, Want};

/// Entries a mapping holds: 8, as 64 bits of classic CAN data allow no more at byte
/// granularity (CiA 301 allows 64 for bit-granular devices, which tandem does not drive).
pub const MAX_ENTRIES: usize = 8;
/// Bits in a classic CAN frame's data.
pub const MAX_BITS: u32 = 64;

/// One mapped object: `index:sub`, `bits` long.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct MapEntry {
    pub index: u16,
    pub sub: u8,
    pub bits: u8,
}

impl MapEntry {
    pub const fn new(index: u16, sub: u8, bits: u8) -> Self {
        Self { index, sub, bits }
    }

    /// The mapping-object value `index << 16 | sub << 8 | bits`.
    pub fn raw(self) -> u32 {
        od::pdo_mapping_entry(self.index, self.sub, self.bits)
    }

    pub fn from_raw(raw: u32) -> Self {
        let (index, sub, bits) = od::parse_pdo_mapping_entry(raw);
        Self { index, sub, bits }
    }
}

impl std::fmt::Display for MapEntry {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "0x{:04X}:{}/{}", self.index, self.sub, self.bits)
    }
}

/// Up to [`MAX_ENTRIES`] entries whose lengths add up to at most 64 bits.
#[derive(Clone, Copy, PartialEq, Eq, Hash)]
pub struct PdoMapping {
    entries: [MapEntry; MAX_ENTRIES],
    len: u8,
}

impl std::fmt::Debug for PdoMapping {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_list().entries(self.entries()).finish()
    }
}

impl std::fmt::Display for PdoMapping {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        for (i, e) in self.entries().iter().enumerate() {
            if i > 0 {
                f.write_str(" + ")?;
            }
            write!(f, "{e}")?;
        }
        Ok(())
    }
}

/// Why a mapping is not valid.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Error)]
pub enum PdoMappingError {
    #[error("a PDO mapping holds at most {MAX_ENTRIES} entries, got {0}")]
    TooManyEntries(usize),
    #[error("PDO mapping {mapping} is {total_bits} bits, more than the {MAX_BITS} of a CAN frame")]
    TooLong { mapping: PdoMapping, total_bits: u32 },
    #[error("PDO mapping entry {0} has length 0")]
    ZeroLength(MapEntry),
}

impl PdoMapping {
    pub const EMPTY: Self = Self { entries: [MapEntry::new(0, 0, 0); MAX_ENTRIES], len: 0 };

    /// A checked mapping. `const`, so the constants below are checked at compile time.
    pub const fn new(entries: &[MapEntry]) -> Result<Self, PdoMappingError> {
        if entries.len() > MAX_ENTRIES {
            return Err(PdoMappingError::TooManyEntries(entries.len()));
        }
        let mut m = Self::EMPTY;
        let mut total = 0u32;
        let mut i = 0;
        while i < entries.len() {
            if entries[i].bits == 0 {
                return Err(PdoMappingError::ZeroLength(entries[i]));
            }
            m.entries[i] = entries[i];
            total += entries[i].bits as u32;
            i += 1;
        }
        // entries.len() <= 8.
        m.len = entries.len() as u8;
        if total > MAX_BITS {
            return Err(PdoMappingError::TooLong { mapping: m, total_bits: total });
        }
        Ok(m)
    }

    pub fn entries(&self) -> &[MapEntry] {
        self.entries.get(..usize::from(self.len)).unwrap_or(&[])
    }

    pub fn total_bits(&self) -> u32 {
        self.entries().iter().map(|e| u32::from(e.bits)).sum()
    }

    /// Frame length in bytes (whole bytes, as CAN frames have).
    pub fn byte_len(&self) -> usize {
        self.total_bits().div_ceil(8) as usize
    }

    /// Each entry with its bit offset in the frame.
    pub fn layout(&self) -> impl Iterator<Item = (MapEntry, u32)> + '_ {
        self.entries().iter().scan(0u32, |at, e| {
            let here = *at;
            *at += u32::from(e.bits);
            Some((*e, here))
        })
    }

    /// Check every entry against a device's EDS: present, mappable in this direction, and
    /// of the mapped length. Returns the first problem.
    pub fn check_against(&self, eds: &Eds, kind: PdoKind) -> Result<(), EdsCheckError> {
        let want = match kind {
            PdoKind::Rpdo => Want::MapRx,
            PdoKind::Tpdo => Want::MapTx,
        };
        self.entries().iter().try_for_each(|e| eds.check_access(e.index, e.sub, want, u32::from(e.bits)))
    }
}

const fn mapping(entries: &[MapEntry]) -> PdoMapping {
    match PdoMapping::new(entries) {
        Ok(m) => m,
        // Only reached in const evaluation, where it is a compile error.
        Err(_) => panic!("invalid PDO mapping constant"),
    }
}

/// What tandem's CST cycle exchanges today: the layouts of [`crate::cia402::DriveRpdo`] and
/// [`crate::cia402::DriveTpdo`] (a test holds them equal).
pub mod tandem {
    use super::{MapEntry, PdoMapping, mapping};
    use crate::cia301::od;

    /// RPDO1: controlword u16, target torque i16 (4 bytes).
    pub const DRIVE_RPDO1: PdoMapping =
        mapping(&[MapEntry::new(od::CONTROLWORD, 0, 16), MapEntry::new(od::TARGET_TORQUE, 0, 16)]);
    /// TPDO1: statusword u16, position actual i32, torque actual i16 (8 bytes).
    pub const DRIVE_TPDO1: PdoMapping = mapping(&[
        MapEntry::new(od::STATUSWORD, 0, 16),
        MapEntry::new(od::POSITION_ACTUAL, 0, 32),
        MapEntry::new(od::TORQUE_ACTUAL, 0, 16),
    ]);
}

/// The CiA 402 predefined mappings a drive starts with, for the emulator to start from.
///
/// Sources: the defaults of 0x1600..0x1603 / 0x1A00..0x1A03 in ros2_canopen's
/// `canopen_fake_slaves/config/cia402_slave.eds` (tests/data/eds, Apache-2.0), and the entry
/// counts 1, 2, 2, 2 in Kollmorgen's AKD manual pages for objects 1600-1603h and 1A00-1A03h.
/// CiA 402-2 itself is not freely available, so this is as given by those two.
pub mod cia402_default {
    use super::{MapEntry, PdoMapping, mapping};

    const CONTROLWORD: MapEntry = MapEntry::new(0x6040, 0, 16);
    const STATUSWORD: MapEntry = MapEntry::new(0x6041, 0, 16);

    /// Controlword.
    pub const RPDO1: PdoMapping = mapping(&[CONTROLWORD]);
    /// Controlword, modes of operation (i8).
    pub const RPDO2: PdoMapping = mapping(&[CONTROLWORD, MapEntry::new(0x6060, 0, 8)]);
    /// Controlword, target position (i32).
    pub const RPDO3: PdoMapping = mapping(&[CONTROLWORD, MapEntry::new(0x607A, 0, 32)]);
    /// Controlword, target velocity (i32).
    pub const RPDO4: PdoMapping = mapping(&[CONTROLWORD, MapEntry::new(0x60FF, 0, 32)]);
    /// Statusword.
    pub const TPDO1: PdoMapping = mapping(&[STATUSWORD]);
    /// Statusword, modes of operation display (i8).
    pub const TPDO2: PdoMapping = mapping(&[STATUSWORD, MapEntry::new(0x6061, 0, 8)]);
    /// Statusword, position actual value (i32).
    pub const TPDO3: PdoMapping = mapping(&[STATUSWORD, MapEntry::new(0x6064, 0, 32)]);
    /// Statusword, velocity actual value (i32).
    pub const TPDO4: PdoMapping = mapping(&[STATUSWORD, MapEntry::new(0x606C, 0, 32)]);

    pub const RPDO: [PdoMapping; 4] = [RPDO1, RPDO2, RPDO3, RPDO4];
    pub const TPDO: [PdoMapping; 4] = [TPDO1, TPDO2, TPDO3, TPDO4];
}

// ---------------------------------------------------------------------------------------------
// Plans

/// Receive (master -> device) or transmit (device -> master).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum PdoKind {
    Rpdo,
    Tpdo,
}

impl PdoKind {
    /// Communication record of PDO `n` (1-based).
    pub fn comm_index(self, n: u16) -> u16 {
        let base = match self {
            Self::Rpdo => od::RPDO1_COMM,
            Self::Tpdo => od::TPDO1_COMM,
        };
        base + n.saturating_sub(1)
    }

    /// Mapping record of PDO `n` (1-based).
    pub fn map_index(self, n: u16) -> u16 {
        let base = match self {
            Self::Rpdo => od::RPDO1_MAP,
            Self::Tpdo => od::TPDO1_MAP,
        };
        base + n.saturating_sub(1)
    }
}

/// One PDO as it should be on the device.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PdoConfig {
    pub kind: PdoKind,
    /// 1..=512.
    pub n: u16,
    /// The COB-ID the PDO uses, with bit 30 (no RTR) / 29 (29-bit) as wanted; bit 31 is
    /// managed by the plan.
    pub cob_id: u32,
    /// 0..=240 synchronous, 254/255 event-driven (can-protocols.md §1.7).
    pub transmission_type: u8,
    pub mapping: PdoMapping,
}

/// Why a PDO cannot be configured as asked.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Error)]
pub enum PdoPlanError {
    #[error("PDO number {0} is outside 1..=512")]
    BadNumber(u16),
    #[error("COB-ID 0x{0:08X} has an 11-bit id above 0x7FF")]
    BadCobId(u32),
    #[error("transmission type {0} is reserved (241..=251)")]
    ReservedTransmissionType(u8),
}

/// Steps of a plan: at most 5 + [`MAX_ENTRIES`].
const MAX_STEPS: usize = 5 + MAX_ENTRIES;

/// The SDO writes that configure one PDO, in the order they must be sent.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PdoPlan {
    steps: [SdoRequest; MAX_STEPS],
    len: usize,
}

impl PdoPlan {
    pub fn steps(&self) -> &[SdoRequest] {
        self.steps.get(..self.len).unwrap_or(&[])
    }

    fn push(&mut self, r: SdoRequest) {
        if let Some(slot) = self.steps.get_mut(self.len) {
            *slot = r;
            self.len += 1;
        }
    }
}

fn check_pdo(n: u16, cob_id: u32) -> Result<(), PdoPlanError> {
    if !(1..=512).contains(&n) {
        return Err(PdoPlanError::BadNumber(n));
    }
    let extended = cob_id & 0x2000_0000 != 0;
    if !extended && cob_id & 0x1FFF_FFFF > 0x7FF {
        return Err(PdoPlanError::BadCobId(cob_id));
    }
    Ok(())
}

/// The ordered writes that give the device `cfg`: disable -> count 0 -> entries -> count ->
/// transmission type -> enable.
pub fn plan_configure(cfg: &PdoConfig) -> Result<PdoPlan, PdoPlanError> {
    check_pdo(cfg.n, cfg.cob_id)?;
    if (241..=251).contains(&cfg.transmission_type) {
        return Err(PdoPlanError::ReservedTransmissionType(cfg.transmission_type));
    }
    let comm = cfg.kind.comm_index(cfg.n);
    let map = cfg.kind.map_index(cfg.n);
    let cob = cfg.cob_id & !od::PDO_COB_ID_INVALID;
    let mut plan = PdoPlan { steps: [SdoRequest::Upload { index: 0, sub: 0 }; MAX_STEPS], len: 0 };
    plan.push(SdoRequest::download_u32(comm, od::PDO_SUB_COB_ID, cob | od::PDO_COB_ID_INVALID));
    plan.push(SdoRequest::download_u8(map, 0, 0));
    for (k, e) in (1u8..).zip(cfg.mapping.entries()) {
        plan.push(SdoRequest::download_u32(map, k, e.raw()));
    }
    plan.push(SdoRequest::download_u8(map, 0, cfg.mapping.len));
    plan.push(SdoRequest::download_u8(comm, od::PDO_SUB_TRANSMISSION_TYPE, cfg.transmission_type));
    plan.push(SdoRequest::download_u32(comm, od::PDO_SUB_COB_ID, cob));
    Ok(plan)
}

/// The one write that disables PDO `n`: its COB-ID with bit 31 set.
pub fn plan_disable(kind: PdoKind, n: u16, cob_id: u32) -> Result<SdoRequest, PdoPlanError> {
    check_pdo(n, cob_id)?;
    Ok(SdoRequest::download_u32(kind.comm_index(n), od::PDO_SUB_COB_ID, cob_id | od::PDO_COB_ID_INVALID))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cia301::cob;
    use crate::cia402::{DriveRpdo, DriveTpdo};
    use crate::units::{EncoderCounts, NodeId, PerMille};

    /// The `bits`-long field at `offset` of a little-endian payload.
    fn field(payload: &[u8], offset: u32, bits: u8) -> u64 {
        let mut b = [0u8; 8];
        b[..payload.len()].copy_from_slice(payload);
        (u64::from_le_bytes(b) >> offset) & ((1u64 << bits) - 1)
    }

    #[test]
    fn tandem_mappings_match_the_cst_codecs() {
        let node = NodeId::new(3).unwrap();
        let t = DriveTpdo { statusword: 0x1122, position: EncoderCounts(0x3344_5566), torque: PerMille(0x7788) };
        let f = t.encode(node);
        assert_eq!(tandem::DRIVE_TPDO1.byte_len(), f.payload().len());
        for (e, at) in tandem::DRIVE_TPDO1.layout() {
            let want = match e.index {
                od::STATUSWORD => 0x1122,
                od::POSITION_ACTUAL => 0x3344_5566,
                od::TORQUE_ACTUAL => 0x7788,
                _ => panic!("{e}"),
            };
            assert_eq!(field(f.payload(), at, e.bits), want, "{e}");
        }
        let r = DriveRpdo { controlword: 0x000F, target_torque: PerMille(-2) };
        let f = r.encode(node);
        assert_eq!(tandem::DRIVE_RPDO1.byte_len(), f.payload().len());
        for (e, at) in tandem::DRIVE_RPDO1.layout() {
            let want = match e.index {
                od::CONTROLWORD => 0x000F,
                od::TARGET_TORQUE => 0xFFFE,
                _ => panic!("{e}"),
            };
            assert_eq!(field(f.payload(), at, e.bits), want, "{e}");
        }
    }

    #[test]
    fn mapping_limits() {
        let e = MapEntry::new(0x6064, 0, 32);
        let err = PdoMapping::new(&[e, e, MapEntry::new(0x6041, 0, 16)]).unwrap_err();
        assert_eq!(
            err.to_string(),
            "PDO mapping 0x6064:0/32 + 0x6064:0/32 + 0x6041:0/16 is 80 bits, more than the 64 of a CAN frame"
        );
        let b = MapEntry::new(0x2000, 1, 8);
        assert_eq!(PdoMapping::new(&[b; 8]).map(|m| m.total_bits()), Ok(64));
        assert_eq!(PdoMapping::new(&[b; 9]), Err(PdoMappingError::TooManyEntries(9)));
        assert_eq!(
            PdoMapping::new(&[MapEntry::new(1, 0, 0)]),
            Err(PdoMappingError::ZeroLength(MapEntry::new(1, 0, 0)))
        );
        assert_eq!(MapEntry::from_raw(0x6041_0010), MapEntry::new(0x6041, 0, 16));
        assert_eq!(
            cia402_default::TPDO3.entries().iter().map(|e| e.raw()).collect::<Vec<_>>(),
            [0x6041_0010, 0x6064_0020]
        );
    }

    #[test]
    fn configure_plan_is_in_the_cia301_order() {
        let cfg = PdoConfig {
            kind: PdoKind::Tpdo,
            n: 1,
            cob_id: od::PDO_COB_ID_NO_RTR | u32::from(cob::TPDO1 + 3),
            transmission_type: 1,
            mapping: tandem::DRIVE_TPDO1,
        };
        let plan = plan_configure(&cfg).unwrap();
        let w32 = SdoRequest::download_u32;
        let w8 = SdoRequest::download_u8;
        assert_eq!(
            plan.steps(),
            [
                w32(0x1800, 1, 0xC000_0183),
                w8(0x1A00, 0, 0),
                w32(0x1A00, 1, 0x6041_0010),
                w32(0x1A00, 2, 0x6064_0020),
                w32(0x1A00, 3, 0x6077_0010),
                w8(0x1A00, 0, 3),
                w8(0x1800, 2, 1),
                w32(0x1800, 1, 0x4000_0183),
            ]
        );
        let rpdo = PdoConfig {
            kind: PdoKind::Rpdo,
            n: 4,
            cob_id: 0x8000_0503,
            transmission_type: 255,
            mapping: PdoMapping::EMPTY,
        };
        let steps = plan_configure(&rpdo).unwrap();
        assert_eq!(
            steps.steps(),
            [
                w32(0x1403, 1, 0x8000_0503),
                w8(0x1603, 0, 0),
                w8(0x1603, 0, 0),
                w8(0x1403, 2, 255),
                w32(0x1403, 1, 0x0503)
            ]
        );
        assert_eq!(plan_disable(PdoKind::Rpdo, 1, 0x203), Ok(w32(0x1400, 1, 0x8000_0203)));
        assert_eq!(plan_disable(PdoKind::Rpdo, 0, 0x203), Err(PdoPlanError::BadNumber(0)));
        assert_eq!(plan_disable(PdoKind::Tpdo, 1, 0x903), Err(PdoPlanError::BadCobId(0x903)));
        assert!(plan_disable(PdoKind::Tpdo, 1, 0x2000_0903).is_ok(), "29-bit id");
        assert_eq!(
            plan_configure(&PdoConfig { transmission_type: 245, ..cfg }),
            Err(PdoPlanError::ReservedTransmissionType(245))
        );
    }
}
