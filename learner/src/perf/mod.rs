//! `sweep bench-suite`: the performance figures the project quotes, measured
//! in one run on this machine and printed as one table: simulator steps/s,
//! DQN update, inference, transports, policy queries.

pub mod transport;

use crate::dqn::{Dqn, DqnConfig};
use crate::replay::{Batch, Replay};
use crate::serve::live::Served;
use crate::serve::policy::{Limits, PolicyService};
use crate::serve::spin::Spinner;
use clap::Args;
use serde::Serialize;
use shared::env::{Env, OBS_LEN, View};
use shared::generator::generate;
use shared::model::{Network, PaperMlp};
use shared::{Action, SweepRng};
use std::hint::black_box;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

#[derive(Debug, Clone, Args)]
pub struct SuiteArgs {
    /// Seconds each figure is measured for (after a short warm-up).
    #[arg(long, default_value_t = 2.0)]
    pub seconds: f64,
    /// Also write perf.json and perf.md into this directory.
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// One measured figure.
#[derive(Debug, Clone, Serialize)]
pub struct Figure {
    pub name: &'static str,
    pub value: f64,
    pub unit: &'static str,
    /// What the project aims for, as its issues state it.
    pub target: &'static str,
    pub how: &'static str,
}

/// Runs `f` repeatedly for `seconds` (after a tenth of that as warm-up);
/// returns the median of the per-call times, in seconds (to within 0.4 %).
fn median_time(seconds: f64, mut f: impl FnMut()) -> f64 {
    let warm = Instant::now();
    while warm.elapsed().as_secs_f64() < seconds / 10.0 {
        f();
    }
    // A histogram, not every time: a fast call runs billions of times in
    // the longest measurement.
    let mut times = crate::histogram::Histogram::default();
    let start = Instant::now();
    while times.is_empty() || start.elapsed().as_secs_f64() < seconds {
        let t = Instant::now();
        f();
        times.record(t.elapsed().as_nanos().min(u128::from(u64::MAX)) as u64);
    }
    times.quantile(0.5).expect("one call at least") / 1e9
}

fn env_steps_per_s(seconds: f64) -> f64 {
    const STEPS: usize = 100_000;
    let rooms: Vec<_> = (0..64).map(|i| generate(1, i).room).collect();
    let mut env = Env::new(&rooms[0], 1800);
    let mut rng = SweepRng::new(7);
    let (mut next, mut obs) = (0, [0f32; OBS_LEN]);
    let t = median_time(seconds, || {
        let mut acc = 0.0;
        for _ in 0..STEPS {
            let a = Action::ALL[(rng.next_u64() % 3) as usize];
            let r = env.step(a).expect("reset before the end");
            env.observe(View::Egocentric, &mut obs);
            acc += obs[40] + r.reward;
            if r.done {
                next = (next + 1) % rooms.len();
                env.reset(&rooms[next], 1800);
            }
        }
        black_box(acc);
    });
    STEPS as f64 / t
}

fn update_us(seconds: f64) -> f64 {
    let replay = Replay::synthetic(10_000, 1);
    let paper = shared::model::ObsLayout::paper(View::Egocentric);
    let mut dqn = Dqn::new(DqnConfig::default(), paper, &PaperMlp::init(1).into());
    let mut rng = SweepRng::new(2);
    let mut batch = Batch::default();
    replay.sample(64, &paper, &mut rng, &mut batch);
    1e6 * median_time(seconds, || {
        black_box(dqn.update(&batch));
    })
}

fn inference_us(seconds: f64, batch: usize) -> f64 {
    let net = Network::from(PaperMlp::init(3));
    let obs = crate::load::observations(4, batch);
    let x: Vec<f32> = obs
        .iter()
        .flat_map(|o| o.cells.iter().map(|&c| c as f32).chain([o.time]))
        .collect();
    let mut q = vec![0f32; batch * 3];
    1e6 * median_time(seconds, || {
        net.q_batch(black_box(&x), &mut q);
        black_box(&q);
    }) / batch as f64
}

fn transport_per_s(seconds: f64, h: anyhow::Result<transport::Harness>) -> anyhow::Result<f64> {
    let mut h = h?;
    let t = median_time(seconds, || h.round());
    h.finish();
    Ok(transport::PER_ROUND as f64 / t)
}

/// A Policy server as `sweep serve` runs it (2 workers, the spinning
/// core), on a free loopback port.
pub fn policy_server() -> anyhow::Result<(tokio::runtime::Runtime, String)> {
    policy_server_for(shared::model::ObsLayout::paper(View::Egocentric))
}

/// The same, serving an untrained network of `layout`.
pub fn policy_server_for(
    layout: shared::model::ObsLayout,
) -> anyhow::Result<(tokio::runtime::Runtime, String)> {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    let served = Served {
        net: PaperMlp::init_for(&layout, 1).into(),
        layout,
        version: 1,
        source: "bench-suite".into(),
    };
    let (keep, served) = tokio::sync::watch::channel(Arc::new(served));
    let (stop, stopping) = tokio::sync::watch::channel(false);
    let listener = rt.block_on(tokio::net::TcpListener::bind("127.0.0.1:0"))?;
    let addr = listener.local_addr()?.to_string();
    let spinner = Spinner::start(Duration::from_millis(2))?;
    rt.spawn(async move {
        let _keep = (keep, stop);
        let policy = PolicyService::new(served, Limits::default(), stopping).with_spinner(spinner);
        let _ = crate::serve::server::builder()
            .add_service(policy.server())
            .serve_with_incoming(crate::serve::server::incoming(listener))
            .await;
    });
    Ok((rt, addr))
}

fn load(
    addr: &str,
    seconds: f64,
    rpc: crate::load::Rpc,
    clients: usize,
) -> anyhow::Result<crate::load::LoadReport> {
    let args = crate::load::LoadArgs {
        server: addr.into(),
        rpc,
        clients,
        connections: None,
        packed: true,
        batch: 4096,
        seconds,
        threads: Some(1),
        seed: 0,
        spin: false,
        json: false,
        credentials: Default::default(),
    };
    let r = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?
        .block_on(crate::load::measure(&args))?;
    // A figure from no calls, or from failing ones, is no figure.
    r.check(&format!("{rpc:?} at the suite's own server {addr}"))?;
    Ok(r)
}

/// Measures every figure.
pub fn measure(seconds: f64) -> anyhow::Result<Vec<Figure>> {
    let mut out = Vec::new();
    // SIGINT or SIGTERM ends the suite after the figure in progress, whose
    // harness then removes what it made (shared-memory files among them).
    let stop = crate::signals::stop_flag();
    let mut add = |name, value, unit, target, how| -> anyhow::Result<()> {
        actor::say!("{name}: {value:.3} {unit}");
        out.push(Figure {
            name,
            value,
            unit,
            target,
            how,
        });
        if stop.load(std::sync::atomic::Ordering::SeqCst) {
            return Err(crate::signals::Stopped(
                "bench-suite was stopped before its last figure; no results were written",
            )
            .into());
        }
        Ok(())
    };
    add(
        "simulator",
        env_steps_per_s(seconds) / 1e6,
        "M steps/s",
        ">= 20",
        "one core, random actions, egocentric observation every step",
    )?;
    add(
        "DQN update, batch 64",
        update_us(seconds),
        "µs",
        "<= 80",
        "Huber, backward, Adam; one core",
    )?;
    add(
        "inference, batch 1024",
        inference_us(seconds, 1024),
        "µs per observation",
        "<= 0.25",
        "PaperMlp::q_batch",
    )?;
    add(
        "inference, batch 1",
        inference_us(seconds, 1),
        "µs",
        "<= 3",
        "PaperMlp::q_batch",
    )?;
    add(
        "transport, shared memory",
        transport_per_s(seconds, transport::shm_one_actor())? / 1e6,
        "M transitions/s",
        ">= 10",
        "one actor thread into the replay buffer",
    )?;
    add(
        "transport, gRPC",
        transport_per_s(seconds, transport::grpc_one_actor())? / 1e6,
        "M transitions/s",
        ">= 2",
        "one actor thread, client stream, into the replay buffer",
    )?;
    let (rt, addr) = policy_server()?;
    let one = load(&addr, seconds, crate::load::Rpc::Act, 1)?;
    add(
        "Act p50, one client",
        one.p50_us,
        "µs",
        "<= 50",
        "loopback gRPC, in-process server and client",
    )?;
    add(
        "Act p99, one client",
        one.p99_us,
        "µs",
        "<= 250",
        "loopback gRPC, in-process server and client",
    )?;
    let many = load(&addr, seconds, crate::load::Rpc::Act, 16)?;
    add(
        "Act, 16 clients",
        many.requests_per_s,
        "calls/s",
        ">= 30000",
        "16 connections, one client thread",
    )?;
    let batch = load(&addr, seconds, crate::load::Rpc::ActBatch, 1)?;
    add(
        "ActBatch, packed",
        batch.observations_per_s / 1e6,
        "M observations/s",
        ">= 2",
        "4096 observations a call, one client",
    )?;
    drop(rt);
    Ok(out)
}

fn markdown(figures: &[Figure]) -> String {
    let mut s = String::from("| figure | measured | target | how |\n|---|---|---|---|\n");
    for f in figures {
        let digits = match f.value.abs() {
            v if v >= 100.0 => 0,
            v if v >= 1.0 => 2,
            _ => 3,
        };
        s.push_str(&format!(
            "| {} | {:.digits$} {} | {} | {} |\n",
            f.name, f.value, f.unit, f.target, f.how
        ));
    }
    s
}

/// `sweep bench-suite`.
pub fn run(args: &SuiteArgs) -> anyhow::Result<()> {
    // Each figure runs this long; an hour is more than any needs.
    if !(args.seconds > 0.0 && args.seconds <= 3600.0) {
        return Err(crate::config::ConfigError::Value(
            "--seconds: a positive number of at most 3600".into(),
        )
        .into());
    }
    // Before the measurements: a bad --out must not cost them.
    if let Some(dir) = &args.out {
        use anyhow::Context;
        std::fs::create_dir_all(dir)
            .with_context(|| format!("--out {}: cannot create the directory", dir.display()))?;
    }
    let figures = measure(args.seconds)?;
    let md = markdown(&figures);
    // The files first: a stdout that fails must not cost the measurements.
    if let Some(dir) = &args.out {
        let json = serde_json::json!({
            "cpu": crate::campaign::cpu_model(),
            "cores": std::thread::available_parallelism().map_or(1, |n| n.get()),
            // What the figures stand on: each one's measuring window.
            "seconds": args.seconds,
            "figures": figures,
        });
        crate::atomic::write_atomic(
            &dir.join("perf.json"),
            serde_json::to_string_pretty(&json)?.as_bytes(),
        )?;
        crate::atomic::write_atomic(&dir.join("perf.md"), md.as_bytes())?;
    }
    crate::stdout::write(&md)
}
