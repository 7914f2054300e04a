//! Policy queries over loopback gRPC, as `sweep serve` answers them: one
//! `Act` (decode, validation, inference, encode, both ways through HTTP/2),
//! a packed `ActBatch` of 4096 observations, and one step of a `Drive`
//! session (for the paper's network, and for a hybrid one whose session runs
//! the planner's search hint). Percentiles under concurrent load: `sweep
//! load-test`.

use divan::counter::ItemsCount;
use learner::load::{observations, pack};
use proto::v1;
use proto::v1::policy_client::PolicyClient;
use tokio::runtime::Runtime;
use tonic::transport::Channel;

fn main() {
    divan::main();
}

/// A server on its own runtime (two workers and the spinning core, as
/// `sweep serve` runs by default) and a single-threaded client.
struct Loopback {
    _server: Runtime,
    client: Runtime,
    policy: PolicyClient<Channel>,
}

fn loopback() -> Loopback {
    loopback_for(shared::model::ObsLayout::paper(shared::View::Egocentric))
}

fn loopback_for(layout: shared::model::ObsLayout) -> Loopback {
    let (server, addr) = learner::perf::policy_server_for(layout).unwrap();
    let client = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    let policy = client.block_on(async {
        let ch = Channel::from_shared(format!("http://{addr}"))
            .unwrap()
            .tcp_nodelay(true)
            .connect()
            .await
            .unwrap();
        PolicyClient::new(ch)
            .max_decoding_message_size(64 << 20)
            .max_encoding_message_size(64 << 20)
    });
    Loopback {
        _server: server,
        client,
        policy,
    }
}

/// One call per sample, so the median is the median call.
#[divan::bench(sample_count = 3000, sample_size = 1)]
fn act(bencher: divan::Bencher) {
    let mut lb = loopback();
    let obs = observations(1, 64);
    let mut i = 0;
    bencher.bench_local(|| {
        i = (i + 1) % obs.len();
        let r = v1::ActRequest {
            observation: Some(obs[i].clone()),
        };
        lb.client.block_on(lb.policy.act(r)).unwrap()
    });
}

const BATCH: usize = 4096;

#[divan::bench(sample_count = 100, sample_size = 1)]
fn act_batch_packed(bencher: divan::Bencher) {
    let mut lb = loopback();
    let packed = pack(&observations(2, BATCH));
    bencher.counter(ItemsCount::new(BATCH)).bench_local(|| {
        let r = v1::ActBatchRequest {
            observations: Vec::new(),
            packed: Some(packed.clone()),
        };
        lb.client.block_on(lb.policy.act_batch(r)).unwrap()
    });
}

#[divan::bench(sample_count = 100, sample_size = 1)]
fn act_batch_messages(bencher: divan::Bencher) {
    let mut lb = loopback();
    let obs = observations(2, BATCH);
    bencher.counter(ItemsCount::new(BATCH)).bench_local(|| {
        let r = v1::ActBatchRequest {
            observations: obs.clone(),
            packed: None,
        };
        lb.client.block_on(lb.policy.act_batch(r)).unwrap()
    });
}

type Outbox = tokio::sync::mpsc::Sender<v1::DriveRequest>;

/// Opens a Drive session with `start`.
fn open_session(
    lb: &mut Loopback,
    start: v1::DriveStart,
) -> (Outbox, tonic::Streaming<v1::DriveResponse>) {
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    let stream = lb.client.block_on(async {
        tx.send(v1::DriveRequest {
            kind: Some(v1::drive_request::Kind::Start(start)),
        })
        .await
        .unwrap();
        let rx = tokio_stream::wrappers::ReceiverStream::new(rx);
        lb.policy.drive(rx).await.unwrap().into_inner()
    });
    (tx, stream)
}

/// One report and the next command in an open Drive session.
#[divan::bench(sample_count = 3000, sample_size = 1)]
fn drive_step(bencher: divan::Bencher) {
    use proto::v1::drive_request::Kind as In;
    use proto::v1::drive_response::Kind as Out;
    let mut lb = loopback();
    let start = v1::DriveStart {
        max_steps: 1_000_000,
        ..Default::default()
    };
    let (tx, mut stream) = open_session(&mut lb, start);
    let next = |s: &mut tonic::Streaming<v1::DriveResponse>| match lb
        .client
        .block_on(s.message())
        .unwrap()
        .and_then(|m| m.kind)
    {
        Some(Out::Command(c)) => c,
        other => panic!("{other:?}"),
    };
    let mut cmd = next(&mut stream);
    bencher.bench_local(|| {
        // Every forward bumps: the robot stays, the session goes on.
        let outcome = match cmd.action {
            0 => v1::Outcome::Bumped,
            _ => v1::Outcome::Turned,
        };
        let report = v1::DriveRequest {
            kind: Some(In::Report(v1::DriveReport {
                step: cmd.step,
                outcome: outcome as i32,
            })),
        };
        tx.try_send(report).unwrap();
        cmd = next(&mut stream);
    });
}

/// One step of a Drive session of the hybrid layout, its robot a simulated
/// generated room (a new session when an episode ends): the tracker, the
/// planner's hint on the robot's map, inference and both ways through HTTP/2.
#[divan::bench(sample_count = 3000, sample_size = 1)]
fn drive_step_hybrid(bencher: divan::Bencher) {
    use proto::v1::drive_request::Kind as In;
    use proto::v1::drive_response::Kind as Out;
    let layout: shared::model::ObsLayout = "egocentric+split+frontier+bump+hint=planner+mask"
        .parse()
        .unwrap();
    let mut lb = loopback_for(layout);
    let mut episode = 0;
    let mut open = |lb: &mut Loopback| {
        let room = shared::generator::generate(5, episode).room;
        episode += 1;
        let start = v1::DriveStart {
            start_heading: room.heading().index() as i32,
            free_cells: room.free_cells() as u32,
            ..Default::default()
        };
        let (tx, stream) = open_session(lb, start);
        (shared::Env::new(&room, 1800), tx, stream)
    };
    let (mut env, mut tx, mut stream) = open(&mut lb);
    let next = |lb: &mut Loopback, s: &mut tonic::Streaming<v1::DriveResponse>| {
        lb.client
            .block_on(s.message())
            .unwrap()
            .and_then(|m| m.kind)
    };
    let mut cmd = match next(&mut lb, &mut stream) {
        Some(Out::Command(c)) => c,
        other => panic!("{other:?}"),
    };
    bencher.bench_local(|| {
        let action = shared::Action::from_index(cmd.action as usize).unwrap();
        let r = env.step(action).unwrap();
        let outcome =
            learner::serve::drive::outcome_to_wire(shared::tracker::Outcome::of(action, &r));
        tx.try_send(v1::DriveRequest {
            kind: Some(In::Report(v1::DriveReport {
                step: cmd.step,
                outcome: outcome as i32,
            })),
        })
        .unwrap();
        match next(&mut lb, &mut stream) {
            Some(Out::Command(c)) => cmd = c,
            Some(Out::End(_)) => {
                (env, tx, stream) = open(&mut lb);
                match next(&mut lb, &mut stream) {
                    Some(Out::Command(c)) => cmd = c,
                    other => panic!("{other:?}"),
                }
            }
            None => panic!("the session ended without an end"),
        }
    });
}
