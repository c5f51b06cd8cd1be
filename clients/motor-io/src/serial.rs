//! The `serial` backend: the MCU serial link of docs/PROTOCOL.md §3 (COBS framing, CRC-16,
//! one command frame for every motor of the link per cycle, one feedback frame back).
//!
//! # Per cycle
//!
//! * [`MotorBackend::write`]: every present motor's [`crate::Drive`] becomes a wire command
//!   ([`DriveUnits::command`]: rated clamp, mV), one command frame (`seq` +1 per frame, `cycle`
//!   = the daemon's cycle's low 32 bits) is written without blocking (a full output buffer is a
//!   `tx_errors` count, never a wait).
//!   The MCU does not answer commands.
//! * [`MotorBackend::request_sample`] (on motor-io's sample grid, `motor_io.sample_lead_us`
//!   before the daemon's wake-up): one sample request frame (same `seq` counter, `cycle` = the
//!   last command sent); the MCU samples on its arrival and answers with one feedback frame
//!   echoing the cycle of the last command it applied.
//! * [`MotorBackend::read`]: collects that answer with a bound: the port's descriptor is
//!   `ppoll`ed until the answer has arrived or `[motor_io] feedback_timeout_s` (0.5 ms by
//!   default) after the request has passed. A missing answer is counted (`bus.dropped_frames`)
//!   and not waited for; a late answer arriving during a later read is used (and counted as
//!   late). [`MotorBackend::sample_time_ns`]: the request's send time plus its wire time at the
//!   configured baud (when the MCU has it whole), capped at the answer's arrival. The streaming decoder
//!   resynchronises at the next `0x00` after garbage or a partial frame; rejected frames count as
//!   `bus.crc_errors` (bad CRC) or `bus.rx_errors` (any other reason), and the MCU's own receive
//!   error counters from the feedback trailer are added to the same two counters.
//!
//! What is published when is documented in [`crate::link`] (the feedback gate, [`MotorBackend::publishable`]): one feedback
//! per answer, echoing the cycle it answers, and `COMM_TIMEOUT` on every motor of the link once
//! the MCU left `daemon.feedback_timeout_cycles` sample requests in a row unanswered (and as many
//! periods passed).
//!
//! # Start-up
//!
//! [`SerialBackend::open`] checks the byte budget of the link ([`check_serial_budget`]: command,
//! sample request and feedback frame within 70 % of the cycle at the configured baud;
//! [`check_serial_sample_lead`]: request and feedback within 70 % of the sample lead) and
//! refuses a configuration that does not fit with the numbers, then opens the port 8N1 raw (the
//! `serialport` crate; a pty works too), makes it non-blocking, drops stale input and sends one
//! `0x00` so that the MCU discards any partial frame (§3.1).
//!
//! # Hang-up and reopen
//!
//! A port that fails — end of file or `POLLHUP`/`POLLERR` (a USB-serial adapter unplugged, the
//! far end of a pty closed, e.g. the emulator restarted), or a read/write error other than
//! "would block" — is *hung up*: counted ([`SerialStats::hangups`]), its output discarded and
//! its descriptor closed (a USB adapter can then come back under the same name), and that
//! `read`/`write` fails with [`BackendError::Io`]. While the port is closed every `write` and
//! `read` fails at once with `Io(NotConnected)` (nothing is sent: [`SerialStats::unsent`]), so
//! every feedback motor-io publishes carries `COMM_TIMEOUT` on every motor of the link, without
//! `ONLINE`: the daemon latches `MotorFault` (and `FeedbackStale`, the echoed cycle being
//! frozen) and commands zero.
//!
//! `write` retries opening the *same device path* ([`SerialSettings::device`]) at most once per
//! [`SerialSettings::reopen_period_ns`] ([`DEFAULT_REOPEN_PERIOD_NS`], 500 ms), counting
//! attempts and successes ([`SerialStats::reopen_attempts`], [`SerialStats::reopens`]). An
//! attempt is a handful of system calls: the open is non-blocking (`O_NONBLOCK`: it does not
//! wait for carrier), then 8N1 raw, non-blocking mode, input flushed; on a USB adapter the
//! driver's open may take a few ms, which only happens while the link is down. A stable path
//! is what makes a replugged adapter come back: use the udev symlink
//! (`/dev/serial/by-id/...`), not `/dev/ttyUSBn`, whose number may change. On success the new
//! link starts like a first one: `0x00` sent, the decoder's partial frame dropped, the feedback
//! `seq` tracking, the MCU error-counter baseline, the per-motor history (velocity, encoder
//! unwrap, answered cycle) and the link timeout restarted, so the new MCU's numbers are not
//! counted as errors and its first answer makes no velocity spike. The link being up again
//! does not move anything: the daemon's latched fault needs an operator reset and enable.
//!
//! Reopens are not counted in `bus.bus_off_count` (a CAN counter; 0 on serial): the hang-up
//! already reaches the daemon as `CommTimeout` on every motor, and the counts are in the exit
//! summary.
//!
//! Nothing in `write`/`read` allocates while the link is up: the frame buffers are arrays, the
//! decoder is fixed-size. A hang-up and a reopen attempt may (the `serialport` open); they are
//! not steady state.

use std::os::fd::{AsRawFd, RawFd};

use hiprehab_bus::budget::{check_serial_budget, BusLoad, DEFAULT_MAX_LOAD};
use hiprehab_bus::budget::{check_serial_sample_lead, UART_BITS_PER_BYTE};
use hiprehab_bus::seq::{SeqClass, SequenceTracker};
use hiprehab_bus::serial::{
    sample_body_len, wire_len, SerialCommand, SerialDecodeError, SerialDecoder, SerialMessage,
    SerialSampleRequest, SERIAL_MAX_WIRE_LEN,
};
use hiprehab_bus::WireCommand;
use hiprehab_core::config::Config;
use hiprehab_shm::{
    active_motor_slots, backend, motor_count_for_mask, BusCounters, MotorFeedback, MAX_MOTORS,
};

use crate::backend::{BackendError, MotorBackend};
use crate::command::ValidatedCommand;
use crate::link::{add_wrapping, MotorLink};
use crate::units::DriveUnits;

/// Default period of the reopen attempts after a hang-up, ns (500 ms): the link comes back
/// within about this long after the device does, and a device that stays away costs one open
/// attempt (a few system calls) per period.
pub const DEFAULT_REOPEN_PERIOD_NS: u64 = 500_000_000;

/// What `write`/`read` report while the port is closed after a hang-up.
const NOT_CONNECTED: BackendError = BackendError::Io(std::io::ErrorKind::NotConnected);

/// Settings of the serial backend.
#[derive(Debug, Clone, PartialEq)]
pub struct SerialSettings {
    /// Device path (`/dev/ttyUSB0`, a pty slave); reopened after a hang-up, so a stable name (a
    /// udev `/dev/serial/by-id/...` symlink) lets a replugged adapter come back.
    pub device: String,
    /// Baud rate.
    pub baud: u32,
    /// Legs on the link (all their motors share the one link).
    pub leg_mask: u8,
    /// Control period, s (budget, velocity).
    pub period_s: f64,
    /// Bound on the wait for one answer, ns.
    pub feedback_timeout_ns: u64,
    /// How long before the daemon's wake-up the MCU is asked to sample, µs
    /// (`motor_io.sample_lead_us`; the exchange must fit, [`check_serial_sample_lead`]).
    pub sample_lead_us: u32,
    /// No valid answer for this long → `COMM_TIMEOUT`, ns ...
    pub link_timeout_ns: u64,
    /// ... and this many commands in a row unanswered.
    pub link_timeout_misses: u32,
    /// After a hang-up: at most one reopen attempt per this period, ns
    /// ([`DEFAULT_REOPEN_PERIOD_NS`]).
    pub reopen_period_ns: u64,
    /// Motor units.
    pub units: DriveUnits,
}

impl SerialSettings {
    /// From the configuration (`[motor_io] serial_device / serial_baud / feedback_timeout_s`,
    /// the link timeout = `daemon.feedback_timeout_cycles` × `robot.period_s`), with the
    /// command-line overrides; the reopen period is [`DEFAULT_REOPEN_PERIOD_NS`].
    pub fn from_config(config: &Config, device: Option<&str>, baud: Option<u32>) -> Self {
        let period_ns = config.robot.period_ns();
        Self {
            device: device.map_or_else(|| config.motor_io.serial_device.clone(), str::to_string),
            baud: baud.unwrap_or(config.motor_io.serial_baud),
            leg_mask: config.robot.leg_mask(),
            period_s: config.robot.period_s,
            feedback_timeout_ns: (config.motor_io.feedback_timeout_s * 1e9).round() as u64,
            sample_lead_us: config.motor_io.sample_lead_us,
            link_timeout_ns: u64::from(config.daemon.feedback_timeout_cycles) * period_ns,
            link_timeout_misses: config.daemon.feedback_timeout_cycles,
            reopen_period_ns: DEFAULT_REOPEN_PERIOD_NS,
            units: DriveUnits::new(config.plant),
        }
    }

    /// Motors on the link.
    pub fn motors(&self) -> usize {
        usize::from(motor_count_for_mask(self.leg_mask))
    }

    /// The budget check of [`SerialBackend::open`]: the link's traffic within 70 % of the cycle
    /// and the sample exchange within 70 % of `motor_io.sample_lead_us`; `Err` with the
    /// explanation.
    pub fn check_budget(&self) -> Result<BusLoad, String> {
        let load =
            check_serial_budget(self.baud, self.motors(), self.period_s, DEFAULT_MAX_LOAD)
                .map_err(|e| format!("serial link {} does not fit the cycle: {e}", self.device))?;
        check_serial_sample_lead(self.baud, self.motors(), self.sample_lead_us)
            .map_err(|e| format!("serial link {}: motor_io.sample_lead_us: {e}", self.device))?;
        Ok(load)
    }
}

/// Counters beyond [`BusCounters`] (exit summary).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct SerialStats {
    /// Command frames written.
    pub frames_tx: u64,
    /// Sample requests written.
    pub requests_tx: u64,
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
    /// Port failures (end of file, `POLLHUP`/`POLLERR`, a read/write error): each closed the
    /// port.
    pub hangups: u64,
    /// Reopen attempts after a hang-up (at most one per reopen period).
    pub reopen_attempts: u64,
    /// Reopen attempts that succeeded (the link resumed).
    pub reopens: u64,
    /// Frames (commands and sample requests) not sent because the port was closed (or failed
    /// just then).
    pub unsent: u64,
    /// Why the last failed reopen attempt failed.
    pub last_reopen_error: Option<serialport::ErrorKind>,
}

/// The serial backend.
pub struct SerialBackend {
    settings: SerialSettings,
    /// The port motor-io opened (None: closed after a hang-up, or a descriptor given by a test).
    port: Option<serialport::TTYPort>,
    /// The descriptor in use; -1 while the port is closed.
    fd: RawFd,
    /// `Some(when the next reopen attempt is due)` while the port is closed after a hang-up.
    reopen_at_ns: Option<u64>,
    decoder: SerialDecoder,
    tx_seq: u16,
    rx_seq: SequenceTracker<u16>,
    slots: [usize; MAX_MOTORS],
    n: usize,
    motors: [MotorLink; MAX_MOTORS],
    latest_sent: Option<u64>,
    /// The last sample request is answered (or given up on).
    latest_answered: bool,
    /// When the last sample request was sent, ns.
    last_send_ns: u64,
    /// Sample requests sent (the index of the newest one).
    requests: u64,
    /// Sample time of the data of the last answer taken (see [`SerialBackend::sample_time_ns`]).
    sampled_ns: Option<u64>,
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
            .field("open", &self.is_open())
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
    hiprehab_shm::now_ns()
}

/// Opens `settings.device` 8N1 raw, exclusive (`serialport`: `O_NONBLOCK` open, so it never
/// waits for carrier), makes it non-blocking and drops stale input.
fn open_port(settings: &SerialSettings) -> Result<serialport::TTYPort, serialport::Error> {
    let port = serialport::new(&settings.device, settings.baud)
        .data_bits(serialport::DataBits::Eight)
        .parity(serialport::Parity::None)
        .stop_bits(serialport::StopBits::One)
        .flow_control(serialport::FlowControl::None)
        .open_native()?;
    let fd = port.as_raw_fd();
    set_nonblocking(fd)?;
    // SAFETY: plain tcflush on our descriptor.
    unsafe { libc::tcflush(fd, libc::TCIFLUSH) };
    Ok(port)
}

impl SerialBackend {
    /// Checks the budget, opens and prepares the port (see the module documentation).
    pub fn open(settings: SerialSettings, now_ns: u64) -> Result<Self, String> {
        settings.check_budget()?;
        let port = open_port(&settings).map_err(|e| {
            format!(
                "opening serial device {} at {} baud: {e}",
                settings.device, settings.baud
            )
        })?;
        let mut b = Self::with_fd(settings, port.as_raw_fd(), now_ns);
        b.port = Some(port);
        // A sender that (re)opens its port first sends one delimiter (PROTOCOL.md §3.1).
        b.write_bytes(&[0], now_ns)
            .map_err(|e| format!("serial device {}: first write: {e}", b.settings.device))?;
        Ok(b)
    }

    /// A backend on an already open, non-blocking descriptor (tests); the caller keeps it open.
    /// After a hang-up the backend stops using it (it is the caller's to close) and reopens
    /// [`SerialSettings::device`] like a backend from [`SerialBackend::open`].
    pub fn with_fd(settings: SerialSettings, fd: RawFd, now_ns: u64) -> Self {
        let mut slots = [0; MAX_MOTORS];
        let mut n = 0;
        for s in active_motor_slots(settings.leg_mask) {
            slots[n] = s;
            n += 1;
        }
        Self {
            settings,
            port: None,
            fd,
            reopen_at_ns: None,
            decoder: SerialDecoder::new(),
            tx_seq: 0,
            rx_seq: SequenceTracker::new(),
            slots,
            n,
            motors: [MotorLink::default(); MAX_MOTORS],
            latest_sent: None,
            latest_answered: true,
            last_send_ns: now_ns,
            requests: 0,
            sampled_ns: None,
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

    /// `false` while the port is closed after a hang-up (until a reopen attempt succeeds).
    pub fn is_open(&self) -> bool {
        self.reopen_at_ns.is_none()
    }

    /// The port failed: count it, discard its output, close it (see the module documentation)
    /// and schedule the first reopen attempt one period from `now_ns`.
    fn hang_up(&mut self, now_ns: u64) {
        if !self.is_open() {
            return;
        }
        self.stats.hangups += 1;
        // SAFETY: our descriptor. Discarding unsent output means the close below never waits
        // for it to drain (a tty's closing_wait).
        unsafe { libc::tcflush(self.fd, libc::TCIOFLUSH) };
        // Closes the port motor-io opened; a descriptor from `with_fd` stays the caller's.
        self.port = None;
        self.fd = -1;
        self.reopen_at_ns = Some(now_ns.saturating_add(self.settings.reopen_period_ns));
    }

    /// `true` when the port is open; while it is closed, one reopen attempt when it is due.
    fn ensure_open(&mut self, now_ns: u64) -> bool {
        let Some(due) = self.reopen_at_ns else {
            return true;
        };
        if now_ns < due {
            return false;
        }
        self.stats.reopen_attempts += 1;
        self.reopen_at_ns = Some(now_ns.saturating_add(self.settings.reopen_period_ns));
        let port = match open_port(&self.settings) {
            Ok(p) => p,
            Err(e) => {
                self.stats.last_reopen_error = Some(e.kind());
                return false;
            }
        };
        self.fd = port.as_raw_fd();
        self.port = Some(port);
        self.reopen_at_ns = None;
        self.restart_link(now_ns);
        // A sender that (re)opens its port first sends one delimiter (PROTOCOL.md §3.1).
        if self.write_bytes(&[0], now_ns).is_err() {
            // Failed again at once (hung up, next attempt scheduled).
            return false;
        }
        self.stats.reopens += 1;
        true
    }

    /// A new link after a reopen: nothing of the old one is carried over (see the module
    /// documentation); the cumulative counters and the command `seq` continue.
    fn restart_link(&mut self, now_ns: u64) {
        self.decoder.reset();
        self.rx_seq.reset();
        self.mcu_errors = None;
        self.latest_sent = None;
        self.latest_answered = true;
        self.last_send_ns = now_ns;
        self.sampled_ns = None;
        self.started_ns = now_ns;
        self.motors = [MotorLink::default(); MAX_MOTORS];
        self.answered = None;
    }

    fn write_bytes(&mut self, bytes: &[u8], now_ns: u64) -> Result<(), BackendError> {
        // SAFETY: valid buffer, our descriptor.
        let n = unsafe { libc::write(self.fd, bytes.as_ptr().cast(), bytes.len()) };
        if n == bytes.len() as isize {
            return Ok(());
        }
        if n < 0 {
            let e = std::io::Error::last_os_error();
            match e.kind() {
                std::io::ErrorKind::WouldBlock | std::io::ErrorKind::Interrupted => {}
                k => {
                    add_wrapping(&mut self.counters.tx_errors, 1);
                    self.hang_up(now_ns);
                    return Err(BackendError::Io(k));
                }
            }
        }
        // Nothing or part of the frame went out: the MCU drops the partial frame at the next
        // delimiter (which every frame ends with).
        self.stats.tx_short += 1;
        add_wrapping(&mut self.counters.tx_errors, 1);
        Ok(())
    }

    /// Maps a 32-bit echo to the daemon cycle: the newest sent cycle with these low 32 bits
    /// (0 before the first command: the MCU has applied none).
    fn full_cycle(&self, echo: u32) -> Option<u64> {
        let Some(latest) = self.latest_sent else {
            return (echo == 0).then_some(0);
        };
        let behind = (latest as u32).wrapping_sub(echo);
        (u64::from(behind) <= latest && behind < 1 << 31).then(|| latest - u64::from(behind))
    }

    /// Reads what is there without blocking and decodes it. A port failure (end of file, an
    /// I/O error) hangs the port up and is returned as `Err`.
    fn drain(&mut self, now_ns: u64) -> Result<(), BackendError> {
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
            let kind = if n == 0 {
                // A non-blocking tty with nothing to read says EAGAIN: 0 is a hang-up.
                std::io::ErrorKind::UnexpectedEof
            } else {
                match std::io::Error::last_os_error().kind() {
                    std::io::ErrorKind::WouldBlock => return Ok(()),
                    std::io::ErrorKind::Interrupted => continue,
                    k => k,
                }
            };
            self.hang_up(now_ns);
            return Err(BackendError::Io(kind));
        }
    }

    /// `ppoll` for readability up to `timeout_ns`. `POLLHUP`/`POLLERR`/`POLLNVAL` without
    /// input (which would make every poll return at once) hangs the port up.
    fn wait_readable(&mut self, timeout_ns: u64, now_ns: u64) -> Result<(), BackendError> {
        let mut pfd = [hiprehab_rt::poll_in(self.fd)];
        hiprehab_rt::ppoll_ns(&mut pfd, timeout_ns).map_err(|e| BackendError::Io(e.kind()))?;
        if hiprehab_rt::failed_without_input(&pfd[0]) {
            self.hang_up(now_ns);
            return Err(BackendError::Io(std::io::ErrorKind::BrokenPipe));
        }
        Ok(())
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
        if self.latest_answered {
            // An answer after its request's timeout (or one nobody asked for).
            self.stats.late += 1;
        } else {
            self.latest_answered = true;
        }
        // The MCU samples when the request's last byte has arrived: its wire time after the
        // send, and never later than the answer's arrival (a pty has no wire time).
        let request_wire_ns = u64::try_from(wire_len(sample_body_len())).unwrap_or(u64::MAX)
            * u64::from(UART_BITS_PER_BYTE)
            * 1_000_000_000
            / u64::from(self.settings.baud.max(1));
        self.sampled_ns = Some(t.min(self.last_send_ns.saturating_add(request_wire_ns)));
        let units = self.settings.units;
        for (k, m) in fb.motors().iter().enumerate() {
            self.motors[k].on_sample(&units, m, self.requests, cycle, t, self.settings.period_s);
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

    /// Sends the command frame; while the port is closed after a hang-up, first a reopen
    /// attempt when one is due, else `Err(Io(NotConnected))` at once and nothing sent (the MCU's
    /// guarding has stopped the motors, PROTOCOL.md §3.3).
    fn write(&mut self, cmd: &ValidatedCommand, now_ns: u64) -> Result<(), BackendError> {
        let mut wire = [WireCommand::DISABLED; MAX_MOTORS];
        for (k, w) in wire.iter_mut().enumerate().take(self.n) {
            let drive = cmd.drive(self.slots[k]);
            let (c, saturated) = self.settings.units.command(drive);
            *w = c;
            self.motors[k].commanded = drive;
            self.motors[k].saturated = saturated;
        }
        if !self.ensure_open(now_ns) {
            self.stats.unsent += 1;
            return Err(NOT_CONNECTED);
        }
        let frame = SerialCommand::new(self.tx_seq, cmd.cycle() as u32, &wire[..self.n])
            .map_err(|_| BackendError::Failure("serial command frame"))?;
        let mut buf = [0u8; SERIAL_MAX_WIRE_LEN];
        let len = frame
            .encode(&mut buf)
            .map_err(|_| BackendError::Failure("serial command encoding"))?;
        // Input that arrived since the last read (a late answer) is decoded first, so that it
        // is matched against the cycles it was sent for.
        if let Err(e) = self.drain(now_ns) {
            // The port hung up (and is closed now).
            self.stats.unsent += 1;
            return Err(e);
        }
        self.tx_seq = self.tx_seq.wrapping_add(1);
        self.latest_sent = Some(cmd.cycle());
        self.stats.frames_tx += 1;
        self.write_bytes(&buf[..len], now_ns)
    }

    /// Sends the sample request (`cycle` = the last command sent); the MCU answers it with one
    /// feedback frame sampled on its arrival. While the port is closed: as `write`.
    fn request_sample(&mut self, now_ns: u64) -> Result<(), BackendError> {
        if !self.ensure_open(now_ns) {
            self.stats.unsent += 1;
            return Err(NOT_CONNECTED);
        }
        let cycle = self.latest_sent.unwrap_or(0) as u32;
        let frame = SerialSampleRequest::new(self.tx_seq, cycle, self.n)
            .map_err(|_| BackendError::Failure("serial sample request"))?;
        let mut buf = [0u8; SERIAL_MAX_WIRE_LEN];
        let len = frame
            .encode(&mut buf)
            .map_err(|_| BackendError::Failure("serial sample request encoding"))?;
        // A late answer to the previous request is taken (and counted) before this one goes out.
        if let Err(e) = self.drain(now_ns) {
            self.stats.unsent += 1;
            return Err(e);
        }
        self.tx_seq = self.tx_seq.wrapping_add(1);
        self.requests += 1;
        self.latest_answered = false;
        self.last_send_ns = now_ns;
        self.stats.requests_tx += 1;
        self.write_bytes(&buf[..len], now_ns)
    }

    /// The request's send time plus its wire time at the configured baud (when the MCU has
    /// received it whole and samples), capped at the answer's arrival; `None` before any answer.
    fn sample_time_ns(&self) -> Option<u64> {
        self.sampled_ns
    }

    fn read(&mut self, now_ns: u64, out: &mut MotorFeedback) -> Result<(), BackendError> {
        let mut result = Ok(());
        if self.is_open() && !self.latest_answered {
            let deadline = self
                .last_send_ns
                .saturating_add(self.settings.feedback_timeout_ns);
            loop {
                if let Err(e) = self.drain(now_ns) {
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
                if let Err(e) = self.wait_readable(deadline - t, now_ns) {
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
        if result.is_ok() && !self.is_open() {
            result = Err(NOT_CONNECTED);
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

    fn answered_cycle(&self) -> Option<u64> {
        self.answered
    }

    fn publishable(&self) -> bool {
        self.publish
    }

    fn summary(&self) -> Option<String> {
        let s = &self.stats;
        let c = &self.counters;
        let mut text = format!(
            "serial {} at {} baud: {} command frames tx, {} sample requests tx, {} feedback rx, {} answers missing in time ({} late), {} feedback \
             frames lost (seq), {} short writes; bus counters rx {} crc {} tx {} dropped {}; \
             {} hang-ups, {} reopen attempts, {} reopened, {} frames not sent (port closed)",
            self.settings.device,
            self.settings.baud,
            s.frames_tx,
            s.requests_tx,
            s.frames_rx,
            s.timeouts,
            s.late,
            s.seq_missing,
            s.tx_short,
            c.rx_errors,
            c.crc_errors,
            c.tx_errors,
            c.dropped_frames,
            s.hangups,
            s.reopen_attempts,
            s.reopens,
            s.unsent,
        );
        if let Some(e) = s.last_reopen_error {
            text.push_str(&format!(" (last reopen failure: {e:?})"));
        }
        if !self.is_open() {
            text.push_str(", port closed at exit");
        }
        Some(text)
    }
}

#[cfg(test)]
mod tests {
    //! Hang-up and reopen without processes: the test plays the MCU on the master side of real
    //! pty pairs, and a symlink plays the stable device name (udev's `/dev/serial/by-id`).
    use std::os::fd::{AsRawFd, OwnedFd};
    use std::path::Path;
    use std::time::{Duration, Instant};

    use hiprehab_bus::serial::SerialFeedback;
    use hiprehab_bus::DriveStatus;
    use hiprehab_shm::{motor_status, MotorCommand, MotorDrive, MotorFaultBits, LEG_MASK_RIGHT};

    use super::*;

    const PERIOD: u64 = 200_000_000;

    /// The MCU end of a pty pair.
    struct Mcu {
        master: OwnedFd,
        _slave: OwnedFd,
        path: String,
        decoder: SerialDecoder,
        seq: u16,
        commands: Vec<SerialCommand>,
    }

    impl Mcu {
        fn new(first_seq: u16) -> Self {
            // The emulator's raw pty pair (master non-blocking): the test plays the MCU on it.
            let (master, _slave, path) = hiprehab_emulator::run::open_pty_parts().unwrap();
            Self {
                master,
                _slave,
                path: path.display().to_string(),
                decoder: SerialDecoder::new(),
                seq: first_seq,
                commands: Vec::new(),
            }
        }

        /// Waits (bounded) for the next sample request (taking the commands before it) and
        /// answers it with every motor at `counts`, echoing the last command; returns that
        /// command.
        fn answer(&mut self, counts: i32) -> SerialCommand {
            let start = Instant::now();
            loop {
                let mut buf = [0u8; 256];
                // SAFETY: valid buffer, non-blocking descriptor.
                let n =
                    unsafe { libc::read(self.master.as_raw_fd(), buf.as_mut_ptr().cast(), 256) };
                let mut requested = false;
                for &b in &buf[..n.max(0) as usize] {
                    match self.decoder.push_byte(b) {
                        Some(Ok(SerialMessage::Command(c))) => self.commands.push(c),
                        Some(Ok(SerialMessage::Sample(r))) => {
                            assert_eq!(r.motor_count(), 3);
                            assert_eq!(r.cycle, self.commands.last().map_or(0, |c| c.cycle));
                            requested = true;
                        }
                        Some(other) => panic!("MCU received {other:?}"),
                        None => {}
                    }
                }
                if requested {
                    break;
                }
                assert!(
                    start.elapsed() < Duration::from_secs(5),
                    "no sample request"
                );
                std::thread::sleep(Duration::from_micros(200));
            }
            let cmd = *self.commands.last().expect("a command before the request");
            let m = hiprehab_bus::WireFeedback {
                encoder_counts: counts,
                current_ma: 100,
                status: DriveStatus::ENABLED,
            };
            let fb = SerialFeedback::new(self.seq, cmd.cycle, &[m; 3], 0, 0).unwrap();
            self.seq = self.seq.wrapping_add(1);
            let mut out = [0u8; SERIAL_MAX_WIRE_LEN];
            let len = SerialMessage::Feedback(fb).encode(&mut out).unwrap();
            // SAFETY: valid buffer.
            let w = unsafe { libc::write(self.master.as_raw_fd(), out.as_ptr().cast(), len) };
            assert_eq!(w, len as isize);
            cmd
        }
    }

    /// Points `link` at `target` atomically (as udev replaces a by-id link).
    fn relink(link: &Path, target: &str) {
        let tmp = link.with_extension("new");
        let _ = std::fs::remove_file(&tmp);
        std::os::unix::fs::symlink(target, &tmp).unwrap();
        std::fs::rename(&tmp, link).unwrap();
    }

    fn settings(device: &str) -> SerialSettings {
        let mut s = SerialSettings::from_config(&Config::default(), Some(device), Some(2_000_000));
        // The test thread is the MCU and may be descheduled: a generous bound on the answer.
        s.feedback_timeout_ns = 500_000_000;
        s.reopen_period_ns = PERIOD;
        s
    }

    fn command(cycle: u64) -> ValidatedCommand {
        let now = clock_ns();
        let mut c = MotorCommand::disabled(cycle, now, LEG_MASK_RIGHT);
        c.enable = 1;
        for m in &mut c.motors[..3] {
            *m = MotorDrive::voltage(2.0);
        }
        ValidatedCommand::from_command(&c, LEG_MASK_RIGHT, now, 20_000_000).unwrap()
    }

    /// One exchange answered by `mcu` with `counts`: the read result and the feedback.
    fn exchange(
        b: &mut SerialBackend,
        mcu: &mut Mcu,
        cycle: u64,
        counts: i32,
    ) -> (Result<(), BackendError>, MotorFeedback) {
        b.write(&command(cycle), clock_ns()).unwrap();
        b.request_sample(clock_ns()).unwrap();
        assert_eq!(mcu.answer(counts).cycle, cycle as u32);
        let mut fb = MotorFeedback::for_legs(LEG_MASK_RIGHT);
        let r = b.read(clock_ns(), &mut fb);
        (r, fb)
    }

    fn read(b: &mut SerialBackend) -> (Result<(), BackendError>, MotorFeedback) {
        let mut fb = MotorFeedback::for_legs(LEG_MASK_RIGHT);
        let r = b.read(clock_ns(), &mut fb);
        (r, fb)
    }

    #[test]
    fn hang_up_closes_reports_and_reopens_the_same_path_at_a_bounded_rate() {
        let dir = tempfile::tempdir().unwrap();
        let link = dir.path().join("ttyMCU");
        let mut a = Mcu::new(1000);
        relink(&link, &a.path);
        let mut b = SerialBackend::open(settings(link.to_str().unwrap()), clock_ns()).unwrap();
        for cycle in 1..=5 {
            let (r, fb) = exchange(&mut b, &mut a, cycle, 1000 * cycle as i32);
            assert!(r.is_ok(), "{r:?}");
            assert!(b.publishable());
            assert_eq!(b.answered_cycle(), Some(cycle));
            assert_ne!(fb.motors[0].status & motor_status::ONLINE, 0);
        }
        assert_eq!(b.stats().frames_rx, 5);
        assert_eq!(b.stats().hangups, 0);

        // Unplugged: the name goes, the far end closes.
        std::fs::remove_file(&link).unwrap();
        drop(a);
        let e = b.write(&command(6), clock_ns()).unwrap_err();
        assert!(matches!(e, BackendError::Io(_)), "{e:?}");
        assert!(!b.is_open());
        assert_eq!(b.stats().hangups, 1);
        assert_eq!(b.stats().unsent, 1);
        // Reported on every motor, every read: Err (COMM_TIMEOUT), offline, published, the
        // answered cycle frozen.
        for _ in 0..3 {
            let (r, fb) = read(&mut b);
            assert_eq!(r, Err(NOT_CONNECTED));
            assert_eq!(
                r.unwrap_err().motor_fault_bits(0),
                hiprehab_shm::motor_fault::COMM_TIMEOUT
            );
            assert!(b.publishable());
            assert_eq!(b.answered_cycle(), Some(5));
            assert!(fb.motors[..3]
                .iter()
                .all(|m| m.status & motor_status::ONLINE == 0));
        }
        // Within the period: nothing is tried, nothing sent, every call returns at once.
        let t0 = Instant::now();
        for cycle in 7..17 {
            assert_eq!(b.write(&command(cycle), clock_ns()), Err(NOT_CONNECTED));
            assert_eq!(read(&mut b).0, Err(NOT_CONNECTED));
        }
        assert!(
            t0.elapsed() < Duration::from_millis(150),
            "{:?}",
            t0.elapsed()
        );
        assert_eq!(b.stats().reopen_attempts, 0);
        assert_eq!(b.stats().hangups, 1, "counted once");

        // Due: one attempt, the name is missing.
        std::thread::sleep(Duration::from_nanos(PERIOD + 50_000_000));
        assert_eq!(b.write(&command(17), clock_ns()), Err(NOT_CONNECTED));
        assert_eq!(b.write(&command(18), clock_ns()), Err(NOT_CONNECTED));
        let s = b.stats();
        assert_eq!((s.reopen_attempts, s.reopens), (1, 0), "{s:?}");
        assert_eq!(
            s.last_reopen_error,
            Some(serialport::ErrorKind::Io(std::io::ErrorKind::NotFound))
        );

        // Plugged in again (another pty, the same name): reopened at the next due attempt.
        let mut c = Mcu::new(7);
        relink(&link, &c.path);
        assert_eq!(b.write(&command(19), clock_ns()), Err(NOT_CONNECTED));
        assert_eq!(b.stats().reopen_attempts, 1);
        std::thread::sleep(Duration::from_nanos(PERIOD + 50_000_000));
        let (r, fb) = exchange(&mut b, &mut c, 20, -50_000);
        assert!(r.is_ok(), "{r:?} {:?}", b.stats());
        assert!(b.is_open());
        let s = b.stats();
        assert_eq!(
            (s.reopen_attempts, s.reopens, s.hangups),
            (2, 1, 1),
            "{s:?}"
        );
        // A new link: its seq (7 after 1004) and its encoder (−50000 after 5000) are no errors,
        // no spike; the cycle is the new command's.
        assert_eq!(b.answered_cycle(), Some(20));
        let m = fb.motors[0];
        assert_eq!(m.fault, MotorFaultBits::empty());
        assert_ne!(m.status & motor_status::ONLINE, 0);
        assert_eq!(m.velocity_rad_s, 0.0);
        assert_eq!(m.angle_rad, settings("x").units.joint_rad(-50_000));
        let (r, fb) = exchange(&mut b, &mut c, 21, -49_000);
        assert!(r.is_ok());
        assert!(fb.motors[0].velocity_rad_s > 0.0);
        let s = b.stats();
        assert_eq!((s.frames_rx, s.seq_missing, s.late), (7, 0, 0), "{s:?}");
        let bus = b.counters();
        assert_eq!(
            (bus.rx_errors, bus.crc_errors, bus.bus_off_count),
            (0, 0, 0),
            "{bus:?}"
        );
        // The new MCU saw a clean start: the delimiter first, then whole frames only.
        assert_eq!(c.decoder.stats().errors(), 0);
        assert_eq!(c.commands.len(), 2);
        let summary = b.summary().unwrap();
        assert!(
            summary.contains("1 hang-ups, 2 reopen attempts, 1 reopened"),
            "{summary}"
        );
        assert!(!summary.contains("port closed at exit"), "{summary}");
    }

    #[test]
    fn hang_up_of_a_borrowed_descriptor_leaves_it_to_its_owner() {
        let dir = tempfile::tempdir().unwrap();
        let link = dir.path().join("ttyMCU");
        let mut a = Mcu::new(0);
        relink(&link, &a.path);
        let slave = nix::fcntl::open(
            link.as_path(),
            nix::fcntl::OFlag::O_RDWR | nix::fcntl::OFlag::O_NOCTTY | nix::fcntl::OFlag::O_NONBLOCK,
            nix::sys::stat::Mode::empty(),
        )
        .unwrap();
        let mut b = SerialBackend::with_fd(
            settings(link.to_str().unwrap()),
            slave.as_raw_fd(),
            clock_ns(),
        );
        let (r, _) = exchange(&mut b, &mut a, 1, 0);
        assert!(r.is_ok(), "{r:?}");
        // The far end closes while a request waits for its answer: the read sees the hang-up.
        b.write(&command(2), clock_ns()).unwrap();
        b.request_sample(clock_ns()).unwrap();
        let _ = a.answer(0);
        drop(a);
        let _ = read(&mut b);
        let (r, _) = read(&mut b);
        assert_eq!(r, Err(NOT_CONNECTED));
        assert_eq!(b.stats().hangups, 1);
        // SAFETY: F_GETFD on a descriptor the test owns: still open.
        assert!(unsafe { libc::fcntl(slave.as_raw_fd(), libc::F_GETFD) } >= 0);
        // A device that is not a tty is a failed attempt, not a link.
        relink(&link, "/dev/null");
        std::thread::sleep(Duration::from_nanos(PERIOD + 50_000_000));
        assert_eq!(b.write(&command(3), clock_ns()), Err(NOT_CONNECTED));
        let s = b.stats();
        assert_eq!((s.reopen_attempts, s.reopens), (1, 0), "{s:?}");
        assert!(s.last_reopen_error.is_some());
        assert!(b.summary().unwrap().contains("port closed at exit"));
    }
}
