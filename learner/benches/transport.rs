//! Transitions from one actor into the learner's replay buffer, over shared
//! memory and over gRPC; weights from the learner to 8 actors over shared
//! memory. The whole path runs: packing, the transport, validation, the
//! ingress queue and the insert.

use actor::shm::{self, Limits};
use divan::counter::ItemsCount;
use iceoryx2::prelude::*;
use learner::perf::transport::{self, cleanup, names};
use shared::model::{ObsLayout, PaperMlp, encode};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Barrier};
use std::time::Duration;

fn main() {
    divan::main();
}

#[divan::bench(sample_count = 20)]
fn shm_one_actor(b: divan::Bencher) {
    let mut h = transport::shm_one_actor().unwrap();
    b.counter(ItemsCount::new(transport::PER_ROUND))
        .bench_local(|| h.round());
    h.finish();
}

#[divan::bench(sample_count = 20)]
fn grpc_one_actor(b: divan::Bencher) {
    let mut h = transport::grpc_one_actor().unwrap();
    b.counter(ItemsCount::new(transport::PER_ROUND))
        .bench_local(|| h.round());
    h.finish();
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
        &encode(
            &PaperMlp::init(2).into(),
            ObsLayout::paper(shared::View::Egocentric),
            7,
        ),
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
                        assert_eq!(net.inputs(), shared::model::INPUTS);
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
