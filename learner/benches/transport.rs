//! Transitions from one actor into the learner's replay buffer, over shared
//! memory and over gRPC; weights from the learner to 8 actors over shared
//! memory. The whole path runs: packing, the transport, validation, the
//! ingress queue and the insert.

use actor::link::PolicyCell;
use actor::shm::{self, Limits, ShmSink};
use actor::sink::{GrpcSink, OutBatch, Sink};
use divan::counter::ItemsCount;
use iceoryx2::prelude::*;
use learner::replay::Replay;
use learner::serve::hub::{Hub, Published, RunInfo, ShmNames};
use proto::v1;
use shared::View;
use shared::model::{ObsLayout, PaperMlp, encode};
use shared::transition::Transition;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Barrier};
use std::time::Duration;

fn main() {
    divan::main();
}

/// Transitions per measured iteration.
const PER_ITER: usize = 64 * 256;

fn transitions(n: usize) -> Vec<Transition> {
    Replay::synthetic(n, 1).transitions().to_vec()
}

fn info(run: &str, shm: Option<ShmNames>) -> RunInfo {
    RunInfo {
        run_id: run.into(),
        seed: 1,
        view: View::Egocentric,
        envs: 8,
        max_steps: 1800,
        grpc_batch: 256,
        shm,
    }
}

fn first_weights() -> Published {
    Published {
        version: 1,
        epsilon: 0.5,
        weights: encode(&PaperMlp::init(1), ObsLayout::Egocentric9, 1).into(),
        run_over: false,
    }
}

/// Drains the hub's ingress into a replay buffer until `n` transitions are in.
fn drain(
    rx: &mut tokio::sync::mpsc::Receiver<learner::serve::hub::Ingress>,
    replay: &mut Replay,
    n: usize,
) {
    let mut got = 0;
    while got < n {
        let b = rx.blocking_recv().expect("the transport runs");
        got += b.transitions.len();
        for t in b.transitions {
            replay.push(t);
        }
    }
}

/// A ring already filled once, as in a running learner (no first-touch page faults).
fn warm_replay() -> Replay {
    let mut r = Replay::new(PER_ITER * 4);
    for t in transitions(PER_ITER * 4) {
        r.push(t);
    }
    r
}

/// Times the actor thread's sending of PER_ITER transitions into a replay
/// buffer, then stops it.
fn measure(
    b: divan::Bencher,
    go: &std::sync::mpsc::SyncSender<bool>,
    rx: &mut tokio::sync::mpsc::Receiver<learner::serve::hub::Ingress>,
    actor: std::thread::JoinHandle<()>,
) {
    let mut replay = warm_replay();
    b.counter(ItemsCount::new(PER_ITER)).bench_local(|| {
        go.send(true).unwrap();
        drain(rx, &mut replay, PER_ITER);
    });
    go.send(false).unwrap();
    actor.join().unwrap();
}

/// Plays an actor: sends all of `data`, in batches of 256, each time it is
/// told to go; returns when told to stop.
fn send_on_request(sink: &mut dyn Sink, data: &[Transition], go: &std::sync::mpsc::Receiver<bool>) {
    let mut seq = 0;
    while go.recv().unwrap_or(false) {
        for chunk in data.chunks(256) {
            let batch = OutBatch {
                seq,
                weights_version: 1,
                transitions: chunk,
                episodes: &[],
            };
            sink.send(&batch).unwrap();
            seq += 1;
        }
    }
}

fn names(tag: &str) -> ShmNames {
    let run = format!("bench-{tag}-{}", std::process::id());
    ShmNames {
        prefix: shm::prefix_for(&run),
        root: shm::root_for(&run),
    }
}

fn cleanup(names: &ShmNames) {
    let _ = std::fs::remove_dir_all(&names.root);
    if let Ok(dir) = std::fs::read_dir("/dev/shm") {
        for e in dir.flatten() {
            if e.file_name().to_string_lossy().starts_with(&names.prefix) {
                let _ = std::fs::remove_file(e.path());
            }
        }
    }
}

#[divan::bench(sample_count = 20)]
fn shm_one_actor(b: divan::Bencher) {
    let names = names("tx");
    let (hub, mut rx) = Hub::new(info("bench-shm", Some(names.clone())), first_weights());
    let id = hub.register("bench", "shm");
    let ingest = learner::serve::shm::ShmIngest::start(hub.clone(), &names, 1).unwrap();
    let reg = v1::RegisterResponse {
        run_id: "bench-shm".into(),
        actor_id: id,
        shm_prefix: names.prefix.clone(),
        shm_root: names.root.clone(),
        ..v1::RegisterResponse::default()
    };
    let data = transitions(PER_ITER);
    let (go_tx, go_rx) = std::sync::mpsc::sync_channel::<bool>(1);
    let actor = std::thread::spawn(move || {
        let mut sink = ShmSink::open(&reg, Arc::new(PolicyCell::default())).unwrap();
        send_on_request(&mut sink, &data, &go_rx);
    });
    measure(b, &go_tx, &mut rx, actor);
    ingest.stop();
    cleanup(&names);
}

#[divan::bench(sample_count = 20)]
fn grpc_one_actor(b: divan::Bencher) {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .unwrap();
    let (hub, mut rx) = Hub::new(info("bench-grpc", None), first_weights());
    let id = hub.register("bench", "grpc");
    let listener = rt
        .block_on(tokio::net::TcpListener::bind("127.0.0.1:0"))
        .unwrap();
    let addr = listener.local_addr().unwrap();
    rt.spawn(learner::serve::grpc::serve(
        hub.clone(),
        listener,
        std::future::pending(),
    ));
    let data = transitions(PER_ITER);
    let (go_tx, go_rx) = std::sync::mpsc::sync_channel::<bool>(1);
    let actor = std::thread::spawn(move || {
        // The actor's own runtime, as in an actor process.
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .enable_all()
            .build()
            .unwrap();
        let channel = rt
            .block_on(actor::link::endpoint(&addr.to_string()).unwrap().connect())
            .unwrap();
        let client = v1::learner_client::LearnerClient::new(channel);
        let mut sink = GrpcSink::open(&rt, client, id);
        send_on_request(&mut sink, &data, &go_rx);
        drop(sink);
    });
    measure(b, &go_tx, &mut rx, actor);
}

/// One publication of the paper network's weights until all 8 actors have
/// received and decoded it: the time to the last of them.
#[divan::bench(sample_count = 200)]
fn shm_weights_to_8_actors(b: divan::Bencher) {
    const ACTORS: usize = 8;
    let names = names("w");
    let cfg = shm::config(&names.prefix, &names.root).unwrap();
    let node = shm::node(&cfg, "learner").unwrap();
    let services = shm::Services::open(&node, &names.root, Limits::for_actors(ACTORS)).unwrap();
    let publisher = services
        .weights
        .publisher_builder()
        .initial_max_slice_len(64 << 10)
        .allocation_strategy(AllocationStrategy::PowerOfTwo)
        .create()
        .unwrap();
    let notifier = services.sent.notifier_builder().create().unwrap();
    let payload = shm::weights_payload(
        0.5,
        false,
        &encode(&PaperMlp::init(2), ObsLayout::Egocentric9, 7),
    );
    let quit = Arc::new(AtomicBool::new(false));
    let done = Arc::new(AtomicUsize::new(0));
    let ready = Arc::new(Barrier::new(ACTORS + 1));
    let actors: Vec<_> = (0..ACTORS)
        .map(|i| {
            let (cfg, root, quit, done, ready) = (
                cfg.clone(),
                names.root.clone(),
                quit.clone(),
                done.clone(),
                ready.clone(),
            );
            std::thread::spawn(move || {
                let node = shm::node(&cfg, &format!("actor-{i}")).unwrap();
                let services =
                    shm::Services::open(&node, &root, Limits::for_actors(ACTORS)).unwrap();
                let sub = services.weights.subscriber_builder().create().unwrap();
                let listener = services.sent.listener_builder().create().unwrap();
                ready.wait();
                while !quit.load(Ordering::SeqCst) {
                    let _ = listener.timed_wait(|_| {}, Duration::from_millis(50));
                    while let Ok(Some(s)) = sub.receive() {
                        let w = shm::weights_from_payload(s.payload()).expect("valid weights");
                        let net = shared::model::decode(&w.weights).unwrap().1;
                        assert_eq!(net.w1.len(), shared::model::INPUTS * shared::model::HIDDEN);
                        done.fetch_add(1, Ordering::SeqCst);
                    }
                }
            })
        })
        .collect();
    ready.wait();
    b.bench_local(|| {
        done.store(0, Ordering::SeqCst);
        let s = publisher.loan_slice_uninit(payload.len()).unwrap();
        s.write_from_slice(&payload).send().unwrap();
        notifier.notify().unwrap();
        while done.load(Ordering::SeqCst) < ACTORS {
            std::hint::spin_loop();
        }
    });
    quit.store(true, Ordering::SeqCst);
    for a in actors {
        a.join().unwrap();
    }
    cleanup(&names);
}
