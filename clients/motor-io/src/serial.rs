//! The `serial` backend: the MCU serial link of docs/PROTOCOL.md §3 (COBS framing, CRC-16,
//! one command frame for every motor of the link per cycle, one feedback frame back).
//!
//! # Per cycle
//!
//! * [`MotorBackend::write`]: every present motor's [`crate::Drive`] becomes a wire command
//!   ([`DriveUnits::command`]: rated clamp, mV), one command frame (`seq` +1 per frame, `cycle`
//!   = the daemon's cycle's low 32 bits) is written without blocking (a full output buffer is a
//!   `tx_errors` count, never a wait).
//! * [`MotorBackend::read`]: collects the answer with a bound inside the cycle: the port's
//!   descriptor is `ppoll`ed until the feedback echoing this command's cycle has arrived or
//!   `[motor_io] feedback_timeout_s` (0.5 ms by default) after the write has passed. A missing
//!   answer is counted (`bus.dropped_frames`) and not waited for; a late answer arriving during a
//!   later read is used if it is the newest (and counted as late). The streaming decoder
//!   resynchronises at the next `0x00` after garbage or a partial frame; rejected frames count as
//!   `bus.crc_errors` (bad CRC) or `bus.rx_errors` (any other reason), and the MCU's own receive
//!   error counters from the feedback trailer are added to the same two counters.
//!
//! What is published when is documented in [`crate::link`] (the [`FeedbackGate`]): one feedback
//! per answer, echoing the cycle it answers, and `COMM_TIMEOUT` on every motor of the link once
//! the MCU left `daemon.feedback_timeout_cycles` commands in a row unanswered (and as many
//! periods passed).
//!
//! # Start-up
//!
//! [`SerialBackend::open`] checks the byte budget of the link ([`check_serial_budget`]: command
//! plus feedback frame within 70 % of the cycle at the configured baud) and refuses a
//! configuration that does not fit with the numbers, then opens the port 8N1 raw (the
//! `serialport` crate; a pty works too), makes it non-blocking, drops stale input and sends one
//! `0x00` so that the MCU discards any partial frame (§3.1).
//!
//! Nothing in `write`/`read` allocates: the frame buffers are arrays, the decoder is fixed-size.

use std::os::fd::{AsRawFd, RawFd};

use hiprehab::config::Config;
use hiprehab_bus::budget::{check_serial_budget, BusLoad, DEFAULT_MAX_LOAD};
use hiprehab_bus::seq::{SeqClass, SequenceTracker};
use hiprehab_bus::serial::{
    SerialCommand, SerialDecodeError, SerialDecoder, SerialMessage, SERIAL_MAX_WIRE_LEN,
};
use hiprehab_bus::MotorCommand;
use hiprehab_shm::{
    active_motor_slots, backend, motor_count_for_mask, BusCounters, MotorFeedback, MAX_MOTORS,
};

use crate::backend::{BackendError, MotorBackend};
use crate::command::ValidatedCommand;
use crate::leg_mask_of;
use crate::link::{add_wrapping, FeedbackGate, MotorLink};
use crate::units::DriveUnits;

/// Settings of the serial backend.
#[derive(Debug, Clone, PartialEq)]
pub struct SerialSettings {
    /// Device path (`/dev/ttyUSB0`, a pty slave).
    pub device: String,
    /// Baud rate.
    pub baud: u32,
    /// Legs on the link (all their motors share the one link).
    pub leg_mask: u8,
    /// Control period, s (budget, velocity).
    pub period_s: f64,
    /// Bound on the wait for one answer, ns.
    pub feedback_timeout_ns: u64,
    /// No valid answer for this long → `COMM_TIMEOUT`, ns ...
    pub link_timeout_ns: u64,
    /// ... and this many commands in a row unanswered.
    pub link_timeout_misses: u32,
    /// Motor units.
    pub units: DriveUnits,
}

impl SerialSettings {
    /// From the configuration (`[motor_io] serial_device / serial_baud / feedback_timeout_s`,
    /// the link timeout = `daemon.feedback_timeout_cycles` × `robot.period_s`), with the
    /// command-line overrides.
    pub fn from_config(config: &Config, device: Option<&str>, baud: Option<u32>) -> Self {
        let period_ns = (config.robot.period_s * 1e9).round() as u64;
        Self {
            device: device.map_or_else(|| config.motor_io.serial_device.clone(), str::to_string),
            baud: baud.unwrap_or(config.motor_io.serial_baud),
            leg_mask: leg_mask_of(&config.robot.legs),
            period_s: config.robot.period_s,
            feedback_timeout_ns: (config.motor_io.feedback_timeout_s * 1e9).round() as u64,
            link_timeout_ns: u64::from(config.daemon.feedback_timeout_cycles) * period_ns,
            link_timeout_misses: config.daemon.feedback_timeout_cycles,
            units: DriveUnits::new(config.plant),
        }
    }

    /// Motors on the link.
    pub fn motors(&self) -> usize {
        usize::from(motor_count_for_mask(self.leg_mask))
    }

    /// The budget check of [`SerialBackend::open`]: `Err` with the explanation.
    pub fn check_budget(&self) -> Result<BusLoad, String> {
        check_serial_budget(self.baud, self.motors(), self.period_s, DEFAULT_MAX_LOAD)
            .map_err(|e| format!("serial link {} does not fit the cycle: {e}", self.device))
    }
}

/// Counters beyond [`BusCounters`] (exit summary).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct SerialStats {
    /// Command frames written.
    pub frames_tx: u64,
    /// Feedback frames accepted.
    pub frames_rx: u64,
    /// Commands whose answer did not arrive within the feedback timeout.
    pub timeouts: u64,
    /// Answers that arrived after their timeout (and were used when newest).
    pub late: u64,
    /// Feedback frames the MCU sent that never arrived intact (its `seq` gaps).
    pub seq_missing: u64,
    /// Writes that did not go out whole (full output buffer).
    pub tx_short: u64,
}

/// The serial backend.
pub struct SerialBackend {
    settings: SerialSettings,
    /// Keeps the port open (None: a descriptor given by a test).
    _port: Option<serialport::TTYPort>,
    fd: RawFd,
    decoder: SerialDecoder,
    tx_seq: u16,
    rx_seq: SequenceTracker<u16>,
    slots: [usize; MAX_MOTORS],
    n: usize,
    motors: [MotorLink; MAX_MOTORS],
    latest_sent: Option<u64>,
    latest_answered: bool,
    last_send_ns: u64,
    started_ns: u64,
    counters: BusCounters,
    stats: SerialStats,
    mcu_errors: Option<(u16, u16)>,
    publish: bool,
    answered: Option<u64>,
}

impl core::fmt::Debug for SerialBackend {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("SerialBackend")
            .field("device", &self.settings.device)
            .field("stats", &self.stats)
            .finish_non_exhaustive()
    }
}

fn set_nonblocking(fd: RawFd) -> std::io::Result<()> {
    // SAFETY: fcntl on a valid descriptor.
    unsafe {
        let flags = libc::fcntl(fd, libc::F_GETFL);
        if flags < 0 || libc::fcntl(fd, libc::F_SETFL, flags | libc::O_NONBLOCK) < 0 {
            return Err(std::io::Error::last_os_error());
        }
    }
    Ok(())
}

fn clock_ns() -> u64 {
    hiprehab_shm::monotonic_now_ns()
}

impl SerialBackend {
    /// Checks the budget, opens and prepares the port (see the module documentation).
    pub fn open(settings: SerialSettings, now_ns: u64) -> Result<Self, String> {
        settings.check_budget()?;
        let port = serialport::new(&settings.device, settings.baud)
            .data_bits(serialport::DataBits::Eight)
            .parity(serialport::Parity::None)
            .stop_bits(serialport::StopBits::One)
            .flow_control(serialport::FlowControl::None)
            .open_native()
            .map_err(|e| {
                format!(
                    "opening serial device {} at {} baud: {e}",
                    settings.device, settings.baud
                )
            })?;
        let fd = port.as_raw_fd();
        set_nonblocking(fd)
            .map_err(|e| format!("serial device {}: non-blocking mode: {e}", settings.device))?;
        // SAFETY: plain tcflush on our descriptor.
        unsafe { libc::tcflush(fd, libc::TCIFLUSH) };
        let mut b = Self::with_fd(settings, fd, now_ns);
        b._port = Some(port);
        // A sender that (re)opens its port first sends one delimiter (PROTOCOL.md §3.1).
        b.write_bytes(&[0])
            .map_err(|e| format!("serial device {}: first write: {e}", b.settings.device))?;
        Ok(b)
    }

    /// A backend on an already open, non-blocking descriptor (tests); the caller keeps it open.
    pub fn with_fd(settings: SerialSettings, fd: RawFd, now_ns: u64) -> Self {
        let mut slots = [0; MAX_MOTORS];
        let mut n = 0;
        for s in active_motor_slots(settings.leg_mask) {
            slots[n] = s;
            n += 1;
        }
        Self {
            settings,
            _port: None,
            fd,
            decoder: SerialDecoder::new(),
            tx_seq: 0,
            rx_seq: SequenceTracker::new(),
            slots,
            n,
            motors: [MotorLink::default(); MAX_MOTORS],
            latest_sent: None,
            latest_answered: true,
            last_send_ns: now_ns,
            started_ns: now_ns,
            counters: BusCounters::zeroed(),
            stats: SerialStats::default(),
            mcu_errors: None,
            publish: false,
            answered: None,
        }
    }

    /// The settings.
    pub fn settings(&self) -> &SerialSettings {
        &self.settings
    }

    /// The counters beyond the bus counters.
    pub fn stats(&self) -> SerialStats {
        self.stats
    }

    /// The cumulative bus counters (as published).
    pub fn counters(&self) -> BusCounters {
        self.counters
    }

    fn write_bytes(&mut self, bytes: &[u8]) -> Result<(), BackendError> {
        // SAFETY: valid buffer, our descriptor.
        let n = unsafe { libc::write(self.fd, bytes.as_ptr().cast(), bytes.len()) };
        if n == bytes.len() as isize {
            return Ok(());
        }
        if n < 0 {
            let e = std::io::Error::last_os_error();
            if e.kind() != std::io::ErrorKind::WouldBlock {
                add_wrapping(&mut self.counters.tx_errors, 1);
                return Err(BackendError::Io(e.kind()));
            }
        }
        // Nothing or part of the frame went out: the MCU drops the partial frame at the next
        // delimiter (which every frame ends with).
        self.stats.tx_short += 1;
        add_wrapping(&mut self.counters.tx_errors, 1);
        Ok(())
    }

    /// Maps a 32-bit echo to the daemon cycle: the newest sent cycle with these low 32 bits.
    fn full_cycle(&self, echo: u32) -> Option<u64> {
        let latest = self.latest_sent?;
        let behind = (latest as u32).wrapping_sub(echo);
        (u64::from(behind) <= latest && behind < 1 << 31).then(|| latest - u64::from(behind))
    }

    /// Reads what is there without blocking and decodes it. Returns `Err` on a port failure
    /// (hang-up, I/O error).
    fn drain(&mut self) -> Result<(), BackendError> {
        let mut buf = [0u8; 512];
        loop {
            // SAFETY: valid buffer, our non-blocking descriptor.
            let n = unsafe { libc::read(self.fd, buf.as_mut_ptr().cast(), buf.len()) };
            if n > 0 {
                for &b in &buf[..n as usize] {
                    if let Some(outcome) = self.decoder.push_byte(b) {
                        self.on_frame(outcome);
                    }
                }
                continue;
            }
            if n == 0 {
                return Err(BackendError::Io(std::io::ErrorKind::UnexpectedEof));
            }
            let e = std::io::Error::last_os_error();
            return match e.kind() {
                std::io::ErrorKind::WouldBlock => Ok(()),
                std::io::ErrorKind::Interrupted => continue,
                k => Err(BackendError::Io(k)),
            };
        }
    }

    fn on_frame(&mut self, outcome: Result<SerialMessage, SerialDecodeError>) {
        let fb = match outcome {
            Ok(SerialMessage::Feedback(fb)) if fb.motors().len() == self.n => fb,
            Ok(_) => {
                // A command (echo on a misconfigured line) or another motor count.
                add_wrapping(&mut self.counters.rx_errors, 1);
                return;
            }
            Err(SerialDecodeError::BadCrc { .. }) => {
                add_wrapping(&mut self.counters.crc_errors, 1);
                return;
            }
            Err(_) => {
                add_wrapping(&mut self.counters.rx_errors, 1);
                return;
            }
        };
        let Some(cycle) = self.full_cycle(fb.cycle_echo) else {
            add_wrapping(&mut self.counters.rx_errors, 1);
            return;
        };
        self.stats.frames_rx += 1;
        if let SeqClass::Gap { missing } = self.rx_seq.observe(fb.seq) {
            self.stats.seq_missing += u64::from(missing);
        }
        // The MCU's receive errors since the last feedback (wrapping u16 counters).
        let (crc, frame) = (fb.rx_crc_errors, fb.rx_frame_errors);
        let (d_crc, d_frame) = match self.mcu_errors {
            Some((c0, f0)) => (crc.wrapping_sub(c0), frame.wrapping_sub(f0)),
            None => (crc, frame),
        };
        self.mcu_errors = Some((crc, frame));
        add_wrapping(&mut self.counters.crc_errors, u64::from(d_crc));
        add_wrapping(&mut self.counters.rx_errors, u64::from(d_frame));
        let t = clock_ns();
        if Some(cycle) == self.latest_sent {
            self.latest_answered = true;
        } else {
            self.stats.late += 1;
        }
        let units = self.settings.units;
        for (k, m) in fb.motors().iter().enumerate() {
            self.motors[k].on_feedback(&units, m, cycle, t, self.settings.period_s);
        }
    }
}

impl MotorBackend for SerialBackend {
    fn name(&self) -> &'static str {
        "serial"
    }

    fn backend_id(&self) -> u32 {
        backend::SERIAL
    }

    fn write(&mut self, cmd: &ValidatedCommand, now_ns: u64) -> Result<(), BackendError> {
        let mut wire = [MotorCommand::DISABLED; MAX_MOTORS];
        for (k, w) in wire.iter_mut().enumerate().take(self.n) {
            let drive = cmd.drive(self.slots[k]);
            let (c, saturated) = self.settings.units.command(drive);
            *w = c;
            self.motors[k].commanded = drive;
            self.motors[k].saturated = saturated;
        }
        let frame = SerialCommand::new(self.tx_seq, cmd.cycle() as u32, &wire[..self.n])
            .map_err(|_| BackendError::Failure("serial command frame"))?;
        let mut buf = [0u8; SERIAL_MAX_WIRE_LEN];
        let len = frame
            .encode(&mut buf)
            .map_err(|_| BackendError::Failure("serial command encoding"))?;
        // Input that arrived since the last read (a late answer) is decoded first, so that it
        // is matched against the cycles it was sent for.
        let drained = self.drain();
        self.tx_seq = self.tx_seq.wrapping_add(1);
        self.latest_sent = Some(cmd.cycle());
        self.latest_answered = false;
        self.last_send_ns = now_ns;
        self.stats.frames_tx += 1;
        let written = self.write_bytes(&buf[..len]);
        drained.and(written)
    }

    fn read(&mut self, now_ns: u64, out: &mut MotorFeedback) -> Result<(), BackendError> {
        let mut result = Ok(());
        if self.latest_sent.is_some() {
            let deadline = self
                .last_send_ns
                .saturating_add(self.settings.feedback_timeout_ns);
            loop {
                if let Err(e) = self.drain() {
                    result = Err(e);
                    break;
                }
                if self.latest_answered {
                    break;
                }
                let t = now_ns.max(self::clock_ns());
                if t >= deadline {
                    break;
                }
                if let Err(e) = poll_readable(self.fd, deadline - t) {
                    result = Err(e);
                    break;
                }
            }
            if !self.latest_answered {
                for m in &mut self.motors[..self.n] {
                    m.misses = m.misses.saturating_add(1);
                }
                self.stats.timeouts += 1;
                add_wrapping(&mut self.counters.dropped_frames, 1);
                // Counted once per command.
                self.latest_answered = true;
            }
        }
        let t = self::clock_ns().max(now_ns);
        let lost = (0..self.n).any(|k| {
            self.motors[k].is_lost(
                t,
                self.started_ns,
                self.settings.link_timeout_ns,
                self.settings.link_timeout_misses,
            )
        });
        if result.is_ok() && lost {
            let mut missing = 0u8;
            for k in 0..self.n {
                missing |= 1 << self.slots[k];
            }
            result = Err(BackendError::Timeout {
                missing_slots: missing,
            });
        }
        for k in 0..self.n {
            out.motors[self.slots[k]] = self.motors[k].state(!lost && result.is_ok());
        }
        // The MCU link does not report its supply.
        out.supply_voltage_v = 0.0;
        out.bus = self.counters;
        let fresh = (0..self.n).all(|k| self.motors[k].fresh);
        self.publish = fresh || result.is_err();
        if self.publish {
            for k in 0..self.n {
                self.motors[k].fresh = false;
            }
        }
        self.answered = self.motors[0].answered_cycle;
        result
    }
}

/// `ppoll` for readability up to `timeout_ns`. A hang-up or error on the descriptor is an
/// `Err` (it would make every poll return at once).
fn poll_readable(fd: RawFd, timeout_ns: u64) -> Result<(), BackendError> {
    let mut pfd = libc::pollfd {
        fd,
        events: libc::POLLIN,
        revents: 0,
    };
    let ts = libc::timespec {
        tv_sec: (timeout_ns / 1_000_000_000) as libc::time_t,
        tv_nsec: (timeout_ns % 1_000_000_000) as libc::c_long,
    };
    // SAFETY: one valid pollfd and timespec.
    let rc = unsafe { libc::ppoll(&mut pfd, 1, &ts, core::ptr::null()) };
    if rc < 0 {
        let e = std::io::Error::last_os_error();
        return if e.kind() == std::io::ErrorKind::Interrupted {
            Ok(())
        } else {
            Err(BackendError::Io(e.kind()))
        };
    }
    if pfd.revents & libc::POLLIN == 0
        && pfd.revents & (libc::POLLERR | libc::POLLHUP | libc::POLLNVAL) != 0
    {
        return Err(BackendError::Io(std::io::ErrorKind::BrokenPipe));
    }
    Ok(())
}

impl FeedbackGate for SerialBackend {
    fn answered_cycle(&self) -> Option<u64> {
        self.answered
    }

    fn publishable(&self) -> bool {
        self.publish
    }

    fn summary(&self) -> Option<String> {
        let s = &self.stats;
        let c = &self.counters;
        Some(format!(
            "serial {} at {} baud: {} frames tx, {} rx, {} answers missing in time ({} late), {} feedback \
             frames lost (seq), {} short writes; bus counters rx {} crc {} tx {} dropped {}",
            self.settings.device,
            self.settings.baud,
            s.frames_tx,
            s.frames_rx,
            s.timeouts,
            s.late,
            s.seq_missing,
            s.tx_short,
            c.rx_errors,
            c.crc_errors,
            c.tx_errors,
            c.dropped_frames,
        ))
    }
}
