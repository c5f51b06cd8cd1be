//! Command line of `hiprehab-emulator`.

use std::path::PathBuf;

use clap::Parser;

/// A stuck encoder: motor number (1-based, in the config's leg order: motors 1–3 of the first
/// leg, 4–6 of the second) and when it sticks.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StuckEncoder {
    /// 1-based motor number.
    pub motor: usize,
    /// Seconds after start.
    pub after_s: f64,
}

fn parse_stuck(s: &str) -> Result<StuckEncoder, String> {
    let (m, t) = match s.split_once(':') {
        Some((m, t)) => (m, Some(t)),
        None => (s, None),
    };
    let motor: usize = m
        .parse()
        .map_err(|_| format!("motor number {m:?} is not an integer"))?;
    if !(1..=6).contains(&motor) {
        return Err(format!("motor number {motor} is not in 1..=6"));
    }
    let after_s = match t {
        Some(t) => t
            .parse::<f64>()
            .map_err(|_| format!("{t:?} is not a number of seconds"))?,
        None => 0.0,
    };
    if !(after_s.is_finite() && after_s >= 0.0) {
        return Err(format!("{after_s} s is not a time ≥ 0"));
    }
    Ok(StuckEncoder { motor, after_s })
}

/// An end stop: motor number (1-based, as for `--stuck-encoder`) and the joint angle it blocks
/// in the positive direction.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EndStop {
    /// 1-based motor number.
    pub motor: usize,
    /// Joint angle of the stop, degrees.
    pub angle_deg: f64,
}

fn parse_end_stop(s: &str) -> Result<EndStop, String> {
    let (m, a) = s
        .split_once(':')
        .ok_or_else(|| format!("{s:?}: need MOTOR:ANGLE_DEG"))?;
    let motor: usize = m
        .parse()
        .map_err(|_| format!("motor number {m:?} is not an integer"))?;
    if !(1..=6).contains(&motor) {
        return Err(format!("motor number {motor} is not in 1..=6"));
    }
    let angle_deg: f64 = a
        .parse()
        .map_err(|_| format!("{a:?} is not an angle in degrees"))?;
    if !(angle_deg.is_finite() && angle_deg.abs() <= 180.0) {
        return Err(format!("{angle_deg}° is not a joint angle in [-180, 180]"));
    }
    Ok(EndStop { motor, angle_deg })
}

/// The CAN protocol the emulated drives speak.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum CanProfile {
    /// The project's MCU-style protocol (docs/PROTOCOL.md §2).
    Mcu,
    /// CiA 402 servo drives (docs/PROTOCOL.md §9).
    Cia402,
}

fn parse_index(s: &str) -> Result<u16, String> {
    let v = match s.strip_prefix("0x").or_else(|| s.strip_prefix("0X")) {
        Some(h) => u16::from_str_radix(h, 16),
        None => s.parse(),
    };
    v.map_err(|_| format!("{s:?} is not an object index (e.g. 0x6060)"))
}

fn parse_rate(s: &str) -> Result<f64, String> {
    let p: f64 = s.parse().map_err(|_| format!("{s:?} is not a number"))?;
    if (0.0..=1.0).contains(&p) {
        Ok(p)
    } else {
        Err(format!("{p} is not a probability in 0..=1"))
    }
}

fn parse_seconds(s: &str) -> Result<f64, String> {
    let t: f64 = s.parse().map_err(|_| format!("{s:?} is not a number"))?;
    if t.is_finite() && t >= 0.0 {
        Ok(t)
    } else {
        Err(format!("{t} is not a time ≥ 0 s"))
    }
}

/// hiprehab drive emulator: plays the motor drives on the far side of a bus (the MCU of the
/// serial link, or the CANopen drives of one CAN bus per leg), running the core's DC motor
/// plant (3 per configured leg) in real time, with the human leg's load and fault injection.
#[derive(Debug, Clone, Parser)]
#[command(name = "hiprehab-emulator", version)]
#[command(group(clap::ArgGroup::new("link").required(true).args(["serial", "pty", "can"])))]
pub struct Args {
    /// Configuration file (robot.legs, geometry, plant, motor_io.node_ids / serial_baud).
    /// Default: the search order of every binary (`hiprehab_core::config::locate`).
    #[arg(long)]
    pub config: Option<PathBuf>,

    /// Serve the serial link on this existing port (a UART, or one end of a pty pair).
    #[arg(long, value_name = "PATH")]
    pub serial: Option<PathBuf>,

    /// Create a pseudo-terminal pair and serve the serial link on it; the slave path (what
    /// `hiprehab-motor-io --serial-device` opens) is printed and written to --pty-link.
    #[arg(long)]
    pub pty: bool,

    /// With --pty: write the slave path to this file (replaced atomically).
    #[arg(long, value_name = "FILE")]
    pub pty_link: Option<PathBuf>,

    /// Serial baud rate [default: motor_io.serial_baud] (ignored on a pty).
    #[arg(long)]
    pub baud: Option<u32>,

    /// Serve CAN on this interface; repeat once per configured leg (config order).
    #[arg(long, value_name = "IFACE")]
    pub can: Vec<String>,

    /// Add the leg's pose-dependent gravity load (besides the plant's constant load_current_a).
    #[arg(long)]
    pub gravity: bool,

    /// Leg mass (thigh + shank + foot), kg.
    #[arg(long, default_value_t = crate::gravity::LegGravity::DEFAULT_MASS_KG)]
    pub leg_mass_kg: f64,

    /// Leg centre of mass below the hip centre in the initial pose, m.
    #[arg(long, default_value_t = crate::gravity::LegGravity::DEFAULT_COM_M)]
    pub leg_com_m: f64,

    /// Fraction of the leg's weight carried by the strap / orthosis, 0..=1.
    #[arg(long, default_value_t = crate::gravity::LegGravity::DEFAULT_SUPPORT, value_parser = parse_rate)]
    pub leg_support: f64,

    /// Drop this fraction of the frames the emulator sends.
    #[arg(long, default_value_t = 0.0, value_parser = parse_rate)]
    pub drop_rate: f64,

    /// Send every frame this many µs late.
    #[arg(long, default_value_t = 0)]
    pub delay_us: u64,

    /// Corrupt this fraction of the frames the emulator sends.
    #[arg(long, default_value_t = 0.0, value_parser = parse_rate)]
    pub corrupt_rate: f64,

    /// Freeze the encoder of MOTOR (1-based) AFTER_S seconds after start (default 0).
    #[arg(long, value_name = "MOTOR[:AFTER_S]", value_parser = parse_stuck)]
    pub stuck_encoder: Option<StuckEncoder>,

    /// Stop sending anything (feedback, heartbeats, EMCY) this many seconds after start.
    #[arg(long, value_name = "S", value_parser = parse_seconds)]
    pub silent_after: Option<f64>,

    /// Latch an over-current fault this many seconds after start (CAN: EMCY 0x2310), on the
    /// motor of `--overcurrent-motor`.
    #[arg(long, value_name = "S", value_parser = parse_seconds)]
    pub overcurrent_after: Option<f64>,

    /// The motor (1-based, as for `--stuck-encoder`) of `--overcurrent-after`.
    #[arg(long, value_name = "MOTOR", default_value_t = 1, requires = "overcurrent_after",
          value_parser = clap::value_parser!(u64).range(1..=6))]
    pub overcurrent_motor: u64,

    /// An end stop on MOTOR (1-based) at ANGLE_DEG (joint side): the joint cannot pass it in the
    /// positive direction (a stiff spring; a mechanical stop or a patient's contracture). A motor
    /// driven against it draws a sustained current (thermal protection tests).
    #[arg(long, value_name = "MOTOR:ANGLE_DEG", value_parser = parse_end_stop)]
    pub end_stop: Option<EndStop>,

    /// The drives' CAN protocol: `mcu` (the project's protocol, docs/PROTOCOL.md §2) or `cia402`
    /// (CiA 402 servo drives, docs/PROTOCOL.md §9).
    #[arg(long, value_enum, default_value_t = CanProfile::Mcu, requires = "can")]
    pub profile: CanProfile,

    /// CiA 402: abort every SDO write of this object index (hex `0x6060` or decimal) with
    /// 0x06090030.
    #[arg(long, value_name = "INDEX", value_parser = parse_index, requires = "can")]
    pub sdo_abort_index: Option<u16>,

    /// CiA 402: the boot-up message comes this many ms after power-up / reset (a slow boot).
    #[arg(long, value_name = "MS", default_value_t = 0, requires = "can")]
    pub boot_delay_ms: u64,

    /// CiA 402: every N-th SYNC is not received (its TPDOs are missing); 0 = none.
    #[arg(long, value_name = "N", default_value_t = 0, requires = "can")]
    pub miss_sync_every: u32,

    /// CiA 402: `--miss-sync-every` only from this many seconds after start (default: from the
    /// start); e.g. `--miss-sync-every 1 --miss-sync-after 10`: every TPDO missing from 10 s on.
    #[arg(long, value_name = "S", value_parser = parse_seconds, requires = "miss_sync_every")]
    pub miss_sync_after: Option<f64>,

    /// CiA 402: EMCY 0x1000 with a drive fault on MOTOR (1-based) AFTER_S seconds after start.
    #[arg(long, value_name = "MOTOR[:AFTER_S]", value_parser = parse_stuck, requires = "can")]
    pub emcy: Option<StuckEncoder>,

    /// CiA 402: every drive stops sending heartbeats this many seconds after start.
    #[arg(long, value_name = "S", value_parser = parse_seconds, requires = "can")]
    pub heartbeat_stop_after: Option<f64>,

    /// CiA 402: the drives go bus-off (neither send nor receive) this many seconds after start.
    #[arg(long, value_name = "S", value_parser = parse_seconds, requires = "can")]
    pub bus_off_after: Option<f64>,

    /// CiA 402: the times of `--emcy`, `--heartbeat-stop-after`, `--bus-off-after` and
    /// `--miss-sync-after` count from the first SIGUSR1 instead of the start, and none of those
    /// faults fires before it (a test arms them once the stack is enabled and moving).
    #[arg(long, requires = "can")]
    pub arm_on_sigusr1: bool,

    /// Seed of the fault-injection PRNG.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,

    /// Stop after this many seconds (default: run until SIGINT/SIGTERM).
    #[arg(long, value_parser = parse_seconds)]
    pub duration_s: Option<f64>,

    /// Run the loop with SCHED_FIFO at this priority, memory locked (needs CAP_SYS_NICE and
    /// CAP_IPC_LOCK or the rlimits; a warning otherwise).
    #[arg(long, value_parser = clap::value_parser!(u8).range(1..=99))]
    pub priority: Option<u8>,

    /// Pin the loop to this CPU.
    #[arg(long)]
    pub cpu: Option<usize>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flags() {
        let a = Args::try_parse_from([
            "e",
            "--pty",
            "--stuck-encoder",
            "2:1.5",
            "--drop-rate",
            "0.01",
        ])
        .unwrap();
        assert!(a.pty);
        assert_eq!(
            a.stuck_encoder,
            Some(StuckEncoder {
                motor: 2,
                after_s: 1.5
            })
        );
        assert_eq!(a.drop_rate, 0.01);
        assert_eq!(a.leg_support, 0.9);
        let a = Args::try_parse_from([
            "e",
            "--can",
            "vcan0",
            "--can",
            "vcan1",
            "--stuck-encoder",
            "3",
        ])
        .unwrap();
        assert_eq!(a.can, ["vcan0", "vcan1"]);
        assert_eq!(a.stuck_encoder.unwrap().after_s, 0.0);
        assert!(Args::try_parse_from(["e"]).is_err(), "a link is required");
        assert!(Args::try_parse_from(["e", "--pty", "--can", "vcan0"]).is_err());
        assert!(Args::try_parse_from(["e", "--pty", "--drop-rate", "1.5"]).is_err());
        assert!(Args::try_parse_from(["e", "--pty", "--stuck-encoder", "7"]).is_err());
        let a = Args::try_parse_from([
            "e",
            "--pty",
            "--overcurrent-after",
            "2",
            "--overcurrent-motor",
            "3",
        ])
        .unwrap();
        assert_eq!((a.overcurrent_after, a.overcurrent_motor), (Some(2.0), 3));
        assert_eq!(
            Args::try_parse_from(["e", "--pty", "--overcurrent-after", "2"])
                .unwrap()
                .overcurrent_motor,
            1
        );
        assert!(
            Args::try_parse_from(["e", "--pty", "--overcurrent-motor", "2"]).is_err(),
            "needs --overcurrent-after"
        );
        assert!(Args::try_parse_from([
            "e",
            "--pty",
            "--overcurrent-after",
            "1",
            "--overcurrent-motor",
            "7"
        ])
        .is_err());
        let a = Args::try_parse_from(["e", "--pty", "--end-stop", "2:0.5"]).unwrap();
        assert_eq!(
            a.end_stop,
            Some(EndStop {
                motor: 2,
                angle_deg: 0.5
            })
        );
        for bad in ["2", "0:1", "7:1", "2:x", "2:inf", "2:200"] {
            assert!(
                Args::try_parse_from(["e", "--pty", "--end-stop", bad]).is_err(),
                "{bad}"
            );
        }
    }
}
