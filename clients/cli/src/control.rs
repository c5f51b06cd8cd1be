//! Operator commands over iceoryx2 request-response: status, enable, disable, estop, reset, stats.

use anyhow::{bail, Context, Result};
use hiprehab_shm::iceoryx2::prelude::*;
use hiprehab_shm::{qos, ControlCommand, ControlRequest, ControlResponse, LatencyStats, State};
use serde_json::json;
use std::time::{Duration, Instant};

/// The iceoryx2 config of this domain from the environment, without joining it (the direct
/// E-stop paths need only its root and prefix).
fn domain_config() -> Result<hiprehab_shm::iceoryx2::config::Config> {
    let prefix = std::env::var(hiprehab_shm::ENV_PREFIX)
        .ok()
        .filter(|s| !s.is_empty());
    let root = std::env::var_os(hiprehab_shm::ENV_ROOT)
        .filter(|s| !s.is_empty())
        .map(std::path::PathBuf::from);
    Ok(hiprehab_shm::iceoryx2_config(
        prefix.as_deref(),
        root.as_deref(),
    )?)
}

/// motor-io's E-stop socket (docs/PROTOCOL.md §8, [`hiprehab_shm::estop::send`]) of this
/// domain. Returns the socket's path.
pub fn send_to_motor_io(request: hiprehab_shm::estop::EstopRequest) -> Result<std::path::PathBuf> {
    Ok(hiprehab_shm::estop::send(request, &domain_config()?)?)
}

/// motor-io's E-stop signal input (docs/PROTOCOL.md §8): sends `sig` to the motor-io of this
/// domain, whose pid is in its pidfile. Needs no iceoryx2 node and no daemon, but motor-io's uid
/// (or root). A pidfile whose process is not motor-io (stale, the pid reused) is refused, so no
/// other process is ever signalled.
pub fn signal_motor_io(sig: i32) -> Result<u32> {
    let path = hiprehab_shm::estop::motor_io_pidfile(&domain_config()?);
    let text = std::fs::read_to_string(&path).with_context(|| {
        format!(
            "reading motor-io's pidfile {} (is hiprehab-motor-io running?)",
            path.display()
        )
    })?;
    let pid: u32 = text
        .trim()
        .parse()
        .with_context(|| format!("{}: not a pid: {text:?}", path.display()))?;
    // The kernel's name of the process (readable for every user): "hiprehab-motor-" (15 bytes).
    let comm = std::fs::read_to_string(format!("/proc/{pid}/comm")).unwrap_or_default();
    if !comm.trim().starts_with("hiprehab-motor") {
        bail!(
            "{}: process {pid} is not hiprehab-motor-io (stale pidfile; is motor-io running?)",
            path.display()
        );
    }
    // SAFETY: kill(2) with a checked pid and a valid signal number.
    if unsafe { libc::kill(pid as libc::pid_t, sig) } != 0 {
        bail!(
            "signalling motor-io (pid {pid}): {}",
            std::io::Error::last_os_error()
        );
    }
    Ok(pid)
}

/// motor-io's direct inputs, the socket first, then the signal: `Ok(what took it)` when one did
/// (the socket's failure, if the signal took it, printed as a WARNING by `what`), else both
/// failures.
fn tell_motor_io(
    request: hiprehab_shm::estop::EstopRequest,
    sig: i32,
    what: &str,
) -> Result<String> {
    let socket = match send_to_motor_io(request) {
        Ok(path) => return Ok(format!("motor-io's E-stop socket {}", path.display())),
        Err(e) => e,
    };
    eprintln!("{what}: WARNING: {socket:#}; trying motor-io's signal");
    match signal_motor_io(sig) {
        Ok(pid) => Ok(format!("motor-io (pid {pid}) by signal")),
        Err(e) => Err(e.context(format!("{socket:#}; motor-io's signal"))),
    }
}

/// `hiprehab estop`: motor-io's E-stop inputs first — its socket, then its signal (no daemon, no
/// new node needed: it brakes every motor at once and latches) — then the daemon's `EStop`
/// request. Succeeds when at least one path took the stop (each failed one is printed as a
/// WARNING); fails when none did.
pub fn estop(as_json: bool) -> Result<()> {
    use hiprehab_shm::estop::{EstopRequest, ESTOP_SIGNAL};
    let direct = tell_motor_io(EstopRequest::Trip, ESTOP_SIGNAL, "estop");
    match &direct {
        Ok(via) => eprintln!("estop: {via} took the stop: motor-io brakes every motor and latches (direct E-stop input)"),
        Err(e) => eprintln!("estop: WARNING: motor-io's E-stop input not reached: {e:#}"),
    }
    match (direct, run(ControlCommand::EStop, as_json)) {
        (_, Ok(())) => Ok(()),
        (Ok(via), Err(e)) => {
            eprintln!(
                "estop: WARNING: the daemon did not take the E-stop ({e:#}); motor-io ({via}) holds every motor \
                 braked until `hiprehab reset`"
            );
            Ok(())
        }
        (Err(d), Err(e)) => {
            Err(e.context(format!("E-STOP NOT DELIVERED: motor-io: {d:#}; the daemon")))
        }
    }
}

/// `hiprehab reset`: asks motor-io to release its E-stop latch (socket, else signal; it releases
/// only at a fresh, not-enabled command of the daemon), then sends the daemon's `Reset`. If
/// motor-io cannot be reached only the daemon is asked.
pub fn reset(as_json: bool) -> Result<()> {
    use hiprehab_shm::estop::{EstopRequest, ESTOP_RELEASE_SIGNAL};
    match tell_motor_io(EstopRequest::ReleaseRequest, ESTOP_RELEASE_SIGNAL, "reset") {
        Ok(_) => {
            // motor-io releases at the daemon's next command; the daemon sees it in the next
            // feedback. A refusal within that time is retried once.
            std::thread::sleep(Duration::from_millis(30));
            let r = request(ControlCommand::Reset, Duration::from_secs(2))?;
            if r.is_accepted() || r.error_code != hiprehab_shm::error_code::FAULT_ACTIVE {
                return report(ControlCommand::Reset, r, as_json);
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        Err(e) => {
            eprintln!("reset: motor-io's E-stop input not reached ({e:#}); asking the daemon only")
        }
    }
    run(ControlCommand::Reset, as_json)
}

/// Where a setting of the domain came from, for messages: `$NAME` if set, else "the default".
fn env_or_default(name: &str) -> String {
    match std::env::var_os(name) {
        Some(v) if !v.is_empty() => format!("${name}"),
        _ => format!("the default (${name} unset)"),
    }
}

/// Send one request to the daemon and wait up to `timeout` for its answer.
pub fn request(command: ControlCommand, timeout: Duration) -> Result<ControlResponse> {
    let iox = hiprehab_shm::config_from_env()?;
    let name = format!("hiprehab-cli-{}", std::process::id());
    let node =
        hiprehab_shm::create_node::<ipc::Service>(&name, &iox, SignalHandlingMode::Disabled)?;
    let service = qos::open_control_service(&node).context("opening the control service")?;
    if service.dynamic_config().number_of_servers() == 0 {
        bail!(
            "hiprehabd is not running in this iceoryx2 domain (no control server on {}; root {} from {}, prefix {:?} from {}). \
             A daemon started by systemd runs in /run/hiprehab: HIPREHAB_IOX2_ROOT=/run/hiprehab hiprehab …",
            hiprehab_shm::SERVICE_CONTROL,
            String::from_utf8_lossy(iox.global.root_path().as_bytes()),
            env_or_default(hiprehab_shm::ENV_ROOT),
            String::from_utf8_lossy(iox.global.prefix.as_bytes()),
            env_or_default(hiprehab_shm::ENV_PREFIX),
        );
    }
    let client = qos::control_client(&service)?;
    let id = std::process::id() as u64 ^ (hiprehab_shm::now_ns() << 20);
    let pending = client
        .send_copy(ControlRequest::new(id, command))
        .map_err(|e| anyhow::anyhow!("sending the request: {e:?}"))?;
    let start = Instant::now();
    loop {
        if let Some(r) = pending
            .receive()
            .map_err(|e| anyhow::anyhow!("receiving the answer: {e:?}"))?
        {
            let resp = *r.payload();
            if resp.request_id == id {
                return Ok(resp);
            }
        }
        if start.elapsed() > timeout {
            bail!("hiprehabd did not answer within {} ms", timeout.as_millis());
        }
        std::thread::sleep(Duration::from_millis(1));
    }
}

fn stats_json(s: &LatencyStats) -> serde_json::Value {
    json!({"count": s.count, "p50_ns": s.p50_ns, "p99_ns": s.p99_ns, "p999_ns": s.p999_ns, "p9999_ns": s.p9999_ns, "max_ns": s.max_ns})
}

/// Run an operator command and print the answer. Refusals exit non-zero.
pub fn run(command: ControlCommand, as_json: bool) -> Result<()> {
    let r = request(command, Duration::from_secs(2))?;
    report(command, r, as_json)
}

/// Version of the `--json` answer of `status`, `enable`, `disable`, `estop`, `reset`, `stats`
/// (its shape: docs/CLI.md): raised when a key changes meaning or goes away.
pub const JSON_VERSION: u32 = 1;

/// Print the daemon's answer `r` to `command`. Refusals exit non-zero.
fn report(command: ControlCommand, r: ControlResponse, as_json: bool) -> Result<()> {
    let state = State::from_u8(r.state)
        .map(|s| s.as_str())
        .unwrap_or("unknown");
    let faults: Vec<&str> = r.fault_names().collect();
    let c = &r.counters;
    if as_json {
        let mut v = json!({
            "json_version": JSON_VERSION,
            "command": command.as_str(),
            "accepted": r.is_accepted(),
            "error_code": r.error_code,
            "error": (r.error_code != hiprehab_shm::error_code::NONE).then(|| hiprehab_shm::error_code::name(r.error_code)),
            "message": r.message(),
            "state": state,
            "faults": faults,
            "fault_bits": r.fault_bits.bits(),
            "cycle": r.cycle,
            "uptime_s": r.uptime_ns as f64 * 1e-9,
            "protocol_version": r.protocol_version,
            "counters": {
                "cycles": c.cycles, "deadline_misses": c.deadline_misses, "overruns": c.overruns,
                "rejected_setpoints": c.rejected_setpoints, "accepted_setpoints": c.accepted_setpoints,
                "stale_feedback": c.stale_feedback, "feedback_received": c.feedback_received,
                "fault_events": c.fault_events,
            },
        });
        if command == ControlCommand::Stats {
            v["wake_latency"] = stats_json(&r.wake_latency);
            v["compute"] = stats_json(&r.compute);
            v["round_trip"] = stats_json(&r.round_trip);
        }
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        let verdict = if r.is_accepted() { "ok" } else { "REFUSED" };
        println!(
            "{} {verdict}: state {state}, faults: {}",
            command.as_str(),
            if faults.is_empty() {
                "none".into()
            } else {
                faults.join(", ")
            }
        );
        if !r.message().is_empty() {
            println!("  {}", r.message());
        }
        println!(
            "  cycle {}  uptime {:.1} s  deadline misses {}  overruns {}  setpoints accepted {} rejected {}  feedback {} (stale/bad {})  fault events {}",
            r.cycle, r.uptime_ns as f64 * 1e-9, c.deadline_misses, c.overruns, c.accepted_setpoints, c.rejected_setpoints,
            c.feedback_received, c.stale_feedback, c.fault_events
        );
        if command == ControlCommand::Stats {
            println!(
                "  {:<11} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9}",
                "µs", "count", "p50", "p99", "p99.9", "p99.99", "max"
            );
            for (n, s) in [
                ("wake", r.wake_latency),
                ("compute", r.compute),
                ("round trip", r.round_trip),
            ] {
                let us = |x: u64| x as f64 / 1000.0;
                println!(
                    "  {:<11} {:>9} {:>9.1} {:>9.1} {:>9.1} {:>9.1} {:>9.1}",
                    n,
                    s.count,
                    us(s.p50_ns),
                    us(s.p99_ns),
                    us(s.p999_ns),
                    us(s.p9999_ns),
                    us(s.max_ns)
                );
            }
        }
    }
    if !r.is_accepted() {
        return Err(Refused.into());
    }
    Ok(())
}

/// The daemon refused the request: its answer is already on stdout (text or JSON), so the
/// command exits 1 without saying it again on stderr.
#[derive(Debug)]
pub struct Refused;

impl std::fmt::Display for Refused {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("refused by the daemon (its answer is on stdout)")
    }
}

impl std::error::Error for Refused {}
