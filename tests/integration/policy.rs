//! `sweep serve` and the Policy service from outside: answers, refusals,
//! hot reload, Drive sessions, and a Python client of our protocol.

use crate::{Reaped, path_str, start_server, sweep_ok, wait};
use proto::v1;
use proto::v1::policy_client::PolicyClient;
use shared::model::{Network, ObsLayout, PaperMlp, argmax, encode};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};
use tonic::Code;
use tonic::transport::Channel;

/// A `sweep serve` process, stopped when dropped.
struct Served {
    child: Reaped,
    addr: String,
}

fn write_checkpoint(dir: &Path, seed: u64, version: u64) {
    std::fs::create_dir_all(dir).unwrap();
    let tmp = dir.join("weights.sweepnet.tmp");
    std::fs::write(
        &tmp,
        encode(
            &PaperMlp::init(seed).into(),
            ObsLayout::paper(shared::View::Egocentric),
            version,
        ),
    )
    .unwrap();
    std::fs::rename(tmp, dir.join("weights.sweepnet")).unwrap();
}

/// A hand-made network that drives until it bumps, then turns: right in the
/// first half of the episode, left in the second. Every outcome a robot can
/// report happens, and the time input matters.
pub(crate) fn write_bouncer(dir: &Path, version: u64) {
    use shared::model::{ACTIONS, HIDDEN, INPUTS};
    const AHEAD: usize = 3 * 9 + 4;
    let mut p = vec![0f32; PaperMlp::PARAMS];
    let (w1, rest) = p.split_at_mut(INPUTS * HIDDEN);
    let (b1, rest) = rest.split_at_mut(HIDDEN);
    let (w2, b2) = rest.split_at_mut(HIDDEN * ACTIONS);
    // h0 = relu(1 - ahead): 0 once the cell ahead is a known obstacle.
    w1[AHEAD * HIDDEN] = -1.0;
    b1[0] = 1.0;
    // h1 = relu(time).
    w1[81 * HIDDEN + 1] = 1.0;
    w2[0] = 1.0; // forward = h0
    w2[ACTIONS + 1] = 0.2; // left = 0.4 + 0.2 h1
    b2.copy_from_slice(&[0.0, 0.4, 0.5]);
    let net = PaperMlp::from_flat(&ObsLayout::paper(shared::View::Egocentric), &p).unwrap();
    std::fs::create_dir_all(dir).unwrap();
    std::fs::write(
        dir.join("weights.sweepnet"),
        encode(
            &net.into(),
            ObsLayout::paper(shared::View::Egocentric),
            version,
        ),
    )
    .unwrap();
}

fn serve(checkpoint: &Path, extra: &[&str]) -> Served {
    let (child, addr) = start_server(
        Command::new(env!("CARGO_BIN_EXE_sweep-under-test"))
            .args(["serve", "--checkpoint", path_str(checkpoint)])
            .args(["--listen", "127.0.0.1:0", "--reload-every", "0.05"])
            .args(extra)
            .env("RUST_LOG", "warn"),
    );
    Served {
        child,
        addr: addr.to_string(),
    }
}

fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap()
}

async fn connect(addr: &str) -> Channel {
    let start = Instant::now();
    loop {
        match Channel::from_shared(format!("http://{addr}"))
            .unwrap()
            .connect()
            .await
        {
            Ok(c) => return c,
            Err(e) if start.elapsed() < Duration::from_secs(20) => {
                let _ = e;
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
            Err(e) => panic!("{addr} does not serve: {e}"),
        }
    }
}

/// The weights versions that Act answers with at `addr`, asked every 20 ms
/// while `running` says so (for at most [`crate::PROCESS_LIMIT`]).
pub fn versions_while(addr: &str, mut running: impl FnMut() -> bool) -> Vec<u64> {
    runtime().block_on(async {
        let mut c = PolicyClient::new(connect(addr).await);
        let mut seen = Vec::new();
        let start = Instant::now();
        while running() {
            assert!(
                start.elapsed() < crate::PROCESS_LIMIT,
                "still running after {:?}",
                crate::PROCESS_LIMIT
            );
            match act(&mut c, observation(0)).await {
                Ok(r) if seen.last() != Some(&r.weights_version) => seen.push(r.weights_version),
                Ok(_) => {}
                // The learner is finishing.
                Err(_) => break,
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        seen
    })
}

fn observation(seed: u64) -> v1::Observation {
    let mut rng = shared::SweepRng::new(seed);
    v1::Observation {
        cells: (0..81).map(|_| rng.index(4) as i32 - 1).collect(),
        time: 0.25,
    }
}

fn inputs(o: &v1::Observation) -> Vec<f32> {
    o.cells.iter().map(|&c| c as f32).chain([o.time]).collect()
}

async fn act(
    c: &mut PolicyClient<Channel>,
    o: v1::Observation,
) -> Result<v1::ActResponse, tonic::Status> {
    c.act(v1::ActRequest {
        observation: Some(o),
    })
    .await
    .map(|r| r.into_inner())
}

#[test]
fn serve_answers_refuses_bad_input_and_reloads() {
    let dir = tempfile::tempdir().unwrap();
    let ckpt = dir.path().join("ckpt");
    write_checkpoint(&ckpt, 3, 41);
    let mut server = serve(&ckpt, &[]);
    runtime().block_on(async {
        let ch = connect(&server.addr).await;
        let mut c = PolicyClient::new(ch.clone());
        let net = Network::from(PaperMlp::init(3));

        // The network's own answer, with its version.
        let o = observation(1);
        let r = act(&mut c, o.clone()).await.unwrap();
        let q = net.q_values(&inputs(&o));
        assert_eq!(r.q_values, q.to_vec());
        assert_eq!(r.action as usize, argmax(&q));
        assert_eq!(r.weights_version, 41);

        // The three malformed calls of the issue, each refused by name.
        let mut short = o.clone();
        short.cells.pop();
        let mut seven = o.clone();
        seven.cells[40] = 7;
        let mut nan = o.clone();
        nan.time = f32::NAN;
        for (bad, field) in [
            (short, "observation.cells: 80 values"),
            (seven, "observation.cells[40]: 7 is not a cell value"),
            (nan, "observation.time: NaN is not finite"),
        ] {
            let e = act(&mut c, bad).await.unwrap_err();
            assert_eq!(e.code(), Code::InvalidArgument, "{e:?}");
            assert!(e.message().starts_with(field), "{}", e.message());
        }
        let e = c
            .act(v1::ActRequest { observation: None })
            .await
            .unwrap_err();
        assert_eq!(
            (e.code(), e.message()),
            (Code::InvalidArgument, "observation: missing")
        );
        // Still serving, the same answer.
        assert_eq!(act(&mut c, o.clone()).await.unwrap(), r);

        // A batch, in both forms, agrees with single calls.
        let batch: Vec<_> = (10..40).map(observation).collect();
        let plain = c
            .act_batch(v1::ActBatchRequest {
                observations: batch.clone(),
                packed: None,
            })
            .await
            .unwrap()
            .into_inner();
        let packed = c
            .act_batch(v1::ActBatchRequest {
                observations: vec![],
                packed: Some(learner::load::pack(&batch)),
            })
            .await
            .unwrap()
            .into_inner();
        assert_eq!(plain, packed);
        for (k, o) in batch.iter().enumerate() {
            let one = act(&mut c, o.clone()).await.unwrap();
            assert_eq!(plain.actions[k], one.action);
            assert_eq!(plain.q_values[3 * k..3 * k + 3], one.q_values[..]);
        }
        let mut bad = batch.clone();
        bad[7].cells[0] = -2;
        let e = c
            .act_batch(v1::ActBatchRequest {
                observations: bad,
                packed: None,
            })
            .await
            .unwrap_err();
        assert_eq!(e.code(), Code::InvalidArgument);
        assert!(
            e.message().starts_with("observations[7].cells[0]: -2"),
            "{}",
            e.message()
        );

        // Too many observations, and too many bytes: refused, not decoded.
        let many = v1::PackedObservations {
            cells: vec![0u8; 81 * 65_537].into(),
            times: vec![0.5; 65_537],
        };
        let e = c
            .act_batch(v1::ActBatchRequest {
                observations: vec![],
                packed: Some(many),
            })
            .await
            .unwrap_err();
        assert_eq!(e.code(), Code::InvalidArgument);
        assert!(
            e.message().starts_with("packed.times: 65537 observations")
                && e.message().contains("at most 65536"),
            "{}",
            e.message()
        );
        let huge = v1::PackedObservations {
            cells: vec![0u8; 9 << 20].into(),
            times: vec![],
        };
        let e = c
            .act_batch(v1::ActBatchRequest {
                observations: vec![],
                packed: Some(huge),
            })
            .await
            .unwrap_err();
        // tonic's code for a message over the limit.
        assert_eq!(e.code(), Code::OutOfRange, "{e:?}");
        assert!(e.message().contains("the limit is: 8388608 bytes"), "{e:?}");

        let info = c.info(v1::InfoRequest {}).await.unwrap().into_inner();
        assert_eq!(
            (info.view.as_str(), info.weights_version),
            ("egocentric", 41)
        );
        assert_eq!(info.invalid_requests, 6);

        // Health and reflection answer too.
        let mut health = tonic_health::pb::health_client::HealthClient::new(ch.clone());
        let h = health
            .check(tonic_health::pb::HealthCheckRequest {
                service: "sweep.v1.Policy".into(),
            })
            .await
            .unwrap()
            .into_inner();
        assert_eq!(
            h.status,
            tonic_health::pb::health_check_response::ServingStatus::Serving as i32
        );
        // Reflection, in both versions, lists what this server serves: no
        // Learner, though its descriptor is in the same set.
        let want = [
            "grpc.health.v1.Health",
            "grpc.reflection.v1.ServerReflection",
            "grpc.reflection.v1alpha.ServerReflection",
            "sweep.v1.Policy",
        ];
        assert_eq!(reflected_services(ch.clone()).await, want);
        assert_eq!(reflected_services_v1alpha(ch.clone()).await, want);

        // The checkpoint is replaced: new calls use the new weights.
        write_checkpoint(&ckpt, 4, 42);
        let start = Instant::now();
        loop {
            let r = act(&mut c, o.clone()).await.unwrap();
            if r.weights_version == 42 {
                let q = PaperMlp::init(4).q_values(&inputs(&o));
                assert_eq!(r.q_values, q.to_vec());
                break;
            }
            assert!(start.elapsed() < Duration::from_secs(10), "not reloaded");
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        // A broken replacement is not served: once the server has read it
        // (Info counts it), the weights are still version 42.
        let info = |mut c: PolicyClient<Channel>| async move {
            c.info(v1::InfoRequest {}).await.unwrap().into_inner()
        };
        assert_eq!(info(c.clone()).await.refused_reloads, 0);
        std::fs::write(ckpt.join("weights.sweepnet"), b"SWEEPNET broken").unwrap();
        let start = Instant::now();
        while info(c.clone()).await.refused_reloads == 0 {
            assert!(start.elapsed() < Duration::from_secs(20), "never read");
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        assert_eq!(act(&mut c, o).await.unwrap().weights_version, 42);
    });
    // SIGTERM: a clean exit.
    crate::signal(server.child.id(), "-TERM");
    assert!(wait(&mut server.child, Duration::from_secs(10)).success());
}

#[test]
fn a_small_max_batch_decodes_small_requests_only() {
    let dir = tempfile::tempdir().unwrap();
    let ckpt = dir.path().join("ckpt");
    write_checkpoint(&ckpt, 2, 1);
    let server = serve(&ckpt, &["--max-batch", "64"]);
    runtime().block_on(async {
        let mut c = PolicyClient::new(connect(&server.addr).await);
        let batch = |n: usize, o: v1::Observation| v1::ActBatchRequest {
            observations: vec![o; n],
            packed: None,
        };
        let r = c.act_batch(batch(64, observation(3))).await.unwrap();
        assert_eq!(r.into_inner().actions.len(), 64);
        // Small enough to decode, then refused by count.
        let e = c.act_batch(batch(65, observation(3))).await.unwrap_err();
        assert_eq!(e.code(), Code::InvalidArgument, "{e:?}");
        // 200 KB of empty observations (6 MB decoded) is not decoded at all.
        let e = c
            .act_batch(batch(100_000, v1::Observation::default()))
            .await
            .unwrap_err();
        assert!(e.message().contains("message length too large"), "{e:?}");
        // And the server answers on.
        assert!(c.act_batch(batch(1, observation(3))).await.is_ok());
    });
}

/// A supervisor may stop the server as soon as it has said where it serves:
/// the signal is the server's to handle from then on, whichever it is.
#[test]
fn a_server_signalled_as_soon_as_it_serves_stops_cleanly() {
    let dir = tempfile::tempdir().unwrap();
    let ckpt = dir.path().join("ckpt");
    write_checkpoint(&ckpt, 1, 1);
    for sig in ["-TERM", "-INT", "-HUP"] {
        let mut server = serve(&ckpt, &[]);
        crate::signal(server.child.id(), sig);
        let status = wait(&mut server.child, Duration::from_secs(15));
        assert!(status.success(), "{sig}: {status}");
    }
}

#[test]
fn a_watcher_of_health_does_not_hold_a_stopping_server_open() {
    use tonic_health::pb::health_check_response::ServingStatus;
    let dir = tempfile::tempdir().unwrap();
    let ckpt = dir.path().join("ckpt");
    write_checkpoint(&ckpt, 1, 1);
    let mut server = serve(&ckpt, &[]);
    let rt = runtime();
    // Health needs no token, and a Watch stream never ends by itself.
    let mut watch = rt.block_on(async {
        let mut h = tonic_health::pb::health_client::HealthClient::new(connect(&server.addr).await);
        let mut w = h
            .watch(tonic_health::pb::HealthCheckRequest {
                service: "sweep.v1.Policy".into(),
            })
            .await
            .unwrap()
            .into_inner();
        let first = w.message().await.unwrap().unwrap();
        assert_eq!(first.status, ServingStatus::Serving as i32);
        w
    });
    crate::signal(server.child.id(), "-TERM");
    // The watcher hears that it is stopping, and the stream is cut off after
    // the grace (5 s) rather than holding the process.
    let heard = rt.block_on(async {
        tokio::time::timeout(Duration::from_secs(10), watch.message())
            .await
            .expect("an update before the grace ends")
    });
    assert_eq!(
        heard.unwrap().unwrap().status,
        ServingStatus::NotServing as i32
    );
    assert!(wait(&mut server.child, Duration::from_secs(15)).success());

    // A second signal, later, does not wait out the grace.
    let mut server = serve(&ckpt, &[]);
    let mut watch = rt.block_on(async {
        let mut h = tonic_health::pb::health_client::HealthClient::new(connect(&server.addr).await);
        let mut w = h
            .watch(tonic_health::pb::HealthCheckRequest::default())
            .await
            .unwrap()
            .into_inner();
        w.message().await.unwrap().unwrap();
        w
    });
    crate::signal(server.child.id(), "-INT");
    // NOT_SERVING: the server has seen the first. Then past the second
    // within which signals count as one, well within the grace (0 after it).
    let heard = rt.block_on(watch.message()).unwrap().unwrap();
    assert_eq!(heard.status, ServingStatus::NotServing as i32);
    std::thread::sleep(Duration::from_millis(1500));
    crate::signal(server.child.id(), "-INT");
    let status = wait(&mut server.child, Duration::from_secs(15));
    assert_eq!(status.code(), Some(130), "{status}");
}

type Outbox = tokio::sync::mpsc::Sender<v1::DriveRequest>;

/// `async fn $name(ch) -> Vec<String>`: the services reflection of
/// version `$v` lists, sorted, each of them described by it (the two
/// versions' types are alike, not one).
macro_rules! reflected_services {
    ($name:ident, $v:ident) => {
        async fn $name(ch: Channel) -> Vec<String> {
            use tonic_reflection::pb::$v::{
                ServerReflectionRequest, server_reflection_client::ServerReflectionClient,
                server_reflection_request::MessageRequest,
                server_reflection_response::MessageResponse,
            };
            let ask = ServerReflectionRequest {
                message_request: Some(MessageRequest::ListServices(String::new())),
                ..Default::default()
            };
            let mut answers = ServerReflectionClient::new(ch.clone())
                .server_reflection_info(tokio_stream::iter([ask]))
                .await
                .unwrap()
                .into_inner();
            let answer = answers.message().await.unwrap().unwrap();
            let Some(MessageResponse::ListServicesResponse(list)) = answer.message_response else {
                panic!("{answer:?}");
            };
            let mut names: Vec<String> = list.service.into_iter().map(|s| s.name).collect();
            names.sort();
            // What a client (grpcurl describe) asks next: each one described.
            let asks = names.iter().map(|n| ServerReflectionRequest {
                message_request: Some(MessageRequest::FileContainingSymbol(n.clone())),
                ..Default::default()
            });
            let mut answers = ServerReflectionClient::new(ch)
                .server_reflection_info(tokio_stream::iter(asks.collect::<Vec<_>>()))
                .await
                .unwrap()
                .into_inner();
            for n in &names {
                let answer = answers.message().await.unwrap().unwrap();
                assert!(
                    matches!(
                        answer.message_response,
                        Some(MessageResponse::FileDescriptorResponse(_))
                    ),
                    "{n}: {answer:?}"
                );
            }
            names
        }
    };
}

reflected_services!(reflected_services, v1);
// grpcio's clients ask v1alpha.
reflected_services!(reflected_services_v1alpha, v1alpha);

async fn open_drive(
    c: &mut PolicyClient<Channel>,
    start: v1::DriveStart,
    timeout: Option<Duration>,
) -> (Outbox, tonic::Streaming<v1::DriveResponse>) {
    try_drive(c, start, timeout).await.unwrap()
}

async fn try_drive(
    c: &mut PolicyClient<Channel>,
    start: v1::DriveStart,
    timeout: Option<Duration>,
) -> Result<(Outbox, tonic::Streaming<v1::DriveResponse>), tonic::Status> {
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    tx.send(v1::DriveRequest {
        kind: Some(v1::drive_request::Kind::Start(start)),
    })
    .await
    .unwrap();
    let mut req = tonic::Request::new(tokio_stream::wrappers::ReceiverStream::new(rx));
    if let Some(t) = timeout {
        req.set_timeout(t);
    }
    let stream = c.drive(req).await?.into_inner();
    Ok((tx, stream))
}

fn report(step: u32, outcome: v1::Outcome) -> v1::DriveRequest {
    v1::DriveRequest {
        kind: Some(v1::drive_request::Kind::Report(v1::DriveReport {
            step,
            outcome: outcome as i32,
        })),
    }
}

async fn next_command(s: &mut tonic::Streaming<v1::DriveResponse>) -> v1::DriveCommand {
    match s.message().await.unwrap().unwrap().kind {
        Some(v1::drive_response::Kind::Command(c)) => c,
        other => panic!("expected a command, got {other:?}"),
    }
}

#[test]
fn drive_sessions_are_checked_bounded_and_freed() {
    let dir = tempfile::tempdir().unwrap();
    let ckpt = dir.path().join("ckpt");
    write_checkpoint(&ckpt, 5, 1);
    let server = serve(&ckpt, &["--max-sessions", "1", "--session-idle", "30"]);
    runtime().block_on(async {
        let mut c = PolicyClient::new(connect(&server.addr).await);
        let start = v1::DriveStart {
            max_steps: 3,
            ..Default::default()
        };
        // A whole short episode: the server counts what the robot reports.
        let (tx, mut s) = open_drive(&mut c, start.clone(), None).await;
        for step in 1..=3 {
            let cmd = next_command(&mut s).await;
            assert_eq!((cmd.step, cmd.weights_version), (step, 1));
            let outcome = match (cmd.action, step) {
                (0, 2) => v1::Outcome::Bumped,
                (0, _) => v1::Outcome::Moved,
                _ => v1::Outcome::Turned,
            };
            tx.send(report(step, outcome)).await.unwrap();
        }
        let end = match s.message().await.unwrap().unwrap().kind {
            Some(v1::drive_response::Kind::End(e)) => e,
            other => panic!("{other:?}"),
        };
        assert_eq!(end.reason, v1::EndReason::MaxSteps as i32);
        assert_eq!((end.steps, end.coverage_percent), (3, 0.0));
        assert!(s.message().await.unwrap().is_none(), "the stream ends");
        drop(tx);

        // One session at most: a second is refused while the first is open,
        // and admitted once its client has gone away.
        let (tx, mut s) = open_drive(&mut c, start.clone(), None).await;
        next_command(&mut s).await;
        let e = try_drive(&mut c, start.clone(), None).await.unwrap_err();
        assert_eq!(e.code(), Code::ResourceExhausted, "{e:?}");
        drop((tx, s));
        let t = Instant::now();
        loop {
            let info = c.info(v1::InfoRequest {}).await.unwrap().into_inner();
            if info.drive_sessions == 0 {
                break;
            }
            assert!(
                t.elapsed() < Duration::from_secs(10),
                "the session was not freed"
            );
            tokio::time::sleep(Duration::from_millis(20)).await;
        }

        // Reports that do not fit are refused by field.
        let cases: [(v1::DriveRequest, Code, &str); 3] = [
            (
                report(9, v1::Outcome::Moved),
                Code::InvalidArgument,
                "report.step: 9",
            ),
            (
                report(1, v1::Outcome::Unspecified),
                Code::InvalidArgument,
                "report.outcome: missing",
            ),
            (
                v1::DriveRequest {
                    kind: Some(v1::drive_request::Kind::Start(start.clone())),
                },
                Code::InvalidArgument,
                "start: the session has already started",
            ),
        ];
        for (bad, code, msg) in cases {
            let (tx, mut s) = open_drive(&mut c, start.clone(), None).await;
            next_command(&mut s).await;
            tx.send(bad).await.unwrap();
            let e = s.message().await.unwrap_err();
            assert_eq!(e.code(), code, "{e:?}");
            assert!(e.message().starts_with(msg), "{}", e.message());
        }
        let cases = [
            (
                v1::DriveRequest { kind: None },
                "a message with none of start, report or stop",
            ),
            (
                v1::DriveRequest {
                    kind: Some(v1::drive_request::Kind::Report(v1::DriveReport {
                        step: 1,
                        outcome: 7,
                    })),
                },
                "report.outcome: 7 is not an outcome",
            ),
        ];
        for (bad, msg) in cases {
            let (tx, mut s) = open_drive(&mut c, start.clone(), None).await;
            next_command(&mut s).await;
            tx.send(bad).await.unwrap();
            let e = s.message().await.unwrap_err();
            assert_eq!(e.code(), Code::InvalidArgument, "{e:?}");
            assert!(e.message().starts_with(msg), "{}", e.message());
        }
        // An outcome the command cannot have had.
        let (tx, mut s) = open_drive(&mut c, start.clone(), None).await;
        let cmd = next_command(&mut s).await;
        let (wrong, msg) = if cmd.action == 0 {
            (v1::Outcome::Turned, "a forward cannot have turned")
        } else {
            (v1::Outcome::Moved, "cannot have moved")
        };
        tx.send(report(1, wrong)).await.unwrap();
        let e = s.message().await.unwrap_err();
        assert_eq!(e.code(), Code::InvalidArgument, "{e:?}");
        assert!(
            e.message().starts_with("report.outcome at step 1: a "),
            "{e:?}"
        );
        assert!(e.message().contains(msg), "{e:?}");
        // A start that does not fit, or a session that does not begin with one.
        for (bad, msg) in [
            (
                v1::DriveStart {
                    max_steps: 1_000_001,
                    ..start.clone()
                },
                "start.max_steps: 1000001, at most 1000000",
            ),
            (
                v1::DriveStart {
                    start_heading: 9,
                    ..start.clone()
                },
                "start.start_heading: 9 is not a heading",
            ),
        ] {
            let (_tx, mut s) = open_drive(&mut c, bad, None).await;
            let e = s.message().await.unwrap_err();
            assert_eq!(e.code(), Code::InvalidArgument, "{e:?}");
            assert!(e.message().starts_with(msg), "{e:?}");
        }
        let (tx, rx) = tokio::sync::mpsc::channel(1);
        tx.send(report(1, v1::Outcome::Moved)).await.unwrap();
        let mut s = c
            .drive(tokio_stream::wrappers::ReceiverStream::new(rx))
            .await
            .unwrap()
            .into_inner();
        let e = s.message().await.unwrap_err();
        assert_eq!(e.code(), Code::InvalidArgument, "{e:?}");
        assert!(
            e.message().starts_with("the first message must be start"),
            "{e:?}"
        );
        // Stop, or the client's end of the stream, ends the episode where
        // it is, as stopped.
        for half_close in [false, true] {
            let (tx, mut s) = open_drive(&mut c, start.clone(), None).await;
            let cmd = next_command(&mut s).await;
            let outcome = if cmd.action == 0 {
                v1::Outcome::Moved
            } else {
                v1::Outcome::Turned
            };
            tx.send(report(1, outcome)).await.unwrap();
            next_command(&mut s).await;
            if half_close {
                drop(tx);
            } else {
                tx.send(v1::DriveRequest {
                    kind: Some(v1::drive_request::Kind::Stop(v1::DriveStop {})),
                })
                .await
                .unwrap();
            }
            let end = match s.message().await.unwrap().unwrap().kind {
                Some(v1::drive_response::Kind::End(e)) => e,
                other => panic!("{other:?}"),
            };
            assert_eq!(end.reason, v1::EndReason::Stopped as i32, "{end:?}");
            assert_eq!(end.steps, 1, "{end:?}");
            assert!(s.message().await.unwrap().is_none(), "the stream ends");
        }
        let (_tx, mut s) = open_drive(
            &mut c,
            v1::DriveStart {
                view: "allocentric".into(),
                ..start.clone()
            },
            None,
        )
        .await;
        let e = s.message().await.unwrap_err();
        assert_eq!(e.code(), Code::FailedPrecondition, "{e:?}");
        assert!(
            e.message().contains("takes egocentric observations"),
            "{}",
            e.message()
        );
        // A long value is quoted in part: the whole would not fit the
        // header that carries the message.
        let (_tx, mut s) = open_drive(
            &mut c,
            v1::DriveStart {
                view: "x".repeat(20_000),
                ..start.clone()
            },
            None,
        )
        .await;
        let e = s.message().await.unwrap_err();
        assert_eq!(e.code(), Code::InvalidArgument, "{e:?}");
        assert!(
            e.message().starts_with(&format!(
                "start.view: unknown view {:?}… (20000 bytes)",
                "x".repeat(64)
            )),
            "{}",
            &e.message()[..e.message().len().min(300)]
        );

        // The call's deadline covers the whole session: the robot never
        // reports, and the call ends when its deadline does (on a slow
        // machine, maybe before the first command).
        let (_tx, mut s) = open_drive(&mut c, start, Some(Duration::from_secs(2))).await;
        let e = loop {
            match s.message().await {
                Ok(Some(_)) => {}
                Ok(None) => panic!("the session ended without its deadline"),
                Err(e) => break e,
            }
        };
        assert_eq!(e.code(), Code::DeadlineExceeded, "{e:?}");
    });
    // A robot that goes quiet past --session-idle loses its session.
    let quick = serve(&ckpt, &["--session-idle", "2"]);
    runtime().block_on(async {
        let mut c = PolicyClient::new(connect(&quick.addr).await);
        let start = v1::DriveStart::default();
        let (_tx, mut s) = open_drive(&mut c, start, None).await;
        next_command(&mut s).await;
        let e = s.message().await.unwrap_err();
        assert_eq!(e.code(), Code::DeadlineExceeded, "{e:?}");
        assert!(
            e.message()
                .starts_with("no message for 2 s: the session is closed"),
            "{e:?}"
        );
        let t = Instant::now();
        while c
            .info(v1::InfoRequest {})
            .await
            .unwrap()
            .into_inner()
            .drive_sessions
            > 0
        {
            assert!(
                t.elapsed() < Duration::from_secs(10),
                "the session was not freed"
            );
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    });
}

/// `python3` with grpcio and grpcio-tools, or why not.
fn python() -> Result<PathBuf, String> {
    let py = PathBuf::from(std::env::var_os("SWEEP_PYTHON").unwrap_or_else(|| "python3".into()));
    match Command::new(&py)
        .args(["-c", "import grpc, grpc_tools"])
        .output()
    {
        Ok(o) if o.status.success() => Ok(py),
        Ok(o) => Err(String::from_utf8_lossy(&o.stderr).trim().to_string()),
        Err(e) => Err(format!("{}: {e}", py.display())),
    }
}

#[test]
fn the_python_client_drives_episodes_as_eval_counts_them() {
    let py = match python() {
        Ok(p) => p,
        Err(why) if std::env::var_os("SWEEP_REQUIRE_PYTHON").is_none() => {
            crate::skipped(&format!(
                "no Python with grpcio ({why}); \
                 pip install -r deploy/clients/python/requirements.txt"
            ));
            return;
        }
        Err(why) => panic!("SWEEP_REQUIRE_PYTHON is set, but: {why}"),
    };
    let dir = tempfile::tempdir().unwrap();
    let ckpt = dir.path().join("ckpt");
    write_bouncer(&ckpt, 3);
    let server = serve(&ckpt, &[]);
    let client =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/clients/python/sweep_drive.py");
    let agent = format!("dqn:{}", ckpt.display());
    // Three generated rooms, and one the robot completes.
    let corridor = dir.path().join("corridor.room");
    std::fs::write(&corridor, "; a corridor\n######\n#>...#\n######\n").unwrap();
    for seed in [11, 12, 13, 0] {
        let room = if seed == 0 {
            corridor.clone()
        } else {
            let room = dir.path().join(format!("r{seed}.room"));
            let seed = seed.to_string();
            sweep_ok(&["room", "--seed", &seed, "--out", path_str(&room)]);
            room
        };
        let start = Instant::now();
        let out = loop {
            let out = Command::new(&py)
                .arg(&client)
                .args(["--server", &server.addr, "--json", path_str(&room)])
                .output()
                .unwrap();
            let err = String::from_utf8_lossy(&out.stderr);
            // The server may still be starting.
            if out.status.success()
                || !err.contains("UNAVAILABLE")
                || start.elapsed() > Duration::from_secs(20)
            {
                break out;
            }
            std::thread::sleep(Duration::from_millis(100));
        };
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(out.status.success(), "{err}");
        let got: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        assert_eq!(got["server_agrees"], true, "{got}");
        let eval: serde_json::Value = serde_json::from_str(&sweep_ok(&[
            "eval",
            "--agent",
            &agent,
            "--rooms",
            path_str(&room),
            "--format",
            "json",
        ]))
        .unwrap();
        let number = |v: &serde_json::Value, k: &str| v[k].as_f64().unwrap();
        let cov = number(&got, "coverage_percent");
        assert!(
            (cov - number(&eval, "coverage_mean")).abs() < 1e-9,
            "{got} vs {eval}"
        );
        let col = number(&got, "collisions");
        assert_eq!(col, number(&eval, "collisions_mean"), "{got} vs {eval}");
        assert_eq!(number(&got, "steps"), number(&eval, "steps_mean"));
        if seed == 0 {
            assert_eq!(got["end_reason"], "END_REASON_COMPLETE", "{got}");
            assert_eq!(got["complete"], true, "{got}");
            assert_eq!(number(&got, "steps"), 3.0, "{got}");
        } else {
            // Every outcome a robot reports happened.
            assert!(col > 0.0 && number(&got, "visited_cells") > 10.0, "{got}");
        }
    }
    // Malformed single calls from Python (the server is up by now): refused
    // by name, and the server goes on serving.
    let act = client.with_file_name("sweep_act.py");
    for (args, says) in [
        (
            &["--cells", "80"][..],
            "INVALID_ARGUMENT: observation.cells: 80 values",
        ),
        (
            &["--set", "12=7"][..],
            "INVALID_ARGUMENT: observation.cells[12]: 7 is not",
        ),
        (
            &["--time", "nan"][..],
            "INVALID_ARGUMENT: observation.time: NaN is not finite",
        ),
        (&["--time", "0.5"][..], "(Q: forward"),
        // Out of what the field holds: the client's own usage error, not
        // protobuf's exception.
        (
            &["--cells", "-1"][..],
            "argument --cells: -1 is not in 0..1048576",
        ),
        (
            &["--cells", "x"][..],
            "argument --cells: 'x' is not an integer",
        ),
    ] {
        let out = Command::new(&py)
            .arg(&act)
            .args(["--server", &server.addr])
            .args(args)
            .output()
            .unwrap();
        let text = String::from_utf8_lossy(if out.status.success() {
            &out.stdout
        } else {
            &out.stderr
        })
        .to_string();
        assert!(text.contains(says), "{args:?}: {text}");
    }
    let out = Command::new(&py)
        .arg(&client)
        .args(["--server", &server.addr, "--max-steps", "4294967296"])
        .arg(&corridor)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains("argument --max-steps: 4294967296 is not in 0..4294967295"),
        "{err}"
    );
}

/// A hand-made network of the hybrid layout that takes the search hint's
/// action: the `frontier` planner, as a network.
fn write_hint_follower(dir: &Path, layout: &ObsLayout) {
    use shared::model::{ACTIONS, HIDDEN};
    let inputs = layout.inputs();
    let hint = layout.exact_inputs() - ACTIONS;
    let mut p = vec![0f32; PaperMlp::params_for(inputs, HIDDEN)];
    let (w1, rest) = p.split_at_mut(inputs * HIDDEN);
    let (_b1, rest) = rest.split_at_mut(HIDDEN);
    let (w2, _b2) = rest.split_at_mut(HIDDEN * ACTIONS);
    for a in 0..ACTIONS {
        w1[(hint + a) * HIDDEN + a] = 1.0;
        w2[a * ACTIONS + a] = 1.0;
    }
    let net = PaperMlp::from_flat(layout, &p).unwrap();
    std::fs::create_dir_all(dir).unwrap();
    std::fs::write(
        dir.join("weights.sweepnet"),
        encode(&net.into(), *layout, 5),
    )
    .unwrap();
}

/// Drives a simulated robot in `room` through a Drive session: the robot
/// does what it is told and reports what happened.
async fn drive_room(
    c: &mut PolicyClient<Channel>,
    room: &shared::Room,
) -> Result<v1::DriveEnd, tonic::Status> {
    let mut env = shared::env::Env::new(room, 1800);
    let start = v1::DriveStart {
        start_heading: room.heading().index() as i32,
        free_cells: room.free_cells() as u32,
        ..v1::DriveStart::default()
    };
    let (tx, mut stream) = try_drive(c, start, None).await?;
    loop {
        let command = match stream.message().await?.and_then(|m| m.kind) {
            Some(v1::drive_response::Kind::Command(command)) => command,
            Some(v1::drive_response::Kind::End(end)) => return Ok(end),
            None => panic!("the stream ended without an end"),
        };
        let action = shared::Action::from_index(command.action as usize).unwrap();
        let r = env.step(action).unwrap();
        let outcome =
            learner::serve::drive::outcome_to_wire(shared::tracker::Outcome::of(action, &r));
        tx.send(report(command.step, outcome)).await.unwrap();
    }
}

#[test]
fn a_hybrid_network_drives_a_robot_as_eval_runs_it_and_act_refuses_it() {
    let dir = tempfile::tempdir().unwrap();
    let ckpt = dir.path().join("hybrid");
    let layout: ObsLayout = "egocentric+split+frontier+bump+hint=planner+mask"
        .parse()
        .unwrap();
    write_hint_follower(&ckpt, &layout);
    let agent = format!("dqn:{}", ckpt.display());
    let server = serve(&ckpt, &[]);
    runtime().block_on(async {
        let mut c = PolicyClient::new(connect(&server.addr).await);
        let info = c.info(v1::InfoRequest {}).await.unwrap().into_inner();
        assert_eq!(info.view, layout.name());
        // Info.view passed on as the session's view is the served one.
        let start = v1::DriveStart {
            view: info.view.clone(),
            ..Default::default()
        };
        let (_tx, mut s) = open_drive(&mut c, start, None).await;
        assert_eq!(next_command(&mut s).await.step, 1);
        // Act and ActBatch carry only the paper's observation.
        let e = act(&mut c, observation(0)).await.unwrap_err();
        assert_eq!(e.code(), Code::FailedPrecondition, "{e:?}");
        assert!(
            e.message().contains(&layout.name()) && e.message().contains("Drive"),
            "{e:?}"
        );
        let e = c
            .act_batch(v1::ActBatchRequest {
                observations: vec![observation(1)],
                packed: None,
            })
            .await
            .unwrap_err();
        assert_eq!(e.code(), Code::FailedPrecondition, "{e:?}");
        // A Drive session builds the whole observation, search hint
        // included, from the robot's reports: the episode is the one `sweep
        // eval` runs in the simulator, and, since this network takes the
        // hint, the planner's own.
        for seed in [21, 22, 23] {
            let room = shared::generator::generate(seed, 0).room;
            let file = dir.path().join(format!("r{seed}.room"));
            std::fs::write(&file, shared::room_file::to_text(&room, &[])).unwrap();
            let got = drive_room(&mut c, &room).await.unwrap();
            assert_eq!(got.reason, v1::EndReason::Complete as i32, "{got:?}");
            for agent in [agent.as_str(), "frontier"] {
                let eval: serde_json::Value = serde_json::from_str(&sweep_ok(&[
                    "eval",
                    "--agent",
                    agent,
                    "--rooms",
                    path_str(&file),
                    "--format",
                    "json",
                ]))
                .unwrap();
                let number = |k: &str| eval[k].as_f64().unwrap();
                assert_eq!(
                    (f64::from(got.steps), f64::from(got.collisions)),
                    (number("steps_mean"), number("collisions_mean")),
                    "{agent} on room {seed}: {got:?} vs {eval}"
                );
                assert_eq!(number("coverage_mean"), 100.0, "{eval}");
            }
        }
        // The planner's map is bounded: a corridor longer than it ends the
        // session, saying why.
        let corridor = format!(
            "{wall}\n#>{free}#\n{wall}\n",
            wall = "#".repeat(142),
            free = ".".repeat(139)
        );
        let room = shared::room_file::parse(&corridor, "corridor.room").unwrap();
        let e = drive_room(&mut c, &room).await.unwrap_err();
        assert_eq!(e.code(), Code::ResourceExhausted, "{e:?}");
        assert!(e.message().contains("at most 126 x 126"), "{e:?}");
        // None of it was the client's bad input: the server still answers.
        assert_eq!(
            c.info(v1::InfoRequest {})
                .await
                .unwrap()
                .into_inner()
                .invalid_requests,
            0
        );
        let (_tx, mut s) = open_drive(
            &mut c,
            v1::DriveStart {
                free_cells: 65_537,
                ..Default::default()
            },
            None,
        )
        .await;
        let e = s.message().await.unwrap_err();
        assert!(e.message().starts_with("start.free_cells: 65537"), "{e:?}");
        let wrong = v1::DriveStart {
            view: format!("{}+x", info.view),
            ..Default::default()
        };
        let (_tx, mut s) = open_drive(&mut c, wrong, None).await;
        let e = s.message().await.unwrap_err();
        assert!(e.message().contains("or the served layout"), "{e:?}");
    });
}
