//! CiA 306 electronic data sheets (EDS) and device configuration files (DCF): what a drive
//! says it has, so tandemd can check a configuration against it before touching the bus.
//!
//! The format is INI text. Sections tandem reads:
//!
//! ```text
//! [FileInfo]            FileName=drive.eds  EDSVersion=4.0 ...
//! [DeviceInfo]          VendorName=...  VendorNumber=0x555  ProductName=...  ProductNumber=...
//! [DeviceComissioning]  NodeID=0x10     (DCF only; the spelling is CiA 306's)
//! [MandatoryObjects]    SupportedObjects=3  1=0x1000  2=0x1001  3=0x1018
//! [OptionalObjects] [ManufacturerObjects]       the same list form
//! [1018]                ParameterName=Identity object  ObjectType=0x9  SubNumber=5
//! [1018sub1]            ParameterName=Vendor-ID  ObjectType=0x7  DataType=0x0007
//!                       AccessType=ro  DefaultValue=0x555  PDOMapping=0
//! [6040]                a VAR has its fields in the object section itself (sub 0)
//! [3004]                CompactSubObj=3 (an ARRAY whose subs are not written out;
//! [3004Name]            1=Name of sub 1 ... optional names)
//! ```
//!
//! ObjectType 0x7 VAR, 0x8 ARRAY, 0x9 RECORD (and 0x0 NULL, 0x2 DOMAIN, 0x5 DEFTYPE,
//! 0x6 DEFSTRUCT). AccessType ro, wo, rw, rwr (rw, mapped to a TPDO), rww (rw, mapped to an
//! RPDO), const. Numbers are `0x` hex, `0`-prefixed octal or decimal; DefaultValue may add
//! `$NODEID`, e.g. `$NODEID+0x180`. Keys and section names are case-insensitive; `;` starts a
//! comment line. Unknown sections and keys are kept out of the way, not rejected, because
//! vendor tools add their own.
//!
//! Why a hand-written reader: errors have to name the file, line and key (CONVENTIONS.md §8),
//! and the INI crates looked at (`rust-ini` 0.21, `configparser`) give a line only for syntax
//! errors, not for the keys they return. The one CANopen EDS crate found (`canopen-host`)
//! skips VISIBLE_STRING objects and pulls in socketcan 3 beside our socketcan 4. The format is
//! small enough that 150 lines of reader cost less than either.

use std::collections::BTreeMap;

use thiserror::Error;

/// A CiA 301 basic data type (DataType key). Codes outside 0x0001..=0x001B, such as the
/// manufacturer-specific complex types 0x0040.., are kept as `Other`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum DataType {
    Boolean,
    Integer8,
    Integer16,
    Integer32,
    Unsigned8,
    Unsigned16,
    Unsigned32,
    Real32,
    VisibleString,
    OctetString,
    UnicodeString,
    TimeOfDay,
    TimeDifference,
    Domain,
    Integer24,
    Real64,
    Integer40,
    Integer48,
    Integer56,
    Integer64,
    Unsigned24,
    Unsigned40,
    Unsigned48,
    Unsigned56,
    Unsigned64,
    /// 0x000E, 0x0017 (not basic types) and anything above 0x001B.
    Other(u16),
}

impl DataType {
    pub fn from_code(code: u16) -> Self {
        match code {
            0x0001 => Self::Boolean,
            0x0002 => Self::Integer8,
            0x0003 => Self::Integer16,
            0x0004 => Self::Integer32,
            0x0005 => Self::Unsigned8,
            0x0006 => Self::Unsigned16,
            0x0007 => Self::Unsigned32,
            0x0008 => Self::Real32,
            0x0009 => Self::VisibleString,
            0x000A => Self::OctetString,
            0x000B => Self::UnicodeString,
            0x000C => Self::TimeOfDay,
            0x000D => Self::TimeDifference,
            0x000F => Self::Domain,
            0x0010 => Self::Integer24,
            0x0011 => Self::Real64,
            0x0012 => Self::Integer40,
            0x0013 => Self::Integer48,
            0x0014 => Self::Integer56,
            0x0015 => Self::Integer64,
            0x0016 => Self::Unsigned24,
            0x0018 => Self::Unsigned40,
            0x0019 => Self::Unsigned48,
            0x001A => Self::Unsigned56,
            0x001B => Self::Unsigned64,
            _ => Self::Other(code),
        }
    }

    /// Size of a value in bits; `None` for strings, domains and unknown types.
    pub fn bits(self) -> Option<u32> {
        Some(match self {
            Self::Boolean => 1,
            Self::Integer8 | Self::Unsigned8 => 8,
            Self::Integer16 | Self::Unsigned16 => 16,
            Self::Integer24 | Self::Unsigned24 => 24,
            Self::Integer32 | Self::Unsigned32 | Self::Real32 => 32,
            Self::Integer40 | Self::Unsigned40 => 40,
            Self::Integer48 | Self::Unsigned48 | Self::TimeOfDay | Self::TimeDifference => 48,
            Self::Integer56 | Self::Unsigned56 => 56,
            Self::Integer64 | Self::Unsigned64 | Self::Real64 => 64,
            Self::VisibleString | Self::OctetString | Self::UnicodeString | Self::Domain | Self::Other(_) => {
                return None;
            }
        })
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::Boolean => "BOOLEAN",
            Self::Integer8 => "INTEGER8",
            Self::Integer16 => "INTEGER16",
            Self::Integer32 => "INTEGER32",
            Self::Unsigned8 => "UNSIGNED8",
            Self::Unsigned16 => "UNSIGNED16",
            Self::Unsigned32 => "UNSIGNED32",
            Self::Real32 => "REAL32",
            Self::VisibleString => "VISIBLE_STRING",
            Self::OctetString => "OCTET_STRING",
            Self::UnicodeString => "UNICODE_STRING",
            Self::TimeOfDay => "TIME_OF_DAY",
            Self::TimeDifference => "TIME_DIFFERENCE",
            Self::Domain => "DOMAIN",
            Self::Integer24 => "INTEGER24",
            Self::Real64 => "REAL64",
            Self::Integer40 => "INTEGER40",
            Self::Integer48 => "INTEGER48",
            Self::Integer56 => "INTEGER56",
            Self::Integer64 => "INTEGER64",
            Self::Unsigned24 => "UNSIGNED24",
            Self::Unsigned40 => "UNSIGNED40",
            Self::Unsigned48 => "UNSIGNED48",
            Self::Unsigned56 => "UNSIGNED56",
            Self::Unsigned64 => "UNSIGNED64",
            Self::Other(_) => "non-basic type",
        }
    }
}

/// ObjectType key.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ObjectType {
    Null,
    Domain,
    DefType,
    DefStruct,
    Var,
    Array,
    Record,
}

impl ObjectType {
    fn from_code(code: i128) -> Option<Self> {
        Some(match code {
            0x0 => Self::Null,
            0x2 => Self::Domain,
            0x5 => Self::DefType,
            0x6 => Self::DefStruct,
            0x7 => Self::Var,
            0x8 => Self::Array,
            0x9 => Self::Record,
            _ => return None,
        })
    }

    /// Holds a value itself (rather than sub-objects).
    pub fn is_value(self) -> bool {
        matches!(self, Self::Var | Self::Domain | Self::DefType)
    }
}

/// AccessType key.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum AccessType {
    Ro,
    Wo,
    Rw,
    /// Read/write, intended for TPDOs (process input).
    Rwr,
    /// Read/write, intended for RPDOs (process output).
    Rww,
    Const,
}

impl AccessType {
    fn parse(s: &str) -> Option<Self> {
        Some(match s.to_ascii_lowercase().as_str() {
            "ro" => Self::Ro,
            "wo" => Self::Wo,
            "rw" => Self::Rw,
            "rwr" => Self::Rwr,
            "rww" => Self::Rww,
            "const" => Self::Const,
            _ => return None,
        })
    }

    pub fn readable(self) -> bool {
        !matches!(self, Self::Wo)
    }

    pub fn writable(self) -> bool {
        matches!(self, Self::Wo | Self::Rw | Self::Rwr | Self::Rww)
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::Ro => "ro",
            Self::Wo => "wo",
            Self::Rw => "rw",
            Self::Rwr => "rwr",
            Self::Rww => "rww",
            Self::Const => "const",
        }
    }
}

/// A value as written in the file (DefaultValue, ParameterValue, LowLimit, HighLimit), with
/// its line. Numbers are evaluated on demand because the same key holds strings and reals.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RawValue {
    pub text: String,
    pub line: usize,
}

impl RawValue {
    /// The value as an integer, with `$NODEID` replaced by `node_id` (an error if it is used
    /// and no node id is known).
    pub fn integer(&self, node_id: Option<u8>) -> Result<i128, NumberError> {
        eval_integer(&self.text, node_id)
    }
}

/// Why a number in an EDS did not parse.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum NumberError {
    #[error("`{0}` is not a number (0x hex, 0 octal or decimal)")]
    NotANumber(String),
    #[error("`{0}` uses $NODEID but no node id is known")]
    NoNodeId(String),
}

/// Evaluate `0x1A`, `017` (octal), `-5`, `$NODEID+0x180` or `0x180+$NODEID`.
pub fn eval_integer(text: &str, node_id: Option<u8>) -> Result<i128, NumberError> {
    let mut sum: i128 = 0;
    for term in text.split('+') {
        let term = term.trim();
        if term.eq_ignore_ascii_case("$NODEID") {
            sum += i128::from(node_id.ok_or_else(|| NumberError::NoNodeId(text.to_string()))?);
        } else {
            sum += number(term).ok_or_else(|| NumberError::NotANumber(text.to_string()))?;
        }
    }
    Ok(sum)
}

fn number(s: &str) -> Option<i128> {
    let (neg, digits) = match s.strip_prefix('-') {
        Some(rest) => (true, rest),
        None => (false, s),
    };
    let v = if let Some(hex) = digits.strip_prefix("0x").or_else(|| digits.strip_prefix("0X")) {
        i128::from_str_radix(hex, 16).ok()?
    } else if digits.len() > 1 && digits.starts_with('0') {
        i128::from_str_radix(&digits[1..], 8).ok()?
    } else {
        digits.parse::<i128>().ok()?
    };
    // from_str_radix accepts a sign of its own; a second one is not a CiA 306 number.
    if digits.starts_with(['+', '-']) || digits.get(2..).is_some_and(|d| d.starts_with(['+', '-'])) {
        return None;
    }
    Some(if neg { -v } else { v })
}

/// One value-holding entry: a VAR object (sub 0) or one sub-object of an ARRAY / RECORD.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ObjectEntry {
    pub index: u16,
    pub sub: u8,
    pub name: String,
    pub object_type: ObjectType,
    pub data_type: DataType,
    pub access: AccessType,
    pub pdo_mapping: bool,
    pub default_value: Option<RawValue>,
    /// DCF: the value configured for this device.
    pub parameter_value: Option<RawValue>,
    pub low_limit: Option<RawValue>,
    pub high_limit: Option<RawValue>,
    /// The line of the section header, and of the AccessType, PDOMapping and DataType keys
    /// (the header's line when the key is absent), for messages.
    pub line: usize,
    pub access_line: usize,
    pub pdo_mapping_line: usize,
    pub data_type_line: usize,
}

/// An object section `[xxxx]`: its own fields, and for ARRAY / RECORD the sub-objects.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Object {
    pub index: u16,
    pub name: String,
    pub object_type: ObjectType,
    /// SubNumber (or CompactSubObj + 1): how many sub-objects the file says there are.
    pub sub_number: Option<u8>,
    pub line: usize,
    pub subs: BTreeMap<u8, ObjectEntry>,
}

/// [DeviceInfo], the keys tandem uses.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct DeviceInfo {
    pub vendor_name: Option<String>,
    pub vendor_number: Option<u32>,
    pub product_name: Option<String>,
    pub product_number: Option<u32>,
    pub revision_number: Option<u32>,
    pub nr_of_rxpdo: Option<u16>,
    pub nr_of_txpdo: Option<u16>,
}

/// [FileInfo], the keys tandem shows.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct FileInfo {
    pub file_name: Option<String>,
    pub file_version: Option<String>,
    pub eds_version: Option<String>,
    pub description: Option<String>,
    pub created_by: Option<String>,
}

/// A parsed EDS or DCF.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Eds {
    /// What the file is called in messages (usually its file name).
    pub origin: String,
    pub file_info: FileInfo,
    pub device_info: DeviceInfo,
    /// DCF `[DeviceComissioning]` NodeID.
    pub node_id: Option<u8>,
    pub mandatory_objects: Vec<u16>,
    pub optional_objects: Vec<u16>,
    pub manufacturer_objects: Vec<u16>,
    pub objects: BTreeMap<u16, Object>,
}

/// A parse error: file, line and key (or section) and what is wrong.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
#[error("{origin}:{line}: {key}: {kind}")]
pub struct EdsError {
    pub origin: String,
    pub line: usize,
    /// The key, or the section name in brackets when the problem is the section.
    pub key: String,
    pub kind: EdsErrorKind,
}

#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum EdsErrorKind {
    #[error("not a [section], key=value or ;comment line")]
    Syntax,
    #[error("key outside any section")]
    NoSection,
    #[error("section appears twice (first at line {0})")]
    DuplicateSection(usize),
    #[error("key appears twice in the section (first at line {0})")]
    DuplicateKey(usize),
    #[error(transparent)]
    Number(#[from] NumberError),
    #[error("{0} is out of range for this key")]
    OutOfRange(i128),
    #[error("unknown ObjectType {0}")]
    UnknownObjectType(i128),
    #[error("unknown AccessType `{0}` (ro, wo, rw, rwr, rww or const)")]
    UnknownAccessType(String),
    #[error("missing; a value-holding object needs it")]
    Missing,
    #[error("sub-object section without its object section [{0:04X}]")]
    Orphan(u16),
}

/// What tandem wants to do with an object.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Want {
    Read,
    Write,
    /// Map into an RPDO (master -> device).
    MapRx,
    /// Map into a TPDO (device -> master).
    MapTx,
}

/// Why the file does not allow what tandem wants. The message is one line naming the object.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum EdsCheckError {
    #[error("{object} is not in {origin}")]
    Missing { object: String, origin: String },
    #[error("{object} is {access} in {origin} (line {line}), cannot be {verb}")]
    Access { object: String, origin: String, line: usize, access: &'static str, verb: &'static str },
    #[error("{object} is not PDO-mappable in {origin} (line {line})")]
    NotMappable { object: String, origin: String, line: usize },
    #[error("{object} is {data_type} ({have}) in {origin} (line {line}), not {want_bits} bits")]
    Size { object: String, origin: String, line: usize, data_type: &'static str, have: String, want_bits: u32 },
}

/// CiA 301 / 402 names of the objects tandem uses, for messages about objects a file lacks.
pub fn standard_name(index: u16, sub: u8) -> Option<&'static str> {
    use crate::cia301::od;
    Some(match (index, sub) {
        (od::DEVICE_TYPE, 0) => "Device type",
        (od::ERROR_REGISTER, 0) => "Error register",
        (0x1008, 0) => "Manufacturer device name",
        (od::HEARTBEAT_CONSUMER, _) => "Consumer heartbeat time",
        (od::HEARTBEAT_PRODUCER, 0) => "Producer heartbeat time",
        (od::IDENTITY, _) => "Identity object",
        (0x1400..=0x15FF, _) => "RPDO communication parameter",
        (0x1600..=0x17FF, _) => "RPDO mapping parameter",
        (0x1800..=0x19FF, _) => "TPDO communication parameter",
        (0x1A00..=0x1BFF, _) => "TPDO mapping parameter",
        (od::ABORT_CONNECTION, 0) => "Abort connection option code",
        (od::ERROR_CODE, 0) => "Error code",
        (od::CONTROLWORD, 0) => "Controlword",
        (od::STATUSWORD, 0) => "Statusword",
        (od::MODES_OF_OPERATION, 0) => "Modes of operation",
        (od::MODES_DISPLAY, 0) => "Modes of operation display",
        (od::POSITION_ACTUAL, 0) => "Position actual value",
        (od::VELOCITY_ACTUAL, 0) => "Velocity actual value",
        (od::TARGET_TORQUE, 0) => "Target torque",
        (od::MAX_TORQUE, 0) => "Max torque",
        (od::RATED_CURRENT, 0) => "Motor rated current",
        (od::RATED_TORQUE, 0) => "Motor rated torque",
        (od::TORQUE_ACTUAL, 0) => "Torque actual value",
        (od::POSITION_ENCODER_RESOLUTION, _) => "Position encoder resolution",
        (od::INTERPOLATION_PERIOD, _) => "Interpolation time period",
        (od::SUPPORTED_MODES, 0) => "Supported drive modes",
        _ => return None,
    })
}

// ---------------------------------------------------------------------------------------------
// INI reader

#[derive(Debug)]
struct Key<'a> {
    name: &'a str,
    value: &'a str,
    line: usize,
}

#[derive(Debug)]
struct Section<'a> {
    name: &'a str,
    line: usize,
    keys: Vec<Key<'a>>,
}

impl<'a> Section<'a> {
    fn get(&self, key: &str) -> Option<&Key<'a>> {
        self.keys.iter().find(|k| k.name.eq_ignore_ascii_case(key))
    }
}

fn read_ini<'a>(text: &'a str, origin: &str) -> Result<Vec<Section<'a>>, EdsError> {
    let err = |line, key: &str, kind| EdsError { origin: origin.to_string(), line, key: key.to_string(), kind };
    let mut sections: Vec<Section<'a>> = Vec::new();
    for (i, raw) in text.lines().enumerate() {
        let line = i + 1;
        let l = raw.trim();
        if l.is_empty() || l.starts_with(';') {
            continue;
        }
        if let Some(name) = l.strip_prefix('[').and_then(|r| r.strip_suffix(']')) {
            let name = name.trim();
            if let Some(first) = sections.iter().find(|s| s.name.eq_ignore_ascii_case(name)) {
                return Err(err(line, &format!("[{name}]"), EdsErrorKind::DuplicateSection(first.line)));
            }
            sections.push(Section { name, line, keys: Vec::new() });
            continue;
        }
        let Some((k, v)) = l.split_once('=') else { return Err(err(line, l, EdsErrorKind::Syntax)) };
        let (name, value) = (k.trim(), v.trim());
        let Some(section) = sections.last_mut() else { return Err(err(line, name, EdsErrorKind::NoSection)) };
        if let Some(first) = section.get(name) {
            return Err(err(line, name, EdsErrorKind::DuplicateKey(first.line)));
        }
        section.keys.push(Key { name, value, line });
    }
    Ok(sections)
}

enum SectionKind {
    Object(u16),
    Sub(u16, u8),
    CompactNames(u16),
    Other,
}

fn section_kind(name: &str) -> SectionKind {
    let hex4 = |s: &str| (s.len() == 4).then(|| u16::from_str_radix(s, 16).ok()).flatten();
    if let Some(index) = hex4(name) {
        return SectionKind::Object(index);
    }
    let (Some(head), Some(tail)) = (name.get(..4), name.get(4..)) else { return SectionKind::Other };
    let Some(index) = hex4(head) else { return SectionKind::Other };
    let lower = tail.to_ascii_lowercase();
    if let Some(sub) = lower.strip_prefix("sub")
        && (1..=2).contains(&sub.len())
        && let Ok(sub) = u8::from_str_radix(sub, 16)
    {
        return SectionKind::Sub(index, sub);
    }
    if lower == "name" { SectionKind::CompactNames(index) } else { SectionKind::Other }
}

struct Ctx<'o> {
    origin: &'o str,
}

impl Ctx<'_> {
    fn err(&self, line: usize, key: &str, kind: EdsErrorKind) -> EdsError {
        EdsError { origin: self.origin.to_string(), line, key: key.to_string(), kind }
    }

    fn int(&self, k: &Key<'_>) -> Result<i128, EdsError> {
        eval_integer(k.value, None).map_err(|e| self.err(k.line, k.name, e.into()))
    }

    fn int_as<T: TryFrom<i128>>(&self, k: &Key<'_>) -> Result<T, EdsError> {
        let v = self.int(k)?;
        T::try_from(v).map_err(|_| self.err(k.line, k.name, EdsErrorKind::OutOfRange(v)))
    }

    fn opt<T: TryFrom<i128>>(&self, s: &Section<'_>, key: &str) -> Result<Option<T>, EdsError> {
        s.get(key).filter(|k| !k.value.is_empty()).map(|k| self.int_as(k)).transpose()
    }

    fn object_list(&self, s: &Section<'_>) -> Result<Vec<u16>, EdsError> {
        let mut v = Vec::new();
        for k in &s.keys {
            if k.name.eq_ignore_ascii_case("SupportedObjects") {
                continue;
            }
            v.push(self.int_as(k)?);
        }
        Ok(v)
    }

    fn object_type(&self, s: &Section<'_>) -> Result<ObjectType, EdsError> {
        // CiA 306: ObjectType may be left out for a VAR.
        let Some(k) = s.get("ObjectType") else { return Ok(ObjectType::Var) };
        let code = self.int(k)?;
        ObjectType::from_code(code).ok_or_else(|| self.err(k.line, k.name, EdsErrorKind::UnknownObjectType(code)))
    }

    fn entry(&self, s: &Section<'_>, index: u16, sub: u8, object_type: ObjectType) -> Result<ObjectEntry, EdsError> {
        let missing = |key: &str| self.err(s.line, key, EdsErrorKind::Missing);
        let dt = s.get("DataType").ok_or_else(|| missing("DataType"))?;
        let at = s.get("AccessType").ok_or_else(|| missing("AccessType"))?;
        let access = AccessType::parse(at.value)
            .ok_or_else(|| self.err(at.line, at.name, EdsErrorKind::UnknownAccessType(at.value.to_string())))?;
        let pdo = s.get("PDOMapping");
        let pdo_mapping = match pdo {
            Some(k) if !k.value.is_empty() => self.int(k)? != 0,
            _ => false,
        };
        let raw = |key: &str| {
            s.get(key).filter(|k| !k.value.is_empty()).map(|k| RawValue { text: k.value.to_string(), line: k.line })
        };
        Ok(ObjectEntry {
            index,
            sub,
            name: s.get("ParameterName").map_or_else(String::new, |k| k.value.to_string()),
            object_type,
            data_type: DataType::from_code(self.int_as(dt)?),
            access,
            pdo_mapping,
            default_value: raw("DefaultValue"),
            parameter_value: raw("ParameterValue"),
            low_limit: raw("LowLimit"),
            high_limit: raw("HighLimit"),
            line: s.line,
            access_line: at.line,
            pdo_mapping_line: pdo.map_or(s.line, |k| k.line),
            data_type_line: dt.line,
        })
    }
}

impl Eds {
    /// Parse EDS or DCF text; `origin` names it in errors and check messages.
    pub fn parse(text: &str, origin: &str) -> Result<Eds, EdsError> {
        let ctx = Ctx { origin };
        let sections = read_ini(text, origin)?;
        let text_of = |s: &Section<'_>, key: &str| s.get(key).map(|k| k.value.to_string());
        let mut eds = Eds {
            origin: origin.to_string(),
            file_info: FileInfo::default(),
            device_info: DeviceInfo::default(),
            node_id: None,
            mandatory_objects: Vec::new(),
            optional_objects: Vec::new(),
            manufacturer_objects: Vec::new(),
            objects: BTreeMap::new(),
        };
        let mut names: Vec<(u16, &Section<'_>)> = Vec::new();
        for s in &sections {
            match s.name.to_ascii_lowercase().as_str() {
                "fileinfo" => {
                    eds.file_info = FileInfo {
                        file_name: text_of(s, "FileName"),
                        file_version: text_of(s, "FileVersion"),
                        eds_version: text_of(s, "EDSVersion"),
                        description: text_of(s, "Description"),
                        created_by: text_of(s, "CreatedBy"),
                    };
                    continue;
                }
                "deviceinfo" => {
                    eds.device_info = DeviceInfo {
                        vendor_name: text_of(s, "VendorName"),
                        vendor_number: ctx.opt(s, "VendorNumber")?,
                        product_name: text_of(s, "ProductName"),
                        product_number: ctx.opt(s, "ProductNumber")?,
                        revision_number: ctx.opt(s, "RevisionNumber")?,
                        nr_of_rxpdo: ctx.opt(s, "NrOfRXPDO")?,
                        nr_of_txpdo: ctx.opt(s, "NrOfTXPDO")?,
                    };
                    continue;
                }
                "devicecomissioning" | "devicecommissioning" => {
                    eds.node_id = ctx.opt(s, "NodeID")?;
                    continue;
                }
                "mandatoryobjects" => eds.mandatory_objects = ctx.object_list(s)?,
                "optionalobjects" => eds.optional_objects = ctx.object_list(s)?,
                "manufacturerobjects" => eds.manufacturer_objects = ctx.object_list(s)?,
                _ => {}
            }
            match section_kind(s.name) {
                SectionKind::Object(index) => {
                    let object_type = ctx.object_type(s)?;
                    let compact: Option<u8> = ctx.opt(s, "CompactSubObj")?;
                    let mut obj = Object {
                        index,
                        name: text_of(s, "ParameterName").unwrap_or_default(),
                        object_type,
                        sub_number: ctx.opt(s, "SubNumber")?,
                        line: s.line,
                        subs: BTreeMap::new(),
                    };
                    if object_type.is_value() {
                        obj.subs.insert(0, ctx.entry(s, index, 0, object_type)?);
                    } else if let Some(n) = compact.filter(|n| *n > 0) {
                        // CiA 306 compact storage: sub 0 is the count, subs 1..=n copy the
                        // object's own fields.
                        let template = ctx.entry(s, index, 1, ObjectType::Var)?;
                        let count = ObjectEntry {
                            sub: 0,
                            name: "Number of entries".to_string(),
                            data_type: DataType::Unsigned8,
                            access: AccessType::Ro,
                            pdo_mapping: false,
                            default_value: Some(RawValue { text: n.to_string(), line: s.line }),
                            parameter_value: None,
                            low_limit: None,
                            high_limit: None,
                            ..template.clone()
                        };
                        obj.subs.insert(0, count);
                        for sub in 1..=n {
                            obj.subs.insert(
                                sub,
                                ObjectEntry { sub, name: format!("{}{sub}", obj.name), ..template.clone() },
                            );
                        }
                        obj.sub_number = Some(n.saturating_add(1));
                    }
                    eds.objects.insert(index, obj);
                }
                SectionKind::Sub(index, sub) => {
                    let object_type = ctx.object_type(s)?;
                    let entry = ctx.entry(s, index, sub, object_type)?;
                    let obj = eds
                        .objects
                        .get_mut(&index)
                        .ok_or_else(|| ctx.err(s.line, &format!("[{}]", s.name), EdsErrorKind::Orphan(index)))?;
                    obj.subs.insert(sub, entry);
                }
                SectionKind::CompactNames(index) => names.push((index, s)),
                SectionKind::Other => {}
            }
        }
        for (index, s) in names {
            let Some(obj) = eds.objects.get_mut(&index) else { continue };
            for k in &s.keys {
                if let Ok(sub) = k.name.parse::<u8>()
                    && let Some(e) = obj.subs.get_mut(&sub)
                {
                    e.name = k.value.to_string();
                }
            }
        }
        Ok(eds)
    }

    /// The value-holding entry `index:sub` (a VAR is sub 0).
    pub fn object(&self, index: u16, sub: u8) -> Option<&ObjectEntry> {
        self.objects.get(&index)?.subs.get(&sub)
    }

    fn label(&self, index: u16, sub: u8) -> String {
        let name = match self.object(index, sub) {
            Some(e) if !e.name.is_empty() => Some(e.name.as_str()),
            _ => standard_name(index, sub),
        };
        match name {
            Some(n) => format!("0x{index:04X}:{sub} ({n})"),
            None => format!("0x{index:04X}:{sub}"),
        }
    }

    /// Does the file allow `want` on `index:sub` with a value of `size_bits` bits? The size
    /// is checked for fixed-size types only (strings and domains take any size).
    pub fn check_access(&self, index: u16, sub: u8, want: Want, size_bits: u32) -> Result<(), EdsCheckError> {
        let origin = self.origin.clone();
        let object = self.label(index, sub);
        let Some(e) = self.object(index, sub) else { return Err(EdsCheckError::Missing { object, origin }) };
        let access_ok = match want {
            Want::Read => e.access.readable(),
            Want::Write => e.access.writable(),
            Want::MapRx => matches!(e.access, AccessType::Wo | AccessType::Rw | AccessType::Rww),
            Want::MapTx => matches!(e.access, AccessType::Ro | AccessType::Rw | AccessType::Rwr | AccessType::Const),
        };
        if !access_ok {
            let access = match e.access {
                AccessType::Ro => "read-only",
                AccessType::Const => "constant",
                AccessType::Wo => "write-only",
                AccessType::Rw => "rw",
                AccessType::Rwr => "rwr (read/write, TPDO side)",
                AccessType::Rww => "rww (read/write, RPDO side)",
            };
            let verb = match want {
                Want::Read => "read",
                Want::Write => "written",
                Want::MapRx => "mapped to an RPDO",
                Want::MapTx => "mapped to a TPDO",
            };
            return Err(EdsCheckError::Access { object, origin, line: e.access_line, access, verb });
        }
        if matches!(want, Want::MapRx | Want::MapTx) && !e.pdo_mapping {
            return Err(EdsCheckError::NotMappable { object, origin, line: e.pdo_mapping_line });
        }
        if let Some(have) = e.data_type.bits()
            && have != size_bits
        {
            return Err(EdsCheckError::Size {
                object,
                origin,
                line: e.data_type_line,
                data_type: e.data_type.name(),
                have: format!("{have} bits"),
                want_bits: size_bits,
            });
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn numbers() {
        assert_eq!(eval_integer("0x1A", None), Ok(26));
        assert_eq!(eval_integer("017", None), Ok(15));
        assert_eq!(eval_integer("0", None), Ok(0));
        assert_eq!(eval_integer("-5", None), Ok(-5));
        assert_eq!(eval_integer("$NODEID+0x180", Some(5)), Ok(0x185));
        assert_eq!(eval_integer("1280+$nodeid", Some(1)), Ok(1281));
        assert_eq!(eval_integer("$NODEID+0x80000200", Some(0x10)), Ok(0x8000_0210));
        assert_eq!(eval_integer("$NODEID+1", None), Err(NumberError::NoNodeId("$NODEID+1".into())));
        for bad in ["", "0x", "08", "4.5", "abc", "0x-1", "--1", "1+"] {
            assert!(eval_integer(bad, None).is_err(), "{bad}");
        }
    }

    const SMALL: &str = "\
[DeviceInfo]\r
VendorNumber=0x555\r
ProductName=Tiny\r
\r
[MandatoryObjects]\r
SupportedObjects=1\r
1=0x1000\r
\r
[1000]\r
ParameterName=Device type\r
DataType=0x0007\r
AccessType=RO\r
DefaultValue=0x00020192\r
\r
[3004]\r
ParameterName=Sensor\r
ObjectType=8\r
CompactSubObj=2\r
DataType=6\r
AccessType=ro\r
PDOMapping=1\r
\r
[3004Name]\r
NrOfEntries=2\r
1=Left\r
";

    #[test]
    fn small_file_with_compact_array() {
        let eds = Eds::parse(SMALL, "tiny.eds").unwrap();
        assert_eq!(eds.device_info.vendor_number, Some(0x555));
        assert_eq!(eds.mandatory_objects, [0x1000]);
        let dt = eds.object(0x1000, 0).unwrap();
        assert_eq!((dt.data_type, dt.access, dt.object_type), (DataType::Unsigned32, AccessType::Ro, ObjectType::Var));
        assert_eq!(dt.default_value.as_ref().unwrap().integer(None), Ok(0x0002_0192));
        assert_eq!(eds.object(0x3004, 0).unwrap().data_type, DataType::Unsigned8);
        assert_eq!(eds.object(0x3004, 1).unwrap().name, "Left");
        assert_eq!(eds.object(0x3004, 2).unwrap().name, "Sensor2");
        assert_eq!(eds.objects[&0x3004].sub_number, Some(3));
        assert!(eds.object(0x3004, 3).is_none());
    }

    #[test]
    fn parse_errors_name_file_line_and_key() {
        let e = |text: &str| Eds::parse(text, "bad.eds").unwrap_err().to_string();
        assert_eq!(
            e("[1000]\nDataType=0x7\nAccessType=rx\n"),
            "bad.eds:3: AccessType: unknown AccessType `rx` (ro, wo, rw, rwr, rww or const)"
        );
        assert_eq!(e("[1000]\nAccessType=ro\n"), "bad.eds:1: DataType: missing; a value-holding object needs it");
        assert_eq!(e("[1000]\nObjectType=0x3\n"), "bad.eds:2: ObjectType: unknown ObjectType 3");
        assert_eq!(e("x=1\n"), "bad.eds:1: x: key outside any section");
        assert_eq!(e("[A]\njunk\n"), "bad.eds:2: junk: not a [section], key=value or ;comment line");
        assert_eq!(e("[A]\n[a]\n"), "bad.eds:2: [a]: section appears twice (first at line 1)");
        assert_eq!(e("[A]\nk=1\nK=2\n"), "bad.eds:3: K: key appears twice in the section (first at line 2)");
        assert_eq!(
            e("[DeviceInfo]\nVendorNumber=0x1FFFFFFFF\n"),
            "bad.eds:2: VendorNumber: 8589934591 is out of range for this key"
        );
        assert_eq!(
            e("[DeviceInfo]\n; c\nVendorNumber=12a\n"),
            "bad.eds:3: VendorNumber: `12a` is not a number (0x hex, 0 octal or decimal)"
        );
        assert_eq!(
            e("[1018sub1]\nDataType=7\nAccessType=ro\n"),
            "bad.eds:1: [1018sub1]: sub-object section without its object section [1018]"
        );
    }

    #[test]
    fn check_messages() {
        let eds = Eds::parse(SMALL, "tiny.eds").unwrap();
        let e = |i, s, w, b| eds.check_access(i, s, w, b).unwrap_err().to_string();
        assert_eq!(e(0x6071, 0, Want::MapRx, 16), "0x6071:0 (Target torque) is not in tiny.eds");
        assert_eq!(e(0x2000, 0, Want::Read, 8), "0x2000:0 is not in tiny.eds");
        assert_eq!(
            e(0x1000, 0, Want::Write, 32),
            "0x1000:0 (Device type) is read-only in tiny.eds (line 12), cannot be written"
        );
        assert_eq!(e(0x1000, 0, Want::MapTx, 32), "0x1000:0 (Device type) is not PDO-mappable in tiny.eds (line 9)");
        assert_eq!(
            e(0x1000, 0, Want::Read, 16),
            "0x1000:0 (Device type) is UNSIGNED32 (32 bits) in tiny.eds (line 11), not 16 bits"
        );
        assert_eq!(eds.check_access(0x1000, 0, Want::Read, 32), Ok(()));
        assert_eq!(eds.check_access(0x3004, 1, Want::MapTx, 16), Ok(()));
    }
}
