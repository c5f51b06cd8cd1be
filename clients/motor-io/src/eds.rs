//! A drive's EDS or DCF file (CiA 306: an INI file of the object dictionary) and the check of
//! what the `can_cia402` master uses against it (docs/PROTOCOL.md §9.10). Pure functions over
//! plain data: [`parse`] turns the text into an [`Eds`], [`check_drive`] compares it with the
//! master's SDO writes ([`ConfigWrite`], `cia402::boot_writes`: the one list the boot runs), its
//! SDO reads ([`ObjectRead`]) and the PDO mapping entries among those writes.
//!
//! # What is read from the file
//!
//! * Sections `[XXXX]` (an object, index hex) and `[XXXXsubY]` (a sub-object, sub-index hex),
//!   section names and keys case-insensitive; every other section is ignored except
//!   `[DummyUsage]` (`Dummy000N=1`: data type N may be mapped as a dummy entry).
//! * An object of `ObjectType` 0x7 (VAR, the default), 0x2 (DOMAIN) or 0x5 (DEFTYPE) is the
//!   entry at sub-index 0; 0x8 (ARRAY), 0x9 (RECORD) and 0x6 (DEFSTRUCT) hold their sub-objects'
//!   sections, or with `CompactSubObj=N` the sub-objects 1..=N of the object's own `DataType`,
//!   `AccessType` and `PDOMapping` (sub-index 0 UNSIGNED8 `ro` = N).
//! * Per entry: `ParameterName`, `DataType`, `AccessType` (`ro`, `wo`, `rw`, `rwr`, `rww`,
//!   `const`), `PDOMapping` (0/1, default 0), `LowLimit`, `HighLimit`, `DefaultValue`, and the
//!   DCF's `ParameterValue`.
//! * Numbers decimal, `0x` hex or, CiA 306 §4.6.3, octal with a leading `0`; values and limits
//!   may add `$NODEID` (`$NODEID+0x180`), evaluated for the drive's node ([`eval_value`]).
//!
//! The INI syntax is `rust-ini`'s (comments `;`/`#`, no quotes or escapes: CiA 306 has neither);
//! what CiA 306 means by the sections and keys is this module's.

use std::collections::BTreeMap;
use std::fmt;

use hiprehab_bus::can::NodeId;
use hiprehab_bus::canopen::{ObjectAddress, PdoMapping};
use hiprehab_bus::cia402::ConfigWrite;

/// CiA 306 `AccessType`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Access {
    /// Read only (may change: actual values).
    Ro,
    /// Write only.
    Wo,
    /// Read and write.
    Rw,
    /// Read and write, mappable into a TPDO only (process input).
    Rwr,
    /// Read and write, mappable into an RPDO only (process output).
    Rww,
    /// Read only, constant.
    Const,
}

impl Access {
    /// From the file's text, case-insensitive.
    pub fn parse(s: &str) -> Option<Self> {
        Some(match s.trim().to_ascii_lowercase().as_str() {
            "ro" => Self::Ro,
            "wo" => Self::Wo,
            "rw" => Self::Rw,
            "rwr" => Self::Rwr,
            "rww" => Self::Rww,
            "const" => Self::Const,
            _ => return None,
        })
    }

    /// As the file writes it.
    pub const fn name(self) -> &'static str {
        match self {
            Self::Ro => "ro",
            Self::Wo => "wo",
            Self::Rw => "rw",
            Self::Rwr => "rwr",
            Self::Rww => "rww",
            Self::Const => "const",
        }
    }

    /// An SDO download is accepted.
    pub const fn writable(self) -> bool {
        matches!(self, Self::Wo | Self::Rw | Self::Rwr | Self::Rww)
    }

    /// An SDO upload is accepted.
    pub const fn readable(self) -> bool {
        !matches!(self, Self::Wo)
    }

    /// May be mapped into an RPDO (the master writes it by PDO): `wo`, `rw`, `rww`.
    pub const fn rpdo_mappable(self) -> bool {
        matches!(self, Self::Wo | Self::Rw | Self::Rww)
    }

    /// May be mapped into a TPDO (the drive sends it): `ro`, `rw`, `rwr`, `const`.
    pub const fn tpdo_mappable(self) -> bool {
        matches!(self, Self::Ro | Self::Rw | Self::Rwr | Self::Const)
    }
}

/// The CiA 301 name and size in bits of a static data type (CiA 301 Table 44); `None` for
/// strings, domains and types this module does not know.
pub const fn data_type(code: u16) -> Option<(&'static str, u32)> {
    Some(match code {
        0x0001 => ("BOOLEAN", 1),
        0x0002 => ("INTEGER8", 8),
        0x0003 => ("INTEGER16", 16),
        0x0004 => ("INTEGER32", 32),
        0x0005 => ("UNSIGNED8", 8),
        0x0006 => ("UNSIGNED16", 16),
        0x0007 => ("UNSIGNED32", 32),
        0x0008 => ("REAL32", 32),
        0x0010 => ("INTEGER24", 24),
        0x0011 => ("REAL64", 64),
        0x0012 => ("INTEGER40", 40),
        0x0013 => ("INTEGER48", 48),
        0x0014 => ("INTEGER56", 56),
        0x0015 => ("INTEGER64", 64),
        0x0016 => ("UNSIGNED24", 24),
        0x0018 => ("UNSIGNED40", 40),
        0x0019 => ("UNSIGNED48", 48),
        0x001A => ("UNSIGNED56", 56),
        0x001B => ("UNSIGNED64", 64),
        _ => return None,
    })
}

/// True for the signed integer types (their limits compare sign-extended values).
const fn signed(code: u16) -> bool {
    matches!(code, 0x0002..=0x0004 | 0x0010 | 0x0012..=0x0015)
}

/// One entry of the object dictionary: an object's sub-index (a VAR's is 0).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Entry {
    /// `ParameterName`; for a sub-object `"object: sub-object"`.
    pub name: String,
    /// `DataType`.
    pub data_type: u16,
    /// `AccessType`.
    pub access: Access,
    /// `PDOMapping=1`.
    pub pdo_mapping: bool,
    /// `LowLimit`, as written (may hold `$NODEID`).
    pub low_limit: Option<String>,
    /// `HighLimit`, as written.
    pub high_limit: Option<String>,
    /// `DefaultValue`, as written.
    pub default_value: Option<String>,
    /// `ParameterValue` (a DCF's configured value), as written.
    pub parameter_value: Option<String>,
}

/// A parsed EDS/DCF: its entries by address and the dummy data types it may map.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct Eds {
    /// Every entry.
    pub entries: BTreeMap<ObjectAddress, Entry>,
    /// Bit N set: `[DummyUsage] Dummy000N=1` (N = 1..=7).
    pub dummy_usage: u8,
}

impl Eds {
    /// The entry at `address`.
    pub fn entry(&self, address: ObjectAddress) -> Option<&Entry> {
        self.entries.get(&address)
    }

    /// `[DummyUsage] Dummy000N=1` for data type `index` (1..=7).
    pub fn dummy_supported(&self, index: u16) -> bool {
        (1..=7).contains(&index) && self.dummy_usage & (1 << index) != 0
    }
}

/// Why a file is not a usable EDS/DCF; names the section and key.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ParseError {
    /// Not INI.
    #[error("not an INI file: {0}")]
    Ini(String),
    /// A key's value is not what CiA 306 allows.
    #[error("[{section}] {key}={value}: {why}")]
    Value {
        /// The section as written.
        section: String,
        /// The key.
        key: String,
        /// The value.
        value: String,
        /// What it should be.
        why: &'static str,
    },
    /// A required key is missing.
    #[error("[{section}]: no {key}")]
    Missing {
        /// The section.
        section: String,
        /// The key.
        key: &'static str,
    },
    /// The same object, sub-object or key twice.
    #[error("[{section}]{key} given twice")]
    Twice {
        /// The section.
        section: String,
        /// The key, `" key"`, or empty for the section itself.
        key: String,
    },
}

/// A number of CiA 306 §4.6.3: decimal, `0x` hex or octal with a leading `0`, an optional
/// sign; `None` otherwise.
pub fn parse_number(s: &str) -> Option<i128> {
    let s = s.trim();
    let (neg, digits) = match s.strip_prefix('-') {
        Some(rest) => (true, rest),
        None => (false, s.strip_prefix('+').unwrap_or(s)),
    };
    let v = if let Some(hex) = digits
        .strip_prefix("0x")
        .or_else(|| digits.strip_prefix("0X"))
    {
        if hex.is_empty() || !hex.bytes().all(|b| b.is_ascii_hexdigit()) {
            return None;
        }
        i128::from_str_radix(hex, 16).ok()?
    } else if digits.len() > 1 && digits.starts_with('0') {
        if !digits.bytes().all(|b| (b'0'..=b'7').contains(&b)) {
            return None;
        }
        i128::from_str_radix(digits, 8).ok()?
    } else {
        if digits.is_empty() || !digits.bytes().all(|b| b.is_ascii_digit()) {
            return None;
        }
        digits.parse().ok()?
    };
    Some(if neg { -v } else { v })
}

/// A value or limit of the file for `node`: a number, `$NODEID`, or `$NODEID` plus a number
/// (either order, case-insensitive): `"$NODEID+0x180"` for node 5 is `0x185`.
pub fn eval_value(s: &str, node: NodeId) -> Option<i128> {
    let t = s.trim();
    let lower = t.to_ascii_lowercase();
    let Some(at) = lower.find("$nodeid") else {
        return parse_number(t);
    };
    let id = i128::from(node.get());
    let before = t[..at].trim();
    let after = t[at + "$nodeid".len()..].trim();
    match (before, after) {
        ("", "") => Some(id),
        ("", rest) => rest
            .strip_prefix('+')
            .and_then(parse_number)
            .map(|v| id + v),
        (rest, "") => rest
            .strip_suffix('+')
            .and_then(parse_number)
            .map(|v| v + id),
        _ => None,
    }
}

/// The parsed keys of one object or sub-object section.
#[derive(Debug, Default)]
struct Keys {
    section: String,
    map: BTreeMap<String, String>,
}

impl Keys {
    fn get(&self, key: &str) -> Option<&str> {
        self.map.get(key).map(String::as_str)
    }

    fn number(&self, key: &str, display: &str) -> Result<Option<i128>, ParseError> {
        self.get(key)
            .map(|v| {
                parse_number(v).ok_or_else(|| ParseError::Value {
                    section: self.section.clone(),
                    key: display.into(),
                    value: v.into(),
                    why: "not a number (decimal, 0x hex or 0 octal)",
                })
            })
            .transpose()
    }

    /// `key`'s number in `0..=max`; `display` names the key in an error.
    fn bounded(&self, key: &str, display: &str, max: i128) -> Result<Option<u32>, ParseError> {
        match self.number(key, display)? {
            Some(v) if (0..=max).contains(&v) => Ok(Some(v as u32)),
            Some(_) => Err(ParseError::Value {
                section: self.section.clone(),
                key: display.into(),
                value: self.get(key).unwrap_or_default().into(),
                why: "out of range",
            }),
            None => Ok(None),
        }
    }

    /// The entry of a VAR (or a sub-object), `name` its display name.
    fn entry(&self, name: String) -> Result<Entry, ParseError> {
        let data_type =
            self.bounded("datatype", "DataType", 0xFFFF)?
                .ok_or(ParseError::Missing {
                    section: self.section.clone(),
                    key: "DataType",
                })? as u16;
        let access = self.get("accesstype").ok_or(ParseError::Missing {
            section: self.section.clone(),
            key: "AccessType",
        })?;
        let access = Access::parse(access).ok_or_else(|| ParseError::Value {
            section: self.section.clone(),
            key: "AccessType".into(),
            value: access.into(),
            why: "not ro, wo, rw, rwr, rww or const",
        })?;
        let pdo_mapping = self.bounded("pdomapping", "PDOMapping", 1)? == Some(1);
        let text = |k: &str| self.get(k).map(str::to_string);
        Ok(Entry {
            name,
            data_type,
            access,
            pdo_mapping,
            low_limit: text("lowlimit"),
            high_limit: text("highlimit"),
            default_value: text("defaultvalue"),
            parameter_value: text("parametervalue"),
        })
    }
}

/// `[XXXX]` → `(index, None)`, `[XXXXsubY]` → `(index, Some(sub))`, else `None`.
fn object_section(lower: &str) -> Option<(u16, Option<u8>)> {
    let hex = |s: &str, n: usize| {
        (!s.is_empty() && s.len() <= n && s.bytes().all(|b| b.is_ascii_hexdigit()))
            .then(|| u32::from_str_radix(s, 16).ok())
            .flatten()
    };
    match lower.split_once("sub") {
        Some((i, s)) => Some((hex(i, 4)? as u16, Some(hex(s, 2)? as u8))),
        None => Some((hex(lower, 4)? as u16, None)),
    }
}

/// Parses the text of an EDS or DCF file (see the module documentation).
pub fn parse(text: &str) -> Result<Eds, ParseError> {
    let opt = ini::ParseOption {
        enabled_quote: false,
        enabled_escape: false,
        ..Default::default()
    };
    let ini = ini::Ini::load_from_str_opt(text, opt).map_err(|e| ParseError::Ini(e.to_string()))?;
    let mut objects: BTreeMap<u16, Keys> = BTreeMap::new();
    let mut subs: BTreeMap<(u16, u8), Keys> = BTreeMap::new();
    let mut eds = Eds::default();
    for (section, props) in ini.iter() {
        let Some(section) = section else { continue };
        let lower = section.trim().to_ascii_lowercase();
        let mut keys = Keys {
            section: section.trim().to_string(),
            map: BTreeMap::new(),
        };
        for (k, v) in props.iter() {
            let k = k.trim().to_ascii_lowercase();
            if keys.map.insert(k.clone(), v.trim().to_string()).is_some() {
                return Err(ParseError::Twice {
                    section: keys.section,
                    key: format!(" {k}"),
                });
            }
        }
        let twice = |keys: &Keys| ParseError::Twice {
            section: keys.section.clone(),
            key: String::new(),
        };
        if lower == "dummyusage" {
            for n in 1..=7u8 {
                let key = format!("dummy000{n}");
                if keys.bounded(&key, &format!("Dummy000{n}"), 1)? == Some(1) {
                    eds.dummy_usage |= 1 << n;
                }
            }
            continue;
        }
        match object_section(&lower) {
            Some((index, None)) => {
                if objects.contains_key(&index) {
                    return Err(twice(&keys));
                }
                objects.insert(index, keys);
            }
            Some((index, Some(sub))) => {
                if subs.contains_key(&(index, sub)) {
                    return Err(twice(&keys));
                }
                subs.insert((index, sub), keys);
            }
            None => {}
        }
    }
    for (&index, keys) in &objects {
        let name = keys.get("parametername").unwrap_or("").to_string();
        let object_type = keys
            .bounded("objecttype", "ObjectType", 0xFF)?
            .unwrap_or(0x7);
        match object_type {
            0x2 | 0x5 | 0x7 => {
                eds.entries
                    .insert(ObjectAddress::new(index, 0), keys.entry(name)?);
            }
            0x6 | 0x8 | 0x9 => {
                if let Some(n) = keys.bounded("compactsubobj", "CompactSubObj", 0xFE)? {
                    let element = keys.entry(name.clone())?;
                    eds.entries.insert(
                        ObjectAddress::new(index, 0),
                        Entry {
                            name: format!("{name}: number of entries"),
                            data_type: 0x0005,
                            access: Access::Ro,
                            pdo_mapping: false,
                            low_limit: None,
                            high_limit: None,
                            default_value: Some(n.to_string()),
                            parameter_value: None,
                        },
                    );
                    for sub in 1..=n as u8 {
                        eds.entries.insert(
                            ObjectAddress::new(index, sub),
                            Entry {
                                name: format!("{name}: {sub}"),
                                ..element.clone()
                            },
                        );
                    }
                }
            }
            _ => {
                return Err(ParseError::Value {
                    section: keys.section.clone(),
                    key: "ObjectType".into(),
                    value: keys.get("objecttype").unwrap_or_default().into(),
                    why: "not 0x2, 0x5, 0x6, 0x7, 0x8 or 0x9",
                })
            }
        }
    }
    for (&(index, sub), keys) in &subs {
        let sub_name = keys.get("parametername").unwrap_or("");
        let name = match objects.get(&index).and_then(|o| o.get("parametername")) {
            Some(object) => format!("{object}: {sub_name}"),
            None => sub_name.to_string(),
        };
        let address = ObjectAddress::new(index, sub);
        if eds.entries.contains_key(&address) {
            return Err(ParseError::Twice {
                section: keys.section.clone(),
                key: String::new(),
            });
        }
        eds.entries.insert(address, keys.entry(name)?);
    }
    Ok(eds)
}

/// An SDO upload of the master: `len` bytes of `address`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ObjectRead {
    /// The object.
    pub address: ObjectAddress,
    /// Its size, bytes.
    pub len: u8,
}

impl ObjectRead {
    /// `index:sub`, `len` bytes.
    pub const fn new(index: u16, sub: u8, len: u8) -> Self {
        Self {
            address: ObjectAddress::new(index, sub),
            len,
        }
    }
}

/// How the master uses an object (what a [`Problem`] is about).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Use {
    /// An SDO download of `len` bytes of `value`.
    Write {
        /// Bytes.
        len: u8,
        /// The value (its low `len` bytes).
        value: u32,
    },
    /// An SDO upload of `len` bytes (a read-back or a rated value).
    Read {
        /// Bytes.
        len: u8,
    },
    /// A PDO mapping entry written into `entry` (`0x16xx`: an RPDO, `0x1Axx`: a TPDO).
    Map {
        /// The mapping object's entry.
        entry: ObjectAddress,
        /// The mapped length, bits.
        bits: u8,
    },
}

impl Use {
    fn describe(&self) -> String {
        match *self {
            Self::Write { len, .. } => format!("written by SDO ({len} bytes)"),
            Self::Read { len } => format!("read by SDO ({len} bytes)"),
            Self::Map { entry, bits } => {
                format!(
                    "mapped into {} by {entry} ({bits} bits)",
                    pdo_kind(entry).unwrap_or("a PDO")
                )
            }
        }
    }
}

/// `"an RPDO"` for a mapping entry of `0x1600..=0x17FF`, `"a TPDO"` for `0x1A00..=0x1BFF`.
fn pdo_kind(entry: ObjectAddress) -> Option<&'static str> {
    match entry.index {
        0x1600..=0x17FF => Some("an RPDO"),
        0x1A00..=0x1BFF => Some("a TPDO"),
        _ => None,
    }
}

/// Every use of an object by the master: each of `writes` (and its read-back when verified),
/// each PDO mapping entry among them (a non-zero value written into sub-index 1..=0x40 of
/// `0x1600..=0x17FF` or `0x1A00..=0x1BFF`), each of `reads`; in that order.
pub fn uses(writes: &[ConfigWrite], reads: &[ObjectRead]) -> Vec<(ObjectAddress, Use)> {
    let mut out = Vec::new();
    for w in writes {
        out.push((
            w.address,
            Use::Write {
                len: w.len,
                value: w.value,
            },
        ));
        if w.verify {
            out.push((w.address, Use::Read { len: w.len }));
        }
        if pdo_kind(w.address).is_some() && (1..=0x40).contains(&w.address.sub) && w.value != 0 {
            let m = PdoMapping::from_raw(w.value);
            out.push((
                m.address,
                Use::Map {
                    entry: w.address,
                    bits: m.bits,
                },
            ));
        }
    }
    out.extend(reads.iter().map(|r| (r.address, Use::Read { len: r.len })));
    out
}

/// One thing the file says the master cannot do with a drive.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Problem {
    /// The object.
    pub address: ObjectAddress,
    /// Its name in the file (empty when it is not there).
    pub name: String,
    /// How the master uses it.
    pub usage: Use,
    /// What is wrong.
    pub what: String,
}

impl fmt::Display for Problem {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.address)?;
        if !self.name.is_empty() {
            write!(f, " ({})", self.name)?;
        }
        write!(f, ", {}: {}", self.usage.describe(), self.what)
    }
}

fn type_text(code: u16) -> String {
    match data_type(code) {
        Some((name, bits)) => format!("{name}, {bits} bits"),
        None => format!("data type {code:#06x}"),
    }
}

/// What is wrong with one use of `address` by the master, `None` if the file allows it.
fn judge(eds: &Eds, node: NodeId, address: ObjectAddress, usage: Use) -> Option<String> {
    if let Use::Map { bits, .. } = usage {
        if PdoMapping::new(address.index, address.sub, bits).is_dummy() {
            let (name, size) = data_type(address.index).unwrap_or(("?", 0));
            if !eds.dummy_supported(address.index) {
                return Some(format!(
                    "a dummy entry of {name}, but [DummyUsage] has no Dummy{:04X}=1: the drive may drop it and shift the PDO",
                    address.index
                ));
            }
            if u32::from(bits) != size || address.sub != 0 {
                return Some(format!(
                    "a dummy entry of {name} is {size} bits at sub-index 0, not {bits} bits at {:02x}",
                    address.sub
                ));
            }
            return None;
        }
    }
    let Some(e) = eds.entry(address) else {
        return Some("not in the file: the drive has no such object".into());
    };
    let size_bits = data_type(e.data_type).map(|t| t.1);
    match usage {
        Use::Write { len, value } => {
            if !e.access.writable() {
                return Some(format!("AccessType={}: not writable", e.access.name()));
            }
            if size_bits != Some(8 * u32::from(len)) {
                return Some(format!("{}, not {len} bytes", type_text(e.data_type)));
            }
            let v = if signed(e.data_type) {
                let shift = 32 - 8 * u32::from(len);
                i128::from(((value << shift) as i32) >> shift)
            } else {
                i128::from(value & (u32::MAX >> (32 - 8 * u32::from(len))))
            };
            for (key, limit, below) in [
                ("LowLimit", &e.low_limit, true),
                ("HighLimit", &e.high_limit, false),
            ] {
                let Some(text) = limit else { continue };
                let Some(l) = eval_value(text, node) else {
                    return Some(format!("{key}={text} is not a number"));
                };
                if (below && v < l) || (!below && v > l) {
                    let shown = if signed(e.data_type) {
                        v.to_string()
                    } else {
                        format!("{v} ({v:#x})")
                    };
                    return Some(format!("the value {shown} is outside {key}={text}"));
                }
            }
            None
        }
        Use::Read { len } => {
            if !e.access.readable() {
                return Some(format!("AccessType={}: not readable", e.access.name()));
            }
            (size_bits != Some(8 * u32::from(len)))
                .then(|| format!("{}, not {len} bytes", type_text(e.data_type)))
        }
        Use::Map { entry, bits } => {
            if !e.pdo_mapping {
                return Some("PDOMapping=0: not mappable".into());
            }
            let rpdo = pdo_kind(entry) == Some("an RPDO");
            if rpdo && !e.access.rpdo_mappable() {
                return Some(format!(
                    "AccessType={}: not mappable into an RPDO (needs wo, rw or rww)",
                    e.access.name()
                ));
            }
            if !rpdo && !e.access.tpdo_mappable() {
                return Some(format!(
                    "AccessType={}: not mappable into a TPDO (needs ro, rw, rwr or const)",
                    e.access.name()
                ));
            }
            (size_bits != Some(u32::from(bits)))
                .then(|| format!("{}, not {bits} bits", type_text(e.data_type)))
        }
    }
}

/// Every use of [`uses`]`(writes, reads)` the file `eds` of drive `node` does not allow
/// (docs/PROTOCOL.md §9.10): an object or sub-index not in it; a write of a read-only object
/// or a read of a write-only one; a size other than its data type's; a written value outside
/// its `LowLimit`/`HighLimit`; a mapped object without `PDOMapping=1` or not mappable in that
/// direction; a dummy entry whose data type `[DummyUsage]` does not allow. Each object and use
/// once; empty when the master may boot the drive.
pub fn check_drive(
    eds: &Eds,
    node: NodeId,
    writes: &[ConfigWrite],
    reads: &[ObjectRead],
) -> Vec<Problem> {
    let mut out: Vec<Problem> = Vec::new();
    for (address, usage) in uses(writes, reads) {
        let Some(what) = judge(eds, node, address, usage) else {
            continue;
        };
        if out.iter().any(|p| p.address == address && p.what == what) {
            continue;
        }
        out.push(Problem {
            address,
            name: eds
                .entry(address)
                .map(|e| e.name.clone())
                .unwrap_or_default(),
            usage,
            what,
        });
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use hiprehab_bus::cia402::{boot_writes, BootConfig, BOOT_WRITES};
    use proptest::prelude::*;

    /// The EDS of the independent-library drive model (tests/vm/canopen/drive.eds).
    const DRIVE_EDS: &str = include_str!("../../../tests/vm/canopen/drive.eds");

    fn node(id: u8) -> NodeId {
        NodeId::new(id).unwrap()
    }

    /// The boot writes of slot `slot` of the leg at nodes 1, 2, 3.
    fn writes(slot: usize) -> [ConfigWrite; BOOT_WRITES] {
        boot_writes(&BootConfig {
            interpolation: hiprehab_bus::cia402::InterpolationPeriod::from_ns(1_000_000).unwrap(),
            node: node(1 + slot as u8),
            slot,
            leg_first_node: node(1),
            master_node: node(127),
            command_timeout_ms: 5,
            heartbeat_ms: 100,
            heartbeat_consumer_ms: 250,
        })
        .unwrap()
    }

    /// The rated values the backend reads (the same list as the boot's).
    fn reads() -> Vec<ObjectRead> {
        crate::can_cia402::SCALE_READS.to_vec()
    }

    /// `text` with `key=value` set in `[section]` (replaced, or added after the header).
    fn set(text: &str, section: &str, key: &str, value: &str) -> String {
        let mut out = Vec::new();
        let mut inside = false;
        let mut done = false;
        for line in text.lines() {
            let header = line.trim_start().starts_with('[');
            if inside && !done && header {
                out.push(format!("{key}={value}"));
                done = true;
            }
            if header {
                inside = line.trim().eq_ignore_ascii_case(&format!("[{section}]"));
            }
            let is_key = line
                .split_once('=')
                .is_some_and(|(k, _)| k.trim().eq_ignore_ascii_case(key));
            if inside && !done && is_key {
                out.push(format!("{key}={value}"));
                done = true;
                continue;
            }
            out.push(line.to_string());
        }
        assert!(done || inside, "no [{section}]");
        if !done {
            out.push(format!("{key}={value}"));
        }
        out.join("\n")
    }

    /// `text` without `[section]` and its keys.
    fn remove(text: &str, section: &str) -> String {
        let mut out = Vec::new();
        let mut inside = false;
        let mut found = false;
        for line in text.lines() {
            if line.trim_start().starts_with('[') {
                inside = line.trim().eq_ignore_ascii_case(&format!("[{section}]"));
                found |= inside;
            }
            if !inside {
                out.push(line);
            }
        }
        assert!(found, "no [{section}]");
        out.join("\n")
    }

    /// The problems of every slot's drive with the file `text`.
    fn problems(text: &str) -> Vec<Problem> {
        let eds = parse(text).unwrap_or_else(|e| panic!("{e}"));
        (0..3)
            .flat_map(|slot| check_drive(&eds, node(1 + slot as u8), &writes(slot), &reads()))
            .collect()
    }

    /// Exactly the problems of `text` (deduplicated across slots) are at `address` and say
    /// `what`.
    fn assert_only(text: &str, address: ObjectAddress, what: &str) -> Problem {
        let p = problems(text);
        assert!(
            !p.is_empty(),
            "no problem found, expected {address}: {what}"
        );
        for q in &p {
            assert_eq!(q.address, address, "{q}");
            assert!(q.to_string().contains(what), "{q} does not say {what:?}");
        }
        p[0].clone()
    }

    #[test]
    fn the_repositorys_drive_eds_allows_everything_the_master_does() {
        let eds = parse(DRIVE_EDS).unwrap();
        let p = problems(DRIVE_EDS);
        assert!(p.is_empty(), "{p:#?}");
        // It was judged, not skipped: every use of every slot is there.
        let all = uses(&writes(1), &reads());
        assert_eq!(all.len(), BOOT_WRITES + 25 + 9 + 3);
        assert!(all
            .iter()
            .any(|(a, u)| *a == ObjectAddress::new(0x0003, 0) && matches!(u, Use::Map { .. })));
        assert!(eds.dummy_supported(3) && !eds.dummy_supported(1));
    }

    #[test]
    fn a_missing_object_or_sub_index_is_named() {
        let p = assert_only(
            &remove(DRIVE_EDS, "6071"),
            ObjectAddress::new(0x6071, 0),
            "not in the file",
        );
        assert!(
            p.to_string().contains("mapped into an RPDO by 0x1600:0"),
            "{p}"
        );
        let p = assert_only(
            &remove(DRIVE_EDS, "1600sub4"),
            ObjectAddress::new(0x1600, 4),
            "not in the file",
        );
        assert!(p.to_string().contains("written by SDO (4 bytes)"), "{p}");
        assert_only(
            &remove(DRIVE_EDS, "6076"),
            ObjectAddress::new(0x6076, 0),
            "read by SDO (4 bytes): not in the file",
        );
    }

    #[test]
    fn an_object_that_is_not_mappable_is_named() {
        let p = assert_only(
            &set(DRIVE_EDS, "6071", "PDOMapping", "0"),
            ObjectAddress::new(0x6071, 0),
            "PDOMapping=0: not mappable",
        );
        assert_eq!(
            p.to_string(),
            "0x6071:00 (Target torque), mapped into an RPDO by 0x1600:02 (16 bits): PDOMapping=0: not mappable"
        );
        assert_only(
            &set(DRIVE_EDS, "6064", "PDOMapping", "0"),
            ObjectAddress::new(0x6064, 0),
            "mapped into a TPDO by 0x1a00:02 (32 bits): PDOMapping=0",
        );
    }

    #[test]
    fn the_mapping_direction_follows_the_access_type() {
        // Controlword read-only: the drive could not take it from the RPDO.
        assert_only(
            &set(DRIVE_EDS, "6040", "AccessType", "ro"),
            ObjectAddress::new(0x6040, 0),
            "AccessType=ro: not mappable into an RPDO",
        );
        // Process input only: not into an RPDO either.
        assert_only(
            &set(DRIVE_EDS, "6071", "AccessType", "rwr"),
            ObjectAddress::new(0x6071, 0),
            "AccessType=rwr: not mappable into an RPDO",
        );
        // Position actual write-only: nothing to send.
        assert_only(
            &set(DRIVE_EDS, "6064", "AccessType", "wo"),
            ObjectAddress::new(0x6064, 0),
            "AccessType=wo: not mappable into a TPDO",
        );
        // Process output only: not into a TPDO.
        assert_only(
            &set(DRIVE_EDS, "6078", "AccessType", "rww"),
            ObjectAddress::new(0x6078, 0),
            "AccessType=rww: not mappable into a TPDO",
        );
        // The other directions pass.
        assert!(problems(&set(DRIVE_EDS, "6071", "AccessType", "rww")).is_empty());
        assert!(problems(&set(DRIVE_EDS, "6064", "AccessType", "const")).is_empty());
    }

    #[test]
    fn read_only_where_the_master_writes_and_write_only_where_it_reads() {
        let p = assert_only(
            &set(DRIVE_EDS, "6060", "AccessType", "ro"),
            ObjectAddress::new(0x6060, 0),
            "written by SDO (1 bytes): AccessType=ro: not writable",
        );
        assert_eq!(p.name, "Modes of operation");
        assert_only(
            &set(DRIVE_EDS, "1400sub5", "AccessType", "const"),
            ObjectAddress::new(0x1400, 5),
            "AccessType=const: not writable",
        );
        assert_only(
            &set(DRIVE_EDS, "1017", "AccessType", "wo"),
            ObjectAddress::new(0x1017, 0),
            "read by SDO (2 bytes): AccessType=wo: not readable",
        );
        assert_only(
            &set(DRIVE_EDS, "6072", "AccessType", "wo"),
            ObjectAddress::new(0x6072, 0),
            "not readable",
        );
    }

    #[test]
    fn a_dummy_entry_needs_its_dummy_usage() {
        let p = assert_only(
            &set(DRIVE_EDS, "DummyUsage", "Dummy0003", "0"),
            ObjectAddress::new(0x0003, 0),
            "[DummyUsage] has no Dummy0003=1",
        );
        assert!(p.to_string().contains("mapped into an RPDO"), "{p}");
        // No [DummyUsage] at all: the canopen package's case (docs/PROTOCOL.md §9.9).
        assert_only(
            &remove(DRIVE_EDS, "DummyUsage"),
            ObjectAddress::new(0x0003, 0),
            "Dummy0003=1",
        );
        // Another dummy type allowed does not help.
        let other = set(DRIVE_EDS, "DummyUsage", "Dummy0003", "0");
        assert!(parse(&other).unwrap().dummy_supported(6));
        assert!(!problems(&other).is_empty());
    }

    #[test]
    fn a_data_type_of_another_size_is_named() {
        assert_only(
            &set(DRIVE_EDS, "6060", "DataType", "0x0003"),
            ObjectAddress::new(0x6060, 0),
            "INTEGER16, 16 bits, not 1 bytes",
        );
        assert_only(
            &set(DRIVE_EDS, "6064", "DataType", "0x0003"),
            ObjectAddress::new(0x6064, 0),
            "INTEGER16, 16 bits, not 32 bits",
        );
        assert_only(
            &set(DRIVE_EDS, "6072", "DataType", "0x0007"),
            ObjectAddress::new(0x6072, 0),
            "read by SDO (2 bytes): UNSIGNED32, 32 bits, not 2 bytes",
        );
        // A write that is not read back is judged by itself.
        let w = ConfigWrite {
            address: ObjectAddress::new(0x6060, 0),
            value: 10,
            len: 2,
            verify: false,
        };
        let p = check_drive(&parse(DRIVE_EDS).unwrap(), node(1), &[w], &[]);
        assert_eq!(p.len(), 1, "{p:#?}");
        assert!(
            p[0].to_string()
                .ends_with("written by SDO (2 bytes): INTEGER8, 8 bits, not 2 bytes"),
            "{}",
            p[0]
        );
        // A signed type of the same size is the same size.
        assert!(problems(&set(DRIVE_EDS, "6040", "DataType", "0x0003")).is_empty());
    }

    #[test]
    fn a_value_outside_the_limits_is_named() {
        assert_only(
            &set(DRIVE_EDS, "1017", "HighLimit", "50"),
            ObjectAddress::new(0x1017, 0),
            "the value 100 (0x64) is outside HighLimit=50",
        );
        // INTEGER8 −3 (written as 0xFD) within −10..=10.
        let t = set(DRIVE_EDS, "60C2sub2", "LowLimit", "-10");
        assert!(problems(&set(&t, "60C2sub2", "HighLimit", "10")).is_empty());
        assert_only(
            &set(&t, "60C2sub2", "HighLimit", "-4"),
            ObjectAddress::new(0x60C2, 2),
            "the value -3 is outside HighLimit=-4",
        );
        // Limits with $NODEID: the TPDO1 COB-ID of node N is 0x180 + N, first written with
        // bit 31 (invalid).
        let t = set(DRIVE_EDS, "1800sub1", "HighLimit", "$NODEID+0x80000180");
        assert!(problems(&t).is_empty(), "{:?}", problems(&t));
        assert_only(
            &set(DRIVE_EDS, "1800sub1", "HighLimit", "$NODEID+0x180"),
            ObjectAddress::new(0x1800, 1),
            ") is outside HighLimit=$NODEID+0x180",
        );
        assert_only(
            &set(DRIVE_EDS, "1800sub1", "LowLimit", "$NODEID+0x181"),
            ObjectAddress::new(0x1800, 1),
            "outside LowLimit=$NODEID+0x181",
        );
    }

    #[test]
    fn every_problem_is_reported_once() {
        let t = set(
            &set(DRIVE_EDS, "6071", "PDOMapping", "0"),
            "6060",
            "AccessType",
            "ro",
        );
        let eds = parse(&t).unwrap();
        let p = check_drive(&eds, node(2), &writes(1), &reads());
        assert_eq!(p.len(), 2, "{p:#?}");
        // Slot 1 maps two dummies: one problem.
        let t = remove(DRIVE_EDS, "DummyUsage");
        let p = check_drive(&parse(&t).unwrap(), node(2), &writes(1), &reads());
        assert_eq!(p.len(), 1, "{p:#?}");
    }

    const STYLED: &str = "; a comment\n\
        [fileinfo]\nFileName=x.dcf\n\
        [dummyusage]\ndummy0005=0x1\n\
        [1a00]\nparametername=TPDO1 mapping\nOBJECTTYPE=0x9\nSubNumber=2\n\
        [1a00SUB0]\nParameterName=Count\nDataType=5\nAccessType=RW\nDefaultValue=0\n\
        [1A00sub1]\nParameterName=Entry 1\nDataType=0x0007\nAccessType=rw\nParameterValue=0x60410010\n\
        [1016]\nParameterName=Consumer heartbeat time\nObjectType=8\nCompactSubObj=3\nDataType=0x0007\nAccessType=rw\nPDOMapping=0\n\
        [1800sub1]\nParameterName=COB-ID\nDataType=0x0007\nAccessType=rw\nDefaultValue=$NODEID+0x180\nLowLimit=0200\n\
        [6041]\nParameterName=Statusword\nDataType=0x0006\nAccessType=ro\nPDOMapping=1\n";

    #[test]
    fn sections_and_keys_are_case_insensitive_and_compact_arrays_expand() {
        let eds = parse(STYLED).unwrap();
        let e = eds.entry(ObjectAddress::new(0x1A00, 0)).unwrap();
        assert_eq!(e.name, "TPDO1 mapping: Count");
        assert_eq!((e.data_type, e.access), (5, Access::Rw));
        let e = eds.entry(ObjectAddress::new(0x1A00, 1)).unwrap();
        assert_eq!(e.parameter_value.as_deref(), Some("0x60410010"));
        assert!(!e.pdo_mapping);
        assert!(eds.entry(ObjectAddress::new(0x1A00, 2)).is_none());
        // CompactSubObj=3: sub 0 (ro, 3) and subs 1..=3.
        let s0 = eds.entry(ObjectAddress::new(0x1016, 0)).unwrap();
        assert_eq!(
            (s0.access, s0.default_value.as_deref()),
            (Access::Ro, Some("3"))
        );
        for sub in 1..=3 {
            let e = eds.entry(ObjectAddress::new(0x1016, sub)).unwrap();
            assert_eq!((e.data_type, e.access), (7, Access::Rw));
        }
        assert!(eds.entry(ObjectAddress::new(0x1016, 4)).is_none());
        // A sub-object without its object's section keeps its own name.
        let e = eds.entry(ObjectAddress::new(0x1800, 1)).unwrap();
        assert_eq!(e.name, "COB-ID");
        assert_eq!(
            eval_value(e.default_value.as_deref().unwrap(), node(5)),
            Some(0x185)
        );
        // Octal, CiA 306 §4.6.3: 0200 = 128.
        assert_eq!(
            eval_value(e.low_limit.as_deref().unwrap(), node(5)),
            Some(128)
        );
        assert!(
            eds.entry(ObjectAddress::new(0x6041, 0))
                .unwrap()
                .pdo_mapping
        );
        assert_eq!(eds.dummy_usage, 1 << 5);
        assert_eq!(eds.entries.len(), 2 + 4 + 1 + 1);
    }

    #[test]
    fn a_malformed_file_is_refused_naming_section_and_key() {
        for (text, says) in [
            (
                "[6040]\nDataType=0x0006\nAccessType=rx\n",
                "[6040] AccessType=rx",
            ),
            ("[6040]\nAccessType=rw\n", "[6040]: no DataType"),
            ("[6040sub1]\nDataType=0x0006\n", "[6040sub1]: no AccessType"),
            (
                "[6040]\nDataType=0x1G\nAccessType=rw\n",
                "[6040] DataType=0x1G",
            ),
            (
                "[6040]\nDataType=6\nAccessType=rw\nPDOMapping=2\n",
                "[6040] PDOMapping=2",
            ),
            (
                "[6040]\nObjectType=0x3\nDataType=6\nAccessType=rw\n",
                "[6040] ObjectType=0x3",
            ),
            (
                "[DummyUsage]\nDummy0003=yes\n",
                "[DummyUsage] Dummy0003=yes",
            ),
            (
                "[6040]\nDataType=6\nAccessType=rw\nDataType=7\n",
                "datatype given twice",
            ),
            (
                "[6040]\nDataType=6\nAccessType=rw\n[6040]\nDataType=6\nAccessType=rw\n",
                "[6040] given twice",
            ),
            ("[6040]\nDataType=08\nAccessType=rw\n", "DataType=08"),
        ] {
            let e = parse(text)
                .err()
                .unwrap_or_else(|| panic!("{text:?} parsed"))
                .to_string();
            assert!(e.contains(says), "{text:?} → {e}");
        }
    }

    #[test]
    fn numbers_and_node_ids() {
        assert_eq!(parse_number("0x1A"), Some(26));
        assert_eq!(parse_number("0X1a"), Some(26));
        assert_eq!(parse_number("-3"), Some(-3));
        assert_eq!(parse_number("017"), Some(15));
        assert_eq!(parse_number("0"), Some(0));
        for bad in ["", "0x", "1.5", "abc", "019", "--1"] {
            assert_eq!(parse_number(bad), None, "{bad:?}");
        }
        assert_eq!(eval_value("$NODEID", node(7)), Some(7));
        assert_eq!(eval_value("$NodeId + 0x600", node(7)), Some(0x607));
        assert_eq!(eval_value("0x80000200+$NODEID", node(3)), Some(0x8000_0203));
        assert_eq!(eval_value("$NODEID-1", node(3)), None);
    }

    proptest! {
        /// Any integer in any of CiA 306's notations, with or without `$NODEID`, evaluates to
        /// itself (plus the node).
        #[test]
        fn every_notation_evaluates_to_its_value(v in 0i64..=u32::MAX as i64, id in 1u8..=127, form in 0usize..4, upper: bool) {
            let text = match form {
                0 => v.to_string(),
                1 if upper => format!("0X{v:X}"),
                1 => format!("0x{v:x}"),
                2 => format!("0{v:o}"),
                _ => format!("{v:#x}"),
            };
            let n = node(id);
            prop_assert_eq!(eval_value(&text, n), Some(i128::from(v)));
            prop_assert_eq!(eval_value(&format!("$NODEID+{text}"), n), Some(i128::from(v) + i128::from(id)));
            prop_assert_eq!(eval_value(&format!("{text}+$nodeid"), n), Some(i128::from(v) + i128::from(id)));
        }

        /// A file of arbitrary VAR objects, written in arbitrary case and notation, parses back
        /// into exactly those entries.
        #[test]
        fn written_entries_parse_back(
            objs in proptest::collection::btree_map(0x1000u16..=0x9FFF, (0u16..=0x1B, 0usize..6, any::<bool>(), any::<bool>(), any::<bool>()), 0..20)
        ) {
            const ACCESS: [Access; 6] = [Access::Ro, Access::Wo, Access::Rw, Access::Rwr, Access::Rww, Access::Const];
            let mut text = String::from("[FileInfo]\nFileName=p.eds\n");
            for (&index, &(dt, a, pdo, upper, hex)) in &objs {
                let section = if upper { format!("[{index:04X}]") } else { format!("[{index:04x}]") };
                let dt_text = if hex { format!("0x{dt:04X}") } else { dt.to_string() };
                let access = if upper { ACCESS[a].name().to_uppercase() } else { ACCESS[a].name().to_string() };
                let key = |k: &str| if upper { k.to_uppercase() } else { k.to_string() };
                text += &format!(
                    "{section}\n{}=Object {index:x}\n{}=0x7\n{}={dt_text}\n{}={access}\n{}={}\n",
                    key("ParameterName"), key("ObjectType"), key("DataType"), key("AccessType"), key("PDOMapping"), u8::from(pdo)
                );
            }
            let eds = parse(&text).unwrap();
            prop_assert_eq!(eds.entries.len(), objs.len());
            for (&index, &(dt, a, pdo, _, _)) in &objs {
                let e = eds.entry(ObjectAddress::new(index, 0)).unwrap();
                prop_assert_eq!(&e.name, &format!("Object {index:x}"));
                prop_assert_eq!((e.data_type, e.access, e.pdo_mapping), (dt, ACCESS[a], pdo));
            }
        }
    }
}
