//! `hiprehab-bridge`: Zenoh link, Foxglove live view and operator console of one stack
//! (docs/BRIDGE.md). Never real-time: it runs at the scheduler's normal priority, on whatever
//! CPU the kernel gives it, and every queue between it and the stack is bounded.

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{Context, Result};
use clap::Parser;
use hiprehab_bridge::hub::HubOptions;
use hiprehab_bridge::{console, foxglove_view, zenoh_link, Bridge, BridgeConfig, Hub};

/// hiprehab-bridge: the stack beyond its box.
#[derive(Parser, Debug)]
#[command(version)]
struct Args {
    /// The bridge's configuration (docs/BRIDGE.md); without it, the defaults (loopback,
    /// view only, every service off).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Print the validated configuration and exit.
    #[arg(long)]
    check: bool,
}

fn main() {
    let args = Args::parse();
    if let Err(e) = run(args) {
        eprintln!("hiprehab-bridge: {e:#}");
        std::process::exit(1);
    }
}

fn run(args: Args) -> Result<()> {
    let config = match &args.config {
        Some(p) => BridgeConfig::load(p)?,
        None => BridgeConfig::default(),
    };
    let token = config.token()?;
    if args.check {
        println!(
            "{config:#?}\ntoken: {}",
            if token.is_some() {
                "set"
            } else {
                "none (view only)"
            }
        );
        return Ok(());
    }
    if !(config.zenoh.enabled || config.foxglove.enabled || config.console.enabled) {
        anyhow::bail!(
            "nothing to do: enable [zenoh], [foxglove] or [console] in the configuration"
        );
    }
    let hub = Hub::start(HubOptions {
        relay_setpoints: config.zenoh_allows("setpoint"),
    })
    .context("joining the stack")?;
    let bridge = Bridge::new(hub, config, token);
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .thread_name("bridge-io")
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let stop_tx = Arc::new(stop_tx);
    {
        let stop_tx = stop_tx.clone();
        ctrlc::set_handler(move || {
            let _ = stop_tx.send(true);
        })
        .context("installing the signal handler")?;
    }
    let result = runtime.block_on(async {
        let mut tasks = tokio::task::JoinSet::new();
        if bridge.config.zenoh.enabled {
            tasks.spawn(named(
                "zenoh",
                zenoh_link::serve(bridge.clone(), stop_rx.clone()),
            ));
        }
        if bridge.config.foxglove.enabled {
            tasks.spawn(named(
                "foxglove",
                foxglove_view::serve(bridge.clone(), stop_rx.clone()),
            ));
        }
        if bridge.config.console.enabled {
            tasks.spawn(named(
                "console",
                console::serve(bridge.clone(), stop_rx.clone()),
            ));
        }
        eprintln!("hiprehab-bridge: running ({} service(s))", tasks.len());
        let mut first: Result<()> = Ok(());
        while let Some(done) = tasks.join_next().await {
            let r = done.context("a service panicked").and_then(|r| r);
            if r.is_err() && first.is_ok() {
                // one service failing stops the others: a half bridge is not what was configured
                let _ = stop_tx.send(true);
                first = r;
            }
        }
        first
    });
    eprintln!("hiprehab-bridge: stopped; counters {}", bridge.stats());
    drop(runtime);
    match Arc::try_unwrap(bridge) {
        Ok(b) => {
            let mut hub = b.hub;
            let hub_result = hub.shutdown();
            result.and(hub_result)
        }
        Err(_) => result,
    }
}

async fn named(name: &'static str, f: impl std::future::Future<Output = Result<()>>) -> Result<()> {
    f.await.with_context(|| format!("the {name} service"))
}
