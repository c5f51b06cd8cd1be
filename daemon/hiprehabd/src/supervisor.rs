//! The safety state machine.
//!
//! ```text
//!            enable (operator, no fault)           any fault cause
//!  Disabled ─────────────────────────────▶ Enabled ──────────────▶ Fault (latched)
//!     ▲   ◀───────────── disable ────────────┘                       │
//!     │                                                              │ reset (operator), only
//!     └──────────────────────────────────────────────────────────────┘ when every cause is gone
//!  any state ── estop ──▶ EStop (latched) ── reset (causes gone) ──▶ Disabled
//! ```
//! Start-up state is `Disabled`; nothing but an operator request enables, so the robot never
//! starts moving on its own (also not after a restart of any process: enable is not persisted).
//! Reset never enables. Faults are bits of [`hiprehab_shm::fault`]; latched bits stay until a
//! successful reset, and the cycle reports the bits active *now* so reset can check the cause.

use hiprehab_shm::{fault, FaultBits, State};

/// Why an operator request was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum Refusal {
    /// Enable while faults are latched.
    #[error("faults latched: reset first")]
    FaultLatched,
    /// Enable or reset while a cause is active.
    #[error("a fault cause is still active")]
    CauseActive,
    /// The request makes no sense in this state (e.g. enable while in E-stop).
    #[error("not allowed in state {0}")]
    InvalidState(State),
}

/// The state machine. Plain data, no I/O.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Supervisor {
    state: State,
    latched: FaultBits,
    active: FaultBits,
    fault_events: u64,
}

impl Default for Supervisor {
    fn default() -> Self {
        Self::new()
    }
}

impl Supervisor {
    /// Start-up: Disabled, nothing latched.
    pub const fn new() -> Self {
        Self {
            state: State::Disabled,
            latched: FaultBits::empty(),
            active: FaultBits::empty(),
            fault_events: 0,
        }
    }

    /// Current state.
    pub fn state(&self) -> State {
        self.state
    }

    /// Latched fault bits.
    pub fn latched(&self) -> FaultBits {
        self.latched
    }

    /// Fault causes active in the last cycle.
    pub fn active(&self) -> FaultBits {
        self.active
    }

    /// Number of transitions into Fault/EStop.
    pub fn fault_events(&self) -> u64 {
        self.fault_events
    }

    /// True when the motors may be driven.
    pub fn is_enabled(&self) -> bool {
        self.state == State::Enabled
    }

    /// Feed the causes detected this cycle. Any cause latches; while Enabled or Disabled a
    /// cause moves to Fault (a fault in Disabled is latched too, so enable is refused until reset).
    pub fn update(&mut self, active: FaultBits) {
        self.active = active;
        let new = active.difference(self.latched);
        self.latched |= active;
        if !new.is_empty() {
            match self.state {
                State::EStop => {}
                State::Fault => {}
                State::Disabled | State::Enabled => {
                    self.state = State::Fault;
                    self.fault_events += 1;
                }
            }
        }
    }

    /// Operator: enable.
    pub fn enable(&mut self) -> Result<(), Refusal> {
        match self.state {
            State::Enabled => Ok(()),
            State::Disabled => {
                if !self.active.is_empty() {
                    Err(Refusal::CauseActive)
                } else if !self.latched.is_empty() {
                    Err(Refusal::FaultLatched)
                } else {
                    self.state = State::Enabled;
                    Ok(())
                }
            }
            s => Err(Refusal::InvalidState(s)),
        }
    }

    /// Operator: disable (always allowed; in Fault/EStop it changes nothing).
    pub fn disable(&mut self) {
        if self.state == State::Enabled {
            self.state = State::Disabled;
        }
    }

    /// Operator or hardware: emergency stop, from any state.
    pub fn estop(&mut self) {
        if self.state != State::EStop {
            self.fault_events += 1;
        }
        self.latched |= fault::ESTOP;
        self.state = State::EStop;
    }

    /// Operator: reset. Clears the latch and goes to Disabled only when no cause is active.
    pub fn reset(&mut self) -> Result<(), Refusal> {
        match self.state {
            State::Fault | State::EStop => {
                if !self.active.difference(fault::ESTOP).is_empty() {
                    return Err(Refusal::CauseActive);
                }
                self.latched = FaultBits::empty();
                self.state = State::Disabled;
                Ok(())
            }
            State::Disabled => {
                if !self.active.is_empty() {
                    return Err(Refusal::CauseActive);
                }
                self.latched = FaultBits::empty();
                Ok(())
            }
            State::Enabled => Err(Refusal::InvalidState(State::Enabled)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn starts_disabled_and_enables_only_on_request() {
        let mut s = Supervisor::new();
        assert_eq!(s.state(), State::Disabled);
        for _ in 0..100 {
            s.update(FaultBits::empty());
        }
        assert_eq!(s.state(), State::Disabled);
        s.enable().unwrap();
        assert!(s.is_enabled());
        s.disable();
        assert_eq!(s.state(), State::Disabled);
    }

    #[test]
    fn fault_latches_until_reset_and_reset_needs_the_cause_gone() {
        let mut s = Supervisor::new();
        s.enable().unwrap();
        s.update(fault::FEEDBACK_STALE);
        assert_eq!(s.state(), State::Fault);
        assert_eq!(s.fault_events(), 1);
        // Cause still active: reset refused, enable refused.
        assert_eq!(s.reset(), Err(Refusal::CauseActive));
        assert!(s.enable().is_err());
        // Cause gone: still latched until reset.
        s.update(FaultBits::empty());
        assert_eq!(s.state(), State::Fault);
        assert_eq!(s.latched(), fault::FEEDBACK_STALE);
        s.reset().unwrap();
        // Reset never enables.
        assert_eq!(s.state(), State::Disabled);
        assert!(s.latched().is_empty());
        s.enable().unwrap();
    }

    #[test]
    fn a_fault_while_disabled_blocks_enable() {
        let mut s = Supervisor::new();
        s.update(fault::MOTOR_IO_DEAD);
        assert_eq!(s.state(), State::Fault);
        s.update(FaultBits::empty());
        assert!(s.enable().is_err());
        s.reset().unwrap();
        s.enable().unwrap();
    }

    #[test]
    fn estop_from_any_state_and_reset_to_disabled() {
        for pre in 0..3 {
            let mut s = Supervisor::new();
            if pre == 1 {
                s.enable().unwrap();
            }
            if pre == 2 {
                s.update(fault::JOINT_LIMIT);
            }
            s.estop();
            assert_eq!(s.state(), State::EStop);
            assert!(s.enable().is_err());
            s.update(FaultBits::empty());
            s.reset().unwrap();
            assert_eq!(s.state(), State::Disabled);
        }
    }

    #[test]
    fn reset_refused_while_enabled() {
        let mut s = Supervisor::new();
        s.enable().unwrap();
        assert!(s.reset().is_err());
    }
}
