//! The learner's own RPCs refuse and count bad input: malformed transition
//! batches (cells, NaN, action index, layout version, count), batches sent
//! twice, batches from strangers or in another actor's name without its
//! session key; good batches around them still count.

use crate::{path_str, start_server};
use proto::v1;
use shared::transition::{LAYOUT_VERSION, PACKED_SIZE, Transition};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

const N: u32 = 32;

fn good() -> Transition {
    Transition {
        window: shared::observation::pack_window(&[0; 81]),
        next_window: shared::observation::pack_window(&[0; 81]),
        maps: [0; shared::coarse::BYTES],
        next_maps: [0; shared::coarse::BYTES],
        extra: [0; 4],
        next_extra: [0; 4],
        action: 1,
        flags: 0,
        time: 0.25,
        next_time: 0.26,
        reward: 1.0,
        priority: 0.0,
    }
}

/// An episode report of `free` cells, `steps` long, covering them all or
/// one.
fn episode(free: u32, steps: u32, complete: bool) -> v1::EpisodeStats {
    v1::EpisodeStats {
        free,
        covered: if complete { free } else { 1 },
        steps,
        complete,
        epsilon: 0.5,
        ..Default::default()
    }
}

fn batch(
    (actor_id, session_key): (u32, u64),
    seq: u64,
    damage: impl Fn(&mut Vec<u8>, &mut v1::TransitionBatch),
) -> v1::TransitionBatch {
    let mut bytes = Vec::new();
    for _ in 0..N {
        good().pack_into(&mut bytes);
    }
    let mut b = v1::TransitionBatch {
        actor_id,
        seq,
        layout_version: LAYOUT_VERSION,
        count: N,
        transitions: Default::default(),
        weights_version: 0,
        episodes: vec![],
        session_key,
    };
    damage(&mut bytes, &mut b);
    b.transitions = bytes.into();
    b
}

/// A `sweep learner` waiting for actors, with its run in `dir`.
fn learner(dir: &std::path::Path) -> (crate::Reaped, std::net::SocketAddr) {
    start_server(
        Command::new(env!("CARGO_BIN_EXE_sweep-under-test"))
            .args(["learner", "--listen", "127.0.0.1:0", "--episodes", "1000"])
            .args(["--run-dir", path_str(&dir.join("run"))])
            .stdout(Stdio::null()),
    )
}

/// The learner's books, as `sweep status` reads them.
async fn books(
    client: &mut v1::learner_client::LearnerClient<tonic::transport::Channel>,
) -> v1::StatsResponse {
    client
        .stats(v1::StatsRequest {})
        .await
        .unwrap()
        .into_inner()
}

fn account(stats: &v1::StatsResponse, id: u32) -> Option<&v1::ActorStats> {
    stats.actors.iter().find(|a| a.actor_id == id)
}

fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap()
}

#[test]
fn malformed_duplicate_and_stranger_batches_are_counted_and_train_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let (_learner, addr) = learner(dir.path());
    runtime().block_on(async {
        let reg = actor::link::Registration {
            run_id: String::new(),
            name: "prober".into(),
            transport: "grpc",
            view: None,
            envs: None,
            max_steps: None,
        };
        let url = format!("http://{addr}");
        let (mut client, r) = actor::link::register(&url, &reg, Duration::from_secs(30), &|| false)
            .await
            .unwrap();
        let (id, me) = (r.actor_id, (r.actor_id, r.session_key));
        let batches = vec![
            batch(me, 0, |_, _| {}),
            // Stray bits past the window's last cell, in the second record.
            batch(me, 1, |bytes, _| bytes[PACKED_SIZE + 20] = 0xfc),
            // A NaN reward.
            batch(me, 2, |bytes, _| {
                bytes[168..172].copy_from_slice(&f32::NAN.to_le_bytes())
            }),
            // Action 3.
            batch(me, 3, |bytes, _| bytes[158] = 3),
            batch(me, 4, |_, b| b.layout_version = LAYOUT_VERSION + 1),
            batch(me, 5, |_, b| b.count = N + 1),
            batch(me, 6, |_, _| {}),
            // Sent again: must not be trained on twice.
            batch(me, 6, |_, _| {}),
            batch((id + 1000, r.session_key), 0, |_, _| {}),
            // In this actor's name, without its key (a later seq, so
            // that, counted as the actor's, it would be inserted).
            batch((id, r.session_key ^ 1), 7, |_, _| {}),
            batch((id, 0), 7, |_, _| {}),
            batch(me, 7, |_, _| {}),
            // An episode no transition of it ended (made up), and one that no
            // episode of a run can be: each batch dropped whole.
            batch(me, 8, |_, b| b.episodes = vec![episode(1, 1, true)]),
            batch(me, 9, |_, b| b.episodes = vec![episode(100, 10, false)]),
            // No records, whatever the count says; or records the count hides.
            batch(me, 10, |bytes, b| {
                bytes.clear();
                b.count = u32::MAX;
            }),
            batch(me, 11, |_, b| b.count = 0),
            // Sound records, but not of this run: a reward no step gives, a
            // 3-step return in a run of 1-step ones.
            batch(me, 12, |bytes, _| {
                bytes[168..172].copy_from_slice(&3e38f32.to_le_bytes())
            }),
            batch(me, 13, |bytes, _| bytes[159] = Transition::steps_flags(3)),
        ];
        let summary = client
            .stream_transitions(tokio_stream::iter(batches))
            .await
            .unwrap()
            .into_inner();
        let n = u64::from(N);
        assert_eq!(summary.received, 17 * n, "{summary:?}");
        assert_eq!(summary.inserted, 3 * n, "{summary:?}");

        // The learner's books say why, per actor, and it still serves.
        let start = Instant::now();
        let account = loop {
            let stats = books(&mut client).await;
            let a = account(&stats, id).unwrap().clone();
            if a.inserted == 3 * n || start.elapsed() > Duration::from_secs(20) {
                // Every id nobody registered is counted on account 0.
                let stranger = account(&stats, 0).cloned();
                break (a, stranger);
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        };
        let (a, stranger) = account;
        assert_eq!(a.inserted, 3 * n, "{a:?}");
        assert_eq!(a.dropped.get("malformed"), Some(&(10 * n)), "{a:?}");
        assert_eq!(a.dropped.get("duplicate"), Some(&n), "{a:?}");
        assert_eq!(a.received, 14 * n, "{a:?}");
        assert_eq!(a.episodes, 0, "{a:?}");
        let stranger = stranger.expect("the stranger's batch is on the books");
        assert_eq!(stranger.dropped.get("unknown_actor"), Some(&(3 * n)));
        assert_eq!(stranger.inserted, 0);
        // Nor may another client follow this actor's weights stream.
        for key in [r.session_key ^ 1, 0] {
            let request = v1::WeightsRequest {
                actor_id: id,
                session_key: key,
                ..Default::default()
            };
            let e = client.stream_weights(request).await.unwrap_err();
            assert_eq!(e.code(), tonic::Code::PermissionDenied, "{e:?}");
            assert!(e.message().contains("session_key"), "{e:?}");
        }
        let unknown = v1::WeightsRequest {
            actor_id: id + 1000,
            session_key: r.session_key,
            ..Default::default()
        };
        let e = client.stream_weights(unknown).await.unwrap_err();
        assert_eq!(e.code(), tonic::Code::NotFound, "{e:?}");
        let own = v1::WeightsRequest {
            actor_id: id,
            session_key: r.session_key,
            ..Default::default()
        };
        assert!(client.stream_weights(own).await.is_ok());
        // An actor of a build before session keys is refused for good.
        let layout = actor::wire::layout(None);
        let old = v1::RegisterRequest {
            actor_name: "old".into(),
            transport: "grpc".into(),
            layout_hash: actor::wire::layout_hash(&layout),
            layout: Some(layout),
            protocol: 0,
            ..Default::default()
        };
        let e = client.register(old).await.unwrap_err();
        assert_eq!(e.code(), tonic::Code::FailedPrecondition, "{e:?}");
        assert!(e.message().contains("speaks protocol 0"), "{e:?}");
        let long = v1::RegisterRequest {
            transport: "t".repeat(20_000),
            ..Default::default()
        };
        let e = client.register(long).await.unwrap_err();
        assert_eq!(e.code(), tonic::Code::InvalidArgument, "{e:?}");
        assert!(
            e.message().ends_with("… (20000 bytes) is not grpc or shm"),
            "{e:?}"
        );
        let again = actor::link::register(&url, &reg, Duration::from_secs(5), &|| false).await;
        assert!(again.is_ok(), "the learner serves on after bad input");
    });
}

/// A registration the learner can take, as this project's actors send it.
fn registration(settings: v1::ActorSettings) -> v1::RegisterRequest {
    let layout = actor::wire::layout(Some(shared::View::Egocentric));
    v1::RegisterRequest {
        actor_name: "prober".into(),
        transport: "grpc".into(),
        layout_hash: actor::wire::layout_hash(&layout),
        layout: Some(layout),
        config_hash: actor::wire::settings_hash(&settings),
        settings: Some(settings),
        protocol: actor::wire::PROTOCOL,
        ..Default::default()
    }
}

#[test]
fn registrations_the_run_cannot_take_and_oversized_batches_are_refused_by_name() {
    use tonic::Code;
    let dir = tempfile::tempdir().unwrap();
    let (_learner, addr) = learner(dir.path());
    runtime().block_on(async {
        let mut client = v1::learner_client::LearnerClient::connect(format!("http://{addr}"))
            .await
            .unwrap()
            .max_encoding_message_size(64 << 20);
        let rehashed = |mut r: v1::RegisterRequest| {
            r.layout_hash = actor::wire::layout_hash(r.layout.as_ref().unwrap());
            r
        };
        let with_layout = |f: fn(&mut v1::Layout)| {
            let mut r = registration(Default::default());
            f(r.layout.as_mut().unwrap());
            rehashed(r)
        };
        let cases: Vec<(v1::RegisterRequest, Code, &str)> = vec![
            (
                v1::RegisterRequest {
                    transport: "shm".into(),
                    ..registration(Default::default())
                },
                Code::FailedPrecondition,
                "this learner has no shared-memory transport",
            ),
            (
                v1::RegisterRequest {
                    run_id: "another-run".into(),
                    ..registration(Default::default())
                },
                Code::FailedPrecondition,
                "run id differs: the actor wants \"another-run\"",
            ),
            (
                v1::RegisterRequest {
                    layout: None,
                    ..registration(Default::default())
                },
                Code::InvalidArgument,
                "layout: missing",
            ),
            (
                v1::RegisterRequest {
                    layout_hash: 1,
                    ..registration(Default::default())
                },
                Code::InvalidArgument,
                "layout_hash does not match layout",
            ),
            (
                with_layout(|l| l.transition_size -= 1),
                Code::FailedPrecondition,
                "the actor does not match this learner's run: transition size 175 bytes \
                 (learner: 176)",
            ),
            (
                with_layout(|l| l.transition_layout_version += 1),
                Code::FailedPrecondition,
                "the actor does not match this learner's run: transition layout version",
            ),
            (
                with_layout(|l| l.view = "allocentric".into()),
                Code::FailedPrecondition,
                "the actor does not match this learner's run: view \"allocentric\" \
                 (learner: egocentric)",
            ),
            (
                v1::RegisterRequest {
                    config_hash: 1,
                    ..registration(Default::default())
                },
                Code::InvalidArgument,
                "config_hash does not match settings",
            ),
            (
                registration(v1::ActorSettings {
                    envs: Some(3),
                    max_steps: Some(900),
                    view: None,
                }),
                Code::FailedPrecondition,
                "the actor does not match this learner's run: envs 3 (learner: 8); \
                 max_steps 900 (learner: 1800)",
            ),
            (
                v1::RegisterRequest {
                    actor_name: "a\u{1b}[2J".into(),
                    ..registration(Default::default())
                },
                Code::InvalidArgument,
                "actor_name",
            ),
            (
                v1::RegisterRequest {
                    actor_name: "n".repeat(257),
                    ..registration(Default::default())
                },
                Code::InvalidArgument,
                "actor_name: 257 bytes, at most 256",
            ),
        ];
        for (request, code, says) in cases {
            let e = client.register(request).await.unwrap_err();
            assert_eq!(e.code(), code, "{says}: {e:?}");
            assert!(e.message().starts_with(says), "{says}: {e:?}");
        }
        let r = client
            .register(registration(Default::default()))
            .await
            .unwrap()
            .into_inner();
        // More records in one message than an actor ever sends: dropped
        // whole, as malformed; past the decode limit, refused by size.
        let most = actor::sink::MESSAGE_TRANSITIONS as u32;
        let many = |count: u32, seq: u64| {
            let mut bytes = Vec::with_capacity(count as usize * PACKED_SIZE);
            for _ in 0..count {
                good().pack_into(&mut bytes);
            }
            v1::TransitionBatch {
                actor_id: r.actor_id,
                seq,
                layout_version: LAYOUT_VERSION,
                count,
                transitions: bytes.into(),
                session_key: r.session_key,
                ..Default::default()
            }
        };
        let summary = client
            .stream_transitions(tokio_stream::iter(vec![many(most + 1, 0)]))
            .await
            .unwrap()
            .into_inner();
        assert_eq!(summary.received, u64::from(most + 1), "{summary:?}");
        assert_eq!(summary.dropped, u64::from(most + 1), "{summary:?}");
        let huge = (8 << 20) / PACKED_SIZE as u32 + 1;
        let e = client
            .stream_transitions(tokio_stream::iter(vec![many(huge, 1)]))
            .await
            .unwrap_err();
        // tonic's code for a message over the limit (gRPC's table says
        // RESOURCE_EXHAUSTED), as the Policy service's test finds too.
        assert_eq!(e.code(), Code::OutOfRange, "{e:?}");
        assert!(e.message().contains("the limit is: 8388608 bytes"), "{e:?}");
        let stats = books(&mut client).await;
        let a = account(&stats, r.actor_id).unwrap();
        assert_eq!(
            a.dropped.get("malformed"),
            Some(&u64::from(most + 1)),
            "{a:?}"
        );
        assert_eq!(a.inserted, 0, "{a:?}");
    });
}
