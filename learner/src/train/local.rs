//! The training loop's state between steps, and the in-process ways to feed
//! it: lock-step on one thread (`--deterministic`), or an actor thread.

use super::*;

/// What the loop keeps between steps: the bar, running averages, the batch.
pub(super) struct Loop {
    troughs: Vec<u64>,
    bar: indicatif::ProgressBar,
    recent: VecDeque<(f64, u32)>,
    batch: Batch,
    /// When the speed window began, with the env steps and updates then: a
    /// resumed window's own counts include updates made before the stop.
    window_start: (Instant, u64, u64),
}

impl Loop {
    pub(super) fn new(run: &Run) -> Loop {
        let bar = progress::bar(run.config.episodes, "train");
        bar.set_position(run.counters.episodes);
        Loop {
            troughs: run.config.epsilon.troughs(),
            bar,
            recent: VecDeque::with_capacity(100),
            batch: Batch::default(),
            window_start: (Instant::now(), run.counters.env_steps, run.dqn.updates()),
        }
    }

    /// Inserts `transitions`, then trains as many samples as the replay
    /// ratio allows, publishing and logging as configured.
    pub(super) fn ingest(
        &mut self,
        run: &mut Run,
        transitions: &[shared::transition::Transition],
    ) -> anyhow::Result<()> {
        // Copied out: `run` is borrowed mutably below to log.
        let c = Knobs {
            learning_starts: run.config.learning_starts,
            samples_per_insert: run.config.samples_per_insert,
            batch_size: run.config.batch_size,
            publish_every: run.config.publish_every,
            log_every: run.config.log_every,
        };
        run.counters.env_steps += transitions.len() as u64;
        for t in transitions {
            if let Some(p) = t.actor_priority() {
                run.window.priority_sum += f64::from(p);
                run.window.prioritized += 1;
            }
            run.replay.push(*t);
        }
        run.window.inserted += transitions.len() as u64;
        if run.replay.len() < c.learning_starts {
            // The first window's speeds start with training, not before it.
            self.window_start = (Instant::now(), run.counters.env_steps, run.dqn.updates());
            return Ok(());
        }
        run.counters.credit += transitions.len() as f64 * c.samples_per_insert;
        while run.counters.credit >= c.batch_size as f64 {
            run.counters.credit -= c.batch_size as f64;
            run.replay
                .sample(c.batch_size, &run.layout, &mut run.sampler, &mut self.batch);
            let s = run.dqn.update(&self.batch);
            if !(s.loss.is_finite() && s.mean_q.is_finite()) {
                return Err(diverged(run, "the loss"));
            }
            run.replay
                .update_priorities(&self.batch.slots, run.dqn.td_errors());
            run.window.loss += f64::from(s.loss);
            run.window.mean_q += f64::from(s.mean_q);
            run.window.updates += 1;
            let updates = run.dqn.updates();
            if updates.is_multiple_of(c.publish_every.max(1)) {
                run.published = run.dqn.params();
                // A ReLU can hide a non-finite weight from the loss.
                if run.published.first_non_finite().is_some() {
                    return Err(diverged(run, "a weight"));
                }
                run.published_version = updates;
            }
            if updates.is_multiple_of(c.log_every.max(1)) {
                let secs = self.window_start.0.elapsed().as_secs_f64().max(1e-9);
                let w = run.window;
                let n = w.updates as f64;
                let mut line = json!({
                    "kind": "train",
                    "updates": updates,
                    "episode": run.counters.episodes,
                    "loss": w.loss / n,
                    "mean_q": w.mean_q / n,
                    "updates_per_s": (updates - self.window_start.2) as f64 / secs,
                    "env_steps_per_s": (run.counters.env_steps - self.window_start.1) as f64 / secs,
                });
                if run.config.prioritized.is_some() {
                    // What share of new transitions came with the actor's
                    // priority, and how large those were.
                    line["actor_prioritized"] =
                        json!(w.prioritized as f64 / w.inserted.max(1) as f64);
                    line["initial_priority_mean"] =
                        json!(w.priority_sum / w.prioritized.max(1) as f64);
                }
                run.log(&line)?;
                run.window = Window::default();
                self.window_start = (Instant::now(), run.counters.env_steps, updates);
            }
        }
        Ok(())
    }

    /// Records finished episodes (up to the run's total), then saves the
    /// state if one of them was due a periodic save: the transitions and
    /// the rollout taken in are the whole message's, so its episodes must
    /// all be counted in that state, or a resume would never report those
    /// after the one that was due.
    pub(super) fn finish(
        &mut self,
        run: &mut Run,
        finished: &[EpisodeReport],
    ) -> anyhow::Result<()> {
        let mut save_due = false;
        for report in finished {
            if run.counters.episodes >= run.config.episodes {
                break;
            }
            save_due |= episode_done(run, report, &self.troughs, &mut self.recent)?;
            self.bar.set_position(run.counters.episodes);
            let x = run.counters.episodes;
            if x.is_multiple_of(10) || x == run.config.episodes {
                let n = self.recent.len().max(1) as f64;
                let cov: f64 = self.recent.iter().map(|r| r.0).sum::<f64>() / n;
                let col: f64 = self.recent.iter().map(|r| f64::from(r.1)).sum::<f64>() / n;
                self.bar.set_message(format!(
                    "train (last {}: coverage {:.1} %, collisions {:.1}, ε {:.3})",
                    self.recent.len(),
                    100.0 * cov,
                    col,
                    run.config.epsilon.epsilon(x)
                ));
            }
        }
        if save_due {
            run.save_state()?;
        }
        Ok(())
    }
}

pub(super) fn stop_wanted(run: &Run, stop: &AtomicBool, stop_after: Option<u64>) -> bool {
    stop.load(Ordering::SeqCst) || stop_after.is_some_and(|s| run.counters.episodes >= s)
}

/// The training loop; returns whether it stopped early.
pub(super) fn train(
    run: &mut Run,
    stop: &AtomicBool,
    stop_after: Option<u64>,
    remote: &mut remote::Remote,
) -> anyhow::Result<bool> {
    let mut lp = Loop::new(run);
    let stopped = if run.config.uses_actor_processes() {
        remote::with_actor_processes(run, &mut lp, stop, stop_after, remote)?
    } else if run.config.deterministic {
        lock_step(run, &mut lp, stop, stop_after)?
    } else {
        with_actor_thread(run, &mut lp, stop, stop_after)?
    };
    if stopped {
        lp.bar.abandon();
    } else {
        lp.bar.finish_and_clear();
    }
    Ok(stopped)
}

/// One thread: step the environments, then train, in turn. Stops only
/// between episodes, where the whole state can be saved.
fn lock_step(
    run: &mut Run,
    lp: &mut Loop,
    stop: &AtomicBool,
    stop_after: Option<u64>,
) -> anyhow::Result<bool> {
    let mut transitions = Vec::with_capacity(run.config.envs);
    let mut finished = Vec::new();
    while run.counters.episodes < run.config.episodes {
        if stop_wanted(run, stop, stop_after) && run.rollout.at_episode_starts() {
            return Ok(true);
        }
        let epsilon = run.config.epsilon.epsilon(run.counters.episodes);
        transitions.clear();
        finished.clear();
        run.rollout.step(
            &run.published,
            run.published_version,
            epsilon,
            &mut transitions,
            &mut finished,
        );
        lp.ingest(run, &transitions)?;
        lp.finish(run, &finished)?;
    }
    Ok(false)
}

/// What the learner publishes to the actor thread.
struct Published {
    net: Arc<Network>,
    version: u64,
    epsilon: f64,
}

/// Environment steps per message from the actor thread.
const STEPS_PER_MESSAGE: usize = 8;

/// The environments step on their own thread, sending transitions over a
/// bounded channel (so a slower learner holds the actor back and the replay
/// ratio stays exact) and reading the latest weights and ε when they change.
fn with_actor_thread(
    run: &mut Run,
    lp: &mut Loop,
    stop: &AtomicBool,
    stop_after: Option<u64>,
) -> anyhow::Result<bool> {
    type Message = (
        Vec<shared::transition::Transition>,
        Vec<EpisodeReport>,
        (Vec<u8>, Vec<u64>),
    );
    let published = Arc::new(std::sync::Mutex::new(Published {
        net: Arc::new(run.published.clone()),
        version: run.published_version,
        epsilon: run.config.epsilon.epsilon(run.counters.episodes),
    }));
    let quit = Arc::new(AtomicBool::new(false));
    let (tx, rx) = std::sync::mpsc::sync_channel::<Message>(4);
    // The rollout moves to the actor thread and comes back when it ends.
    let placeholder = VecRollout::new(RolloutConfig {
        envs: 1,
        ..*run.rollout.config()
    });
    // Until the first message, the state is the rollout's as it leaves.
    run.rollout_away = Some(run.rollout.save());
    let mut rollout = std::mem::replace(&mut run.rollout, placeholder);
    let actor = {
        let (published, quit) = (published.clone(), quit.clone());
        std::thread::Builder::new()
            .name("actor".into())
            .spawn(move || {
                while !quit.load(Ordering::Relaxed) {
                    let (net, version, epsilon) = {
                        let p = published.lock().unwrap_or_else(|e| e.into_inner());
                        (p.net.clone(), p.version, p.epsilon)
                    };
                    let envs = rollout.config().envs;
                    let mut ts = Vec::with_capacity(envs * STEPS_PER_MESSAGE);
                    let mut done = Vec::new();
                    for _ in 0..STEPS_PER_MESSAGE {
                        rollout.step(&net, version, epsilon, &mut ts, &mut done);
                    }
                    if tx.send((ts, done, rollout.save())).is_err() {
                        break;
                    }
                }
                rollout
            })?
    };
    let mut stopped = false;
    let mut outcome = Ok(());
    while run.counters.episodes < run.config.episodes {
        if stop_wanted(run, stop, stop_after) {
            stopped = true;
            break;
        }
        let Ok((ts, done, saved)) = rx.recv() else {
            outcome = Err(ActorsFailed("the actor thread ended unexpectedly".into()).into());
            break;
        };
        run.rollout_away = Some(saved);
        if let Err(e) = lp.ingest(run, &ts).and_then(|()| lp.finish(run, &done)) {
            outcome = Err(e);
            break;
        }
        let mut p = published.lock().unwrap_or_else(|e| e.into_inner());
        if p.version != run.published_version {
            p.net = Arc::new(run.published.clone());
            p.version = run.published_version;
        }
        p.epsilon = run.config.epsilon.epsilon(run.counters.episodes);
    }
    quit.store(true, Ordering::Relaxed);
    drop(rx);
    match actor.join() {
        Ok(r) => run.rollout = r,
        Err(_) => return Err(ActorsFailed("the actor thread panicked".into()).into()),
    }
    outcome.map(|()| stopped)
}

/// Logs one finished episode and writes the checkpoints it is due;
/// returns whether it is due a periodic state, which the caller saves.
fn episode_done(
    run: &mut Run,
    report: &EpisodeReport,
    troughs: &[u64],
    recent: &mut VecDeque<(f64, u32)>,
) -> anyhow::Result<bool> {
    let x = run.counters.episodes;
    let line = json!({
        "kind": "episode",
        "episode": x,
        "coverage": report.coverage(),
        "collisions": report.collisions,
        "steps": report.steps,
        "complete": report.complete,
        "epsilon": report.epsilon,
        "weights_version": report.weights_version,
        "reward": report.reward,
    });
    run.log(&line)?;
    if recent.len() == 100 {
        recent.pop_front();
    }
    recent.push_back((report.coverage(), report.collisions));
    run.counters.episodes += 1;
    let done = run.counters.episodes;
    // In a short run two troughs may fall on one episode: each gets its epoch.
    for (k, _) in troughs.iter().enumerate().filter(|&(_, &t)| t + 1 == done) {
        run.checkpoint_validated(&epoch_name(k as u32 + 1))?;
    }
    let every = run.config.checkpoint_every;
    let periodic = every > 0 && done.is_multiple_of(every) && done < run.config.episodes;
    if periodic {
        run.checkpoint_validated(&periodic_name(done))?;
    }
    Ok(periodic)
}
