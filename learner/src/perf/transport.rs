//! One actor streaming transitions into a replay buffer over shared memory
//! or gRPC, the whole path (packing, transport, validation, ingress queue,
//! insert), as the transport bench and `sweep bench-suite` measure it.

use crate::replay::Replay;
use crate::serve::hub::{Hub, Ingress, Published, RunInfo, ShmNames};
use actor::link::PolicyCell;
use actor::shm::{self, ShmSink};
use actor::sink::{GrpcSink, OutBatch, Sink};
use proto::v1;
use shared::View;
use shared::model::{ObsLayout, PaperMlp, encode};
use shared::transition::Transition;
use std::sync::Arc;

/// Transitions per measured round.
pub const PER_ROUND: usize = 64 * 256;

pub fn transitions(n: usize) -> Vec<Transition> {
    Replay::synthetic(n, 1).transitions().to_vec()
}

pub(crate) fn info(run: &str, shm: Option<ShmNames>) -> RunInfo {
    RunInfo {
        run_id: run.into(),
        seed: 1,
        layout: ObsLayout::paper(View::Egocentric),
        step_penalty: 0.0,
        hint_bonus: 0.0,
        n_steps: 1,
        gamma: 0.99,
        actor_priorities: false,
        envs: 8,
        max_steps: 1800,
        grpc_batch: 256,
        shm,
    }
}

pub(crate) fn first_weights() -> Published {
    Published {
        version: 1,
        epsilon: 0.5,
        weights: encode(
            &PaperMlp::init(1).into(),
            ObsLayout::paper(View::Egocentric),
            1,
        )
        .into(),
        run_over: false,
    }
}

/// A ring already filled once, as in a running learner (no first-touch page faults).
fn warm_replay() -> Replay {
    let mut r = Replay::new(PER_ROUND * 4);
    for t in transitions(PER_ROUND * 4) {
        r.push(t);
    }
    r
}

/// Plays an actor: sends all of `data`, in batches of 256, each time it is
/// told to go; returns when told to stop.
fn send_on_request(sink: &mut dyn Sink, data: &[Transition], go: &std::sync::mpsc::Receiver<bool>) {
    while go.recv().unwrap_or(false) {
        for chunk in data.chunks(256) {
            let batch = OutBatch {
                weights_version: 1,
                transitions: chunk,
                episodes: &[],
            };
            sink.send(&batch).unwrap();
        }
    }
}

/// Names of a run of its own for this process.
pub fn names(tag: &str) -> ShmNames {
    remove_dead_runs(tag);
    bench_names(tag, std::process::id())
}

fn bench_names(tag: &str, pid: u32) -> ShmNames {
    let run = format!("bench-{tag}-{pid}");
    ShmNames {
        prefix: shm::prefix_for(&run),
        root: shm::root_for(&run),
    }
}

/// Removes the files of `tag` runs whose process is gone: one quit by a
/// second signal, or killed, mid-measurement, never removes its own, and
/// its process id names them, so no later run would.
fn remove_dead_runs(tag: &str) {
    let start = shm::prefix_for(&format!("bench-{tag}-"));
    let start = start.strip_suffix('_').unwrap_or(&start);
    let Ok(dir) = std::fs::read_dir("/dev/shm") else {
        return;
    };
    let mut dead = std::collections::BTreeSet::new();
    for e in dir.flatten() {
        let name = e.file_name();
        let Some(pid) = name
            .to_str()
            .and_then(|n| n.strip_prefix(start))
            .and_then(|rest| rest.split('_').next())
            .and_then(|pid| pid.parse::<u32>().ok())
        else {
            continue;
        };
        if pid != std::process::id() && !std::path::Path::new(&format!("/proc/{pid}")).exists() {
            dead.insert(pid);
        }
    }
    for pid in dead {
        tracing::info!(
            pid,
            "removing the shared-memory files of a bench run that is gone"
        );
        cleanup(&bench_names(tag, pid));
    }
}

/// Removes what iceoryx2 left of `names` (its files in /dev/shm and the root).
pub fn cleanup(names: &ShmNames) {
    shm::remove_run_files(&names.prefix, &names.root);
}

/// An actor thread and the learner's end of one transport.
pub struct Harness {
    go: std::sync::mpsc::SyncSender<bool>,
    rx: tokio::sync::mpsc::Receiver<Ingress>,
    actor: Option<std::thread::JoinHandle<()>>,
    replay: Replay,
    stop: Option<Box<dyn FnOnce()>>,
    // Keeps the gRPC server's runtime alive.
    _rt: Option<tokio::runtime::Runtime>,
}

impl std::fmt::Debug for Harness {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Harness").finish_non_exhaustive()
    }
}

impl Harness {
    /// The actor sends [`PER_ROUND`] transitions; returns once all are in the replay.
    pub fn round(&mut self) {
        self.go.send(true).expect("the actor runs");
        let mut got = 0;
        while got < PER_ROUND {
            let b = self.rx.blocking_recv().expect("the transport runs");
            got += b.transitions.len();
            for t in b.transitions {
                self.replay.push(t);
            }
        }
    }

    /// Stops the actor and the transport.
    pub fn finish(mut self) {
        let _ = self.go.send(false);
        if let Some(a) = self.actor.take() {
            let _ = a.join();
        }
        if let Some(stop) = self.stop.take() {
            stop();
        }
    }
}

/// One actor over shared memory, records of 64 transitions.
pub fn shm_one_actor() -> anyhow::Result<Harness> {
    let names = names("tx");
    let (hub, rx) = Hub::new(info("bench-shm", Some(names.clone())), first_weights());
    let session = hub.register("bench", "shm")?;
    let ingest = crate::serve::shm::ShmIngest::start(hub.clone(), &names, 1)?;
    let reg = v1::RegisterResponse {
        run_id: "bench-shm".into(),
        actor_id: session.actor_id,
        session_key: session.key.0,
        shm_prefix: names.prefix.clone(),
        shm_root: names.root.clone(),
        ..v1::RegisterResponse::default()
    };
    let data = transitions(PER_ROUND);
    let (go, go_rx) = std::sync::mpsc::sync_channel::<bool>(1);
    let actor = std::thread::spawn(move || {
        let mut sink = ShmSink::open(&reg, Arc::new(PolicyCell::default()), Arc::default())
            .expect("shm opens");
        send_on_request(&mut sink, &data, &go_rx);
    });
    Ok(Harness {
        go,
        rx,
        actor: Some(actor),
        replay: warm_replay(),
        stop: Some(Box::new(move || {
            ingest.stop();
            cleanup(&names);
        })),
        _rt: None,
    })
}

/// One actor over a gRPC client stream, batches of 256.
pub fn grpc_one_actor() -> anyhow::Result<Harness> {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()?;
    let (hub, rx) = Hub::new(info("bench-grpc", None), first_weights());
    let session = hub.register("bench", "grpc")?;
    let listener = rt.block_on(tokio::net::TcpListener::bind("127.0.0.1:0"))?;
    let addr = listener.local_addr()?;
    rt.spawn(crate::serve::grpc::serve(
        hub.clone(),
        listener,
        std::future::pending(),
        Default::default(),
    ));
    let data = transitions(PER_ROUND);
    let (go, go_rx) = std::sync::mpsc::sync_channel::<bool>(1);
    let actor = std::thread::spawn(move || {
        // The actor's own runtime, as in an actor process.
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .enable_all()
            .build()
            .expect("a runtime");
        let channel = rt
            .block_on(
                actor::link::endpoint(&addr.to_string())
                    .expect("an address")
                    .connect(),
            )
            .expect("the server listens");
        let client = v1::learner_client::LearnerClient::new(channel);
        let mut sink = GrpcSink::open(&rt, client, session.actor_id, session.key.0);
        send_on_request(&mut sink, &data, &go_rx);
        drop(sink);
    });
    Ok(Harness {
        go,
        rx,
        actor: Some(actor),
        replay: warm_replay(),
        stop: None,
        _rt: Some(rt),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_gone_bench_runs_files_are_removed_by_the_next_one() {
        // No process has this id (beyond any pid_max).
        let gone = bench_names("leftover", 4_000_000_000);
        let mine = bench_names("leftover", std::process::id());
        let files = [
            format!("/dev/shm/{}x.data", gone.prefix),
            format!("/dev/shm/{}x.data", mine.prefix),
        ];
        for f in &files {
            std::fs::write(f, "x").unwrap();
        }
        std::fs::create_dir_all(&gone.root).unwrap();
        let names = names("leftover");
        assert_eq!(names.prefix, mine.prefix);
        assert!(!std::path::Path::new(&files[0]).exists());
        assert!(!std::path::Path::new(&gone.root).exists());
        // This process's own are its to remove.
        assert!(std::path::Path::new(&files[1]).exists());
        cleanup(&mine);
        assert!(!std::path::Path::new(&files[1]).exists());
    }
}
