//! The one interface between motor-io's loop and the motors (ros2_control style: the hardware
//! behind one trait, the emulated implementation runs the same code paths).

use hiprehab_shm::{motor_fault, MotorFaultBits, MotorFeedback};

use crate::command::ValidatedCommand;

/// Why a backend could not complete a [`MotorBackend::write`] or [`MotorBackend::read`].
///
/// Plain `Copy` data, so returning one never allocates in the loop.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum BackendError {
    /// Not every drive answered within the backend's feedback timeout.
    #[error("drives did not answer in time (missing slots {missing_slots:#08b})")]
    Timeout {
        /// Bit `1 << slot` for every slot without an answer.
        missing_slots: u8,
    },
    /// The bus or port failed (send/receive system call error).
    #[error("bus I/O error: {0:?}")]
    Io(std::io::ErrorKind),
    /// Any other backend failure.
    #[error("backend failure: {0}")]
    Failure(&'static str),
}

impl BackendError {
    /// The [`motor_fault`] bits the loop ORs into the feedback of `slot` when a `read` failed
    /// with this error.
    pub const fn motor_fault_bits(&self, slot: usize) -> MotorFaultBits {
        match self {
            BackendError::Timeout { missing_slots } => {
                if slot < 8 && *missing_slots & (1 << slot) != 0 {
                    motor_fault::COMM_TIMEOUT
                } else {
                    MotorFaultBits::empty()
                }
            }
            BackendError::Io(_) => motor_fault::COMM_TIMEOUT,
            BackendError::Failure(_) => motor_fault::DRIVER,
        }
    }
}

/// The motors behind one interface: the simulated plant ([`crate::sim::SimBackend`]), the serial
/// and the CAN drives, all driven by the same loop ([`crate::engine::MotorIo`]).
///
/// Per command the loop calls `write` at once (apply the command: a bus backend sends its frames,
/// which the drives do not answer). On its own grid, `motor_io.sample_lead_us` before each
/// daemon wake-up (docs/PROTOCOL.md §7), it calls `request_sample` (a bus backend asks the drives
/// to sample), then `read` (collect the sample: a bus backend waits for the answer, bounded by
/// its own timeout, never blocking longer), and stamps the feedback with
/// [`MotorBackend::sample_time_ns`]. While the watchdog holds the motors stopped it writes
/// [`ValidatedCommand::zero`] and samples at a slow rate. All of them run on the real-time
/// thread:
///
/// * **allocation-free** and bounded in time (no unbounded waits, no blocking on a dead peer);
/// * `now_ns` is `CLOCK_MONOTONIC` ([`hiprehab_shm::now_ns`]) taken by the loop just
///   before the call, non-decreasing from call to call;
/// * `write` must leave the motors in the commanded state or, on `Err`, in a state that does not
///   drive them (zero output);
/// * `read` fills `out.motors` (present slots: angle, velocity, current, `motor_status` and
///   `motor_fault` bits), `out.supply_voltage_v` and `out.bus` (its cumulative counters), and
///   nothing else: the loop owns the header (`cycle`, `sequence`, `timestamp_ns`, `backend_id`,
///   `leg_mask`, `motor_count`), adds its own rejected-command count to `bus.rx_errors` and ORs
///   the watchdog's [`motor_fault::COMMAND_TIMEOUT`]. On `Err` it still fills what it can; the
///   loop publishes it with [`BackendError::motor_fault_bits`] ORed into the present slots.
pub trait MotorBackend {
    /// Short name for logs (`"sim"`, `"serial"`, `"can"`).
    fn name(&self) -> &'static str;

    /// [`hiprehab_shm::backend`] id published in [`MotorFeedback::backend_id`].
    fn backend_id(&self) -> u32;

    /// Applies `cmd` (every present slot; absent slots are [`crate::Drive::Off`]).
    fn write(&mut self, cmd: &ValidatedCommand, now_ns: u64) -> Result<(), BackendError>;

    /// Asks the drives to sample now (a bus backend sends its sample request; the in-process
    /// plant samples in `read`). On `Err` the following `read` reports the failure.
    fn request_sample(&mut self, now_ns: u64) -> Result<(), BackendError>;

    /// Samples every present motor into `out` (see the trait documentation for the fields).
    fn read(&mut self, now_ns: u64, out: &mut MotorFeedback) -> Result<(), BackendError>;

    /// When the data of the last `read` was sampled by the drives (`CLOCK_MONOTONIC`, ns; each
    /// backend documents its estimate); `None`: at the `read` itself (the in-process plant).
    fn sample_time_ns(&self) -> Option<u64>;

    /// The operator's reset reached motor-io at `now_ns` (`hiprehab reset`, the E-stop release
    /// path, docs/PROTOCOL.md §8): a backend whose drives latch faults that only a command of
    /// the master clears (CiA 402's fault reset) may clear them at its next command that is not
    /// enabled, never enabling. Default: nothing.
    fn operator_reset(&mut self, now_ns: u64) {
        let _ = now_ns;
    }

    /// The daemon cycle the motor data of the last `read` answers (a bus backend's answers may
    /// be late, [`crate::link`]); default `None`: the command's (the in-process plant).
    fn answered_cycle(&self) -> Option<u64> {
        None
    }

    /// `true` when the last `read` produced something to publish: a new answer of every drive,
    /// or an error to report ([`crate::link`]); default: always (the in-process plant).
    fn publishable(&self) -> bool {
        true
    }

    /// Backend counters for the exit summary; default: none.
    fn summary(&self) -> Option<String> {
        None
    }
}

impl<B: MotorBackend + ?Sized> MotorBackend for Box<B> {
    fn name(&self) -> &'static str {
        (**self).name()
    }
    fn backend_id(&self) -> u32 {
        (**self).backend_id()
    }
    fn write(&mut self, cmd: &ValidatedCommand, now_ns: u64) -> Result<(), BackendError> {
        (**self).write(cmd, now_ns)
    }
    fn request_sample(&mut self, now_ns: u64) -> Result<(), BackendError> {
        (**self).request_sample(now_ns)
    }
    fn read(&mut self, now_ns: u64, out: &mut MotorFeedback) -> Result<(), BackendError> {
        (**self).read(now_ns, out)
    }
    fn sample_time_ns(&self) -> Option<u64> {
        (**self).sample_time_ns()
    }
    fn operator_reset(&mut self, now_ns: u64) {
        (**self).operator_reset(now_ns)
    }
    fn answered_cycle(&self) -> Option<u64> {
        (**self).answered_cycle()
    }
    fn publishable(&self) -> bool {
        (**self).publishable()
    }
    fn summary(&self) -> Option<String> {
        (**self).summary()
    }
}
