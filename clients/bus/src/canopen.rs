//! CANopen application layer (CiA 301) as the CiA 402 drives of the `can_cia402` backend use it:
//! COB-ID classification of the pre-defined connection set, the SDO protocol (expedited and
//! segmented transfers, client and server state machines, abort codes decoded into readable
//! errors), PDO mapping entries, and the classification of EMCY error codes.
//!
//! NMT, SYNC, heartbeat and the EMCY frame itself are the codecs of [`crate::can`] (the same
//! CiA 301 frames serve both CAN protocols): this module adds what only a standard device needs.
//! Written here rather than taken from a crate: the CANopen crates on crates.io either need
//! `std`/`alloc` and their own socket handling or cover only parts (no segmented server), and the
//! subset used here is small; every frame layout below is pinned by golden frames from CiA 301
//! in the tests (`clients/bus/tests/canopen.rs`).
//!
//! | service | COB-ID | direction |
//! |---------|--------|-----------|
//! | SDO request (client → server) | `0x600 + node` | master → drive |
//! | SDO response (server → client) | `0x580 + node` | drive → master |
//!
//! Every SDO frame has DLC 8 (CiA 301 §7.2.4.3): byte 0 the command specifier, bytes 1–2 the
//! index (LE), byte 3 the sub-index, bytes 4–7 data (or, in segments, bytes 1–7 data).

use core::fmt;

use crate::can::{CanFrame, NodeId, COB_EMCY, COB_HEARTBEAT, COB_NMT, COB_SYNC};
use crate::wire::{Reader, Writer};

/// COB-ID base of SDO responses (server → client, "TSDO").
pub const COB_SDO_TX: u16 = 0x580;
/// COB-ID base of SDO requests (client → server, "RSDO").
pub const COB_SDO_RX: u16 = 0x600;
/// COB-ID bases of TPDO1..4.
pub const COB_TPDO: [u16; 4] = [0x180, 0x280, 0x380, 0x480];
/// COB-ID bases of RPDO1..4.
pub const COB_RPDO: [u16; 4] = [0x200, 0x300, 0x400, 0x500];
/// Largest object an [`SdoClient`] or [`SdoServer`] transfers, bytes (segmented transfers carry
/// 7 bytes per segment; the objects of a drive's configuration are at most 4 bytes, names and
/// versions a few dozen).
pub const SDO_MAX_DATA: usize = 64;

/// One object of the object dictionary: index and sub-index.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct ObjectAddress {
    /// Index, `0x1000..=0x9FFF` for communication and profile objects.
    pub index: u16,
    /// Sub-index.
    pub sub: u8,
}

impl ObjectAddress {
    /// `index:sub`.
    pub const fn new(index: u16, sub: u8) -> Self {
        Self { index, sub }
    }
}

impl fmt::Display for ObjectAddress {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{:#06x}:{:02x}", self.index, self.sub)
    }
}

/// What a COB-ID of the pre-defined connection set is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Cob {
    /// NMT module control (`0x000`).
    Nmt,
    /// SYNC (`0x080`).
    Sync,
    /// EMCY of a node (`0x080 + node`).
    Emcy(NodeId),
    /// TPDO *n* (1..=4) of a node.
    Tpdo(u8, NodeId),
    /// RPDO *n* (1..=4) of a node.
    Rpdo(u8, NodeId),
    /// SDO response of a node's server.
    SdoResponse(NodeId),
    /// SDO request to a node's server.
    SdoRequest(NodeId),
    /// Heartbeat / boot-up of a node (`0x700 + node`).
    Heartbeat(NodeId),
}

/// The function of `id` in the pre-defined connection set (CiA 301 §7.3.5), `None` for ids it
/// does not define (TIME `0x100`, LSS, node 0 of per-node functions, > `0x7FF`).
pub fn classify(id: u16) -> Option<Cob> {
    if id == COB_NMT {
        return Some(Cob::Nmt);
    }
    if id == COB_SYNC {
        return Some(Cob::Sync);
    }
    if id > 0x7FF {
        return None;
    }
    let node = NodeId::new((id & 0x7F) as u8)?;
    let base = id & !0x7F;
    let pdo = |bases: &[u16; 4]| bases.iter().position(|&b| b == base).map(|n| n as u8 + 1);
    if base == COB_EMCY {
        Some(Cob::Emcy(node))
    } else if let Some(n) = pdo(&COB_TPDO) {
        Some(Cob::Tpdo(n, node))
    } else if let Some(n) = pdo(&COB_RPDO) {
        Some(Cob::Rpdo(n, node))
    } else if base == COB_SDO_TX {
        Some(Cob::SdoResponse(node))
    } else if base == COB_SDO_RX {
        Some(Cob::SdoRequest(node))
    } else if base == COB_HEARTBEAT {
        Some(Cob::Heartbeat(node))
    } else {
        None
    }
}

/// An SDO abort code (CiA 301 §7.2.4.3.17): why a transfer was aborted.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct SdoAbortCode(pub u32);

impl SdoAbortCode {
    /// Toggle bit not alternated.
    pub const TOGGLE_BIT: Self = Self(0x0503_0000);
    /// SDO protocol timed out.
    pub const TIMEOUT: Self = Self(0x0504_0000);
    /// Client/server command specifier not valid or unknown.
    pub const COMMAND_SPECIFIER: Self = Self(0x0504_0001);
    /// Out of memory.
    pub const OUT_OF_MEMORY: Self = Self(0x0504_0005);
    /// Unsupported access to an object.
    pub const UNSUPPORTED_ACCESS: Self = Self(0x0601_0000);
    /// Attempt to read a write-only object.
    pub const WRITE_ONLY: Self = Self(0x0601_0001);
    /// Attempt to write a read-only object.
    pub const READ_ONLY: Self = Self(0x0601_0002);
    /// Object does not exist in the object dictionary.
    pub const NO_OBJECT: Self = Self(0x0602_0000);
    /// Object cannot be mapped to the PDO.
    pub const NOT_MAPPABLE: Self = Self(0x0604_0041);
    /// The number and length of the objects to be mapped would exceed the PDO length.
    pub const PDO_TOO_LONG: Self = Self(0x0604_0042);
    /// General parameter incompatibility.
    pub const PARAMETER_INCOMPATIBLE: Self = Self(0x0604_0043);
    /// General internal incompatibility in the device.
    pub const INTERNAL_INCOMPATIBLE: Self = Self(0x0604_0047);
    /// Access failed due to a hardware error.
    pub const HARDWARE_ERROR: Self = Self(0x0606_0000);
    /// Data type does not match, length of service parameter does not match.
    pub const LENGTH_MISMATCH: Self = Self(0x0607_0010);
    /// Data type does not match, length of service parameter too high.
    pub const LENGTH_TOO_HIGH: Self = Self(0x0607_0012);
    /// Data type does not match, length of service parameter too low.
    pub const LENGTH_TOO_LOW: Self = Self(0x0607_0013);
    /// Sub-index does not exist.
    pub const NO_SUB_INDEX: Self = Self(0x0609_0011);
    /// Invalid value for parameter (download only).
    pub const INVALID_VALUE: Self = Self(0x0609_0030);
    /// Value of parameter written too high (download only).
    pub const VALUE_TOO_HIGH: Self = Self(0x0609_0031);
    /// Value of parameter written too low (download only).
    pub const VALUE_TOO_LOW: Self = Self(0x0609_0032);
    /// General error.
    pub const GENERAL: Self = Self(0x0800_0000);
    /// Data cannot be transferred or stored to the application.
    pub const CANNOT_STORE: Self = Self(0x0800_0020);
    /// Data cannot be transferred or stored because of local control.
    pub const LOCAL_CONTROL: Self = Self(0x0800_0021);
    /// Data cannot be transferred or stored because of the present device state.
    pub const DEVICE_STATE: Self = Self(0x0800_0022);

    /// CiA 301's text for the code, `None` for codes it does not define.
    pub const fn description(self) -> Option<&'static str> {
        Some(match self.0 {
            0x0503_0000 => "toggle bit not alternated",
            0x0504_0000 => "SDO protocol timed out",
            0x0504_0001 => "client/server command specifier not valid or unknown",
            0x0504_0002 => "invalid block size",
            0x0504_0003 => "invalid sequence number",
            0x0504_0004 => "CRC error",
            0x0504_0005 => "out of memory",
            0x0601_0000 => "unsupported access to an object",
            0x0601_0001 => "attempt to read a write-only object",
            0x0601_0002 => "attempt to write a read-only object",
            0x0602_0000 => "object does not exist in the object dictionary",
            0x0604_0041 => "object cannot be mapped to the PDO",
            0x0604_0042 => "the number and length of the objects to be mapped would exceed the PDO length",
            0x0604_0043 => "general parameter incompatibility",
            0x0604_0047 => "general internal incompatibility in the device",
            0x0606_0000 => "access failed due to a hardware error",
            0x0607_0010 => "data type does not match, length of service parameter does not match",
            0x0607_0012 => "data type does not match, length of service parameter too high",
            0x0607_0013 => "data type does not match, length of service parameter too low",
            0x0609_0011 => "sub-index does not exist",
            0x0609_0030 => "invalid value for parameter",
            0x0609_0031 => "value of parameter written too high",
            0x0609_0032 => "value of parameter written too low",
            0x0609_0036 => "maximum value is less than minimum value",
            0x060A_0023 => "resource not available: SDO connection",
            0x0800_0000 => "general error",
            0x0800_0020 => "data cannot be transferred or stored to the application",
            0x0800_0021 => "data cannot be transferred or stored to the application because of local control",
            0x0800_0022 => "data cannot be transferred or stored to the application because of the present device state",
            0x0800_0023 => "object dictionary dynamic generation fails or no object dictionary is present",
            0x0800_0024 => "no data available",
            _ => return None,
        })
    }
}

impl fmt::Display for SdoAbortCode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.description() {
            Some(d) => write!(f, "{:#010x} ({d})", self.0),
            None => write!(
                f,
                "{:#010x} (not defined by CiA 301: manufacturer-specific)",
                self.0
            ),
        }
    }
}

/// Read (upload) or write (download).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum SdoDirection {
    /// Upload: the client reads the server's object.
    Read,
    /// Download: the client writes the server's object.
    Write,
}

impl fmt::Display for SdoDirection {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Self::Read => "read",
            Self::Write => "write",
        })
    }
}

/// Why an SDO transfer failed; the `Display` names the node, the object and the reason.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum SdoError {
    /// The server aborted the transfer.
    #[error("node {node}: SDO {direction} of {address} aborted by the drive: {code}")]
    Aborted {
        /// Server node.
        node: NodeId,
        /// Read or write.
        direction: SdoDirection,
        /// Object.
        address: ObjectAddress,
        /// The server's reason.
        code: SdoAbortCode,
    },
    /// The server did not answer in time ([`SdoClient::timeout`]; the client aborts with
    /// [`SdoAbortCode::TIMEOUT`]).
    #[error("node {node}: SDO {direction} of {address} timed out: the drive did not answer")]
    Timeout {
        /// Server node.
        node: NodeId,
        /// Read or write.
        direction: SdoDirection,
        /// Object.
        address: ObjectAddress,
    },
    /// The server's answer broke the protocol (the client aborts with `code`).
    #[error("node {node}: SDO {direction} of {address}: protocol error, {code}")]
    Protocol {
        /// Server node.
        node: NodeId,
        /// Read or write.
        direction: SdoDirection,
        /// Object.
        address: ObjectAddress,
        /// The abort code the client sent.
        code: SdoAbortCode,
    },
    /// A write of more than [`SDO_MAX_DATA`] bytes, or a transfer started while one is running.
    #[error("node {node}: SDO {direction} of {address}: {reason}")]
    Refused {
        /// Server node.
        node: NodeId,
        /// Read or write.
        direction: SdoDirection,
        /// Object.
        address: ObjectAddress,
        /// Why.
        reason: &'static str,
    },
}

// Command specifiers (bits 7..5 of byte 0).
const CCS_DOWNLOAD_SEGMENT: u8 = 0;
const CCS_INITIATE_DOWNLOAD: u8 = 1;
const CCS_INITIATE_UPLOAD: u8 = 2;
const CCS_UPLOAD_SEGMENT: u8 = 3;
const CS_ABORT: u8 = 4;
const SCS_UPLOAD_SEGMENT: u8 = 0;
const SCS_DOWNLOAD_SEGMENT: u8 = 1;
const SCS_INITIATE_UPLOAD: u8 = 2;
const SCS_INITIATE_DOWNLOAD: u8 = 3;
const TOGGLE: u8 = 0x10;
const SEGMENT_DATA: usize = 7;

fn sdo_frame(id: u16, bytes: [u8; 8]) -> CanFrame {
    CanFrame {
        id,
        len: 8,
        data: bytes,
    }
}

fn with_address(cs_byte: u8, a: ObjectAddress, data: [u8; 4]) -> [u8; 8] {
    let i = a.index.to_le_bytes();
    [
        cs_byte, i[0], i[1], a.sub, data[0], data[1], data[2], data[3],
    ]
}

fn frame_address(d: &[u8; 8]) -> ObjectAddress {
    ObjectAddress::new(u16::from_le_bytes([d[1], d[2]]), d[3])
}

/// The abort frame for `address` with `code`, from (`to_server == false`) or to a server.
pub fn abort_frame(
    node: NodeId,
    to_server: bool,
    address: ObjectAddress,
    code: SdoAbortCode,
) -> CanFrame {
    let base = if to_server { COB_SDO_RX } else { COB_SDO_TX };
    sdo_frame(
        base + u16::from(node.get()),
        with_address(CS_ABORT << 5, address, code.0.to_le_bytes()),
    )
}

/// A fixed-capacity byte buffer (no `alloc`).
#[derive(Clone, Copy)]
struct Buf {
    data: [u8; SDO_MAX_DATA],
    len: usize,
}

impl Buf {
    const fn new() -> Self {
        Self {
            data: [0; SDO_MAX_DATA],
            len: 0,
        }
    }
    fn as_slice(&self) -> &[u8] {
        self.data.get(..self.len).unwrap_or(&[])
    }
    fn set(&mut self, bytes: &[u8]) -> bool {
        match self.data.get_mut(..bytes.len()) {
            Some(dst) => {
                dst.copy_from_slice(bytes);
                self.len = bytes.len();
                true
            }
            None => false,
        }
    }
    fn push(&mut self, bytes: &[u8]) -> bool {
        let end = self.len.saturating_add(bytes.len());
        match self.data.get_mut(self.len..end) {
            Some(dst) => {
                dst.copy_from_slice(bytes);
                self.len = end;
                true
            }
            None => false,
        }
    }
}

impl fmt::Debug for Buf {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_list().entries(self.as_slice()).finish()
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum ClientState {
    Idle,
    InitiateDownload,
    /// Waiting for the answer to a download segment; `last` when it was the final one.
    DownloadSegment {
        last: bool,
    },
    InitiateUpload,
    UploadSegment,
}

/// What the client does after a received frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SdoStep {
    /// Not an answer of this client's server, or no transfer running: nothing to do.
    Ignored,
    /// Send this frame (the next segment request) and wait for its answer.
    Send(CanFrame),
    /// The transfer completed; after an upload [`SdoClient::data`] holds the object.
    Done,
    /// The transfer failed; send `abort` when there is one (the client's own abort).
    Failed {
        /// Why.
        error: SdoError,
        /// The client's abort frame to send, `None` when the server aborted.
        abort: Option<CanFrame>,
    },
}

/// An SDO client for one server node: expedited transfers for up to 4 bytes, segmented
/// transfers up to [`SDO_MAX_DATA`] bytes, one transfer at a time. Pure: frames in, frames out;
/// the caller sends them and calls [`SdoClient::timeout`] when its own time-out expired.
#[derive(Debug, Clone)]
pub struct SdoClient {
    node: NodeId,
    state: ClientState,
    direction: SdoDirection,
    address: ObjectAddress,
    buf: Buf,
    /// Download: bytes sent so far.
    pos: usize,
    toggle: bool,
    /// Upload: size the server announced.
    size: Option<usize>,
}

impl SdoClient {
    /// A client of `node`'s default SDO server.
    pub const fn new(node: NodeId) -> Self {
        Self {
            node,
            state: ClientState::Idle,
            direction: SdoDirection::Read,
            address: ObjectAddress::new(0, 0),
            buf: Buf::new(),
            pos: 0,
            toggle: false,
            size: None,
        }
    }

    /// The server node.
    pub const fn node(&self) -> NodeId {
        self.node
    }

    /// True while a transfer is running.
    pub fn busy(&self) -> bool {
        self.state != ClientState::Idle
    }

    /// The object of the last completed upload.
    pub fn data(&self) -> &[u8] {
        self.buf.as_slice()
    }

    fn request(&self, bytes: [u8; 8]) -> CanFrame {
        sdo_frame(COB_SDO_RX + u16::from(self.node.get()), bytes)
    }

    fn refuse(
        &self,
        direction: SdoDirection,
        address: ObjectAddress,
        reason: &'static str,
    ) -> SdoError {
        SdoError::Refused {
            node: self.node,
            direction,
            address,
            reason,
        }
    }

    /// Starts writing `data` into `address`: the initiate request to send. Expedited for 1–4
    /// bytes, segmented (size indicated) above.
    pub fn download(&mut self, address: ObjectAddress, data: &[u8]) -> Result<CanFrame, SdoError> {
        if self.busy() {
            return Err(self.refuse(SdoDirection::Write, address, "another transfer is running"));
        }
        if data.is_empty() {
            return Err(self.refuse(SdoDirection::Write, address, "nothing to write"));
        }
        if !self.buf.set(data) {
            return Err(self.refuse(
                SdoDirection::Write,
                address,
                "object longer than SDO_MAX_DATA bytes",
            ));
        }
        self.direction = SdoDirection::Write;
        self.address = address;
        self.toggle = false;
        self.pos = 0;
        self.state = ClientState::InitiateDownload;
        let frame = if data.len() <= 4 {
            // e = 1, s = 1, n = 4 − len.
            let n = (4 - data.len()) as u8;
            let mut d = [0u8; 4];
            if let Some(dst) = d.get_mut(..data.len()) {
                dst.copy_from_slice(data);
            }
            self.pos = data.len();
            self.request(with_address(
                CCS_INITIATE_DOWNLOAD << 5 | n << 2 | 0b11,
                address,
                d,
            ))
        } else {
            self.request(with_address(
                CCS_INITIATE_DOWNLOAD << 5 | 0b01,
                address,
                (data.len() as u32).to_le_bytes(),
            ))
        };
        Ok(frame)
    }

    /// Starts reading `address`: the initiate request to send.
    pub fn upload(&mut self, address: ObjectAddress) -> Result<CanFrame, SdoError> {
        if self.busy() {
            return Err(self.refuse(SdoDirection::Read, address, "another transfer is running"));
        }
        self.direction = SdoDirection::Read;
        self.address = address;
        self.toggle = false;
        self.buf.len = 0;
        self.size = None;
        self.state = ClientState::InitiateUpload;
        Ok(self.request(with_address(CCS_INITIATE_UPLOAD << 5, address, [0; 4])))
    }

    /// The server did not answer in time: the transfer ends with [`SdoError::Timeout`] and the
    /// abort frame to send. `None` when no transfer is running.
    pub fn timeout(&mut self) -> Option<(SdoError, CanFrame)> {
        if !self.busy() {
            return None;
        }
        self.state = ClientState::Idle;
        Some((
            SdoError::Timeout {
                node: self.node,
                direction: self.direction,
                address: self.address,
            },
            abort_frame(self.node, true, self.address, SdoAbortCode::TIMEOUT),
        ))
    }

    fn fail(&mut self, code: SdoAbortCode) -> SdoStep {
        self.state = ClientState::Idle;
        SdoStep::Failed {
            error: SdoError::Protocol {
                node: self.node,
                direction: self.direction,
                address: self.address,
                code,
            },
            abort: Some(abort_frame(self.node, true, self.address, code)),
        }
    }

    fn next_download_segment(&mut self) -> SdoStep {
        let rest = self.buf.as_slice().get(self.pos..).unwrap_or(&[]);
        let take = rest.len().min(SEGMENT_DATA);
        let last = take == rest.len();
        let mut bytes = [0u8; 8];
        if let (Some(dst), Some(src)) = (bytes.get_mut(1..1 + take), rest.get(..take)) {
            dst.copy_from_slice(src);
        }
        let t = if self.toggle { TOGGLE } else { 0 };
        let n = (SEGMENT_DATA - take) as u8;
        bytes[0] = CCS_DOWNLOAD_SEGMENT << 5 | t | n << 1 | u8::from(last);
        self.pos += take;
        self.state = ClientState::DownloadSegment { last };
        SdoStep::Send(self.request(bytes))
    }

    /// Handles a received frame (any frame of the bus; only this server's responses count).
    pub fn on_frame(&mut self, frame: &CanFrame) -> SdoStep {
        if frame.id != COB_SDO_TX + u16::from(self.node.get()) || !self.busy() {
            return SdoStep::Ignored;
        }
        if frame.len != 8 {
            return self.fail(SdoAbortCode::COMMAND_SPECIFIER);
        }
        let d = frame.data;
        let cs = d[0] >> 5;
        if cs == CS_ABORT {
            let code = SdoAbortCode(u32::from_le_bytes([d[4], d[5], d[6], d[7]]));
            self.state = ClientState::Idle;
            return SdoStep::Failed {
                error: SdoError::Aborted {
                    node: self.node,
                    direction: self.direction,
                    address: self.address,
                    code,
                },
                abort: None,
            };
        }
        match self.state {
            ClientState::Idle => SdoStep::Ignored,
            ClientState::InitiateDownload => {
                if cs != SCS_INITIATE_DOWNLOAD || frame_address(&d) != self.address {
                    return self.fail(SdoAbortCode::COMMAND_SPECIFIER);
                }
                if self.pos >= self.buf.len {
                    self.state = ClientState::Idle;
                    return SdoStep::Done;
                }
                self.next_download_segment()
            }
            ClientState::DownloadSegment { last } => {
                if cs != SCS_DOWNLOAD_SEGMENT {
                    return self.fail(SdoAbortCode::COMMAND_SPECIFIER);
                }
                if (d[0] & TOGGLE != 0) != self.toggle {
                    return self.fail(SdoAbortCode::TOGGLE_BIT);
                }
                self.toggle = !self.toggle;
                if last {
                    self.state = ClientState::Idle;
                    return SdoStep::Done;
                }
                self.next_download_segment()
            }
            ClientState::InitiateUpload => {
                if cs != SCS_INITIATE_UPLOAD || frame_address(&d) != self.address {
                    return self.fail(SdoAbortCode::COMMAND_SPECIFIER);
                }
                let expedited = d[0] & 0b10 != 0;
                let size_indicated = d[0] & 0b01 != 0;
                if expedited {
                    let len = if size_indicated {
                        4 - usize::from((d[0] >> 2) & 0b11)
                    } else {
                        4
                    };
                    let ok = d.get(4..4 + len).is_some_and(|src| self.buf.set(src));
                    self.state = ClientState::Idle;
                    return if ok {
                        SdoStep::Done
                    } else {
                        self.fail(SdoAbortCode::GENERAL)
                    };
                }
                let size =
                    size_indicated.then(|| u32::from_le_bytes([d[4], d[5], d[6], d[7]]) as usize);
                if size.is_some_and(|s| s > SDO_MAX_DATA) {
                    return self.fail(SdoAbortCode::OUT_OF_MEMORY);
                }
                self.size = size;
                self.buf.len = 0;
                self.state = ClientState::UploadSegment;
                SdoStep::Send(self.request([CCS_UPLOAD_SEGMENT << 5, 0, 0, 0, 0, 0, 0, 0]))
            }
            ClientState::UploadSegment => {
                if cs != SCS_UPLOAD_SEGMENT {
                    return self.fail(SdoAbortCode::COMMAND_SPECIFIER);
                }
                if (d[0] & TOGGLE != 0) != self.toggle {
                    return self.fail(SdoAbortCode::TOGGLE_BIT);
                }
                let n = usize::from((d[0] >> 1) & 0b111);
                let last = d[0] & 1 != 0;
                let got = d.get(1..1 + SEGMENT_DATA - n).unwrap_or(&[]);
                if !self.buf.push(got) {
                    return self.fail(SdoAbortCode::OUT_OF_MEMORY);
                }
                self.toggle = !self.toggle;
                if last {
                    if self.size.is_some_and(|s| s != self.buf.len) {
                        return self.fail(SdoAbortCode::LENGTH_MISMATCH);
                    }
                    self.state = ClientState::Idle;
                    return SdoStep::Done;
                }
                let t = if self.toggle { TOGGLE } else { 0 };
                SdoStep::Send(self.request([CCS_UPLOAD_SEGMENT << 5 | t, 0, 0, 0, 0, 0, 0, 0]))
            }
        }
    }
}

/// The object dictionary behind an [`SdoServer`].
pub trait ObjectDictionary {
    /// The value of `address` into `out` (its length: [`SDO_MAX_DATA`]), returning its length.
    fn read(&mut self, address: ObjectAddress, out: &mut [u8]) -> Result<usize, SdoAbortCode>;
    /// Writes `data` into `address`.
    fn write(&mut self, address: ObjectAddress, data: &[u8]) -> Result<(), SdoAbortCode>;
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum ServerState {
    Idle,
    /// Segmented download running; `size` as announced.
    Download {
        size: Option<usize>,
    },
    /// Segmented upload running; `pos` bytes sent.
    Upload {
        pos: usize,
    },
}

/// An SDO server of one node: answers expedited and segmented uploads and downloads from its
/// [`ObjectDictionary`]. Pure: request frame in, response frame out.
#[derive(Debug, Clone)]
pub struct SdoServer {
    node: NodeId,
    state: ServerState,
    address: ObjectAddress,
    buf: Buf,
    toggle: bool,
}

impl SdoServer {
    /// The default SDO server of `node`.
    pub const fn new(node: NodeId) -> Self {
        Self {
            node,
            state: ServerState::Idle,
            address: ObjectAddress::new(0, 0),
            buf: Buf::new(),
            toggle: false,
        }
    }

    fn response(&self, bytes: [u8; 8]) -> CanFrame {
        sdo_frame(COB_SDO_TX + u16::from(self.node.get()), bytes)
    }

    fn abort(&mut self, address: ObjectAddress, code: SdoAbortCode) -> Option<CanFrame> {
        self.state = ServerState::Idle;
        Some(abort_frame(self.node, false, address, code))
    }

    /// Handles a received frame; `Some(response)` for a request to this server.
    pub fn on_frame<D: ObjectDictionary + ?Sized>(
        &mut self,
        od: &mut D,
        frame: &CanFrame,
    ) -> Option<CanFrame> {
        if frame.id != COB_SDO_RX + u16::from(self.node.get()) {
            return None;
        }
        let d = frame.data;
        if frame.len != 8 {
            let a = self.address;
            return self.abort(a, SdoAbortCode::COMMAND_SPECIFIER);
        }
        let cs = d[0] >> 5;
        match cs {
            CS_ABORT => {
                self.state = ServerState::Idle;
                None
            }
            CCS_INITIATE_DOWNLOAD => {
                let address = frame_address(&d);
                self.address = address;
                let expedited = d[0] & 0b10 != 0;
                let size_indicated = d[0] & 0b01 != 0;
                if expedited {
                    let len = if size_indicated {
                        4 - usize::from((d[0] >> 2) & 0b11)
                    } else {
                        4
                    };
                    let data = d.get(4..4 + len).unwrap_or(&[]);
                    self.state = ServerState::Idle;
                    return match od.write(address, data) {
                        Ok(()) => Some(self.response(with_address(
                            SCS_INITIATE_DOWNLOAD << 5,
                            address,
                            [0; 4],
                        ))),
                        Err(code) => self.abort(address, code),
                    };
                }
                let size =
                    size_indicated.then(|| u32::from_le_bytes([d[4], d[5], d[6], d[7]]) as usize);
                if size.is_some_and(|s| s > SDO_MAX_DATA) {
                    return self.abort(address, SdoAbortCode::OUT_OF_MEMORY);
                }
                self.buf.len = 0;
                self.toggle = false;
                self.state = ServerState::Download { size };
                Some(self.response(with_address(SCS_INITIATE_DOWNLOAD << 5, address, [0; 4])))
            }
            CCS_DOWNLOAD_SEGMENT => {
                let address = self.address;
                let ServerState::Download { size } = self.state else {
                    return self.abort(address, SdoAbortCode::COMMAND_SPECIFIER);
                };
                if (d[0] & TOGGLE != 0) != self.toggle {
                    return self.abort(address, SdoAbortCode::TOGGLE_BIT);
                }
                let n = usize::from((d[0] >> 1) & 0b111);
                let last = d[0] & 1 != 0;
                if !self.buf.push(d.get(1..1 + SEGMENT_DATA - n).unwrap_or(&[])) {
                    return self.abort(address, SdoAbortCode::OUT_OF_MEMORY);
                }
                let t = if self.toggle { TOGGLE } else { 0 };
                self.toggle = !self.toggle;
                if last {
                    if size.is_some_and(|s| s != self.buf.len) {
                        return self.abort(address, SdoAbortCode::LENGTH_MISMATCH);
                    }
                    self.state = ServerState::Idle;
                    let buf = self.buf;
                    if let Err(code) = od.write(address, buf.as_slice()) {
                        return self.abort(address, code);
                    }
                }
                Some(self.response([SCS_DOWNLOAD_SEGMENT << 5 | t, 0, 0, 0, 0, 0, 0, 0]))
            }
            CCS_INITIATE_UPLOAD => {
                let address = frame_address(&d);
                self.address = address;
                let mut tmp = [0u8; SDO_MAX_DATA];
                let len = match od.read(address, &mut tmp) {
                    Ok(len) if len <= SDO_MAX_DATA => len,
                    Ok(_) => return self.abort(address, SdoAbortCode::OUT_OF_MEMORY),
                    Err(code) => return self.abort(address, code),
                };
                if len <= 4 {
                    let mut v = [0u8; 4];
                    if let (Some(dst), Some(src)) = (v.get_mut(..len), tmp.get(..len)) {
                        dst.copy_from_slice(src);
                    }
                    let n = (4 - len) as u8;
                    self.state = ServerState::Idle;
                    return Some(self.response(with_address(
                        SCS_INITIATE_UPLOAD << 5 | n << 2 | 0b11,
                        address,
                        v,
                    )));
                }
                self.buf.set(tmp.get(..len).unwrap_or(&[]));
                self.toggle = false;
                self.state = ServerState::Upload { pos: 0 };
                Some(self.response(with_address(
                    SCS_INITIATE_UPLOAD << 5 | 0b01,
                    address,
                    (len as u32).to_le_bytes(),
                )))
            }
            CCS_UPLOAD_SEGMENT => {
                let address = self.address;
                let ServerState::Upload { pos } = self.state else {
                    return self.abort(address, SdoAbortCode::COMMAND_SPECIFIER);
                };
                if (d[0] & TOGGLE != 0) != self.toggle {
                    return self.abort(address, SdoAbortCode::TOGGLE_BIT);
                }
                let rest = self.buf.as_slice().get(pos..).unwrap_or(&[]);
                let take = rest.len().min(SEGMENT_DATA);
                let last = take == rest.len();
                let mut bytes = [0u8; 8];
                if let (Some(dst), Some(src)) = (bytes.get_mut(1..1 + take), rest.get(..take)) {
                    dst.copy_from_slice(src);
                }
                let t = if self.toggle { TOGGLE } else { 0 };
                bytes[0] = SCS_UPLOAD_SEGMENT << 5
                    | t
                    | ((SEGMENT_DATA - take) as u8) << 1
                    | u8::from(last);
                self.toggle = !self.toggle;
                self.state = if last {
                    ServerState::Idle
                } else {
                    ServerState::Upload { pos: pos + take }
                };
                Some(self.response(bytes))
            }
            _ => {
                let a = frame_address(&d);
                self.abort(a, SdoAbortCode::COMMAND_SPECIFIER)
            }
        }
    }
}

/// One PDO mapping entry (CiA 301 §7.4.8.3): `index << 16 | sub << 8 | length in bits`. A dummy
/// entry (index `0x0001..=0x0007`, a data type) fills a gap of a PDO the node does not use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct PdoMapping {
    /// The mapped object.
    pub address: ObjectAddress,
    /// Its length, bits.
    pub bits: u8,
}

/// Dummy mapping entry for 16 bits (data type INTEGER16, index `0x0003`).
pub const DUMMY_16: PdoMapping = PdoMapping {
    address: ObjectAddress::new(0x0003, 0),
    bits: 16,
};

impl PdoMapping {
    /// Entry `index:sub` of `bits`.
    pub const fn new(index: u16, sub: u8, bits: u8) -> Self {
        Self {
            address: ObjectAddress::new(index, sub),
            bits,
        }
    }

    /// The entry's `u32` value (written into `0x1600 + n` / `0x1A00 + n`, sub-index 1..).
    pub const fn raw(self) -> u32 {
        (self.address.index as u32) << 16 | (self.address.sub as u32) << 8 | self.bits as u32
    }

    /// The entry of a raw value.
    pub const fn from_raw(raw: u32) -> Self {
        Self::new((raw >> 16) as u16, (raw >> 8) as u8, raw as u8)
    }

    /// True for a dummy entry (a data type index `0x0001..=0x0007`).
    pub const fn is_dummy(self) -> bool {
        self.address.index >= 1 && self.address.index <= 7
    }
}

/// Class of an EMCY error code (CiA 301 Table 21, CiA 402 Annex): the high nibble, and the
/// monitoring sub-classes that matter to a master.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum EmcyClass {
    /// `0x0000`: error reset / no error.
    NoError,
    /// `0x10xx`: generic error.
    Generic,
    /// `0x2xxx`: current (device input side, inside the device, output side).
    Current,
    /// `0x3xxx`: voltage (mains, inside the device, output).
    Voltage,
    /// `0x4xxx`: temperature (ambient, device).
    Temperature,
    /// `0x5xxx`: device hardware.
    Hardware,
    /// `0x6xxx`: device software.
    Software,
    /// `0x7xxx` other than sensors: additional modules.
    AdditionalModules,
    /// `0x73xx`: sensor (encoder, resolver).
    Sensor,
    /// `0x8110`: CAN overrun, frames lost.
    CanOverrun,
    /// `0x8120`, `0x8140`: CAN error passive / recovered from bus-off.
    CanBus,
    /// `0x8130`: life guard or heartbeat error (the drive lost its master's heartbeat).
    HeartbeatLoss,
    /// `0x8250`: RPDO timeout (the drive's command watchdog, RPDO deadline monitoring).
    RpdoTimeout,
    /// Other `0x8xxx`: monitoring (communication, protocol, following error `0x8611`…).
    Monitoring,
    /// `0x9xxx`: external error.
    External,
    /// `0xFxxx`: additional functions, device specific.
    DeviceSpecific,
    /// Any code CiA 301 does not assign.
    Other,
}

impl EmcyClass {
    /// The class of `code`.
    pub const fn of(code: u16) -> Self {
        match code {
            0x0000 => Self::NoError,
            0x8110 => Self::CanOverrun,
            0x8120 | 0x8140 => Self::CanBus,
            0x8130 => Self::HeartbeatLoss,
            0x8250 => Self::RpdoTimeout,
            0x7300..=0x73FF => Self::Sensor,
            _ => match code >> 12 {
                0x1 => Self::Generic,
                0x2 => Self::Current,
                0x3 => Self::Voltage,
                0x4 => Self::Temperature,
                0x5 => Self::Hardware,
                0x6 => Self::Software,
                0x7 => Self::AdditionalModules,
                0x8 => Self::Monitoring,
                0x9 => Self::External,
                0xF => Self::DeviceSpecific,
                _ => Self::Other,
            },
        }
    }
}

/// Reads a little-endian integer of `N` bytes from an SDO upload's data, `None` if the length
/// differs.
pub fn le_u32(data: &[u8]) -> Option<u32> {
    let mut r = Reader::new(data);
    match data.len() {
        1 => r.u8().map(u32::from),
        2 => r.u16().map(u32::from),
        4 => r.u32(),
        _ => None,
    }
}

/// The `len` (1, 2 or 4) little-endian bytes of `value`, as an SDO download carries them.
pub fn le_bytes(value: u32, len: usize, out: &mut [u8; 4]) -> &[u8] {
    let mut w = Writer::new(out);
    w.u32(value);
    let _ = w.finish();
    out.get(..len.min(4)).unwrap_or(&[])
}
