//! An emulated device's object dictionary as data, built from its EDS (`config/eds/`), and the
//! CiA 301 rules its SDO server and PDOs follow.
//!
//! The dictionary is a sorted table of value slots (one per VAR, one per sub-object of an
//! ARRAY or RECORD), allocated once at construction; reads, writes and PDO encoding look slots
//! up by binary search and never allocate, because the embedded emulator answers SDOs and
//! SYNCs on the daemon's control thread. Values are held as raw little-endian integers of the
//! object's size; VISIBLE_STRING objects are constants kept beside the table.
//!
//! What the generic rules refuse (the device adds its own value checks on top):
//!
//! ```text
//! no such index                                 0x06020000 object does not exist
//! index present, no such sub                    0x06090011 sub-index does not exist
//! write to ro / const                           0x06010002 read-only
//! value of the wrong size                       0x06070010 type / length mismatch
//! mapping write while the PDO is valid          0x08000022 device state (COB-ID bit 31 clear)
//! mapping entry write while sub0 != 0           0x06040043 general parameter incompatibility
//! entry naming an absent / unmappable object,   0x06040041 cannot be mapped
//!   the wrong direction or the wrong length
//! sub0 > 8, or entries 1..=sub0 over 64 bits    0x06040042 PDO length exceeded
//! COB-ID: 29-bit id, or a new id while valid    0x06090030 invalid value
//! transmission type 241..=253 (reserved, RTR)   0x06090030 invalid value
//! ```
//!
//! The mapping rules are CiA 301's remap procedure (can-protocols.md §1.7): a master disables
//! the PDO, sets sub0 = 0, writes the entries, then sub0 = n, then enables it. Mapping
//! directions follow the EDS access type as `Eds::check_access` reads it: `rww`, `rw` and `wo`
//! objects map into RPDOs, `ro`, `rw`, `rwr` and `const` ones into TPDOs.

use std::ops::RangeInclusive;

use tandem_drivers::Frame;
use tandem_drivers::cia301::{SdoAbortCode, od};
use tandem_drivers::eds::{AccessType, DataType, Eds, ObjectEntry};
use tandem_drivers::pdo::{MAX_BITS, MAX_ENTRIES, MapEntry, PdoKind};
use tandem_drivers::sdo::SdoBuf;
use thiserror::Error;

/// The EDS of the emulated CiA 402 drive, as shipped in `config/eds/`.
pub const DRIVE_EDS: &str = include_str!("../../config/eds/tandem-sim-drive.eds");
/// The EDS of the emulated CiA 406 output encoder.
pub const ENCODER_EDS: &str = include_str!("../../config/eds/tandem-sim-encoder.eds");

/// Why an EDS cannot become an emulated dictionary (a bug in `config/eds/`, caught by tests).
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum OdError {
    #[error("{origin}: 0x{index:04X}:{sub}: data type {data_type} is not one the emulator holds")]
    UnsupportedType { origin: String, index: u16, sub: u8, data_type: &'static str },
    #[error("{origin}: 0x{index:04X}:{sub}: DefaultValue: {message}")]
    BadDefault { origin: String, index: u16, sub: u8, message: String },
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    Unsigned(u8),
    Signed(u8),
    /// Index into `ObjectDictionary::texts`.
    Text(usize),
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Slot {
    index: u16,
    sub: u8,
    kind: Kind,
    access: AccessType,
    mappable: bool,
    value: u64,
    default: u64,
}

impl Slot {
    fn bits(&self) -> u32 {
        match self.kind {
            Kind::Unsigned(b) | Kind::Signed(b) => u32::from(b),
            Kind::Text(_) => 0,
        }
    }

    fn can_map(&self, kind: PdoKind) -> bool {
        self.mappable
            && match kind {
                PdoKind::Rpdo => matches!(self.access, AccessType::Wo | AccessType::Rw | AccessType::Rww),
                PdoKind::Tpdo => {
                    matches!(self.access, AccessType::Ro | AccessType::Rw | AccessType::Rwr | AccessType::Const)
                }
            }
    }
}

fn mask(bits: u32) -> u64 {
    if bits >= 64 { u64::MAX } else { (1u64 << bits) - 1 }
}

/// Sign-extend the low `bits` of `raw`.
fn signed(raw: u64, bits: u32) -> i64 {
    if bits == 0 || bits >= 64 {
        return raw as i64;
    }
    let shift = 64 - bits;
    // Reinterpreting the bit pattern is the point.
    ((raw << shift) as i64) >> shift
}

/// One device's dictionary.
#[derive(Debug, Clone)]
pub struct ObjectDictionary {
    slots: Vec<Slot>,
    texts: Vec<String>,
}

impl ObjectDictionary {
    /// Every value-holding entry of `eds`, with its DefaultValue (`$NODEID` = `node`).
    pub fn from_eds(eds: &Eds, node: u8) -> Result<Self, OdError> {
        let mut slots = Vec::new();
        let mut texts = Vec::new();
        for obj in eds.objects.values() {
            for e in obj.subs.values() {
                slots.push(slot(eds, e, node, &mut texts)?);
            }
        }
        slots.sort_by_key(|s| (s.index, s.sub));
        Ok(Self { slots, texts })
    }

    fn position(&self, index: u16, sub: u8) -> Result<usize, SdoAbortCode> {
        self.slots.binary_search_by_key(&(index, sub), |s| (s.index, s.sub)).map_err(|at| {
            let index_known = self.slots.get(at).is_some_and(|s| s.index == index)
                || at.checked_sub(1).and_then(|p| self.slots.get(p)).is_some_and(|s| s.index == index);
            if index_known { SdoAbortCode::SUBINDEX_DOES_NOT_EXIST } else { SdoAbortCode::OBJECT_DOES_NOT_EXIST }
        })
    }

    /// Whether `index:sub` is in the dictionary.
    pub fn contains(&self, index: u16, sub: u8) -> bool {
        self.position(index, sub).is_ok()
    }

    /// Every `(index, sub, access, bits, mappable)` served, in order (bits 0 for strings).
    pub fn entries(&self) -> impl Iterator<Item = (u16, u8, AccessType, u32, bool)> + '_ {
        self.slots.iter().map(|s| (s.index, s.sub, s.access, s.bits(), s.mappable))
    }

    /// The raw (zero-extended) value; 0 for an absent object or a string.
    pub fn get(&self, index: u16, sub: u8) -> u64 {
        self.position(index, sub).ok().and_then(|p| self.slots.get(p)).map_or(0, |s| s.value)
    }

    /// The value sign-extended from its size (for INTEGERn objects).
    pub fn get_signed(&self, index: u16, sub: u8) -> i64 {
        match self.position(index, sub).ok().and_then(|p| self.slots.get(p)) {
            Some(s) => signed(s.value, s.bits()),
            None => 0,
        }
    }

    /// Set a value without the SDO rules (the device's own process data and settings).
    /// Returns false for an absent object.
    pub fn set(&mut self, index: u16, sub: u8, value: u64) -> bool {
        match self.position(index, sub).ok().and_then(|p| self.slots.get_mut(p)) {
            Some(s) => {
                s.value = value & mask(s.bits());
                true
            }
            None => false,
        }
    }

    /// As [`set`](Self::set), and make it the value a reset returns to (per-device settings
    /// that the EDS cannot know: resolution, gear, serial number).
    pub fn set_default(&mut self, index: u16, sub: u8, value: u64) -> bool {
        match self.position(index, sub).ok().and_then(|p| self.slots.get_mut(p)) {
            Some(s) => {
                s.value = value & mask(s.bits());
                s.default = s.value;
                true
            }
            None => false,
        }
    }

    /// Put every object in `range` back to its default (NMT reset node / communication).
    pub fn reset(&mut self, range: RangeInclusive<u16>) {
        for s in self.slots.iter_mut().filter(|s| range.contains(&s.index)) {
            s.value = s.default;
        }
    }

    /// The value as an SDO upload carries it.
    pub fn read(&self, index: u16, sub: u8, out: &mut SdoBuf) -> Result<(), SdoAbortCode> {
        let s = self.slots.get(self.position(index, sub)?).ok_or(SdoAbortCode::GENERAL)?;
        if !s.access.readable() {
            return Err(SdoAbortCode::WRITE_ONLY);
        }
        let r = match s.kind {
            Kind::Text(t) => out.set(self.texts.get(t).map_or(&[][..], |t| t.as_bytes())),
            Kind::Unsigned(b) | Kind::Signed(b) => {
                let n = usize::from(b).div_ceil(8);
                out.set(s.value.to_le_bytes().get(..n).unwrap_or(&[]))
            }
        };
        r.map_err(|_| SdoAbortCode::OUT_OF_MEMORY)
    }

    /// Check an SDO write against access, size and the PDO rules; on success the raw value
    /// to store (the caller checks values of its own objects, then calls [`set`](Self::set)).
    pub fn check_write(&self, index: u16, sub: u8, value: &[u8]) -> Result<u64, SdoAbortCode> {
        let s = self.slots.get(self.position(index, sub)?).ok_or(SdoAbortCode::GENERAL)?;
        if !s.access.writable() {
            return Err(SdoAbortCode::READ_ONLY);
        }
        let n = match s.kind {
            Kind::Unsigned(b) | Kind::Signed(b) => usize::from(b).div_ceil(8),
            Kind::Text(_) => return Err(SdoAbortCode::READ_ONLY),
        };
        if value.len() != n {
            return Err(SdoAbortCode::TYPE_MISMATCH);
        }
        let mut b = [0u8; 8];
        b.get_mut(..n).ok_or(SdoAbortCode::TYPE_MISMATCH)?.copy_from_slice(value);
        let raw = u64::from_le_bytes(b);
        self.check_pdo_write(index, sub, raw)?;
        Ok(raw)
    }

    fn check_pdo_write(&self, index: u16, sub: u8, raw: u64) -> Result<(), SdoAbortCode> {
        let Some((kind, n, is_map)) = pdo_of(index) else { return Ok(()) };
        let comm = kind.comm_index(n);
        let cob = self.get(comm, od::PDO_SUB_COB_ID) as u32;
        let valid = cob & od::PDO_COB_ID_INVALID == 0;
        if is_map {
            if valid {
                return Err(SdoAbortCode::DEVICE_STATE);
            }
            let map = kind.map_index(n);
            if sub == 0 {
                let count = raw as usize;
                if count > MAX_ENTRIES {
                    return Err(SdoAbortCode::PDO_LENGTH_EXCEEDED);
                }
                let mut total = 0u32;
                for k in 1..=count {
                    // count <= 8.
                    let e = MapEntry::from_raw(self.get(map, k as u8) as u32);
                    self.check_entry(kind, e)?;
                    total += u32::from(e.bits);
                }
                if total > MAX_BITS {
                    return Err(SdoAbortCode::PDO_LENGTH_EXCEEDED);
                }
            } else {
                if self.get(map, 0) != 0 {
                    return Err(SdoAbortCode::PARAMETER_INCOMPATIBLE);
                }
                self.check_entry(kind, MapEntry::from_raw(raw as u32))?;
            }
            return Ok(());
        }
        match sub {
            od::PDO_SUB_COB_ID => {
                let new = raw as u32;
                if new & 0x2000_0000 != 0 || new & 0x1FFF_FFFF > 0x7FF {
                    return Err(SdoAbortCode::INVALID_VALUE);
                }
                // CiA 301: the id of a valid PDO may not change; disable it first.
                let new_valid = new & od::PDO_COB_ID_INVALID == 0;
                if valid && new_valid && (new & 0x7FF) != (cob & 0x7FF) {
                    return Err(SdoAbortCode::INVALID_VALUE);
                }
                Ok(())
            }
            od::PDO_SUB_TRANSMISSION_TYPE => match raw {
                0..=240 | 254 | 255 => Ok(()),
                _ => Err(SdoAbortCode::INVALID_VALUE),
            },
            _ => Ok(()),
        }
    }

    /// An entry a master may put in a `kind` mapping: an object that exists, maps that way,
    /// and is mapped at its full size.
    fn check_entry(&self, kind: PdoKind, e: MapEntry) -> Result<(), SdoAbortCode> {
        let s = self.position(e.index, e.sub).ok().and_then(|p| self.slots.get(p)).ok_or(SdoAbortCode::NOT_MAPPABLE)?;
        if !s.can_map(kind) || s.bits() != u32::from(e.bits) {
            return Err(SdoAbortCode::NOT_MAPPABLE);
        }
        Ok(())
    }

    /// The COB-ID of PDO `n` if it is valid (bit 31 clear).
    pub fn pdo_cob_id(&self, kind: PdoKind, n: u16) -> Option<u16> {
        let cob = self.get(kind.comm_index(n), od::PDO_SUB_COB_ID) as u32;
        // Masked to 11 bits; 29-bit ids are refused on write.
        (cob & od::PDO_COB_ID_INVALID == 0 && self.contains(kind.comm_index(n), 1)).then_some((cob & 0x7FF) as u16)
    }

    pub fn transmission_type(&self, kind: PdoKind, n: u16) -> u8 {
        self.get(kind.comm_index(n), od::PDO_SUB_TRANSMISSION_TYPE) as u8
    }

    /// Entry `k` (1-based) of PDO `n`'s mapping, for `k` in 1..=sub0.
    fn entry(&self, kind: PdoKind, n: u16, k: u8) -> MapEntry {
        MapEntry::from_raw(self.get(kind.map_index(n), k) as u32)
    }

    fn mapped_count(&self, kind: PdoKind, n: u16) -> u8 {
        // Writes keep sub0 <= 8.
        (self.get(kind.map_index(n), 0) as u8).min(MAX_ENTRIES as u8)
    }

    /// Bytes PDO `n` carries under its current mapping.
    pub fn pdo_len(&self, kind: PdoKind, n: u16) -> usize {
        let bits: u32 = (1..=self.mapped_count(kind, n)).map(|k| u32::from(self.entry(kind, n, k).bits)).sum();
        bits.div_ceil(8) as usize
    }

    /// TPDO `n` as its mapping lays out the current values, from byte 0 in entry order, little
    /// endian. `None` if it is disabled or maps nothing.
    pub fn tpdo_frame(&self, n: u16) -> Option<Frame> {
        let id = self.pdo_cob_id(PdoKind::Tpdo, n)?;
        let count = self.mapped_count(PdoKind::Tpdo, n);
        if count == 0 {
            return None;
        }
        let mut acc = 0u64;
        let mut at = 0u32;
        for k in 1..=count {
            let e = self.entry(PdoKind::Tpdo, n, k);
            let bits = u32::from(e.bits);
            if at + bits > MAX_BITS {
                break;
            }
            acc |= (self.get(e.index, e.sub) & mask(bits)) << at;
            at += bits;
        }
        let len = at.div_ceil(8) as usize;
        Frame::new(id, acc.to_le_bytes().get(..len).unwrap_or(&[])).ok()
    }

    /// Split an RPDO payload into its mapped values: `(index, sub, raw)` for each entry, in
    /// order, into `out`; returns how many. The caller checked the payload is long enough.
    pub fn rpdo_values(&self, n: u16, payload: &[u8], out: &mut [(u16, u8, u64); MAX_ENTRIES]) -> usize {
        let mut b = [0u8; 8];
        let len = payload.len().min(8);
        b[..len].copy_from_slice(&payload[..len]);
        let data = u64::from_le_bytes(b);
        let mut at = 0u32;
        let mut k = 0;
        for slot in out.iter_mut().take(usize::from(self.mapped_count(PdoKind::Rpdo, n))) {
            let e = self.entry(PdoKind::Rpdo, n, (k + 1) as u8);
            let bits = u32::from(e.bits);
            if at + bits > MAX_BITS {
                break;
            }
            *slot = (e.index, e.sub, (data >> at) & mask(bits));
            at += bits;
            k += 1;
        }
        k
    }
}

/// (kind, n, is mapping record) for a PDO communication or mapping index.
fn pdo_of(index: u16) -> Option<(PdoKind, u16, bool)> {
    Some(match index {
        0x1400..=0x15FF => (PdoKind::Rpdo, index - 0x1400 + 1, false),
        0x1600..=0x17FF => (PdoKind::Rpdo, index - 0x1600 + 1, true),
        0x1800..=0x19FF => (PdoKind::Tpdo, index - 0x1800 + 1, false),
        0x1A00..=0x1BFF => (PdoKind::Tpdo, index - 0x1A00 + 1, true),
        _ => return None,
    })
}

fn slot(eds: &Eds, e: &ObjectEntry, node: u8, texts: &mut Vec<String>) -> Result<Slot, OdError> {
    let bad = |message: String| OdError::BadDefault { origin: eds.origin.clone(), index: e.index, sub: e.sub, message };
    let kind = match e.data_type {
        DataType::Boolean | DataType::Unsigned8 => Kind::Unsigned(8),
        DataType::Unsigned16 => Kind::Unsigned(16),
        DataType::Unsigned32 => Kind::Unsigned(32),
        DataType::Integer8 => Kind::Signed(8),
        DataType::Integer16 => Kind::Signed(16),
        DataType::Integer32 => Kind::Signed(32),
        DataType::VisibleString => {
            texts.push(e.default_value.as_ref().map(|v| v.text.clone()).unwrap_or_default());
            Kind::Text(texts.len() - 1)
        }
        other => {
            return Err(OdError::UnsupportedType {
                origin: eds.origin.clone(),
                index: e.index,
                sub: e.sub,
                data_type: other.name(),
            });
        }
    };
    let value = match (kind, &e.default_value) {
        (Kind::Text(_), _) | (_, None) => 0,
        (Kind::Unsigned(b) | Kind::Signed(b), Some(v)) => {
            let n = v.integer(Some(node)).map_err(|err| bad(err.to_string()))?;
            // Negative defaults of INTEGERn objects are kept as their bit pattern.
            (n as u64) & mask(u32::from(b))
        }
    };
    Ok(Slot { index: e.index, sub: e.sub, kind, access: e.access, mappable: e.pdo_mapping, value, default: value })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn drive() -> ObjectDictionary {
        let eds = Eds::parse(DRIVE_EDS, "tandem-sim-drive.eds").unwrap();
        ObjectDictionary::from_eds(&eds, 3).unwrap()
    }

    #[test]
    fn defaults_node_ids_and_lookup_errors() {
        let d = drive();
        assert_eq!(d.get(0x1400, 1), 0x203);
        assert_eq!(d.get(0x1800, 1), 0x4000_0183);
        assert_eq!(d.get(0x1017, 0), 0);
        assert_eq!(d.position(0x1018, 9), Err(SdoAbortCode::SUBINDEX_DOES_NOT_EXIST));
        assert_eq!(d.position(0x2000, 0), Err(SdoAbortCode::OBJECT_DOES_NOT_EXIST));
        assert_eq!(d.position(0x0FFF, 0), Err(SdoAbortCode::OBJECT_DOES_NOT_EXIST));
        let mut buf = SdoBuf::new();
        d.read(0x1008, 0, &mut buf).unwrap();
        assert_eq!(buf.as_slice(), b"tandem-sim CiA 402 drive");
        assert_eq!(d.tpdo_frame(1).map(|f| f.payload().len()), Some(2));
    }

    #[test]
    fn mapping_rules() {
        let mut d = drive();
        let w = |d: &ObjectDictionary, i, s, v: u32| d.check_write(i, s, &v.to_le_bytes());
        assert_eq!(w(&d, 0x1A00, 1, 0x6064_0020), Err(SdoAbortCode::DEVICE_STATE));
        d.set(0x1800, 1, 0xC000_0183);
        assert_eq!(w(&d, 0x1A00, 1, 0x6064_0020), Err(SdoAbortCode::PARAMETER_INCOMPATIBLE));
        d.set(0x1A00, 0, 0);
        assert_eq!(w(&d, 0x1A00, 1, 0x6064_0020), Ok(0x6064_0020));
        assert_eq!(w(&d, 0x1A00, 1, 0x6064_0010), Err(SdoAbortCode::NOT_MAPPABLE), "wrong length");
        assert_eq!(w(&d, 0x1A00, 1, 0x6040_0010), Err(SdoAbortCode::NOT_MAPPABLE), "RPDO-side object");
        assert_eq!(w(&d, 0x1A00, 1, 0x6072_0010), Err(SdoAbortCode::NOT_MAPPABLE), "not mappable");
        assert_eq!(w(&d, 0x1A00, 1, 0x2000_0010), Err(SdoAbortCode::NOT_MAPPABLE), "absent");
        for k in 1..=3 {
            d.set(0x1A00, k, 0x6064_0020);
        }
        assert_eq!(d.check_write(0x1A00, 0, &[3]), Err(SdoAbortCode::PDO_LENGTH_EXCEEDED));
        assert_eq!(d.check_write(0x1A00, 0, &[9]), Err(SdoAbortCode::PDO_LENGTH_EXCEEDED));
        assert_eq!(d.check_write(0x1A00, 0, &[2]), Ok(2));
        assert_eq!(d.check_write(0x1800, 2, &[252]), Err(SdoAbortCode::INVALID_VALUE));
        assert_eq!(w(&d, 0x1400, 1, 0x205), Err(SdoAbortCode::INVALID_VALUE), "new id while valid");
        assert_eq!(w(&d, 0x1400, 1, 0x8000_0203), Ok(0x8000_0203));
        assert_eq!(d.check_write(0x6041, 0, &[0, 0]), Err(SdoAbortCode::READ_ONLY));
        assert_eq!(d.check_write(0x6040, 0, &[0]), Err(SdoAbortCode::TYPE_MISMATCH));
        d.set(0x6071, 0, (-5i16) as u16 as u64);
        assert_eq!(d.get_signed(0x6071, 0), -5);
        let mut vals = [(0, 0, 0); MAX_ENTRIES];
        assert_eq!(d.rpdo_values(1, &[0x0F, 0x00], &mut vals), 1);
        assert_eq!(vals[0], (0x6040, 0, 0x000F));
    }
}
