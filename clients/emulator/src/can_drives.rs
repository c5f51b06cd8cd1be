//! The CANopen-style drives of one bus (docs/PROTOCOL.md §2): one node per motor of a leg, NMT
//! state machine, heartbeat producer, the leg's RPDO1 applied, SYNC → TPDO1 (+ TPDO2), guarding
//! and EMCY.
//!
//! Pure: frames in, frames out; the process ([`crate::run`]) moves them to and from the socket.
//!
//! * Power-up: boot-up heartbeat (`0x00`), then pre-operational (`0x7F`) heartbeats every
//!   [`HEARTBEAT_PERIOD_MS`].
//! * NMT start → operational: the leg's RPDO1 (at `0x200 +` the first node) is applied by every
//!   drive to its own slot (node *k* of the bus ↔ slot *k*), unless its sequence is not newer
//!   than the last applied one ([`DriveCycleCounter::accept`]: a duplicated, delayed or replayed
//!   frame is counted and not applied). Each SYNC is answered by every drive that has applied a
//!   command with TPDO1, sampled at the SYNC's arrival and echoing the last applied sequence,
//!   and, when the drive's extended cycle of that command is a multiple of
//!   [`TPDO2_EVERY_N_CYCLES`] not reported yet, TPDO2. Stop / pre-operational: RPDO1 and SYNC
//!   ignored, output off.
//! * NMT reset node / communication: latched faults cleared (the rig's [`Rig::reset`]), boot-up
//!   again, and EMCY `0x0000` when no error is left.
//! * Faults of the rig ([`crate::rig::DriveEvent`]: guarding, over-current) → EMCY with the
//!   error register of the table in §2.6 and the manufacturer bytes (current mA, DC-link mV,
//!   status bits).

use hiprehab_bus::can::{
    CanDecoder, CanFeedback, CanFeedbackExt, CanFrame, CanMessage, DriveCycleCounter, EmcyCode,
    Emergency, ErrorRegister, Heartbeat, NmtCommand, NmtState, NodeId, NodeSet,
    HEARTBEAT_PERIOD_MS, TPDO2_EVERY_N_CYCLES,
};
use hiprehab_bus::units::amps_to_ma;
use hiprehab_bus::{DriveStatus, WireCommand};

use crate::inject::{Injector, Verdict};
use crate::rig::Rig;

const HEARTBEAT_PERIOD_NS: u64 = HEARTBEAT_PERIOD_MS as u64 * 1_000_000;
/// DC-link voltage the drives report, mV.
pub const BUS_VOLTAGE_MV: u16 = 24_000;
/// Drive temperature the drives report, 0.1 °C.
pub const DRIVE_TEMP_DECIDEGC: i16 = 350;

#[derive(Debug, Clone)]
struct Node {
    id: NodeId,
    /// Rig motor index.
    motor: usize,
    state: NmtState,
    counter: DriveCycleCounter,
    /// Sequence byte of the last applied command (since start-up or reset).
    applied_seq: Option<u8>,
    /// Extended cycle last reported in a TPDO2.
    tpdo2_reported: Option<u32>,
    next_heartbeat_ns: u64,
    /// A boot-up heartbeat is due.
    boot_pending: bool,
}

/// Counters of one bus.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct CanDriveStats {
    /// Frames accepted (for our nodes).
    pub frames_rx: u64,
    /// Frames sent (after injection).
    pub frames_tx: u64,
    /// Frames rejected by the decoder (not for us, malformed).
    pub frames_bad: u64,
    /// RPDO1 received while not operational (ignored).
    pub ignored_commands: u64,
    /// RPDO1 not newer than the last applied one (duplicated, delayed, replayed), per drive: not
    /// applied.
    pub replayed_commands: u64,
    /// RPDO1 at the id of a node that is not the leg's first (not this leg's command address).
    pub misaddressed_commands: u64,
    /// SYNC received.
    pub syncs: u64,
    /// EMCY sent.
    pub emcy_tx: u64,
}

/// The drives of one bus.
#[derive(Debug)]
pub struct CanDrives {
    nodes: Vec<Node>,
    decoder: CanDecoder,
    stats: CanDriveStats,
}

impl CanDrives {
    /// Drives `ids[k]` for rig motors `first_motor + k`, powered up at `now_ns`.
    pub fn new(ids: &[NodeId], first_motor: usize, now_ns: u64) -> Self {
        let set = ids.iter().fold(NodeSet::EMPTY, |s, &n| s.with(n));
        let nodes = ids
            .iter()
            .enumerate()
            .map(|(k, &id)| Node {
                id,
                motor: first_motor + k,
                state: NmtState::BootUp,
                counter: DriveCycleCounter::new(),
                applied_seq: None,
                tpdo2_reported: None,
                next_heartbeat_ns: now_ns,
                boot_pending: true,
            })
            .collect();
        Self {
            nodes,
            decoder: CanDecoder::new(set),
            stats: CanDriveStats::default(),
        }
    }

    /// The counters.
    pub fn stats(&self) -> CanDriveStats {
        self.stats
    }

    /// NMT state of `node`.
    pub fn state(&self, node: NodeId) -> Option<NmtState> {
        self.nodes.iter().find(|n| n.id == node).map(|n| n.state)
    }

    /// The node ids, in motor order.
    pub fn node_ids(&self) -> impl Iterator<Item = NodeId> + '_ {
        self.nodes.iter().map(|n| n.id)
    }

    fn send(&mut self, inj: &mut Injector, msg: CanMessage, now_ns: u64, out: &mut Vec<CanFrame>) {
        let mut f = msg.encode();
        match inj.outgoing(now_ns) {
            Verdict::Drop => return,
            Verdict::Corrupt => {
                if inj.pick(2) == 0 || f.len < 7 {
                    // A DLC the message does not have.
                    f.len = if f.len == 8 { 7 } else { f.len + 1 };
                } else {
                    // The reserved status bit of TPDO1 / reserved register bit of EMCY, or bit 7 of
                    // byte 6 of any other 8-byte frame.
                    f.data[6] |= 0x80;
                    if let CanMessage::Emergency(_) = msg {
                        f.data[2] |= ErrorRegister::RESERVED_MASK;
                    }
                }
            }
            Verdict::Send => {}
        }
        self.stats.frames_tx += 1;
        out.push(f);
    }

    /// Handle one received frame at `now_ns`; answers are appended to `out`.
    pub fn on_frame(
        &mut self,
        rig: &mut Rig,
        inj: &mut Injector,
        frame: &CanFrame,
        now_ns: u64,
        out: &mut Vec<CanFrame>,
    ) {
        let msg = match self.decoder.decode(frame) {
            Ok(m) => m,
            Err(_) => {
                self.stats.frames_bad += 1;
                return;
            }
        };
        self.stats.frames_rx += 1;
        match msg {
            CanMessage::Nmt(nmt) => {
                for k in 0..self.nodes.len() {
                    if nmt.target.is_none_or(|t| t == self.nodes[k].id) {
                        self.nmt(rig, inj, k, nmt.command, now_ns, out);
                    }
                }
            }
            CanMessage::Command(cmd) => {
                if self.nodes.first().is_none_or(|n| n.id != cmd.node) {
                    self.stats.misaddressed_commands += 1;
                    return;
                }
                rig.step_to(now_ns);
                for k in 0..self.nodes.len() {
                    let Some(&slot_cmd) = cmd.motors.get(k) else {
                        break;
                    };
                    if self.nodes[k].state != NmtState::Operational {
                        self.stats.ignored_commands += 1;
                        continue;
                    }
                    if self.nodes[k].counter.accept(cmd.seq).is_none() {
                        self.stats.replayed_commands += 1;
                        continue;
                    }
                    self.nodes[k].applied_seq = Some(cmd.seq);
                    rig.apply(self.nodes[k].motor, slot_cmd, now_ns);
                }
                self.emit_events(rig, inj, now_ns, out);
            }
            CanMessage::Sync => {
                self.stats.syncs += 1;
                rig.step_to(now_ns);
                for k in 0..self.nodes.len() {
                    let n = &self.nodes[k];
                    let (Some(seq), Some(ext)) = (n.applied_seq, n.counter.last()) else {
                        continue;
                    };
                    if n.state != NmtState::Operational {
                        continue;
                    }
                    let id = n.id;
                    let fb = rig.sample(n.motor);
                    let tpdo2 =
                        ext.is_multiple_of(TPDO2_EVERY_N_CYCLES) && n.tpdo2_reported != Some(ext);
                    self.send(
                        inj,
                        CanFeedback {
                            node: id,
                            seq_echo: seq,
                            feedback: fb,
                        }
                        .into(),
                        now_ns,
                        out,
                    );
                    if tpdo2 {
                        self.nodes[k].tpdo2_reported = Some(ext);
                        let ext_msg = CanFeedbackExt {
                            node: id,
                            cycle_echo: ext,
                            drive_temp_decidegc: DRIVE_TEMP_DECIDEGC,
                            bus_voltage_mv: BUS_VOLTAGE_MV,
                        };
                        self.send(inj, ext_msg.into(), now_ns, out);
                    }
                }
                self.emit_events(rig, inj, now_ns, out);
            }
            // Other drives' or the master's echo of our own traffic: nothing to do.
            _ => {}
        }
    }

    fn nmt(
        &mut self,
        rig: &mut Rig,
        inj: &mut Injector,
        k: usize,
        command: NmtCommand,
        now_ns: u64,
        out: &mut Vec<CanFrame>,
    ) {
        let motor = self.nodes[k].motor;
        match command {
            NmtCommand::Start => self.nodes[k].state = NmtState::Operational,
            NmtCommand::Stop => {
                self.nodes[k].state = NmtState::Stopped;
                rig.apply(motor, WireCommand::DISABLED, now_ns);
            }
            NmtCommand::EnterPreOperational => {
                self.nodes[k].state = NmtState::PreOperational;
                rig.apply(motor, WireCommand::DISABLED, now_ns);
            }
            NmtCommand::ResetNode | NmtCommand::ResetCommunication => {
                rig.step_to(now_ns);
                let clean = rig.reset(motor);
                let n = &mut self.nodes[k];
                n.state = NmtState::BootUp;
                n.counter = DriveCycleCounter::new();
                n.applied_seq = None;
                n.tpdo2_reported = None;
                n.boot_pending = true;
                n.next_heartbeat_ns = now_ns;
                self.tick(rig, inj, now_ns, out);
                if clean {
                    let id = self.nodes[k].id;
                    self.emcy(rig, inj, id, motor, EmcyCode::NO_ERROR, now_ns, out);
                }
            }
        }
    }

    #[allow(clippy::too_many_arguments)]
    fn emcy(
        &mut self,
        rig: &Rig,
        inj: &mut Injector,
        node: NodeId,
        motor: usize,
        code: EmcyCode,
        now_ns: u64,
        out: &mut Vec<CanFrame>,
    ) {
        let reg = match code {
            EmcyCode::NO_ERROR => ErrorRegister::NONE,
            EmcyCode::OVER_CURRENT => ErrorRegister::GENERIC.union(ErrorRegister::CURRENT),
            EmcyCode::OVER_VOLTAGE | EmcyCode::UNDER_VOLTAGE => {
                ErrorRegister::GENERIC.union(ErrorRegister::VOLTAGE)
            }
            EmcyCode::OVER_TEMPERATURE => ErrorRegister::GENERIC.union(ErrorRegister::TEMPERATURE),
            EmcyCode::ENCODER => ErrorRegister::GENERIC.union(ErrorRegister::DEVICE_PROFILE),
            EmcyCode::GUARDING | EmcyCode::CAN_OVERRUN => {
                ErrorRegister::GENERIC.union(ErrorRegister::COMMUNICATION)
            }
            _ => ErrorRegister::GENERIC,
        };
        let ma = amps_to_ma(rig.current_a(motor)).to_le_bytes();
        let mv = BUS_VOLTAGE_MV.to_le_bytes();
        let status: DriveStatus = rig.sample(motor).status;
        let msg = Emergency {
            node,
            code,
            error_register: reg,
            manufacturer: [ma[0], ma[1], mv[0], mv[1], status.bits()],
        };
        self.stats.emcy_tx += 1;
        self.send(inj, msg.into(), now_ns, out);
    }

    fn emit_events(
        &mut self,
        rig: &mut Rig,
        inj: &mut Injector,
        now_ns: u64,
        out: &mut Vec<CanFrame>,
    ) {
        let events: Vec<_> = rig.take_events().collect();
        for e in events {
            let Some(k) = self.nodes.iter().position(|n| n.motor == e.motor) else {
                continue;
            };
            // Guarding only counts in operational (the master commands only there).
            if e.code == EmcyCode::GUARDING && self.nodes[k].state != NmtState::Operational {
                continue;
            }
            let id = self.nodes[k].id;
            self.emcy(rig, inj, id, e.motor, e.code, now_ns, out);
        }
    }

    /// Periodic work at `now_ns`: heartbeats, EMCY of new faults.
    pub fn tick(
        &mut self,
        rig: &mut Rig,
        inj: &mut Injector,
        now_ns: u64,
        out: &mut Vec<CanFrame>,
    ) {
        for k in 0..self.nodes.len() {
            if now_ns < self.nodes[k].next_heartbeat_ns {
                continue;
            }
            let n = &mut self.nodes[k];
            let state = if n.boot_pending {
                n.boot_pending = false;
                n.state = NmtState::PreOperational;
                NmtState::BootUp
            } else {
                n.state
            };
            // Never a burst after a stall.
            n.next_heartbeat_ns = now_ns + HEARTBEAT_PERIOD_NS;
            let id = n.id;
            self.send(inj, Heartbeat { node: id, state }.into(), now_ns, out);
        }
        self.emit_events(rig, inj, now_ns, out);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::inject::LinkFaults;
    use crate::rig::{Guarding, MotorFaults};
    use hiprehab_bus::can::{decode, CanCommand, Nmt};
    use hiprehab_core::config::Config;

    const MS: u64 = 1_000_000;

    fn ids() -> [NodeId; 3] {
        [1, 2, 3].map(|i| NodeId::new(i).unwrap())
    }

    fn setup(faults: MotorFaults) -> (Rig, Injector, CanDrives) {
        let rig = Rig::from_config(&Config::default(), None, Guarding::Latched, faults, 0).unwrap();
        (
            rig,
            Injector::new(LinkFaults::default(), 0),
            CanDrives::new(&ids(), 0, 0),
        )
    }

    fn msgs(out: &mut Vec<CanFrame>) -> Vec<CanMessage> {
        out.drain(..)
            .map(|f| decode(&f, NodeSet::RIGHT_LEG).unwrap())
            .collect()
    }

    fn nmt(command: NmtCommand, target: Option<NodeId>) -> CanFrame {
        CanMessage::from(Nmt { command, target }).encode()
    }

    /// The leg's command of `cycle`: `mv` on every slot.
    fn cmd(cycle: u64, mv: i16) -> CanFrame {
        CanMessage::from(CanCommand::numbered(
            ids()[0],
            cycle,
            [WireCommand::voltage(mv); 3],
        ))
        .encode()
    }

    fn sync() -> CanFrame {
        CanMessage::Sync.encode()
    }

    #[test]
    fn boot_start_command_answer() {
        let (mut rig, mut inj, mut d) = setup(MotorFaults::default());
        let mut out = Vec::new();
        d.tick(&mut rig, &mut inj, 0, &mut out);
        let boot = msgs(&mut out);
        assert_eq!(boot.len(), 3);
        assert!(boot
            .iter()
            .all(|m| matches!(m, CanMessage::Heartbeat(h) if h.state == NmtState::BootUp)));
        d.tick(&mut rig, &mut inj, 50 * MS, &mut out);
        assert!(out.is_empty());
        d.tick(&mut rig, &mut inj, 100 * MS, &mut out);
        assert!(msgs(&mut out)
            .iter()
            .all(|m| matches!(m, CanMessage::Heartbeat(h) if h.state == NmtState::PreOperational)));
        // Commands and SYNC before NMT start are ignored.
        d.on_frame(&mut rig, &mut inj, &cmd(5, 1000), 101 * MS, &mut out);
        d.on_frame(&mut rig, &mut inj, &sync(), 101 * MS, &mut out);
        assert!(out.is_empty());
        assert_eq!(d.stats().ignored_commands, 3);
        d.on_frame(
            &mut rig,
            &mut inj,
            &nmt(NmtCommand::Start, None),
            102 * MS,
            &mut out,
        );
        assert!(ids()
            .iter()
            .all(|&n| d.state(n) == Some(NmtState::Operational)));
        // Operational but no command applied yet: nothing to echo, SYNC not answered.
        d.on_frame(&mut rig, &mut inj, &sync(), 102 * MS, &mut out);
        assert!(out.is_empty());
        // Commands are not answered; each SYNC is, by every drive: TPDO1 echoes the low byte of
        // the last applied command; TPDO2 at extended cycles % 100 == 0, once each.
        let mut tpdo2 = Vec::new();
        for k in 0..300u64 {
            let t = 103 * MS + k * MS;
            d.on_frame(
                &mut rig,
                &mut inj,
                &cmd(0x1_0000_00F0 + k, 2000),
                t,
                &mut out,
            );
            assert!(out.is_empty(), "a command is not answered");
            for _ in 0..(1 + k % 2) {
                // Every other cycle a second SYNC (a master's slow watchdog rate would differ).
                d.on_frame(&mut rig, &mut inj, &sync(), t + MS / 2, &mut out);
            }
            let m = msgs(&mut out);
            assert_eq!(
                m.iter()
                    .filter(|m| matches!(m, CanMessage::Feedback(_)))
                    .count(),
                3 * (1 + k as usize % 2)
            );
            for m in m {
                match m {
                    CanMessage::Feedback(f) => assert_eq!(f.seq_echo, (0xF0 + k) as u8),
                    CanMessage::FeedbackExt(e) => {
                        assert_eq!(e.cycle_echo as u8, (0xF0 + k) as u8);
                        tpdo2.push(e.cycle_echo);
                    }
                    m => panic!("{m:?}"),
                }
            }
        }
        // Drive counter starts at 0xF0: 300, 400, 500 (+0xF0 = 240 → ext 240..539) → 300, 400, 500.
        assert_eq!(tpdo2, [300, 300, 300, 400, 400, 400, 500, 500, 500]);
        assert_eq!(d.stats().syncs, 2 + 450);
        assert!(rig.sample(0).encoder_counts > 0);
    }

    #[test]
    fn the_sample_is_taken_when_the_sync_arrives() {
        let (mut rig, mut inj, mut d) = setup(MotorFaults::default());
        let mut out = Vec::new();
        d.on_frame(
            &mut rig,
            &mut inj,
            &nmt(NmtCommand::Start, None),
            0,
            &mut out,
        );
        d.on_frame(&mut rig, &mut inj, &cmd(1, 12_000), MS, &mut out);
        out.clear();
        // The motors turn under 12 V: a SYNC later samples a larger angle, both equal to the rig
        // at that instant.
        let mut counts = Vec::new();
        for t in [3 * MS, 4 * MS] {
            d.on_frame(
                &mut rig,
                &mut inj,
                &cmd(t / MS, 12_000),
                t - MS / 2,
                &mut out,
            );
            d.on_frame(&mut rig, &mut inj, &sync(), t, &mut out);
            let expected = rig.sample(0).encoder_counts;
            let m = msgs(&mut out);
            let CanMessage::Feedback(f) = m[0] else {
                panic!("{m:?}")
            };
            assert_eq!(f.feedback.encoder_counts, expected);
            counts.push(expected);
        }
        assert!(counts[1] > counts[0], "{counts:?}");
    }

    #[test]
    fn replayed_and_misaddressed_commands_are_not_applied() {
        let (mut rig, mut inj, mut d) = setup(MotorFaults::default());
        let mut out = Vec::new();
        d.on_frame(
            &mut rig,
            &mut inj,
            &nmt(NmtCommand::Start, None),
            0,
            &mut out,
        );
        d.on_frame(&mut rig, &mut inj, &cmd(10, 0), MS, &mut out);
        d.on_frame(&mut rig, &mut inj, &cmd(11, 0), 2 * MS, &mut out);
        // A recorded 12 V command of cycle 9, and a duplicate of cycle 11 with 12 V: refused.
        d.on_frame(&mut rig, &mut inj, &cmd(9, 12_000), 3 * MS, &mut out);
        d.on_frame(&mut rig, &mut inj, &cmd(11, 12_000), 3 * MS, &mut out);
        assert_eq!(d.stats().replayed_commands, 6);
        // A leg command at node 2's id is not this leg's command address.
        let wrong = CanMessage::from(CanCommand::numbered(
            ids()[1],
            12,
            [WireCommand::voltage(12_000); 3],
        ))
        .encode();
        d.on_frame(&mut rig, &mut inj, &wrong, 3 * MS, &mut out);
        assert_eq!(d.stats().misaddressed_commands, 1);
        rig.step_to(20 * MS);
        assert_eq!(rig.sample(0).encoder_counts, 0, "nothing moved");
        d.on_frame(&mut rig, &mut inj, &sync(), 20 * MS, &mut out);
        let m = msgs(&mut out);
        assert!(m
            .iter()
            .all(|m| matches!(m, CanMessage::Feedback(f) if f.seq_echo == 11)));
        assert!(out.is_empty());
    }

    #[test]
    fn guarding_emcy_and_reset() {
        let (mut rig, mut inj, mut d) = setup(MotorFaults::default());
        let mut out = Vec::new();
        d.tick(&mut rig, &mut inj, 0, &mut out);
        d.on_frame(
            &mut rig,
            &mut inj,
            &nmt(NmtCommand::Start, None),
            MS,
            &mut out,
        );
        out.clear();
        let n1 = ids()[0];
        d.on_frame(&mut rig, &mut inj, &cmd(1, 1000), 2 * MS, &mut out);
        out.clear();
        // 6 ms later: guarding trips, EMCY 0x8130 with the latched status.
        rig.step_to(8 * MS);
        rig.guard(8 * MS);
        d.tick(&mut rig, &mut inj, 8 * MS, &mut out);
        let m = msgs(&mut out);
        let emcy = m
            .iter()
            .find_map(|m| match m {
                CanMessage::Emergency(e) => Some(*e),
                _ => None,
            })
            .unwrap();
        assert_eq!(emcy.node, n1);
        assert_eq!(emcy.code, EmcyCode::GUARDING);
        assert_eq!(emcy.error_register.bits(), 0x11);
        assert_eq!(
            emcy.manufacturer[4],
            (DriveStatus::FAULT | DriveStatus::COMMAND_TIMEOUT).bits()
        );
        // Still faulted with the next command; reset node clears it, boots and reports 0x0000.
        d.on_frame(&mut rig, &mut inj, &cmd(2, 1000), 9 * MS, &mut out);
        d.on_frame(&mut rig, &mut inj, &sync(), 9 * MS, &mut out);
        match msgs(&mut out)[0] {
            CanMessage::Feedback(f) => assert!(f.feedback.status.contains(DriveStatus::FAULT)),
            ref m => panic!("{m:?}"),
        }
        d.on_frame(
            &mut rig,
            &mut inj,
            &nmt(NmtCommand::ResetNode, Some(n1)),
            10 * MS,
            &mut out,
        );
        let m = msgs(&mut out);
        assert!(m.iter().any(
            |m| matches!(m, CanMessage::Heartbeat(h) if h.node == n1 && h.state == NmtState::BootUp)
        ));
        assert!(m
            .iter()
            .any(|m| matches!(m, CanMessage::Emergency(e) if e.code == EmcyCode::NO_ERROR)));
        assert_eq!(d.state(n1), Some(NmtState::PreOperational));
        assert_eq!(rig.sample(0).status, DriveStatus::EMPTY);
    }

    #[test]
    fn overcurrent_emcy() {
        let (mut rig, mut inj, mut d) = setup(MotorFaults {
            overcurrent: Some((0, 0.005)),
            ..Default::default()
        });
        let mut out = Vec::new();
        d.on_frame(
            &mut rig,
            &mut inj,
            &nmt(NmtCommand::Start, None),
            0,
            &mut out,
        );
        for k in 1..10 {
            d.on_frame(&mut rig, &mut inj, &cmd(k, 1000), k * MS, &mut out);
            d.on_frame(&mut rig, &mut inj, &sync(), k * MS + MS / 2, &mut out);
        }
        let m = msgs(&mut out);
        let e = m
            .iter()
            .find_map(|m| match m {
                CanMessage::Emergency(e) => Some(*e),
                _ => None,
            })
            .unwrap();
        assert_eq!(
            (e.node, e.code, e.error_register.bits()),
            (ids()[0], EmcyCode::OVER_CURRENT, 0x03)
        );
        let last_fb = m
            .iter()
            .rev()
            .find_map(|m| match m {
                CanMessage::Feedback(f) if f.node == ids()[0] => Some(*f),
                _ => None,
            })
            .unwrap();
        assert!(last_fb
            .feedback
            .status
            .contains(DriveStatus::FAULT | DriveStatus::OVER_CURRENT));
    }
}
