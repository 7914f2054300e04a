//! `sweep status ADDR`: a learner's counters, per actor and transport, live.

use clap::Args;
use proto::v1;
use proto::v1::learner_client::LearnerClient;
use std::time::Duration;

#[derive(Debug, Clone, Args)]
pub struct StatusArgs {
    /// The learner's gRPC address.
    #[arg(default_value = "http://127.0.0.1:50051")]
    pub learner: String,
    /// Print once and exit (default: refresh every --every seconds).
    #[arg(long)]
    pub once: bool,
    /// Seconds between refreshes.
    #[arg(long, default_value_t = 1.0)]
    pub every: f64,
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
    #[command(flatten)]
    pub credentials: actor::credentials::ClientArgs,
}

fn table(s: &v1::StatsResponse) -> String {
    let mut out = format!(
        "run {}: episode {}/{}, {} updates, {} env steps, ε {:.3}, replay {}\n",
        s.run_id, s.episodes, s.target_episodes, s.updates, s.env_steps, s.epsilon, s.replay_len
    );
    out.push_str(&format!(
        "{:>5}  {:<16} {:<5} {:>4} {:>12} {:>12} {:>10} {:>9} {:>9}  {}\n",
        "actor",
        "name",
        "via",
        "up",
        "received",
        "inserted",
        "dropped",
        "stale",
        "stale max",
        "episodes"
    ));
    for a in &s.actors {
        let dropped: u64 = a.dropped.values().sum();
        out.push_str(&format!(
            "{:>5}  {:<16} {:<5} {:>4} {:>12} {:>12} {:>10} {:>9.1} {:>9}  {}\n",
            a.actor_id,
            a.name,
            a.transport,
            if a.connected { "yes" } else { "no" },
            a.received,
            a.inserted,
            dropped,
            a.staleness_mean,
            a.staleness_max,
            a.episodes
        ));
        for (why, n) in &a.dropped {
            out.push_str(&format!("{:>7}dropped {n} ({why})\n", ""));
        }
    }
    out
}

pub fn run(args: &StatusArgs) -> anyhow::Result<()> {
    args.credentials.apply()?;
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    rt.block_on(async {
        let channel = actor::link::endpoint(&args.learner)?
            .connect()
            .await
            .map_err(|e| anyhow::anyhow!("cannot reach the learner at {}: {e}", args.learner))?;
        let mut client = LearnerClient::new(channel);
        loop {
            let s = client
                .stats(actor::credentials::request(v1::StatsRequest {}))
                .await
                .map_err(|s| anyhow::anyhow!("Stats: {:?}: {}", s.code(), s.message()))?
                .into_inner();
            if args.json {
                println!("{}", crate::serve::hub::accounting_json(&s));
            } else {
                print!("{}", table(&s));
            }
            if args.once {
                return Ok(());
            }
            tokio::time::sleep(Duration::from_secs_f64(args.every.max(0.05))).await;
            if !args.json {
                println!();
            }
        }
    })
}
