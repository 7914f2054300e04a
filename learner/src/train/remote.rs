//! Training with actor processes: the learner serves gRPC (and shared memory),
//! starts and supervises its actors, and feeds their transitions to the loop.

use super::Transport;
use super::{Loop, Run, stop_wanted};
use crate::serve::grpc;
use crate::serve::hub::{DropReason, Hub, Ingress, Progress, Published, RunInfo, ShmNames};
use crate::supervise::{ActorCommand, Supervisor};
use anyhow::Context;
use shared::model::encode;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// Where the learner listens and how many actors it starts.
#[derive(Debug)]
pub struct Remote {
    pub listen: String,
    /// `listen`, already bound (a fresh run binds before it makes the run);
    /// taken by the server, so that the port closes with it.
    pub bound: Option<std::net::TcpListener>,
    pub spawn: usize,
    pub security: crate::serve::security::Security,
}

impl Remote {
    /// The listener on `listen`: the one bound before the run was made, or
    /// a new one.
    fn listener(
        &mut self,
        rt: &tokio::runtime::Runtime,
    ) -> anyhow::Result<tokio::net::TcpListener> {
        let cannot = || format!("cannot listen on {}", self.listen);
        match self.bound.take() {
            Some(l) => {
                l.set_nonblocking(true).with_context(cannot)?;
                let _runtime = rt.enter();
                tokio::net::TcpListener::from_std(l).with_context(cannot)
            }
            None => rt
                .block_on(tokio::net::TcpListener::bind(&self.listen))
                .with_context(cannot),
        }
    }
}

/// How often metrics.jsonl gets the actors' accounts while a run goes on
/// (and once at its end).
const ACCOUNTING_EVERY: Duration = Duration::from_secs(10);
/// Transitions per gRPC message: large enough to amortise the per-message
/// cost, small enough to keep the actors' policy fresh.
const GRPC_BATCH: u32 = 256;

/// How long actors get to finish after the run is over.
const DRAIN: Duration = Duration::from_secs(10);

/// Actors not stopped this long after a stop are waited for with the
/// state saved.
const SLOW_TO_STOP: Duration = Duration::from_secs(1);

/// What the learner publishes now; the weights are encoded again only when
/// their version moved on (ε changes every episode, the weights less often).
fn published(run: &Run, last: Option<&Published>) -> Published {
    let weights = match last {
        Some(p) if p.version == run.published_version => p.weights.clone(),
        _ => encode(&run.published, run.layout, run.published_version).into(),
    };
    Published {
        version: run.published_version,
        epsilon: run.config.epsilon.epsilon(run.counters.episodes),
        weights,
        run_over: false,
    }
}

/// Runs the loop on transitions from actor processes; returns whether it stopped early.
pub(super) fn with_actor_processes(
    run: &mut Run,
    lp: &mut Loop,
    stop: &AtomicBool,
    stop_after: Option<u64>,
    remote: &mut Remote,
) -> anyhow::Result<bool> {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .thread_name("learner-io")
        .enable_all()
        .build()?;
    let listener = remote.listener(&rt)?;
    let addr = listener.local_addr()?;
    let run_id = run.run_id();
    let shm = (run.config.transport == Transport::Shm).then(|| ShmNames {
        prefix: actor::shm::prefix_for(&run_id),
        root: actor::shm::root_for(&run_id),
    });
    let info = RunInfo {
        run_id: run_id.clone(),
        // Actor ids start at 1 in every learner process: a resumed run must
        // not hand its actors the rooms and exploration of its start again.
        seed: match run.counters.episodes {
            0 => run.config.seed,
            done => shared::rng::derive_seed(run.config.seed, &[0x7265_7375, done]),
        },
        layout: run.config.layout(),
        step_penalty: run.config.step_penalty,
        hint_bonus: run.config.hint_bonus,
        n_steps: run.config.n_steps as u32,
        gamma: run.config.dqn.gamma,
        actor_priorities: run.config.actor_priorities(),
        envs: run.config.envs as u32,
        max_steps: run.config.max_steps,
        grpc_batch: GRPC_BATCH,
        shm: shm.clone(),
    };
    let (hub, mut ingress) = Hub::new(info, published(run, None));
    // Before it serves, so that `sweep status` shows the target from the
    // first answer on.
    hub.set_progress(progress(run));
    // Shared memory first: an actor may register the moment gRPC serves.
    let shm_ingest = match &shm {
        Some(names) => Some(crate::serve::shm::ShmIngest::start(
            hub.clone(),
            names,
            remote.spawn.max(8),
        )?),
        None => None,
    };
    let (quit_tx, quit_rx) = tokio::sync::watch::channel(false);
    let quit = move || {
        let mut rx = quit_rx.clone();
        async move {
            let _ = rx.wait_for(|q| *q).await;
        }
    };
    let mut servers = vec![rt.spawn(grpc::serve(
        hub.clone(),
        listener,
        quit(),
        remote.security.clone(),
    ))];
    tracing::info!(%addr, run = %run_id, "learner listening");
    actor::say!("learner listening on {addr} (run {run_id})");
    // The actors it starts itself reach it over loopback: in the clear (but
    // with the token) on a port of their own when the public one is TLS.
    let local = if remote.security.tls.is_some() && remote.spawn > 0 {
        let l = rt.block_on(tokio::net::TcpListener::bind("127.0.0.1:0"))?;
        let a = l.local_addr()?;
        let plain = crate::serve::security::Security {
            tls: None,
            token: remote.security.token.clone(),
        };
        servers.push(rt.spawn(grpc::serve(hub.clone(), l, quit(), plain)));
        a
    } else {
        addr
    };
    hub.supervises((0..remote.spawn).map(crate::supervise::actor_name));
    let mut supervisor = if remote.spawn > 0 {
        Some(Supervisor::start(
            ActorCommand {
                learner: format!("http://{local}"),
                transport: run.config.transport.name(),
                run_id: run_id.clone(),
                token: remote.security.token.clone(),
            },
            remote.spawn,
        )?)
    } else {
        None
    };
    let mut last_accounting = Instant::now();
    let mut last_progress = Instant::now();
    let mut stopped = false;
    let mut outcome: anyhow::Result<()> = (|| {
        while run.counters.episodes < run.config.episodes {
            if stop_wanted(run, stop, stop_after) {
                stopped = true;
                break;
            }
            if let Some(s) = supervisor.as_mut() {
                s.check()
                    .map_err(|e| super::ActorsFailed(format!("{e:#}")))?;
            }
            // Most batches are already waiting; block (with a timeout, to
            // notice signals and dead actors) only when none is.
            let batch = match ingress.try_recv() {
                Ok(b) => b,
                Err(_) => {
                    let next = rt.block_on(async {
                        tokio::time::timeout(Duration::from_millis(200), ingress.recv()).await
                    });
                    let Ok(Some(b)) = next else { continue };
                    b
                }
            };
            take(run, lp, &hub, batch)?;
            let last = hub.weights.borrow().clone();
            let eps = run.config.epsilon.epsilon(run.counters.episodes);
            if last.version != run.published_version || (eps - last.epsilon).abs() > 1e-4 {
                hub.publish(published(run, Some(&last)));
            }
            // `sweep status` reads the progress live, next to the actors'
            // counters; metrics.jsonl gets the accounting less often (a line
            // holds every account the run has had: hundreds of bytes each).
            if last_progress.elapsed() > Duration::from_millis(100) {
                hub.set_progress(progress(run));
                last_progress = Instant::now();
            }
            if last_accounting.elapsed() > ACCOUNTING_EVERY {
                write_accounting(run, &hub)?;
                last_accounting = Instant::now();
            }
        }
        Ok(())
    })();
    // Tell the actors (they stop at once), then count what is still coming.
    // A run that failed (a full disk) is not over: it can be resumed.
    hub.ending();
    if !stopped && outcome.is_ok() {
        let last = hub.weights.borrow().clone();
        hub.publish(Published {
            run_over: true,
            ..published(run, Some(&last))
        });
    } else {
        if let Some(s) = supervisor.as_mut() {
            s.ask_to_stop();
        }
        // Actors from elsewhere are not told that the run is over: they wait
        // to rejoin it when it resumes (after a failure, once it is fixed).
        // Their streams end with the servers, now, or they would hold the
        // servers' shutdown open.
        let _ = quit_tx.send(true);
    }
    hub.set_progress(progress(run));
    let waiting = Instant::now();
    let deadline = waiting + DRAIN;
    let mut saved_early = false;
    loop {
        // Our own actors are done when their processes are (one killed
        // mid-run never said goodbye); actors from elsewhere when they
        // have all disconnected: beside our own, when their gRPC streams
        // have ended, or the servers' shutdown would cut them off before
        // they read that the run is over, and they would wait to rejoin it.
        let done = match supervisor.as_mut() {
            Some(s) => s.running() == 0 && hub.open_streams() == 0,
            None => hub.connected() == 0,
        };
        if done || Instant::now() >= deadline {
            break;
        }
        // Actors slow to stop (one that hangs is killed only after the
        // drain and a grace) would hold the save back, and a second signal
        // meanwhile quits without one: saved now, once the second within
        // which a repeated signal counts as the same one is over. (The
        // caller saves it again, with what the stop adds to the metrics.)
        if stopped && outcome.is_ok() && !saved_early && waiting.elapsed() >= SLOW_TO_STOP {
            saved_early = true;
            outcome = run.save_state();
            if outcome.is_ok() {
                let quits = if stop.load(Ordering::SeqCst) {
                    ": a second signal quits now"
                } else {
                    ""
                };
                actor::say!("waiting for the actors to stop (the state is saved{quits})");
            }
        }
        let next = rt.block_on(async {
            tokio::time::timeout(Duration::from_millis(50), ingress.recv()).await
        });
        if let Ok(Some(b)) = next {
            hub.dropped(b.actor_id, DropReason::RunOver, b.transitions.len() as u64);
        }
    }
    // From here on every step runs whatever failed before (a full disk
    // must not leave shared memory or servers behind); the first error is
    // the one reported.
    let mut logged: anyhow::Result<()> = Ok(());
    if let Some(mut s) = supervisor.take() {
        s.stop(Duration::from_secs(5));
        for session in s.sessions() {
            if logged.is_ok() {
                logged = run.log(&session);
            }
        }
    }
    // Whatever is left in the queue now will never be trained on. Closed
    // first: the shm thread may be blocked on a full queue, and would never
    // see its stop flag.
    ingress.close();
    if let Some(shm) = shm_ingest {
        shm.stop();
    }
    while let Ok(b) = ingress.try_recv() {
        hub.dropped(b.actor_id, DropReason::RunOver, b.transitions.len() as u64);
    }
    let _ = quit_tx.send(true);
    for server in servers {
        let _ = rt.block_on(server);
    }
    // Only now: a stream handler may still have held a batch it had counted
    // as received, and counts it as dropped when the closed queue refuses it.
    if logged.is_ok() {
        logged = write_accounting(run, &hub);
    }
    ended(outcome.map(|()| stopped), logged)
}

/// How the run ended, given how its loop ended and whether its last metrics
/// were written.
fn ended(outcome: anyhow::Result<bool>, logged: anyhow::Result<()>) -> anyhow::Result<bool> {
    match (outcome, logged) {
        // Not reported as the actors' failure: the caller would save a
        // state after a metrics line that was cut short.
        (Err(e), Err(w)) if e.downcast_ref::<super::ActorsFailed>().is_some() => {
            Err(w.context(format!("after the actors failed ({e:#})")))
        }
        (outcome, logged) => outcome.and_then(|stopped| logged.map(|()| stopped)),
    }
}

/// Inserts one batch (the loop stops taking batches once the run is over).
fn take(run: &mut Run, lp: &mut Loop, hub: &Hub, b: Ingress) -> anyhow::Result<()> {
    let n = b.transitions.len() as u64;
    hub.inserted(
        b.actor_id,
        n,
        b.episodes.len() as u64,
        b.weights_version,
        run.dqn.updates(),
    );
    lp.ingest(run, &b.transitions)?;
    lp.finish(run, &b.episodes)
}

fn progress(run: &Run) -> Progress {
    Progress {
        episodes: run.counters.episodes,
        target_episodes: run.config.episodes,
        updates: run.dqn.updates(),
        env_steps: run.counters.env_steps,
        epsilon: run.config.epsilon.epsilon(run.counters.episodes),
        replay_len: run.replay.len() as u64,
    }
}

fn write_accounting(run: &mut Run, hub: &Hub) -> anyhow::Result<()> {
    hub.tidy();
    let line = crate::serve::hub::accounting_json(&hub.stats());
    run.log(&line)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn failed() -> anyhow::Result<bool> {
        Err(super::super::ActorsFailed("actor 1 exited with 3".into()).into())
    }

    #[test]
    fn actors_that_failed_where_the_metrics_could_not_be_written_are_not_their_failure() {
        // The caller saves a state after the actors' failure: not over a
        // metrics file cut short.
        let e = ended(
            failed(),
            Err(anyhow::anyhow!("metrics.jsonl: No space left")),
        )
        .unwrap_err();
        assert!(
            e.downcast_ref::<super::super::ActorsFailed>().is_none(),
            "{e:#}"
        );
        assert_eq!(
            format!("{e:#}"),
            "after the actors failed (actor 1 exited with 3): metrics.jsonl: No space left"
        );
        let e = ended(failed(), Ok(())).unwrap_err();
        assert!(e.downcast_ref::<super::super::ActorsFailed>().is_some());
        // The loop's own failure is said over the metrics'.
        let e = ended(
            Err(anyhow::anyhow!("diverged")),
            Err(anyhow::anyhow!("full")),
        )
        .unwrap_err();
        assert_eq!(e.to_string(), "diverged");
        assert!(ended(Ok(true), Err(anyhow::anyhow!("full"))).is_err());
        assert!(ended(Ok(true), Ok(())).unwrap());
    }
}
