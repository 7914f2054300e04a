//! The learner's shared-memory side: a thread that takes actors' records into
//! the ingress queue and publishes the weights to the slice service.

use super::hub::{DropReason, Hub, Ingress, ShmNames};
use actor::shm::{self, Limits, RECORD_EPISODES, RECORD_TRANSITIONS, Services, ShmRecord};
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use shared::transition::LAYOUT_VERSION;
use std::collections::{BTreeMap, VecDeque};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// The running ingest thread.
#[derive(Debug)]
pub struct ShmIngest {
    quit: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
    prefix: String,
    root: String,
}

/// Checks one record and unpacks it; `Err` says what is wrong.
fn unpack(r: &ShmRecord) -> Result<Ingress, String> {
    if r.layout_version != LAYOUT_VERSION {
        return Err(format!(
            "layout_version {} (expected {LAYOUT_VERSION})",
            r.layout_version
        ));
    }
    let (n, e) = (r.count as usize, r.episode_count as usize);
    if n > RECORD_TRANSITIONS || e > RECORD_EPISODES {
        return Err(format!(
            "{n} transitions and {e} episodes do not fit a record"
        ));
    }
    let transitions = r.transitions[..n].to_vec();
    for (i, t) in transitions.iter().enumerate() {
        t.check(i).map_err(|e| e.to_string())?;
    }
    let episodes = r.episodes[..e]
        .iter()
        .map(shm::ShmEpisode::report)
        .collect::<Result<Vec<_>, _>>()?;
    Ok(Ingress {
        actor_id: r.actor_id,
        weights_version: r.weights_version,
        transitions,
        episodes,
    })
}

/// Counts one record and unpacks it; `None` if there is nothing to train on.
fn take_record(hub: &Hub, r: &ShmRecord) -> Option<Ingress> {
    let n = u64::from(r.count.min(RECORD_TRANSITIONS as u32));
    let (id, counted) = hub.received(r.actor_id, r.session_key, r.seq, n);
    if let Err(why) = counted {
        hub.dropped(id, why, n);
        return None;
    }
    if r.flags & ShmRecord::LAST != 0 {
        hub.session_ended(id);
    }
    match unpack(r).and_then(|i| hub.admit(id, i)) {
        Ok(i) if i.transitions.is_empty() && i.episodes.is_empty() => None,
        Ok(i) => Some(i),
        Err(why) => {
            tracing::warn!(actor_id = id, %why, "malformed shm record");
            hub.dropped(id, DropReason::Malformed, n);
            None
        }
    }
}

/// Why the shared-memory ingest did not start.
#[derive(Debug, thiserror::Error)]
pub enum ShmIngestError {
    #[error("cannot set up shared memory: {0}")]
    Setup(#[from] shm::ShmError),
    #[error("cannot start the shared-memory thread: {0}")]
    Thread(std::io::Error),
    #[error("the shared-memory thread ended as it started")]
    ThreadEnded,
}

impl ShmIngest {
    /// Creates the run's services (cleaning what dead nodes left) and starts
    /// the thread; fails if shared memory cannot be set up.
    pub fn start(
        hub: Arc<Hub>,
        names: &ShmNames,
        actors: usize,
    ) -> Result<ShmIngest, ShmIngestError> {
        shm::prepare_root(&names.root)?;
        let cfg = shm::config(&names.prefix, &names.root)?;
        let quit = Arc::new(AtomicBool::new(false));
        let (ready_tx, ready_rx) = std::sync::mpsc::channel();
        let root = names.root.clone();
        let prefix = names.prefix.clone();
        let q = quit.clone();
        let thread = std::thread::Builder::new()
            .name("shm-ingest".into())
            .spawn(move || {
                let setup = (|| -> Result<_, shm::ShmError> {
                    let node = shm::node(&cfg, "learner")?;
                    shm::tighten(&prefix);
                    node.try_cleanup_dead_nodes();
                    let limits = Limits::for_actors(actors.max(1));
                    let services = Services::open(&node, &root, limits)?;
                    let subscriber = services
                        .transitions
                        .subscriber_builder()
                        .buffer_size(limits.buffer)
                        .create()
                        .map_err(shm::ice("subscriber"))?;
                    let weights = services
                        .weights
                        .publisher_builder()
                        .initial_max_slice_len(64 << 10)
                        .allocation_strategy(AllocationStrategy::PowerOfTwo)
                        .create()
                        .map_err(shm::ice("weights publisher"))?;
                    let sent = services
                        .sent
                        .listener_builder()
                        .create()
                        .map_err(shm::ice("listener"))?;
                    let drained = services
                        .drained
                        .notifier_builder()
                        .create()
                        .map_err(shm::ice("notifier"))?;
                    Ok((node, services, subscriber, weights, sent, drained))
                })();
                let (node, _services, subscriber, weights, sent, drained) = match setup {
                    Ok(s) => {
                        let _ = ready_tx.send(Ok(()));
                        s
                    }
                    Err(e) => {
                        let _ = ready_tx.send(Err(e));
                        return;
                    }
                };
                let max_round = Limits::for_actors(actors.max(1)).buffer * 4;
                let mut backlog: BTreeMap<u32, VecDeque<Ingress>> = BTreeMap::new();
                let mut watch = hub.weights.subscribe();
                watch.mark_changed();
                let mut last_cleanup = Instant::now();
                let mut last_connections = Instant::now();
                while !q.load(Ordering::SeqCst) {
                    if watch.has_changed().unwrap_or(false) {
                        let p = watch.borrow_and_update().clone();
                        let payload = shm::weights_payload(p.epsilon, p.run_over, &p.weights);
                        match weights.loan_slice_uninit(payload.len()) {
                            Ok(s) => {
                                let _ = s.write_from_slice(&payload).send();
                            }
                            Err(e) => tracing::warn!("cannot publish weights over shm: {e:?}"),
                        }
                    }
                    let _ = sent.timed_wait(|_| {}, Duration::from_millis(20));
                    // Take everything waiting, then hand it on one record
                    // per actor at a time: receive() drains one publisher
                    // before the next, and a fast actor that refills its
                    // queue at once would otherwise starve the others.
                    let mut took = 0;
                    while took < max_round {
                        let sample = match subscriber.receive() {
                            Ok(Some(s)) => s,
                            Ok(None) => break,
                            Err(e) => {
                                tracing::warn!("shm receive: {e:?}");
                                break;
                            }
                        };
                        took += 1;
                        if let Some(ingress) = take_record(&hub, sample.payload()) {
                            backlog
                                .entry(ingress.actor_id)
                                .or_default()
                                .push_back(ingress);
                        }
                    }
                    if took > 0 {
                        let _ = drained.notify();
                    }
                    while !backlog.is_empty() {
                        backlog.retain(|_, queue| {
                            if let Some(ingress) = queue.pop_front() {
                                let id = ingress.actor_id;
                                if let Err(lost) = hub.ingress.blocking_send(ingress) {
                                    let n = lost.0.transitions.len() as u64;
                                    hub.dropped(id, DropReason::RunOver, n);
                                }
                            }
                            !queue.is_empty()
                        });
                    }
                    if last_connections.elapsed() > Duration::from_millis(200) {
                        // Late subscribers get the weights history only now.
                        let _ = weights.update_connections();
                        last_connections = Instant::now();
                    }
                    if last_cleanup.elapsed() > Duration::from_secs(1) {
                        node.try_cleanup_dead_nodes();
                        // Restarted actors' nodes make new files.
                        shm::tighten(&prefix);
                        last_cleanup = Instant::now();
                    }
                }
                // Records that arrived after the last round are counted
                // (received, then dropped: the run is over), so that every
                // record an actor sent is on the books.
                while let Ok(Some(sample)) = subscriber.receive() {
                    if let Some(ingress) = take_record(&hub, sample.payload()) {
                        let n = ingress.transitions.len() as u64;
                        hub.dropped(ingress.actor_id, DropReason::RunOver, n);
                    }
                }
                // An actor killed at the end (one that outlived its grace)
                // left its segments; a dead node's are removed only here.
                node.try_cleanup_dead_nodes();
            })
            .map_err(ShmIngestError::Thread)?;
        match ready_rx.recv() {
            Ok(Ok(())) => Ok(ShmIngest {
                quit,
                thread: Some(thread),
                prefix: names.prefix.clone(),
                root: names.root.clone(),
            }),
            Ok(Err(e)) => Err(e.into()),
            Err(_) => Err(ShmIngestError::ThreadEnded),
        }
    }

    /// Stops the thread and waits for it; the drop then removes the run's
    /// files.
    pub fn stop(mut self) {
        self.quit.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for ShmIngest {
    /// Removes the 16-byte management file that iceoryx2 leaves in /dev/shm
    /// even after a clean exit (one per prefix, and every run has its own
    /// prefix, so they would pile up), and the run's root directory with
    /// what is left in it; also when training fails before
    /// [`ShmIngest::stop`]. The thread is then told to quit and given a
    /// second, not waited for longer: it may wait on a queue that nobody
    /// reads any more.
    fn drop(&mut self) {
        self.quit.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let start = Instant::now();
            while !t.is_finished() && start.elapsed() < Duration::from_secs(1) {
                std::thread::sleep(Duration::from_millis(5));
            }
            if t.is_finished() {
                let _ = t.join();
            }
        }
        let _ = std::fs::remove_dir_all(&self.root);
        if let Ok(dir) = std::fs::read_dir("/dev/shm") {
            for e in dir.flatten() {
                let name = e.file_name().to_string_lossy().into_owned();
                if name.starts_with(&self.prefix) && name.ends_with("global_mgmt") {
                    let _ = std::fs::remove_file(e.path());
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::perf::transport::{first_weights, info, names};
    use crate::serve::hub::UNREGISTERED;
    use shared::transition::Transition;

    #[test]
    fn a_record_without_its_actors_key_is_a_strangers() {
        let (hub, _rx) = Hub::new(info("keys", None), first_weights());
        let me = hub.register("a", "shm").unwrap();
        let t = Transition {
            reward: 1.0,
            ..shm::EMPTY
        };
        let record = |seq, key, flags| ShmRecord {
            actor_id: me.actor_id,
            layout_version: LAYOUT_VERSION,
            seq,
            weights_version: 1,
            count: 1,
            episode_count: 0,
            flags,
            _reserved: 0,
            session_key: key,
            episodes: [shm::ShmEpisode::default(); RECORD_EPISODES],
            transitions: [t; RECORD_TRANSITIONS],
        };
        assert!(take_record(&hub, &record(0, me.key.0, 0)).is_some());
        // Another's key, or none, and even its goodbye: not this actor's.
        for (seq, key, flags) in [(1, me.key.0 ^ 1, 0), (2, 0, ShmRecord::LAST)] {
            assert!(take_record(&hub, &record(seq, key, flags)).is_none());
        }
        let books = hub.snapshot();
        let (mine, strangers) = (&books[&me.actor_id], &books[&UNREGISTERED]);
        assert_eq!((mine.received, mine.next_seq, mine.ended), (1, 1, false));
        assert!(mine.connected);
        assert_eq!(strangers.received, 2);
        assert_eq!(strangers.dropped[&DropReason::UnknownActor], 2);
    }

    #[test]
    fn the_runs_files_go_also_without_a_stop() {
        let names = names("drop");
        let (hub, _rx) = Hub::new(info("drop", Some(names.clone())), first_weights());
        let ingest = ShmIngest::start(hub, &names, 1).unwrap();
        let root = std::path::Path::new(&names.root);
        assert!(root.exists());
        // As when training fails before it stops the ingest.
        drop(ingest);
        assert!(!root.exists());
    }
}
