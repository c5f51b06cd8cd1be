//! The MCU serial link: one command frame for all motors of the link per
//! cycle (not answered), and one sample request per cycle, answered by one
//! feedback frame sampled when the request arrived (docs/PROTOCOL.md §3.3).
//!
//! On the wire every frame is `COBS(body) 0x00`. The body is
//!
//! | offset | size | field |
//! |--------|------|-------|
//! | 0 | 1 | version, [`SERIAL_VERSION`] |
//! | 1 | 1 | message type, [`MSG_COMMAND`], [`MSG_FEEDBACK`] or [`MSG_SAMPLE`] |
//! | 2 | 2 | `seq` u16 LE: the sender's frame counter, +1 per frame sent |
//! | 4 | 4 | `cycle` u32 LE: command → its cycle; feedback → the cycle of the last command applied when sampled; sample request → the cycle of the last command sent |
//! | 8 | 1 | motor count `n`, `1..=6` |
//! | 9 | … | `n` per-motor records, then message trailer |
//! | end − 2 | 2 | CRC-16/CCITT-FALSE u16 LE over all preceding body bytes |
//!
//! Command record (3 bytes): `voltage_mv` i16 LE, mode u8. No trailer.
//! Body length `11 + 3 n`.
//!
//! Feedback record (7 bytes): `encoder_counts` i32 LE, `current_ma` i16 LE,
//! status u8. Trailer: `rx_crc_errors` u16 LE, `rx_frame_errors` u16 LE (the
//! drive side's free-running, wrapping receive error counters). Body length
//! `15 + 7 n`.
//!
//! Sample request: no record, no trailer. Body length `11` (`n` is the
//! link's motor count, checked by the MCU like a command's).
//!
//! COBS is the `cobs` crate (no_std, no alloc); bodies are at most 57 bytes,
//! so COBS adds exactly one byte.

use cobs::{DecodeResult, DecoderState};

use crate::crc::crc16_ccitt_false;
use crate::motor::{DriveMode, DriveStatus, WireCommand, WireFeedback};
use crate::wire::{Reader, Writer};

/// Protocol version byte.
pub const SERIAL_VERSION: u8 = 0x01;
/// Message type of [`SerialCommand`].
pub const MSG_COMMAND: u8 = 0x01;
/// Message type of [`SerialFeedback`].
pub const MSG_FEEDBACK: u8 = 0x02;
/// Message type of [`SerialSampleRequest`].
pub const MSG_SAMPLE: u8 = 0x03;
/// Most motors one link carries.
pub const SERIAL_MAX_MOTORS: usize = 6;
/// Frame delimiter.
pub const SERIAL_DELIMITER: u8 = 0x00;
/// Capacity of [`SerialDecoder`]'s buffer: an encoded frame with more bytes
/// than this before its delimiter is dropped as
/// [`SerialDecodeError::Oversize`].
pub const SERIAL_RX_BUFFER_LEN: usize = 256;

const HEADER_LEN: usize = 9;
const CRC_LEN: usize = 2;
const COMMAND_RECORD_LEN: usize = 3;
const FEEDBACK_RECORD_LEN: usize = 7;
const FEEDBACK_TRAILER_LEN: usize = 4;
const MIN_BODY_LEN: usize = HEADER_LEN + CRC_LEN;
const MAX_BODY_LEN: usize = feedback_body_len(SERIAL_MAX_MOTORS);

/// Body length (before COBS, CRC included) of a command for `motors` motors.
pub const fn command_body_len(motors: usize) -> usize {
    HEADER_LEN + COMMAND_RECORD_LEN * motors + CRC_LEN
}

/// Body length (before COBS, CRC included) of a sample request (any motor
/// count): 11.
pub const fn sample_body_len() -> usize {
    HEADER_LEN + CRC_LEN
}

/// Body length (before COBS, CRC included) of a feedback for `motors` motors.
pub const fn feedback_body_len(motors: usize) -> usize {
    HEADER_LEN + FEEDBACK_RECORD_LEN * motors + FEEDBACK_TRAILER_LEN + CRC_LEN
}

/// Bytes on the wire for a body of `body_len` bytes: COBS overhead plus the
/// delimiter.
pub const fn wire_len(body_len: usize) -> usize {
    cobs::max_encoding_length(body_len) + 1
}

/// Largest frame on the wire (feedback for 6 motors): 59 bytes.
pub const SERIAL_MAX_WIRE_LEN: usize = wire_len(MAX_BODY_LEN);

/// Why a message could not be built or encoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum SerialEncodeError {
    /// Motor count outside `1..=6`.
    #[error("{count} motors, a serial frame carries 1..=6")]
    BadMotorCount {
        /// Requested count.
        count: usize,
    },
    /// The output buffer is too small for the encoded frame.
    #[error("output buffer of {available} bytes, frame needs {needed}")]
    BufferTooSmall {
        /// Bytes the frame needs.
        needed: usize,
        /// Bytes offered.
        available: usize,
    },
}

/// Field of a serial record that held an impossible value.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum SerialField {
    /// Command mode byte.
    Mode,
    /// Feedback status byte (reserved bit set).
    Status,
}

/// Why a received frame was rejected. The decoder counts each kind in
/// [`SerialDecodeStats`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum SerialDecodeError {
    /// Not valid COBS (a zero run overran the delimiter).
    #[error("invalid COBS encoding")]
    BadCobs,
    /// More than [`SERIAL_RX_BUFFER_LEN`] bytes without a delimiter; the rest
    /// up to the next delimiter is discarded.
    #[error("frame longer than {SERIAL_RX_BUFFER_LEN} bytes before a delimiter")]
    Oversize,
    /// Body too short, or its length does not match type and motor count.
    #[error("body of {len} bytes does not match its header")]
    BadLength {
        /// Decoded body length, CRC included.
        len: usize,
    },
    /// CRC mismatch.
    #[error("CRC {got:#06x}, computed {expected:#06x}")]
    BadCrc {
        /// CRC computed over the received body.
        expected: u16,
        /// CRC received.
        got: u16,
    },
    /// Unsupported protocol version.
    #[error("protocol version {version}, supported {SERIAL_VERSION}")]
    BadVersion {
        /// Received version byte.
        version: u8,
    },
    /// Unknown message type.
    #[error("unknown message type {msg_type:#04x}")]
    BadType {
        /// Received type byte.
        msg_type: u8,
    },
    /// Motor count outside `1..=6`.
    #[error("motor count {count}, expected 1..=6")]
    BadMotorCount {
        /// Received count.
        count: u8,
    },
    /// A record field holds a value the protocol does not define.
    #[error("motor {motor}: {field:?} has impossible value {value:#04x}")]
    BadValue {
        /// Offending field.
        field: SerialField,
        /// Index of the record, 0-based.
        motor: u8,
        /// Its raw value.
        value: u8,
    },
}

/// Outcome counters of a [`SerialDecoder`]: every non-empty delimited frame
/// (and every oversize run) increments exactly one field.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct SerialDecodeStats {
    /// Frames decoded.
    pub frames_ok: u64,
    /// [`SerialDecodeError::BadCobs`].
    pub bad_cobs: u64,
    /// [`SerialDecodeError::Oversize`].
    pub oversize: u64,
    /// [`SerialDecodeError::BadLength`].
    pub bad_length: u64,
    /// [`SerialDecodeError::BadCrc`].
    pub bad_crc: u64,
    /// [`SerialDecodeError::BadVersion`].
    pub bad_version: u64,
    /// [`SerialDecodeError::BadType`].
    pub bad_type: u64,
    /// [`SerialDecodeError::BadMotorCount`].
    pub bad_motor_count: u64,
    /// [`SerialDecodeError::BadValue`].
    pub bad_value: u64,
}

impl SerialDecodeStats {
    /// Frames rejected, all kinds.
    pub fn errors(&self) -> u64 {
        [
            self.bad_cobs,
            self.oversize,
            self.bad_length,
            self.bad_crc,
            self.bad_version,
            self.bad_type,
            self.bad_motor_count,
            self.bad_value,
        ]
        .iter()
        .fold(0u64, |acc, &n| acc.saturating_add(n))
    }

    fn record(&mut self, result: &Result<SerialMessage, SerialDecodeError>) {
        let counter = match result {
            Ok(_) => &mut self.frames_ok,
            Err(SerialDecodeError::BadCobs) => &mut self.bad_cobs,
            Err(SerialDecodeError::Oversize) => &mut self.oversize,
            Err(SerialDecodeError::BadLength { .. }) => &mut self.bad_length,
            Err(SerialDecodeError::BadCrc { .. }) => &mut self.bad_crc,
            Err(SerialDecodeError::BadVersion { .. }) => &mut self.bad_version,
            Err(SerialDecodeError::BadType { .. }) => &mut self.bad_type,
            Err(SerialDecodeError::BadMotorCount { .. }) => &mut self.bad_motor_count,
            Err(SerialDecodeError::BadValue { .. }) => &mut self.bad_value,
        };
        *counter = counter.saturating_add(1);
    }
}

/// Command frame: every motor of the link for one cycle.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct SerialCommand {
    /// Sender's frame counter (wrapping, +1 per command frame).
    pub seq: u16,
    /// Low 32 bits of the daemon's control cycle.
    pub cycle: u32,
    count: u8,
    motors: [WireCommand; SERIAL_MAX_MOTORS],
}

/// Feedback frame: every motor of the link, answering one command frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct SerialFeedback {
    /// Drive side's frame counter (wrapping, +1 per feedback frame).
    pub seq: u16,
    /// `cycle` of the command frame this answers.
    pub cycle_echo: u32,
    /// Command frames the drive side rejected for a bad CRC (wrapping).
    pub rx_crc_errors: u16,
    /// Command frames the drive side rejected for any other reason: COBS,
    /// oversize, length, version, type, motor count, value (wrapping).
    pub rx_frame_errors: u16,
    count: u8,
    motors: [WireFeedback; SERIAL_MAX_MOTORS],
}

/// Sample request: the drive side samples every motor when it arrives and
/// answers with one [`SerialFeedback`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct SerialSampleRequest {
    /// Sender's frame counter (the same counter as the command frames').
    pub seq: u16,
    /// Low 32 bits of the cycle of the last command frame sent (0: none yet).
    pub cycle: u32,
    count: u8,
}

impl SerialSampleRequest {
    /// Request for a link of `motors` motors (1 to 6).
    pub fn new(seq: u16, cycle: u32, motors: usize) -> Result<Self, SerialEncodeError> {
        Ok(Self {
            seq,
            cycle,
            count: motor_count(motors)?,
        })
    }

    /// Motors of the link the request is for.
    pub fn motor_count(&self) -> usize {
        usize::from(self.count)
    }

    /// Bytes [`encode`](Self::encode) writes: 13.
    pub fn wire_len(&self) -> usize {
        wire_len(sample_body_len())
    }

    /// Write `COBS(body) 0x00` to the start of `out`; returns the length.
    pub fn encode(&self, out: &mut [u8]) -> Result<usize, SerialEncodeError> {
        let mut body = [0u8; MAX_BODY_LEN];
        let mut w = Writer::new(&mut body);
        header(&mut w, MSG_SAMPLE, self.seq, self.cycle, self.count);
        let body_len = append_crc(w, self.count)?;
        cobs_frame(body.get(..body_len).unwrap_or(&[]), out)
    }
}

/// Any serial message.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum SerialMessage {
    /// Master → drive side.
    Command(SerialCommand),
    /// Drive side → master.
    Feedback(SerialFeedback),
    /// Master → drive side.
    Sample(SerialSampleRequest),
}

const EMPTY_FEEDBACK: WireFeedback = WireFeedback {
    encoder_counts: 0,
    current_ma: 0,
    status: DriveStatus::EMPTY,
};

fn motor_count(len: usize) -> Result<u8, SerialEncodeError> {
    match u8::try_from(len) {
        Ok(n) if (1..=SERIAL_MAX_MOTORS).contains(&len) => Ok(n),
        _ => Err(SerialEncodeError::BadMotorCount { count: len }),
    }
}

fn copy_prefix<T: Copy>(dst: &mut [T; SERIAL_MAX_MOTORS], src: &[T]) {
    for (d, s) in dst.iter_mut().zip(src) {
        *d = *s;
    }
}

impl SerialCommand {
    /// Command for `motors` (1 to 6, in link order).
    pub fn new(seq: u16, cycle: u32, motors: &[WireCommand]) -> Result<Self, SerialEncodeError> {
        let count = motor_count(motors.len())?;
        let mut all = [WireCommand::DISABLED; SERIAL_MAX_MOTORS];
        copy_prefix(&mut all, motors);
        Ok(Self {
            seq,
            cycle,
            count,
            motors: all,
        })
    }

    /// The motor commands, in link order.
    pub fn motors(&self) -> &[WireCommand] {
        self.motors.get(..usize::from(self.count)).unwrap_or(&[])
    }

    /// Bytes [`encode`](Self::encode) writes.
    pub fn wire_len(&self) -> usize {
        wire_len(command_body_len(self.motors().len()))
    }

    /// Write `COBS(body) 0x00` to the start of `out`; returns the length.
    pub fn encode(&self, out: &mut [u8]) -> Result<usize, SerialEncodeError> {
        let mut body = [0u8; MAX_BODY_LEN];
        let mut w = Writer::new(&mut body);
        header(&mut w, MSG_COMMAND, self.seq, self.cycle, self.count);
        for m in self.motors() {
            w.i16(m.voltage_mv);
            w.u8(m.mode.as_u8());
        }
        let body_len = append_crc(w, self.count)?;
        cobs_frame(body.get(..body_len).unwrap_or(&[]), out)
    }
}

impl SerialFeedback {
    /// Feedback for `motors` (1 to 6, in link order).
    pub fn new(
        seq: u16,
        cycle_echo: u32,
        motors: &[WireFeedback],
        rx_crc_errors: u16,
        rx_frame_errors: u16,
    ) -> Result<Self, SerialEncodeError> {
        let count = motor_count(motors.len())?;
        let mut all = [EMPTY_FEEDBACK; SERIAL_MAX_MOTORS];
        copy_prefix(&mut all, motors);
        Ok(Self {
            seq,
            cycle_echo,
            rx_crc_errors,
            rx_frame_errors,
            count,
            motors: all,
        })
    }

    /// The motor feedback records, in link order.
    pub fn motors(&self) -> &[WireFeedback] {
        self.motors.get(..usize::from(self.count)).unwrap_or(&[])
    }

    /// Bytes [`encode`](Self::encode) writes.
    pub fn wire_len(&self) -> usize {
        wire_len(feedback_body_len(self.motors().len()))
    }

    /// Write `COBS(body) 0x00` to the start of `out`; returns the length.
    pub fn encode(&self, out: &mut [u8]) -> Result<usize, SerialEncodeError> {
        let mut body = [0u8; MAX_BODY_LEN];
        let mut w = Writer::new(&mut body);
        header(&mut w, MSG_FEEDBACK, self.seq, self.cycle_echo, self.count);
        for m in self.motors() {
            w.i32(m.encoder_counts);
            w.i16(m.current_ma);
            w.u8(m.status.bits());
        }
        w.u16(self.rx_crc_errors);
        w.u16(self.rx_frame_errors);
        let body_len = append_crc(w, self.count)?;
        cobs_frame(body.get(..body_len).unwrap_or(&[]), out)
    }
}

impl SerialMessage {
    /// Write `COBS(body) 0x00` to the start of `out`; returns the length.
    pub fn encode(&self, out: &mut [u8]) -> Result<usize, SerialEncodeError> {
        match self {
            Self::Command(m) => m.encode(out),
            Self::Feedback(m) => m.encode(out),
            Self::Sample(m) => m.encode(out),
        }
    }
}

fn header(w: &mut Writer<'_>, msg_type: u8, seq: u16, cycle: u32, count: u8) {
    w.u8(SERIAL_VERSION);
    w.u8(msg_type);
    w.u16(seq);
    w.u32(cycle);
    w.u8(count);
}

/// Append the CRC of everything written so far; returns the body length.
fn append_crc(mut w: Writer<'_>, count: u8) -> Result<usize, SerialEncodeError> {
    let crc = crc16_ccitt_false(w.written());
    w.u16(crc);
    // The body buffer is sized for 6 motors and `count <= 6` is an invariant
    // of the message types, so this cannot overflow; if it ever did, the
    // count is what made the body too long.
    w.finish().ok_or(SerialEncodeError::BadMotorCount {
        count: usize::from(count),
    })
}

/// `COBS(body) 0x00` into `out`.
fn cobs_frame(body: &[u8], out: &mut [u8]) -> Result<usize, SerialEncodeError> {
    let needed = wire_len(body.len());
    let too_small = SerialEncodeError::BufferTooSmall {
        needed,
        available: out.len(),
    };
    if out.len() < needed {
        return Err(too_small);
    }
    let n = cobs::try_encode(body, out).map_err(|_| too_small)?;
    *out.get_mut(n).ok_or(too_small)? = SERIAL_DELIMITER;
    Ok(n + 1)
}

/// COBS framing layer of the decoder: collects one delimited frame at a time
/// and decodes it in a streaming fashion into a fixed buffer.
#[derive(Debug)]
struct Framer {
    state: DecoderState,
    buf: [u8; SERIAL_RX_BUFFER_LEN],
    /// Decoded bytes in `buf`.
    len: usize,
    /// Encoded bytes of the current frame seen so far.
    raw_len: usize,
    /// The current frame was already reported (oversize): drop bytes up to
    /// the next delimiter.
    discarding: bool,
}

impl Framer {
    const fn new() -> Self {
        Self {
            state: DecoderState::Idle,
            buf: [0; SERIAL_RX_BUFFER_LEN],
            len: 0,
            raw_len: 0,
            discarding: false,
        }
    }

    fn reset(&mut self) {
        self.state = DecoderState::Idle;
        self.len = 0;
        self.raw_len = 0;
        self.discarding = false;
    }

    /// Feed one byte. Returns the decoded body length when a delimiter ends
    /// a valid frame, an error when a frame is rejected, `None` otherwise.
    /// Each non-empty frame yields exactly one outcome; empty frames (runs of
    /// delimiters) yield nothing.
    fn push(&mut self, byte: u8) -> Option<Result<usize, SerialDecodeError>> {
        if byte == SERIAL_DELIMITER {
            let discarding = self.discarding;
            let raw_len = self.raw_len;
            let len = self.len;
            let mut state = core::mem::replace(&mut self.state, DecoderState::Idle);
            self.reset();
            if discarding || raw_len == 0 {
                return None;
            }
            return Some(match state.feed(SERIAL_DELIMITER) {
                Ok(DecodeResult::DataComplete) => Ok(len),
                _ => Err(SerialDecodeError::BadCobs),
            });
        }
        if self.discarding {
            return None;
        }
        self.raw_len += 1;
        if self.raw_len > SERIAL_RX_BUFFER_LEN {
            self.discarding = true;
            return Some(Err(SerialDecodeError::Oversize));
        }
        match self.state.feed(byte) {
            Ok(DecodeResult::DataContinue(b)) => match self.buf.get_mut(self.len) {
                Some(slot) => {
                    *slot = b;
                    self.len += 1;
                }
                // Unreachable: decoded length < encoded length <= buffer.
                None => {
                    self.discarding = true;
                    return Some(Err(SerialDecodeError::Oversize));
                }
            },
            Ok(_) => {}
            // Unreachable: the COBS state machine only fails on a zero byte.
            Err(_) => {
                self.discarding = true;
                return Some(Err(SerialDecodeError::BadCobs));
            }
        }
        None
    }

    fn body(&self, len: usize) -> &[u8] {
        self.buf.get(..len).unwrap_or(&[])
    }
}

/// Parse and check one decoded body.
///
/// Order of checks: minimum length, CRC, version, type, motor count, exact
/// length, field values.
fn parse(body: &[u8]) -> Result<SerialMessage, SerialDecodeError> {
    let bad_length = SerialDecodeError::BadLength { len: body.len() };
    if body.len() < MIN_BODY_LEN {
        return Err(bad_length);
    }
    let (content, crc) = body
        .split_at_checked(body.len() - CRC_LEN)
        .ok_or(bad_length)?;
    let got = Reader::new(crc).u16().ok_or(bad_length)?;
    let expected = crc16_ccitt_false(content);
    if got != expected {
        return Err(SerialDecodeError::BadCrc { expected, got });
    }
    let mut r = Reader::new(content);
    let version = r.u8().ok_or(bad_length)?;
    if version != SERIAL_VERSION {
        return Err(SerialDecodeError::BadVersion { version });
    }
    let msg_type = r.u8().ok_or(bad_length)?;
    if ![MSG_COMMAND, MSG_FEEDBACK, MSG_SAMPLE].contains(&msg_type) {
        return Err(SerialDecodeError::BadType { msg_type });
    }
    let seq = r.u16().ok_or(bad_length)?;
    let cycle = r.u32().ok_or(bad_length)?;
    let count = r.u8().ok_or(bad_length)?;
    let n = usize::from(count);
    if !(1..=SERIAL_MAX_MOTORS).contains(&n) {
        return Err(SerialDecodeError::BadMotorCount { count });
    }
    let expected_len = match msg_type {
        MSG_COMMAND => command_body_len(n),
        MSG_SAMPLE => sample_body_len(),
        _ => feedback_body_len(n),
    };
    if body.len() != expected_len {
        return Err(bad_length);
    }
    let bad_value = |field, motor: usize, value| SerialDecodeError::BadValue {
        field,
        motor: motor as u8,
        value,
    };
    if msg_type == MSG_SAMPLE {
        Ok(SerialMessage::Sample(SerialSampleRequest {
            seq,
            cycle,
            count,
        }))
    } else if msg_type == MSG_COMMAND {
        let mut motors = [WireCommand::DISABLED; SERIAL_MAX_MOTORS];
        for (i, slot) in motors.iter_mut().take(n).enumerate() {
            let voltage_mv = r.i16().ok_or(bad_length)?;
            let mode = r.u8().ok_or(bad_length)?;
            let mode = DriveMode::from_u8(mode).ok_or(bad_value(SerialField::Mode, i, mode))?;
            *slot = WireCommand { voltage_mv, mode };
        }
        Ok(SerialMessage::Command(SerialCommand {
            seq,
            cycle,
            count,
            motors,
        }))
    } else {
        let mut motors = [EMPTY_FEEDBACK; SERIAL_MAX_MOTORS];
        for (i, slot) in motors.iter_mut().take(n).enumerate() {
            let encoder_counts = r.i32().ok_or(bad_length)?;
            let current_ma = r.i16().ok_or(bad_length)?;
            let status = r.u8().ok_or(bad_length)?;
            let status =
                DriveStatus::from_bits(status).ok_or(bad_value(SerialField::Status, i, status))?;
            *slot = WireFeedback {
                encoder_counts,
                current_ma,
                status,
            };
        }
        let rx_crc_errors = r.u16().ok_or(bad_length)?;
        let rx_frame_errors = r.u16().ok_or(bad_length)?;
        Ok(SerialMessage::Feedback(SerialFeedback {
            seq,
            cycle_echo: cycle,
            rx_crc_errors,
            rx_frame_errors,
            count,
            motors,
        }))
    }
}

/// Streaming decoder for one direction of a serial link.
///
/// Feed it whatever chunks the port returns; it yields every complete frame
/// and resynchronises at the next `0x00` after garbage, partial or corrupted
/// frames. Memory is one fixed [`SERIAL_RX_BUFFER_LEN`]-byte buffer.
#[derive(Debug)]
pub struct SerialDecoder {
    framer: Framer,
    stats: SerialDecodeStats,
}

impl Default for SerialDecoder {
    fn default() -> Self {
        Self::new()
    }
}

impl SerialDecoder {
    /// Decoder waiting for the start of a frame.
    pub const fn new() -> Self {
        Self {
            framer: Framer::new(),
            stats: SerialDecodeStats {
                frames_ok: 0,
                bad_cobs: 0,
                oversize: 0,
                bad_length: 0,
                bad_crc: 0,
                bad_version: 0,
                bad_type: 0,
                bad_motor_count: 0,
                bad_value: 0,
            },
        }
    }

    /// Feed one byte; returns the outcome of a frame this byte completed or
    /// rejected.
    pub fn push_byte(&mut self, byte: u8) -> Option<Result<SerialMessage, SerialDecodeError>> {
        let result = match self.framer.push(byte)? {
            Ok(len) => parse(self.framer.body(len)),
            Err(e) => Err(e),
        };
        self.stats.record(&result);
        Some(result)
    }

    /// Iterate over the outcomes in `bytes`. Bytes the iterator has not
    /// reached when it is dropped are not consumed (see [`Feed::remaining`]).
    pub fn feed<'d, 'b>(&'d mut self, bytes: &'b [u8]) -> Feed<'d, 'b> {
        Feed {
            decoder: self,
            rest: bytes,
        }
    }

    /// Drop any partial frame, e.g. after reopening the port. Counters are
    /// kept.
    pub fn reset(&mut self) {
        self.framer.reset();
    }

    /// Outcome counters since construction.
    pub fn stats(&self) -> &SerialDecodeStats {
        &self.stats
    }
}

/// Iterator returned by [`SerialDecoder::feed`].
#[derive(Debug)]
pub struct Feed<'d, 'b> {
    decoder: &'d mut SerialDecoder,
    rest: &'b [u8],
}

impl<'b> Feed<'_, 'b> {
    /// The bytes not consumed yet.
    pub fn remaining(&self) -> &'b [u8] {
        self.rest
    }
}

impl Iterator for Feed<'_, '_> {
    type Item = Result<SerialMessage, SerialDecodeError>;

    fn next(&mut self) -> Option<Self::Item> {
        while let Some((&byte, rest)) = self.rest.split_first() {
            self.rest = rest;
            if let Some(outcome) = self.decoder.push_byte(byte) {
                return Some(outcome);
            }
        }
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Frames the raw framer decodes from `wire`, as (ok bodies, errors).
    fn frames(wire: &[u8]) -> Vec<Result<Vec<u8>, SerialDecodeError>> {
        let mut f = Framer::new();
        let mut out = Vec::new();
        for &b in wire {
            if let Some(r) = f.push(b) {
                out.push(r.map(|len| f.body(len).to_vec()));
            }
        }
        out
    }

    fn encode(body: &[u8]) -> Vec<u8> {
        let mut out = vec![0u8; wire_len(body.len()) + 8];
        let n = cobs_frame(body, &mut out).unwrap();
        out.truncate(n);
        out
    }

    /// Vectors from the COBS paper / Wikipedia, with delimiter.
    fn vectors() -> Vec<(Vec<u8>, Vec<u8>)> {
        let r = |a: u8, b: u8| (a..=b).collect::<Vec<u8>>();
        let cat = |parts: &[&[u8]]| parts.concat();
        vec![
            (vec![], vec![0x01, 0x00]),
            (vec![0x00], vec![0x01, 0x01, 0x00]),
            (vec![0x00, 0x00], vec![0x01, 0x01, 0x01, 0x00]),
            (vec![0x00, 0x11, 0x00], vec![0x01, 0x02, 0x11, 0x01, 0x00]),
            (
                vec![0x11, 0x22, 0x00, 0x33],
                vec![0x03, 0x11, 0x22, 0x02, 0x33, 0x00],
            ),
            (
                vec![0x11, 0x22, 0x33, 0x44],
                vec![0x05, 0x11, 0x22, 0x33, 0x44, 0x00],
            ),
            (
                vec![0x11, 0x00, 0x00, 0x00],
                vec![0x02, 0x11, 0x01, 0x01, 0x01, 0x00],
            ),
            (r(0x01, 0xFE), cat(&[&[0xFF], &r(0x01, 0xFE), &[0x00]])),
            (
                cat(&[&[0x00], &r(0x01, 0xFE)]),
                cat(&[&[0x01, 0xFF], &r(0x01, 0xFE), &[0x00]]),
            ),
            (
                r(0x01, 0xFF),
                cat(&[&[0xFF], &r(0x01, 0xFE), &[0x02, 0xFF, 0x00]]),
            ),
            (
                cat(&[&r(0x02, 0xFF), &[0x00]]),
                cat(&[&[0xFF], &r(0x02, 0xFF), &[0x01, 0x01, 0x00]]),
            ),
            (
                cat(&[&r(0x03, 0xFF), &[0x00, 0x01]]),
                cat(&[&[0xFE], &r(0x03, 0xFF), &[0x02, 0x01, 0x00]]),
            ),
        ]
    }

    #[test]
    fn cobs_vectors_encode() {
        for (plain, wire) in vectors() {
            assert_eq!(encode(&plain), wire, "encoding {plain:02x?}");
        }
    }

    #[test]
    fn cobs_vectors_decode_through_framer() {
        for (plain, wire) in vectors() {
            if wire.len() - 1 > SERIAL_RX_BUFFER_LEN {
                continue;
            }
            assert_eq!(
                frames(&wire),
                vec![Ok(plain.clone())],
                "decoding {wire:02x?}"
            );
        }
    }

    #[test]
    fn framer_rejects_truncated_run() {
        // Code byte 0x05 promises 4 data bytes, delimiter after 2.
        assert_eq!(
            frames(&[0x05, 0x11, 0x22, 0x00]),
            vec![Err(SerialDecodeError::BadCobs)]
        );
        // Resynchronises on the next frame.
        assert_eq!(
            frames(&[0x05, 0x11, 0x00, 0x02, 0x33, 0x00]),
            vec![Err(SerialDecodeError::BadCobs), Ok(vec![0x33])]
        );
    }

    #[test]
    fn framer_oversize_then_resync() {
        let mut wire = vec![0xFF; SERIAL_RX_BUFFER_LEN + 10];
        wire.push(0x00);
        wire.extend_from_slice(&[0x02, 0x33, 0x00]);
        assert_eq!(
            frames(&wire),
            vec![Err(SerialDecodeError::Oversize), Ok(vec![0x33])]
        );
        // Exactly SERIAL_RX_BUFFER_LEN encoded bytes still decode, one more
        // is oversize. (Zeros every 200 bytes: COBS adds exactly one byte.)
        let plain: Vec<u8> = (0..SERIAL_RX_BUFFER_LEN - 1)
            .map(|i| (i % 200) as u8)
            .collect();
        let wire = encode(&plain);
        assert_eq!(wire.len() - 1, SERIAL_RX_BUFFER_LEN);
        assert_eq!(frames(&wire), vec![Ok(plain)]);
        let plain: Vec<u8> = (0..SERIAL_RX_BUFFER_LEN).map(|i| (i % 200) as u8).collect();
        let wire = encode(&plain);
        assert_eq!(wire.len() - 1, SERIAL_RX_BUFFER_LEN + 1);
        assert_eq!(frames(&wire), vec![Err(SerialDecodeError::Oversize)]);
    }

    #[test]
    fn max_wire_len() {
        assert_eq!(SERIAL_MAX_WIRE_LEN, 59);
        assert_eq!(command_body_len(3), 20);
        assert_eq!(feedback_body_len(3), 36);
    }
}
