//! `sweep load-test`: drives a Policy server with concurrent clients and
//! reports throughput and latency percentiles.

use crate::histogram::Histogram;
use anyhow::Context;
use clap::{Args, ValueEnum};
use proto::v1;
use proto::v1::policy_client::PolicyClient;
use serde::Serialize;
use shared::SweepRng;
use shared::env::WINDOW_CELLS;
use std::time::{Duration, Instant};
use tonic::transport::{Channel, Endpoint};

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Rpc {
    /// One observation a call.
    Act,
    /// `--batch` observations a call.
    ActBatch,
}

#[derive(Debug, Clone, Args)]
pub struct LoadArgs {
    /// The server: host:port or http://host:port.
    pub server: String,
    /// Which call to make.
    #[arg(long, value_enum, default_value = "act")]
    pub rpc: Rpc,
    /// Clients calling at once, each waiting for its answer before the next call.
    #[arg(long, default_value_t = 16)]
    pub clients: usize,
    /// HTTP/2 connections the clients share [default: one per client].
    #[arg(long)]
    pub connections: Option<usize>,
    /// ActBatch with the packed form of the observations.
    #[arg(long)]
    pub packed: bool,
    /// Observations per ActBatch call.
    #[arg(long, default_value_t = 1024)]
    pub batch: usize,
    /// Seconds to measure, after a one-second warm-up.
    #[arg(long, default_value_t = 5.0)]
    pub seconds: f64,
    /// Threads for the clients [default: the machine's cores].
    #[arg(long)]
    pub threads: Option<usize>,
    /// Seed of the observations sent.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Keep a core of the client awake during the test (as `sweep serve
    /// --spin-ms` does), to see the call's cost without the wake-up of an
    /// idle CPU.
    #[arg(long)]
    pub spin: bool,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    pub json: bool,
    #[command(flatten)]
    pub credentials: actor::credentials::ClientArgs,
}

/// What a load test measured.
#[derive(Debug, Clone, Serialize)]
pub struct LoadReport {
    pub rpc: &'static str,
    pub clients: usize,
    pub connections: usize,
    pub batch: usize,
    pub seconds: f64,
    pub requests: u64,
    pub errors: u64,
    /// The status code and message of a call that failed after the warm-up
    /// (the first of the lowest-numbered client with one).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub first_error: Option<String>,
    pub requests_per_s: f64,
    pub observations_per_s: f64,
    pub p50_us: f64,
    pub p90_us: f64,
    pub p99_us: f64,
    pub p999_us: f64,
    pub max_us: f64,
}

/// Random observations of the paper's shape, as clients send them.
pub fn observations(seed: u64, n: usize) -> Vec<v1::Observation> {
    let mut rng = SweepRng::new(seed);
    (0..n)
        .map(|_| v1::Observation {
            cells: (0..WINDOW_CELLS).map(|_| rng.index(4) as i32 - 1).collect(),
            time: rng.unit_f64() as f32,
        })
        .collect()
}

/// The packed form of `obs`, as a client builds it for every call.
pub fn pack(obs: &[v1::Observation]) -> v1::PackedObservations {
    v1::PackedObservations {
        cells: obs
            .iter()
            .flat_map(|o| o.cells.iter().map(|&c| c as i8 as u8))
            .collect::<Vec<u8>>()
            .into(),
        times: obs.iter().map(|o| o.time).collect(),
    }
}

fn endpoint(server: &str) -> anyhow::Result<Endpoint> {
    Ok(actor::link::endpoint(server)?.connect_timeout(Duration::from_secs(5)))
}

/// One client's loop: calls until `until`, recording latencies after `from`.
async fn client(
    mut c: PolicyClient<Channel>,
    rpc: Rpc,
    packed: bool,
    obs: Vec<v1::Observation>,
    from: Instant,
    until: Instant,
) -> Calls {
    let mut calls = Calls {
        latencies: Histogram::default(),
        errors: 0,
        first_error: None,
    };
    let mut i = 0;
    loop {
        let t0 = Instant::now();
        if t0 >= until {
            return calls;
        }
        let failed = match rpc {
            Rpc::Act => {
                i = (i + 1) % obs.len();
                let r = v1::ActRequest {
                    observation: Some(obs[i].clone()),
                };
                c.act(actor::credentials::request(r)).await.err()
            }
            Rpc::ActBatch if packed => {
                let r = v1::ActBatchRequest {
                    observations: Vec::new(),
                    packed: Some(pack(&obs)),
                };
                c.act_batch(actor::credentials::request(r)).await.err()
            }
            Rpc::ActBatch => {
                let r = v1::ActBatchRequest {
                    observations: obs.clone(),
                    packed: None,
                };
                c.act_batch(actor::credentials::request(r)).await.err()
            }
        };
        match failed {
            None if t0 >= from => calls
                .latencies
                .record(t0.elapsed().as_nanos().min(u128::from(u64::MAX)) as u64),
            None => {}
            Some(status) => {
                // As the latencies: the warm-up does not count.
                if t0 >= from {
                    calls.errors += 1;
                    calls.first_error.get_or_insert_with(|| {
                        format!("{:?}: {}", status.code(), status.message())
                    });
                }
                // A server that is gone fails at once: no spinning on it.
                tokio::time::sleep(Duration::from_millis(10)).await;
            }
        }
    }
}

/// What one client's calls came to.
struct Calls {
    /// Of the calls that succeeded, in nanoseconds (64 bits: a call over
    /// 4.3 s is not 4.3 s), in a histogram: a day's calls would not fit.
    latencies: Histogram,
    errors: u64,
    /// The status of the client's first call that failed after the warm-up.
    first_error: Option<String>,
}

/// Longest `--seconds` taken: a day.
const MAX_SECONDS: f64 = 86_400.0;
/// Observations all clients hold together (about 1.4 GB).
const MAX_OBSERVATIONS: usize = 1 << 22;

/// The latency at `p`, in µs (NaN with none).
fn percentile(h: &Histogram, p: f64) -> f64 {
    h.quantile(p).map_or(f64::NAN, |ns| ns / 1e3)
}

impl LoadReport {
    /// Refuses a report that measured nothing sound: calls to `server`
    /// failed, or none finished.
    pub fn check(&self, server: &str) -> anyhow::Result<()> {
        if let Some(e) = &self.first_error {
            anyhow::bail!(
                "{} calls to {server} failed after the warm-up ({} succeeded); one of them: {e}",
                self.errors,
                self.requests
            );
        }
        anyhow::ensure!(
            self.requests > 0,
            "no call finished in {} s against {server}: give a longer --seconds",
            self.seconds
        );
        Ok(())
    }
}

/// Runs the load test.
pub async fn measure(args: &LoadArgs) -> anyhow::Result<LoadReport> {
    // Bad arguments: EX_USAGE, as clap's own.
    let usage = |m: String| anyhow::Error::new(crate::config::ConfigError::Value(m));
    if args.clients == 0 {
        return Err(usage("--clients: at least 1".into()));
    }
    if args.batch == 0 {
        return Err(usage("--batch: at least 1".into()));
    }
    if args.connections == Some(0) {
        return Err(usage("--connections: at least 1".into()));
    }
    if args.connections.is_some_and(|c| c > args.clients) {
        return Err(usage(format!(
            "--connections: at most --clients ({}); a connection with no client is idle",
            args.clients
        )));
    }
    // Every client builds its observations before the first call.
    if args.batch > crate::serve::policy::MAX_BATCH {
        return Err(usage(format!(
            "--batch: at most {} (what a server takes)",
            crate::serve::policy::MAX_BATCH
        )));
    }
    if args.clients.saturating_mul(args.batch) > MAX_OBSERVATIONS {
        return Err(usage(format!(
            "--clients x --batch: at most {MAX_OBSERVATIONS} observations held at once, not {} x {}",
            args.clients, args.batch
        )));
    }
    if !(args.seconds > 0.0 && args.seconds <= MAX_SECONDS) {
        return Err(usage(format!(
            "--seconds: a positive number of at most {MAX_SECONDS}"
        )));
    }
    let connections = args.connections.unwrap_or(args.clients);
    let ep = endpoint(&args.server)?;
    let mut channels = Vec::new();
    for _ in 0..connections {
        channels.push(
            ep.connect()
                .await
                .with_context(|| format!("cannot connect to {}", args.server))?,
        );
    }
    let per_call = match args.rpc {
        Rpc::Act => 256,
        Rpc::ActBatch => args.batch,
    };
    let spinner = if args.spin {
        let s = crate::serve::spin::Spinner::start(Duration::from_secs(3600))?;
        s.poke();
        Some(s)
    } else {
        None
    };
    let from = Instant::now() + Duration::from_secs(1);
    let until = from + Duration::from_secs_f64(args.seconds);
    let tasks: Vec<_> = (0..args.clients)
        .map(|k| {
            let c = PolicyClient::new(channels[k % connections].clone())
                .max_decoding_message_size(64 << 20)
                .max_encoding_message_size(64 << 20);
            let obs = observations(args.seed.wrapping_add(k as u64), per_call);
            tokio::spawn(client(c, args.rpc, args.packed, obs, from, until))
        })
        .collect();
    let mut all = Histogram::default();
    let (mut errors, mut first_error) = (0, None);
    for t in tasks {
        let calls = t.await?;
        all.merge(&calls.latencies);
        errors += calls.errors;
        first_error = first_error.or(calls.first_error);
    }
    drop(spinner);
    let requests = all.len();
    let obs_per_call = match args.rpc {
        Rpc::Act => 1,
        Rpc::ActBatch => args.batch,
    };
    Ok(LoadReport {
        rpc: match args.rpc {
            Rpc::Act => "act",
            Rpc::ActBatch => "act-batch",
        },
        clients: args.clients,
        connections,
        batch: obs_per_call,
        seconds: args.seconds,
        requests,
        errors,
        first_error,
        requests_per_s: requests as f64 / args.seconds,
        observations_per_s: (requests * obs_per_call as u64) as f64 / args.seconds,
        p50_us: percentile(&all, 0.5),
        p90_us: percentile(&all, 0.9),
        p99_us: percentile(&all, 0.99),
        p999_us: percentile(&all, 0.999),
        max_us: if all.is_empty() {
            f64::NAN
        } else {
            all.max() as f64 / 1e3
        },
    })
}

/// `sweep load-test`.
pub fn run(args: &LoadArgs) -> anyhow::Result<()> {
    if args.threads == Some(0) {
        return Err(crate::config::ConfigError::Value("--threads: at least 1".into()).into());
    }
    args.credentials.apply()?;
    let threads = args
        .threads
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    // One thread: no hand-offs between threads on the way to the socket.
    let rt = if threads <= 1 {
        tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()?
    } else {
        tokio::runtime::Builder::new_multi_thread()
            .worker_threads(threads)
            .enable_all()
            .build()?
    };
    let r = rt.block_on(measure(args))?;
    if args.json {
        crate::stdout::line(&serde_json::to_string(&r)?)?;
    } else {
        crate::stdout::line(&format!(
            "{} x {} clients on {} connections, {} s: {} calls, {} errors",
            r.rpc, r.clients, r.connections, r.seconds, r.requests, r.errors
        ))?;
    }
    // With no call that succeeded there is no throughput or latency to show
    // (NaN), only the error below.
    if !args.json && r.requests > 0 {
        crate::stdout::write(&format!(
            "throughput  {:.0} calls/s, {:.0} observations/s\n\
             latency µs  p50 {:.1}  p90 {:.1}  p99 {:.1}  p99.9 {:.1}  max {:.1}\n",
            r.requests_per_s,
            r.observations_per_s,
            r.p50_us,
            r.p90_us,
            r.p99_us,
            r.p999_us,
            r.max_us
        ))?;
    }
    r.check(&args.server)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_are_in_microseconds() {
        let mut h = Histogram::default();
        for v in [100, 110, 120] {
            h.record(v * 1000);
        }
        let p50 = percentile(&h, 0.5);
        assert!((p50 - 110.0).abs() < 0.5, "{p50}");
        assert!(percentile(&Histogram::default(), 0.5).is_nan());
    }

    #[test]
    fn observations_are_valid_and_seeded() {
        let a = observations(3, 50);
        assert_eq!(a, observations(3, 50));
        for o in &a {
            let mut x = [0f32; 82];
            crate::serve::observation::fill(Some(o), || "o", &mut x).unwrap();
        }
    }
}
