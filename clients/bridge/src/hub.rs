//! The bridge's one seam to the stack: three plain threads, each with its own iceoryx2 node and
//! each blocking (never spinning), and the bounded queues between them and the async side.
//!
//! * **telemetry**: waits on the daemon's telemetry event, drains the subscriber, and fans every
//!   sample out through a [`tokio::sync::broadcast`] ring of [`TELEMETRY_RING`] samples. A
//!   consumer that falls behind loses its oldest samples and counts them itself
//!   ([`TelemetryRx::recv`]); the ring never grows and never waits, so no consumer can make the
//!   bridge's subscriber fall behind the daemon (whose publisher discards when a subscriber's
//!   buffer is full: the daemon never waits for the bridge either).
//! * **control**: the daemon's control service, one request at a time from a queue of
//!   [`CONTROL_QUEUE`]; every enable, disable, reset or E-stop of the console goes through it, so
//!   the daemon's rules hold.
//! * **setpoint** (only when asked for): the single publisher of the pose-setpoint service. A
//!   remote setpoint is checked structurally, then re-stamped — sequence after the daemon's last
//!   accepted one, timestamp the bridge's CLOCK_MONOTONIC at publication — so the daemon's own
//!   age and sequence checks judge it on this machine's clock. The daemon's validation stays the
//!   last word. A remote planner that stalls sends nothing, and the daemon's stale-setpoint
//!   behaviour follows.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, RecvTimeoutError, SyncSender, TrySendError};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Context, Result};
use hiprehab_shm::iceoryx2::port::listener::ListenerWaitError;
use hiprehab_shm::iceoryx2::port::publisher::PublisherCreateError;
use hiprehab_shm::iceoryx2::prelude::*;
use hiprehab_shm::{
    config_from_env, create_node, qos, ControlCommand, ControlRequest, ControlResponse,
    PoseSetpoint, ShmError, Telemetry,
};
use tokio::sync::{broadcast, oneshot, watch};

/// Samples the telemetry fan-out ring holds (1 s at 1 kHz).
pub const TELEMETRY_RING: usize = 1024;
/// Control requests that may wait for the control thread.
pub const CONTROL_QUEUE: usize = 16;
/// Setpoints that may wait for the setpoint thread.
pub const SETPOINT_QUEUE: usize = 8;
/// How long a control request waits for the daemon's answer.
pub const CONTROL_TIMEOUT: Duration = Duration::from_millis(500);
/// The telemetry thread's longest wait, so it sees the stop flag.
const TELEMETRY_WAIT: Duration = Duration::from_millis(50);

/// The hub's counters (every drop and refusal is counted; none is silent).
#[derive(Debug, Default)]
pub struct HubCounters {
    /// Telemetry samples received from the daemon.
    pub telemetry_received: AtomicU64,
    /// Cycles missing between consecutive received samples (the daemon's publisher discarded
    /// them because the bridge's subscriber buffer was full).
    pub telemetry_missed_cycles: AtomicU64,
    /// Control requests answered by the daemon.
    pub control_answered: AtomicU64,
    /// Control requests that failed (queue full, no daemon, no answer in time).
    pub control_failed: AtomicU64,
    /// Setpoints published to the daemon.
    pub setpoints_published: AtomicU64,
    /// Setpoints refused by the structural check (never published).
    pub setpoints_invalid: AtomicU64,
    /// Setpoints dropped because the setpoint queue was full.
    pub setpoints_queue_full: AtomicU64,
}

impl HubCounters {
    /// The counters as JSON (for `/api/stats` and the exit report).
    pub fn to_json(&self) -> serde_json::Value {
        let g = |a: &AtomicU64| a.load(Ordering::Relaxed);
        serde_json::json!({
            "telemetry_received": g(&self.telemetry_received),
            "telemetry_missed_cycles": g(&self.telemetry_missed_cycles),
            "control_answered": g(&self.control_answered),
            "control_failed": g(&self.control_failed),
            "setpoints_published": g(&self.setpoints_published),
            "setpoints_invalid": g(&self.setpoints_invalid),
            "setpoints_queue_full": g(&self.setpoints_queue_full),
        })
    }
}

/// Why a setpoint was not queued.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum SetpointRefused {
    /// The bridge does not relay setpoints (`zenoh.allow` lacks `"setpoint"`).
    #[error("this bridge does not relay setpoints")]
    NotRelayed,
    /// The structural check failed.
    #[error("invalid setpoint: {0}")]
    Invalid(String),
    /// The queue to the setpoint thread is full.
    #[error("the setpoint queue is full")]
    QueueFull,
    /// The setpoint thread has stopped.
    #[error("the setpoint thread has stopped")]
    Stopped,
}

struct ControlJob {
    command: ControlCommand,
    reply: oneshot::Sender<Result<ControlResponse>>,
}

/// A consumer's view of the telemetry stream.
pub struct TelemetryRx {
    rx: broadcast::Receiver<Telemetry>,
    /// Samples this consumer lost because it fell behind the ring.
    pub lagged: u64,
}

impl TelemetryRx {
    /// The next sample; `None` when the hub has stopped. Samples lost to lag are added to
    /// [`TelemetryRx::lagged`] and skipped.
    pub async fn recv(&mut self) -> Option<Telemetry> {
        loop {
            match self.rx.recv().await {
                Ok(t) => return Some(t),
                Err(broadcast::error::RecvError::Lagged(n)) => self.lagged += n,
                Err(broadcast::error::RecvError::Closed) => return None,
            }
        }
    }

    /// The next sample without waiting, if any.
    pub fn try_recv(&mut self) -> Option<Telemetry> {
        loop {
            match self.rx.try_recv() {
                Ok(t) => return Some(t),
                Err(broadcast::error::TryRecvError::Lagged(n)) => self.lagged += n,
                Err(_) => return None,
            }
        }
    }
}

/// What the hub opens.
#[derive(Debug, Clone, Copy, Default)]
pub struct HubOptions {
    /// Create the setpoint publisher (the service's single slot).
    pub relay_setpoints: bool,
}

/// The bridge's connection to the stack (see the module's doc).
pub struct Hub {
    telemetry: broadcast::Sender<Telemetry>,
    latest: watch::Receiver<Option<Telemetry>>,
    control: SyncSender<ControlJob>,
    setpoints: Option<SyncSender<PoseSetpoint>>,
    counters: Arc<HubCounters>,
    stop: Arc<AtomicBool>,
    threads: Vec<JoinHandle<Result<()>>>,
}

impl Hub {
    /// Join the iceoryx2 domain of `$HIPREHAB_IOX2_PREFIX` / `$HIPREHAB_IOX2_ROOT` and start the
    /// threads. Fails (naming what) when a service cannot be opened or another process holds
    /// the setpoint publisher.
    pub fn start(options: HubOptions) -> Result<Self> {
        let counters = Arc::new(HubCounters::default());
        let stop = Arc::new(AtomicBool::new(false));
        let (tel_tx, _) = broadcast::channel(TELEMETRY_RING);
        let (latest_tx, latest) = watch::channel(None);
        let daemon_sequence = Arc::new(AtomicU64::new(0));
        let mut threads = Vec::new();

        let (ready_tx, ready_rx) = std::sync::mpsc::channel::<Result<()>>();
        {
            let (tx, counters, stop, seq, ready) = (
                tel_tx.clone(),
                counters.clone(),
                stop.clone(),
                daemon_sequence.clone(),
                ready_tx.clone(),
            );
            threads.push(spawn("bridge-telemetry", move || {
                telemetry_thread(tx, latest_tx, counters, stop, seq, ready)
            })?);
        }
        let (control, control_rx) = sync_channel(CONTROL_QUEUE);
        {
            let (counters, stop, ready) = (counters.clone(), stop.clone(), ready_tx.clone());
            threads.push(spawn("bridge-control", move || {
                control_thread(control_rx, counters, stop, ready)
            })?);
        }
        let mut setpoints = None;
        let mut expected = 2;
        if options.relay_setpoints {
            let (tx, rx) = sync_channel(SETPOINT_QUEUE);
            setpoints = Some(tx);
            expected += 1;
            let (counters, stop, ready) = (counters.clone(), stop.clone(), ready_tx.clone());
            threads.push(spawn("bridge-setpoint", move || {
                setpoint_thread(rx, counters, stop, daemon_sequence, ready)
            })?);
        }
        drop(ready_tx);
        let mut hub = Hub {
            telemetry: tel_tx,
            latest,
            control,
            setpoints,
            counters,
            stop,
            threads,
        };
        for _ in 0..expected {
            match ready_rx.recv() {
                Ok(Ok(())) => {}
                Ok(Err(e)) => {
                    // the setup error is the one worth reporting
                    let _ = hub.shutdown();
                    return Err(e);
                }
                Err(_) => {
                    let _ = hub.shutdown();
                    bail!("a bridge thread stopped while starting");
                }
            }
        }
        Ok(hub)
    }

    /// A new consumer of the telemetry stream (it sees samples from now on).
    pub fn subscribe(&self) -> TelemetryRx {
        TelemetryRx {
            rx: self.telemetry.subscribe(),
            lagged: 0,
        }
    }

    /// The newest telemetry sample (`None` before the first), and a way to wait for the next.
    pub fn latest(&self) -> watch::Receiver<Option<Telemetry>> {
        self.latest.clone()
    }

    /// Send `command` to the daemon's control service and wait for its answer (at most
    /// [`CONTROL_TIMEOUT`] plus the queue). A refusal by the daemon is an `Ok` answer with
    /// `accepted == 0`; an `Err` means the request did not reach the daemon or got no answer.
    pub async fn control(&self, command: ControlCommand) -> Result<ControlResponse> {
        let (reply, rx) = oneshot::channel();
        match self.control.try_send(ControlJob { command, reply }) {
            Ok(()) => {}
            Err(TrySendError::Full(_)) => {
                self.counters.control_failed.fetch_add(1, Ordering::Relaxed);
                bail!("the bridge's control queue is full ({CONTROL_QUEUE} requests waiting)");
            }
            Err(TrySendError::Disconnected(_)) => bail!("the bridge's control thread has stopped"),
        }
        rx.await
            .map_err(|_| anyhow!("the bridge's control thread has stopped"))?
    }

    /// [`Hub::control`] from a plain thread (not inside the async runtime).
    pub fn control_blocking(&self, command: ControlCommand) -> Result<ControlResponse> {
        let (reply, rx) = oneshot::channel();
        self.control
            .try_send(ControlJob { command, reply })
            .map_err(|_| anyhow!("the bridge's control queue is full or stopped"))?;
        rx.blocking_recv()
            .map_err(|_| anyhow!("the bridge's control thread has stopped"))?
    }

    /// Queue a remote setpoint for the daemon. Its `sequence` and `timestamp_ns` are replaced
    /// at publication (see the module's doc); the rest is checked here and by the daemon.
    pub fn submit_setpoint(&self, sp: PoseSetpoint) -> Result<(), SetpointRefused> {
        let Some(tx) = &self.setpoints else {
            return Err(SetpointRefused::NotRelayed);
        };
        // the remote's own timestamp is not checked: it is replaced
        let mut probe = sp;
        probe.timestamp_ns = 1;
        if let Err(e) = probe.validate() {
            self.counters
                .setpoints_invalid
                .fetch_add(1, Ordering::Relaxed);
            return Err(SetpointRefused::Invalid(e.to_string()));
        }
        match tx.try_send(sp) {
            Ok(()) => Ok(()),
            Err(TrySendError::Full(_)) => {
                self.counters
                    .setpoints_queue_full
                    .fetch_add(1, Ordering::Relaxed);
                Err(SetpointRefused::QueueFull)
            }
            Err(TrySendError::Disconnected(_)) => Err(SetpointRefused::Stopped),
        }
    }

    /// The hub's counters.
    pub fn counters(&self) -> &HubCounters {
        &self.counters
    }

    /// Stop the threads and wait for them; the first error any of them hit is returned.
    pub fn shutdown(&mut self) -> Result<()> {
        self.stop.store(true, Ordering::Relaxed);
        let mut first = Ok(());
        for t in self.threads.drain(..) {
            let r = t
                .join()
                .map_err(|_| anyhow!("a bridge thread panicked"))
                .and_then(|r| r);
            if first.is_ok() {
                first = r;
            }
        }
        first
    }
}

impl Drop for Hub {
    fn drop(&mut self) {
        let _ = self.shutdown();
    }
}

fn spawn(
    name: &str,
    f: impl FnOnce() -> Result<()> + Send + 'static,
) -> Result<JoinHandle<Result<()>>> {
    std::thread::Builder::new()
        .name(name.into())
        .spawn(f)
        .with_context(|| format!("starting thread {name}"))
}

/// Report a thread's setup to [`Hub::start`] (ready, or the error, which the thread returns too).
fn announce<T>(ready: &std::sync::mpsc::Sender<Result<()>>, setup: Result<T>) -> Result<T> {
    let _ = ready.send(setup.as_ref().map(|_| ()).map_err(|e| anyhow!("{e:#}")));
    setup
}

fn node_name(role: &str) -> String {
    format!("hiprehab-bridge-{role}-{}", std::process::id())
}

fn telemetry_thread(
    tx: broadcast::Sender<Telemetry>,
    latest: watch::Sender<Option<Telemetry>>,
    counters: Arc<HubCounters>,
    stop: Arc<AtomicBool>,
    daemon_sequence: Arc<AtomicU64>,
    ready: std::sync::mpsc::Sender<Result<()>>,
) -> Result<()> {
    let setup = || -> Result<_> {
        let config = config_from_env()?;
        let node =
            create_node::<ipc::Service>(&node_name("tel"), &config, SignalHandlingMode::Disabled)?;
        let service = qos::open_telemetry_service(&node).context("the telemetry service")?;
        let subscriber = qos::subscriber(&service, None).context("the telemetry subscriber")?;
        let event = qos::open_telemetry_event(&node).context("the telemetry event")?;
        let listener = qos::listener(&event).context("the telemetry listener")?;
        Ok((node, service, subscriber, event, listener))
    };
    let (_node, _service, subscriber, _event, listener) = announce(&ready, setup())?;
    let mut last_cycle: Option<u64> = None;
    while !stop.load(Ordering::Relaxed) {
        match listener.timed_wait(|_| {}, TELEMETRY_WAIT) {
            Ok(_) | Err(ListenerWaitError::InterruptSignal) => {}
            Err(e) => bail!("waiting for the telemetry event: {e:?}"),
        }
        while let Some(sample) = subscriber
            .receive()
            .map_err(|e| anyhow!("receiving telemetry: {e:?}"))?
        {
            let t: Telemetry = *sample.payload();
            drop(sample);
            counters.telemetry_received.fetch_add(1, Ordering::Relaxed);
            if let Some(c) = last_cycle {
                // a restarted daemon counts from 0 again: not a gap
                if t.cycle > c + 1 {
                    counters
                        .telemetry_missed_cycles
                        .fetch_add(t.cycle - c - 1, Ordering::Relaxed);
                }
            }
            last_cycle = Some(t.cycle);
            daemon_sequence.store(t.setpoint_sequence, Ordering::Relaxed);
            latest.send_replace(Some(t));
            // no receiver is not an error: nobody is watching
            let _ = tx.send(t);
        }
    }
    Ok(())
}

fn control_thread(
    jobs: Receiver<ControlJob>,
    counters: Arc<HubCounters>,
    stop: Arc<AtomicBool>,
    ready: std::sync::mpsc::Sender<Result<()>>,
) -> Result<()> {
    let setup = || -> Result<_> {
        let config = config_from_env()?;
        let node =
            create_node::<ipc::Service>(&node_name("ctl"), &config, SignalHandlingMode::Disabled)?;
        let service = qos::open_control_service(&node).context("the control service")?;
        let client = qos::control_client(&service).context("the control client")?;
        Ok((node, service, client))
    };
    let (_node, service, client) = announce(&ready, setup())?;
    let mut next_id = (std::process::id() as u64) << 32;
    while !stop.load(Ordering::Relaxed) {
        let job = match jobs.recv_timeout(TELEMETRY_WAIT) {
            Ok(j) => j,
            Err(RecvTimeoutError::Timeout) => continue,
            Err(RecvTimeoutError::Disconnected) => break,
        };
        next_id += 1;
        let answer = (|| -> Result<ControlResponse> {
            if service.dynamic_config().number_of_servers() == 0 {
                bail!("hiprehabd is not running (no control server in this iceoryx2 domain)");
            }
            let pending = client
                .send_copy(ControlRequest::new(next_id, job.command))
                .map_err(|e| anyhow!("sending the request: {e:?}"))?;
            let start = Instant::now();
            loop {
                if let Some(r) = pending
                    .receive()
                    .map_err(|e| anyhow!("receiving the answer: {e:?}"))?
                {
                    let resp = *r.payload();
                    if resp.request_id == next_id {
                        return Ok(resp);
                    }
                }
                if start.elapsed() > CONTROL_TIMEOUT {
                    bail!(
                        "hiprehabd did not answer within {} ms",
                        CONTROL_TIMEOUT.as_millis()
                    );
                }
                std::thread::sleep(Duration::from_millis(1));
            }
        })();
        let counter = if answer.is_ok() {
            &counters.control_answered
        } else {
            &counters.control_failed
        };
        counter.fetch_add(1, Ordering::Relaxed);
        let _ = job.reply.send(answer);
    }
    Ok(())
}

fn setpoint_thread(
    queue: Receiver<PoseSetpoint>,
    counters: Arc<HubCounters>,
    stop: Arc<AtomicBool>,
    daemon_sequence: Arc<AtomicU64>,
    ready: std::sync::mpsc::Sender<Result<()>>,
) -> Result<()> {
    let setup = || -> Result<_> {
        let config = config_from_env()?;
        // a crashed planner or bridge would otherwise still hold the single publisher slot
        let _ = hiprehab_shm::cleanup_dead_nodes::<ipc::Service>(&config);
        let node =
            create_node::<ipc::Service>(&node_name("sp"), &config, SignalHandlingMode::Disabled)?;
        let service = qos::open_setpoint_service(&node).context("the setpoint service")?;
        let publisher = match qos::publisher(&service, &qos::POSE_SETPOINT) {
            Ok(p) => p,
            Err(ShmError::Publisher(PublisherCreateError::ExceedsMaxSupportedPublishers)) => bail!(
                "another process already publishes on {} (a planner or another bridge; the service admits one publisher): stop it, or leave \"setpoint\" out of zenoh.allow",
                hiprehab_shm::SERVICE_POSE_SETPOINT
            ),
            Err(e) => return Err(anyhow!("the setpoint publisher: {e}")),
        };
        Ok((node, service, publisher))
    };
    let (_node, _service, publisher) = announce(&ready, setup())?;
    let mut sequence = 0u64;
    while !stop.load(Ordering::Relaxed) {
        let mut sp = match queue.recv_timeout(TELEMETRY_WAIT) {
            Ok(sp) => sp,
            Err(RecvTimeoutError::Timeout) => continue,
            Err(RecvTimeoutError::Disconnected) => break,
        };
        sequence = sequence.max(daemon_sequence.load(Ordering::Relaxed)) + 1;
        sp.sequence = sequence;
        sp.timestamp_ns = hiprehab_shm::now_ns();
        let sample = publisher
            .loan_uninit()
            .map_err(|e| anyhow!("loaning a setpoint sample: {e}"))?;
        sample
            .write_payload(sp)
            .send()
            .map_err(|e| anyhow!("sending a setpoint: {e}"))?;
        counters.setpoints_published.fetch_add(1, Ordering::Relaxed);
    }
    Ok(())
}
