//! `sweep status ADDR`: a learner's counters, per actor and transport, live.

use anyhow::Context;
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
        if a.lost_batches > 0 {
            out.push_str(&format!(
                "{:>7}lost {} batches (sequence numbers that never arrived)\n",
                "", a.lost_batches
            ));
        }
    }
    if s.unlisted_idle > 0 {
        out.push_str(&format!(
            "and {} more registered actors that have sent nothing yet\n",
            s.unlisted_idle
        ));
    }
    out
}

/// The accounting line `metrics.jsonl` keeps (`"kind":"actors"`), with the
/// run's header: what the table shows.
fn json(s: &v1::StatsResponse) -> serde_json::Value {
    let mut v = crate::serve::hub::accounting_json(s);
    v["run_id"] = s.run_id.clone().into();
    v["target_episodes"] = s.target_episodes.into();
    v["env_steps"] = s.env_steps.into();
    v["epsilon"] = s.epsilon.into();
    v["replay_len"] = s.replay_len.into();
    v
}

pub fn run(args: &StatusArgs) -> anyhow::Result<()> {
    args.credentials.apply()?;
    if !(0.05..=3600.0).contains(&args.every) {
        return Err(crate::config::ConfigError::Value(
            "--every: seconds between 0.05 and 3600".into(),
        )
        .into());
    }
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    rt.block_on(async {
        let channel = actor::link::endpoint(&args.learner)
            .map_err(|e| crate::config::ConfigError::Value(format!("{}: {e}", args.learner)))?
            .connect()
            .await
            .with_context(|| format!("cannot reach the learner at {}", args.learner))?;
        // A long run's accounts (every registration it had) outgrow tonic's
        // 4 MiB default; the learner sends up to its own limit.
        let mut client =
            LearnerClient::new(channel).max_decoding_message_size(crate::serve::grpc::MAX_MESSAGE);
        loop {
            let s = client
                .stats(actor::credentials::request(v1::StatsRequest {}))
                .await
                .map_err(|s| {
                    anyhow::anyhow!(
                        "{}: Stats: {:?}: {}",
                        args.learner,
                        s.code(),
                        actor::link::refusal(&args.learner, &s)
                    )
                })?
                .into_inner();
            if args.json {
                crate::stdout::line(&json(&s).to_string())?;
            } else {
                crate::stdout::write(&table(&s))?;
            }
            if args.once {
                return Ok(());
            }
            tokio::time::sleep(Duration::from_secs_f64(args.every)).await;
            if !args.json {
                crate::stdout::write("\n")?;
            }
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_table_and_the_json_show_the_same_counters() {
        let s = v1::StatsResponse {
            run_id: "paper-1".into(),
            episodes: 3,
            target_episodes: 50,
            env_steps: 5400,
            replay_len: 5400,
            actors: vec![v1::ActorStats {
                actor_id: 1,
                lost_batches: 2,
                ..Default::default()
            }],
            ..Default::default()
        };
        let t = table(&s);
        assert!(
            t.starts_with("run paper-1: episode 3/50, 0 updates, 5400 env steps"),
            "{t}"
        );
        assert!(t.contains("lost 2 batches"), "{t}");
        let j = json(&s);
        for (k, v) in [
            ("target_episodes", 50),
            ("env_steps", 5400),
            ("replay_len", 5400),
        ] {
            assert_eq!(j[k], v, "{k}");
        }
        assert_eq!(
            (
                j["run_id"].as_str(),
                j["actors"][0]["lost_batches"].as_u64()
            ),
            (Some("paper-1"), Some(2))
        );
    }
}
