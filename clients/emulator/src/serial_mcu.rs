//! The MCU at the far end of the serial link (docs/PROTOCOL.md §3): decodes command frames and
//! applies them (no answer), answers each valid sample request with one feedback frame sampled
//! on its arrival (echoing the cycle of the last command applied), counts what it rejects in the
//! trailer. Its replay guard is the CAN drives' ([`ReplayGuard`] on the master's frame counter
//! `seq`): a frame that is not newer than the last one admitted — duplicated, delayed or
//! replayed — is neither applied nor answered, only counted.
//!
//! Pure: bytes in, bytes out; the process ([`crate::run`]) moves them to and from the port.

use hiprehab_bus::seq::{Admission, ReplayGuard, SequenceTracker};
use hiprehab_bus::serial::{
    SerialCommand, SerialDecodeError, SerialDecoder, SerialFeedback, SerialMessage,
    SERIAL_MAX_MOTORS, SERIAL_MAX_WIRE_LEN,
};
use hiprehab_bus::WireFeedback;

use crate::inject::{Injector, Verdict};
use crate::rig::Rig;

/// Counters of the MCU.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct McuStats {
    /// Valid command frames received.
    pub frames_rx: u64,
    /// Valid sample requests received (each answered, unless injection drops the answer).
    pub samples_rx: u64,
    /// Feedback frames sent (after injection).
    pub frames_tx: u64,
    /// Frames rejected (any decode error, wrong type, wrong motor count).
    pub frames_bad: u64,
    /// Command `seq` gaps seen (sum of missing frames).
    pub missing_commands: u64,
    /// Valid frames (commands and sample requests) not newer than the last one admitted
    /// (duplicated, delayed, replayed): neither applied nor answered.
    pub replayed_frames: u64,
}

/// The serial MCU.
#[derive(Debug)]
pub struct SerialMcu {
    decoder: SerialDecoder,
    tx_seq: u16,
    rx_seq: SequenceTracker<u16>,
    /// The replay guard over the master's `seq` and the last one it admitted.
    guard: ReplayGuard<u16>,
    admitted_seq: Option<u16>,
    rx_crc_errors: u16,
    rx_frame_errors: u16,
    /// Cycle of the last command applied (0: none yet), echoed in every feedback.
    last_cycle: u32,
    stats: McuStats,
}

impl Default for SerialMcu {
    fn default() -> Self {
        Self::new()
    }
}

impl SerialMcu {
    /// An MCU that has received nothing.
    pub fn new() -> Self {
        Self {
            decoder: SerialDecoder::new(),
            tx_seq: 0,
            rx_seq: SequenceTracker::new(),
            guard: ReplayGuard::new(),
            admitted_seq: None,
            rx_crc_errors: 0,
            rx_frame_errors: 0,
            last_cycle: 0,
            stats: McuStats::default(),
        }
    }

    /// The counters.
    pub fn stats(&self) -> McuStats {
        self.stats
    }

    /// Feed received `bytes` at `now_ns`; the answers (whole wire frames) are appended to
    /// `out`. Returns the number of valid frames (commands and sample requests).
    pub fn on_bytes(
        &mut self,
        rig: &mut Rig,
        inj: &mut Injector,
        bytes: &[u8],
        now_ns: u64,
        out: &mut Vec<u8>,
    ) -> usize {
        let mut valid = 0;
        for &b in bytes {
            let Some(outcome) = self.decoder.push_byte(b) else {
                continue;
            };
            match outcome {
                Ok(SerialMessage::Command(c)) if c.motors().len() == rig.len() => {
                    if !self.admit(c.seq) {
                        continue;
                    }
                    self.observe_seq(c.seq);
                    self.on_command(rig, &c, now_ns);
                }
                Ok(SerialMessage::Sample(r)) if r.motor_count() == rig.len() => {
                    if !self.admit(r.seq) {
                        continue;
                    }
                    self.observe_seq(r.seq);
                    self.stats.samples_rx += 1;
                    self.answer(rig, inj, now_ns, out);
                }
                Ok(_) => {
                    // A feedback frame, or a frame for another number of motors.
                    self.reject(false);
                    continue;
                }
                Err(e) => {
                    self.reject(matches!(e, SerialDecodeError::BadCrc { .. }));
                    continue;
                }
            }
            valid += 1;
        }
        valid
    }

    /// The replay guard: `true` if the frame with `seq` is to be applied or answered.
    fn admit(&mut self, seq: u16) -> bool {
        match self.guard.admit(self.admitted_seq, seq) {
            Admission::Newer | Admission::Resync => {
                self.admitted_seq = Some(seq);
                true
            }
            Admission::Refused => {
                self.stats.replayed_frames += 1;
                false
            }
        }
    }

    /// Commands and sample requests share the master's frame counter.
    fn observe_seq(&mut self, seq: u16) {
        if let hiprehab_bus::seq::SeqClass::Gap { missing } = self.rx_seq.observe(seq) {
            self.stats.missing_commands += u64::from(missing);
        }
    }

    /// Steps the plants to the command's arrival under the previous command, then applies it.
    fn on_command(&mut self, rig: &mut Rig, cmd: &SerialCommand, now_ns: u64) {
        self.stats.frames_rx += 1;
        rig.step_to(now_ns);
        for (i, m) in cmd.motors().iter().enumerate() {
            rig.apply(i, *m, now_ns);
        }
        self.last_cycle = cmd.cycle;
    }

    /// Samples every motor at the request's arrival and appends the feedback frame.
    fn answer(&mut self, rig: &mut Rig, inj: &mut Injector, now_ns: u64, out: &mut Vec<u8>) {
        rig.step_to(now_ns);
        let mut fb = [WireFeedback {
            encoder_counts: 0,
            current_ma: 0,
            status: hiprehab_bus::DriveStatus::EMPTY,
        }; SERIAL_MAX_MOTORS];
        let n = rig.len();
        for (i, slot) in fb.iter_mut().enumerate().take(n) {
            *slot = rig.sample(i);
        }
        let seq = self.tx_seq;
        self.tx_seq = self.tx_seq.wrapping_add(1);
        let Ok(frame) = SerialFeedback::new(
            seq,
            self.last_cycle,
            &fb[..n],
            self.rx_crc_errors,
            self.rx_frame_errors,
        ) else {
            return;
        };
        let mut buf = [0u8; SERIAL_MAX_WIRE_LEN];
        let Ok(len) = frame.encode(&mut buf) else {
            return;
        };
        match inj.outgoing(now_ns) {
            Verdict::Drop => return,
            Verdict::Corrupt => {
                // Any byte but the delimiter; never create a 0x00 inside the frame.
                let i = inj.pick(len - 1);
                let x = inj.nonzero_byte();
                let flipped = buf[i] ^ x;
                buf[i] = if flipped == 0 { !buf[i] | 1 } else { flipped };
            }
            Verdict::Send => {}
        }
        out.extend_from_slice(&buf[..len]);
        self.stats.frames_tx += 1;
    }

    fn reject(&mut self, crc: bool) {
        self.stats.frames_bad += 1;
        if crc {
            self.rx_crc_errors = self.rx_crc_errors.wrapping_add(1);
        } else {
            self.rx_frame_errors = self.rx_frame_errors.wrapping_add(1);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::inject::LinkFaults;
    use crate::rig::{Guarding, MotorFaults};
    use hiprehab_bus::serial::{SerialCommand, SerialSampleRequest};
    use hiprehab_bus::WireCommand;
    use hiprehab_core::config::Config;

    fn setup() -> (Rig, Injector, SerialMcu) {
        let rig = Rig::from_config(
            &Config::default(),
            None,
            Guarding::UntilNextCommand,
            MotorFaults::default(),
            0,
        )
        .unwrap();
        (
            rig,
            Injector::new(LinkFaults::default(), 0),
            SerialMcu::new(),
        )
    }

    fn command(seq: u16, cycle: u32, mv: i16) -> Vec<u8> {
        let c = SerialCommand::new(seq, cycle, &[WireCommand::voltage(mv); 3]).unwrap();
        let mut buf = [0u8; 64];
        let n = c.encode(&mut buf).unwrap();
        buf[..n].to_vec()
    }

    fn sample(seq: u16, cycle: u32) -> Vec<u8> {
        let r = SerialSampleRequest::new(seq, cycle, 3).unwrap();
        let mut buf = [0u8; 64];
        let n = r.encode(&mut buf).unwrap();
        buf[..n].to_vec()
    }

    fn answers(out: &[u8]) -> Vec<SerialFeedback> {
        let mut d = SerialDecoder::new();
        d.feed(out)
            .map(|r| match r.unwrap() {
                SerialMessage::Feedback(f) => f,
                m => panic!("{m:?}"),
            })
            .collect()
    }

    #[test]
    fn commands_are_applied_unanswered_and_each_sample_request_answered() {
        let (mut rig, mut inj, mut mcu) = setup();
        let mut out = Vec::new();
        // Before any command: the answer echoes cycle 0, at rest.
        assert_eq!(
            mcu.on_bytes(&mut rig, &mut inj, &sample(0, 0), 0, &mut out),
            1
        );
        for k in 0..20u32 {
            let t = u64::from(k) * 1_000_000;
            // The command at the start of the period, the request 0.5 ms later.
            let n = mcu.on_bytes(
                &mut rig,
                &mut inj,
                &command(1 + 2 * k as u16, 1000 + k, 5000),
                t,
                &mut out,
            );
            assert_eq!(n, 1);
            let n = mcu.on_bytes(
                &mut rig,
                &mut inj,
                &sample(2 + 2 * k as u16, 1000 + k),
                t + 500_000,
                &mut out,
            );
            assert_eq!(n, 1);
        }
        let fb = answers(&out);
        assert_eq!(fb.len(), 21, "one answer per request, none per command");
        assert_eq!(fb[0].cycle_echo, 0);
        assert_eq!(fb[0].motors()[0].encoder_counts, 0);
        for (k, f) in fb[1..].iter().enumerate() {
            assert_eq!(f.cycle_echo, 1000 + k as u32, "the last command applied");
            assert_eq!(f.seq, k as u16 + 1);
            assert_eq!(f.motors().len(), 3);
        }
        // Sampled at the request, 0.5 ms after the first +5 V: already moving.
        assert!(fb[20].motors()[0].encoder_counts > fb[1].motors()[0].encoder_counts);
        let s = mcu.stats();
        assert_eq!(
            (s.frames_rx, s.samples_rx, s.frames_tx, s.missing_commands),
            (20, 21, 21, 0)
        );
        // A request for another motor count is rejected like such a command.
        let r = SerialSampleRequest::new(99, 0, 2).unwrap();
        let mut buf = [0u8; 64];
        let n = r.encode(&mut buf).unwrap();
        out.clear();
        assert_eq!(
            mcu.on_bytes(&mut rig, &mut inj, &buf[..n], 30_000_000, &mut out),
            0
        );
        assert!(out.is_empty());
        assert_eq!(mcu.stats().frames_bad, 1);
    }

    #[test]
    fn rejections_are_counted_in_the_trailer_and_get_no_answer() {
        let (mut rig, mut inj, mut mcu) = setup();
        let mut out = Vec::new();
        let mut bad_crc = command(0, 1, 1234);
        let crc_byte = bad_crc.len() - 2; // the CRC's high byte (non-zero here)
        bad_crc[crc_byte] ^= 0x01;
        mcu.on_bytes(&mut rig, &mut inj, &bad_crc, 0, &mut out);
        // A command for 1 motor on a 3-motor link, and garbage.
        let one = SerialCommand::new(1, 2, &[WireCommand::DISABLED]).unwrap();
        let mut buf = [0u8; 64];
        let n = one.encode(&mut buf).unwrap();
        mcu.on_bytes(&mut rig, &mut inj, &buf[..n], 0, &mut out);
        mcu.on_bytes(&mut rig, &mut inj, &[0x13, 0x37, 0x00], 0, &mut out);
        assert!(out.is_empty());
        mcu.on_bytes(&mut rig, &mut inj, &command(2, 3, 0), 0, &mut out);
        assert!(out.is_empty(), "commands are not answered");
        mcu.on_bytes(&mut rig, &mut inj, &sample(3, 3), 0, &mut out);
        let fb = answers(&out);
        assert_eq!(fb.len(), 1);
        assert_eq!(fb[0].cycle_echo, 3);
        assert_eq!((fb[0].rx_crc_errors, fb[0].rx_frame_errors), (1, 2));
        assert_eq!(mcu.stats().frames_bad, 3);
    }

    /// Issue 11, finding 10: the MCU applied replayed frames. Now the CAN drives' guard on the
    /// master's frame counter: a duplicated, delayed or replayed frame is neither applied nor
    /// answered; a restarted master is followed after three consecutive frames.
    #[test]
    fn replayed_frames_are_neither_applied_nor_answered() {
        let (mut rig, mut inj, mut mcu) = setup();
        let mut out = Vec::new();
        let recorded = command(10, 100, 5000);
        assert_eq!(mcu.on_bytes(&mut rig, &mut inj, &recorded, 0, &mut out), 1);
        assert_eq!(
            mcu.on_bytes(&mut rig, &mut inj, &sample(11, 100), 500_000, &mut out),
            1
        );
        assert_eq!(
            mcu.on_bytes(
                &mut rig,
                &mut inj,
                &command(12, 101, 0),
                1_000_000,
                &mut out
            ),
            1
        );
        // the recorded +5 V command again (twice), and the recorded request: refused, no answer
        assert_eq!(
            mcu.on_bytes(&mut rig, &mut inj, &recorded, 1_100_000, &mut out),
            0
        );
        assert_eq!(
            mcu.on_bytes(&mut rig, &mut inj, &recorded, 1_150_000, &mut out),
            0
        );
        assert_eq!(
            mcu.on_bytes(&mut rig, &mut inj, &sample(11, 100), 1_200_000, &mut out),
            0
        );
        assert_eq!(
            mcu.on_bytes(&mut rig, &mut inj, &sample(13, 101), 1_500_000, &mut out),
            1
        );
        assert_eq!(
            mcu.on_bytes(
                &mut rig,
                &mut inj,
                &command(12, 101, 0),
                1_600_000,
                &mut out
            ),
            0,
            "a duplicate"
        );
        let fb = answers(&out);
        assert_eq!(fb.len(), 2, "the replayed request got no answer");
        assert_eq!(
            fb[1].cycle_echo, 101,
            "the replayed command was not applied"
        );
        assert_eq!(mcu.stats().replayed_frames, 4);
        // a replay of recorded frames out of their order never gets in
        for (k, seq) in [5u16, 9, 7, 11, 3].into_iter().enumerate() {
            assert_eq!(
                mcu.on_bytes(
                    &mut rig,
                    &mut inj,
                    &command(seq, 90, 5000),
                    2_000_000 + k as u64,
                    &mut out
                ),
                0
            );
        }
        assert_eq!(mcu.stats().replayed_frames, 9);
        // a restarted master (seq from 0): followed at its third consecutive frame
        out.clear();
        assert_eq!(
            mcu.on_bytes(
                &mut rig,
                &mut inj,
                &command(0, 1, 1000),
                3_000_000,
                &mut out
            ),
            0
        );
        assert_eq!(
            mcu.on_bytes(&mut rig, &mut inj, &sample(1, 1), 3_500_000, &mut out),
            0
        );
        assert_eq!(
            mcu.on_bytes(
                &mut rig,
                &mut inj,
                &command(2, 2, 1000),
                4_000_000,
                &mut out
            ),
            1
        );
        assert_eq!(
            mcu.on_bytes(&mut rig, &mut inj, &sample(3, 2), 4_500_000, &mut out),
            1
        );
        let fb = answers(&out);
        assert_eq!((fb.len(), fb[0].cycle_echo), (1, 2));
        assert_eq!(mcu.stats().replayed_frames, 11);
    }

    #[test]
    fn injected_drop_corrupt_and_silence() {
        let (mut rig, _, mut mcu) = setup();
        let mut inj = Injector::new(
            LinkFaults {
                drop_rate: 0.2,
                corrupt_rate: 0.2,
                silent_after_s: Some(1.0),
                seed: 7,
                ..Default::default()
            },
            0,
        );
        let mut out = Vec::new();
        for k in 0..1000u32 {
            mcu.on_bytes(
                &mut rig,
                &mut inj,
                &sample(k as u16, k),
                u64::from(k) * 1_000_000,
                &mut out,
            );
        }
        let mut d = SerialDecoder::new();
        let results: Vec<_> = d.feed(&out).collect();
        let ok = results.iter().filter(|r| r.is_ok()).count();
        let s = inj.stats();
        assert!(s.dropped > 100 && s.corrupted > 100, "{s:?}");
        // Every corrupted frame is rejected, every other one decodes.
        assert_eq!(results.len() as u64, 1000 - s.dropped);
        assert_eq!(ok as u64, 1000 - s.dropped - s.corrupted);
        // Silent after 1 s.
        let before = out.len();
        mcu.on_bytes(
            &mut rig,
            &mut inj,
            &sample(1000, 1000),
            1_000_000_000,
            &mut out,
        );
        assert_eq!(out.len(), before);
        assert_eq!(inj.stats().silenced, 1);
    }
}
