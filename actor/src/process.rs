//! An actor process: register with the learner, follow its weights, step K
//! environments ε-greedily and stream the transitions, reconnecting with
//! backoff when the learner goes away.

use crate::link::{self, LinkError, Policy, PolicyCell, Registration};
use crate::sink::{GrpcSink, OutBatch, Sink, SinkError};
use crate::{EpisodeReport, RolloutConfig, VecRollout};
use shared::View;
use shared::observation::ObsLayout;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};
use thiserror::Error;

/// How transitions leave this actor.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ActorTransport {
    /// iceoryx2 shared memory (the learner must be on this host).
    Shm,
    /// The gRPC stream.
    Grpc,
}

impl ActorTransport {
    pub fn name(self) -> &'static str {
        match self {
            ActorTransport::Shm => "shm",
            ActorTransport::Grpc => "grpc",
        }
    }
}

/// `sweep actor` / `sweep-actor` flags.
#[derive(Debug, Clone, clap::Args)]
pub struct ActorArgs {
    /// The learner's gRPC address (registration and weights travel over it
    /// whatever the transport).
    #[arg(long, default_value = "http://127.0.0.1:50051")]
    pub learner: String,
    /// How to send transitions.
    #[arg(long, value_enum, default_value = "grpc")]
    pub transport: ActorTransport,
    /// Join only this run (by id); default: the learner's run.
    #[arg(long, default_value = "")]
    pub run_id: String,
    /// Insist on this many environments (registration fails if the learner
    /// wants another number); default: the learner's.
    #[arg(long)]
    pub envs: Option<u32>,
    /// Insist on this observation view.
    #[arg(long)]
    pub view: Option<View>,
    /// A name for the learner's counters [default: host:pid].
    #[arg(long)]
    pub name: Option<String>,
    /// Keep trying to reach a missing learner this long, in seconds.
    #[arg(long, default_value_t = 300)]
    pub retry_for: u64,
    #[command(flatten)]
    pub credentials: crate::credentials::ClientArgs,
    /// Stop when stdin closes (set by the learner for the actors it starts,
    /// so that none outlives it).
    #[arg(long, hide = true)]
    pub exit_with_stdin: bool,
}

/// Sets `stop` on SIGINT/SIGTERM and, if asked, when stdin closes; names
/// the process first, so that the threads it starts take the name.
pub fn stop_signals(args: &ActorArgs) -> Arc<AtomicBool> {
    name_from_arg0();
    let stop = Arc::new(AtomicBool::new(false));
    let s = stop.clone();
    if let Err(e) = crate::signals::on_signals(s) {
        tracing::warn!("cannot catch SIGINT/SIGTERM: {e}");
    }
    if args.exit_with_stdin {
        let s = stop.clone();
        std::thread::spawn(move || {
            let mut sink = Vec::new();
            let _ = std::io::Read::read_to_end(&mut std::io::stdin(), &mut sink);
            s.store(true, Ordering::SeqCst);
        });
    }
    stop
}

#[derive(Debug, Error)]
pub enum ActorError {
    #[error(transparent)]
    Link(#[from] LinkError),
    #[error("the shared-memory transport: {0}")]
    Shm(String),
    #[error("cannot start the async runtime: {0}")]
    Runtime(#[from] std::io::Error),
    #[error(transparent)]
    Credentials(#[from] crate::credentials::CredentialsError),
    #[error("the learner's run does not fit this actor: {0}")]
    Mismatch(String),
    #[error("{0}")]
    Usage(String),
}

impl ActorError {
    /// The exit status `sweep actor` and `sweep-actor` end with (see
    /// [`exit_code`]), 1 for what it does not name.
    pub fn exit_code(&self) -> u8 {
        match self {
            ActorError::Usage(_) => Some(64),
            ActorError::Link(e) => exit_code(e),
            ActorError::Credentials(e) => exit_code(e),
            _ => None,
        }
        .unwrap_or(1)
    }
}

/// The exit status for this crate's errors, as `sweep`'s README says:
/// EX_USAGE for a bad address or token, EX_IOERR for a file that cannot be
/// read; `None` for the others (and for errors of other crates).
pub fn exit_code(e: &(dyn std::error::Error + 'static)) -> Option<u8> {
    use crate::credentials::CredentialsError;
    if let Some(e) = e.downcast_ref::<ActorError>() {
        return Some(e.exit_code());
    }
    match e.downcast_ref::<CredentialsError>() {
        Some(CredentialsError::Read { .. }) => return Some(74),
        Some(_) => return Some(64),
        None => {}
    }
    match e.downcast_ref::<LinkError>() {
        Some(LinkError::Address { .. }) => Some(64),
        _ => None,
    }
}

/// What one registration session handed to its transport: printed as a JSON
/// line on stdout when it ends, so that a supervisor (and tests) can check
/// the learner's counts. They match for a session that ends with the run; for
/// a session cut off mid-way they may differ by the batches in flight: queued
/// (gRPC) but never arrived, or sent in part (the messages or records of a
/// batch that failed midway: not counted here, received there).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct SessionSummary {
    pub actor_id: u32,
    pub run_id: String,
    pub transport: &'static str,
    pub sent_transitions: u64,
    pub sent_batches: u64,
    pub episodes: u64,
    pub ended: &'static str,
}

impl SessionSummary {
    pub fn json(&self) -> String {
        format!(
            "{{\"kind\":\"actor_session\",\"actor_id\":{},\"run_id\":{:?},\"transport\":\"{}\",\"sent_transitions\":{},\"sent_batches\":{},\"episodes\":{},\"ended\":\"{}\"}}",
            self.actor_id,
            self.run_id,
            self.transport,
            self.sent_transitions,
            self.sent_batches,
            self.episodes,
            self.ended
        )
    }
}

#[derive(Debug)]
enum Ended {
    RunOver,
    Stopped,
    Lost(String),
    /// The learner asks for what this actor cannot do: registering again
    /// would only be told the same.
    Mismatch(String),
}

/// A process started from `/proc/self/exe` (as the learner starts its
/// actors, so that a rebuilt binary does not replace them) is named `exe`:
/// it takes its `argv[0]` as its name, so that `pgrep sweep`, `top` and `ps
/// -C sweep` find it.
fn name_from_arg0() {
    let comm = std::path::Path::new("/proc/self/comm");
    if std::fs::read_to_string(comm).is_ok_and(|c| c.trim_end() == "exe")
        && let Some(arg0) = std::env::args_os().next()
        && let Some(name) = std::path::Path::new(&arg0).file_name()
    {
        // The kernel keeps 15 bytes of it.
        let name: Vec<u8> = name.as_encoded_bytes().iter().copied().take(15).collect();
        let _ = std::fs::write(comm, name);
    }
}

/// Runs the actor until the run is over or `stop` is set; reconnects when
/// the learner goes away, and gives up after `--retry-for` without one.
pub fn run(args: &ActorArgs, stop: &Arc<AtomicBool>) -> Result<(), ActorError> {
    // Here, not after minutes of retries against a learner that refuses it.
    if let Some(n) = args.envs
        && !(1..=MAX_ENVS).contains(&n)
    {
        return Err(ActorError::Usage(format!("--envs {n}: 1 to {MAX_ENVS}")));
    }
    args.credentials.apply()?;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .thread_name("actor-io")
        .enable_all()
        .build()?;
    let reg = Registration {
        run_id: args.run_id.clone(),
        name: args.name.clone().unwrap_or_else(default_name),
        transport: args.transport.name(),
        view: args.view,
        envs: args.envs,
        max_steps: None,
    };
    let stopped = || stop.load(Ordering::SeqCst);
    // After a session lost soon after it began (a learner that accepts and
    // then fails), a pause before registering again, or that is a loop.
    let mut pause = Duration::ZERO;
    loop {
        let resume_at = Instant::now() + pause;
        while Instant::now() < resume_at {
            if stopped() {
                return Ok(());
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        let retry = Duration::from_secs(args.retry_for);
        let (client, r) = match rt.block_on(link::register(&args.learner, &reg, retry, &stopped)) {
            Ok(ok) => ok,
            Err(LinkError::GaveUp { .. }) if stopped() => return Ok(()),
            Err(e) => return Err(e.into()),
        };
        tracing::info!(actor_id = r.actor_id, run = %r.run_id, envs = r.envs, "registered");
        let cell = Arc::new(PolicyCell::default());
        // Over shared memory the weights come on the slice service; the gRPC
        // stream then only tells that the learner lives and when it is over.
        let control_only = args.transport == ActorTransport::Shm;
        let follow = rt.spawn(link::follow_weights(
            client.clone(),
            r.actor_id,
            r.session_key,
            control_only,
            cell.clone(),
        ));
        let sink: Box<dyn Sink> = match args.transport {
            ActorTransport::Grpc => {
                Box::new(GrpcSink::open(&rt, client, r.actor_id, r.session_key))
            }
            ActorTransport::Shm => Box::new(
                crate::shm::ShmSink::open(&r, cell.clone(), stop.clone())
                    .map_err(|e| ActorError::Shm(e.to_string()))?,
            ),
        };
        let mut summary = SessionSummary {
            actor_id: r.actor_id,
            run_id: r.run_id.clone(),
            transport: args.transport.name(),
            ..SessionSummary::default()
        };
        let began = Instant::now();
        let ended = session(&r, &cell, sink, stop, &mut summary);
        // Its stream would stay open as long as the learner lives.
        follow.abort();
        summary.ended = match &ended {
            Ended::RunOver => "run_over",
            Ended::Stopped => "stopped",
            Ended::Lost(_) => "lost",
            Ended::Mismatch(_) => "mismatch",
        };
        // Not println!: a learner gone with the pipe must not make this a
        // panic; the summary is then for no one.
        let _ = std::io::Write::write_fmt(
            &mut std::io::stdout().lock(),
            format_args!("{}\n", summary.json()),
        );
        match ended {
            Ended::RunOver | Ended::Stopped => return Ok(()),
            Ended::Mismatch(why) => return Err(ActorError::Mismatch(why)),
            Ended::Lost(_) if stopped() => return Ok(()),
            Ended::Lost(why) => {
                pause = if began.elapsed() < SHORT_SESSION {
                    (pause * 2).clamp(Duration::from_millis(100), Duration::from_secs(2))
                } else {
                    Duration::ZERO
                };
                tracing::warn!(%why, ?pause, "lost the learner; reconnecting");
            }
        }
    }
}

fn default_name() -> String {
    let host = std::fs::read_to_string("/etc/hostname")
        .map(|h| h.trim().to_string())
        .unwrap_or_else(|_| "actor".into());
    format!("{host}:{}", std::process::id())
}

/// A session lost sooner than this is followed by a pause before the next.
const SHORT_SESSION: Duration = Duration::from_secs(5);

/// The most environments and transitions per batch a learner may ask of an
/// actor: far above any run's, and below what would exhaust its memory.
pub const MAX_ENVS: u32 = 1 << 16;
const MAX_BATCH: u32 = 1 << 20;

/// One registration: steps and streams until the run ends, the actor is
/// stopped, the link breaks, or the learner asks for what it cannot do.
fn session(
    r: &proto::v1::RegisterResponse,
    cell: &PolicyCell,
    mut sink: Box<dyn Sink>,
    stop: &AtomicBool,
    summary: &mut SessionSummary,
) -> Ended {
    let layout = match r.view.parse::<ObsLayout>() {
        Ok(v) => v,
        Err(e) => return Ended::Mismatch(format!("the learner's observation layout: {e}")),
    };
    if ![r.step_penalty, r.hint_bonus, r.gamma]
        .iter()
        .all(|v| v.is_finite() && *v >= 0.0)
        || r.gamma > 1.0
        || r.n_steps as usize > shared::transition::Transition::MAX_STEPS
    {
        return Ended::Mismatch(format!(
            "the learner's reward settings (step penalty {}, hint bonus {}, {} steps, gamma {})",
            r.step_penalty, r.hint_bonus, r.n_steps, r.gamma
        ));
    }
    if r.max_steps == 0 {
        return Ended::Mismatch("the learner's episodes have max_steps = 0".into());
    }
    if r.envs > MAX_ENVS || r.batch_size > MAX_BATCH {
        return Ended::Mismatch(format!(
            "{} environments and batches of {} (at most {MAX_ENVS} and {MAX_BATCH})",
            r.envs, r.batch_size
        ));
    }
    // Wait for the first weights: acting before them would waste episodes.
    let start = Instant::now();
    // Weights for another layout would be read with the wrong inputs.
    let fits = |p: &Policy| -> Result<(), Ended> {
        if p.layout == layout {
            Ok(())
        } else {
            Err(Ended::Mismatch(format!(
                "weights version {} take the {} observation, but the learner registered {layout}",
                p.version, p.layout
            )))
        }
    };
    let mut policy = loop {
        sink.poll();
        if let Some(p) = cell.get() {
            if let Err(e) = fits(&p) {
                return e;
            }
            break p;
        }
        if stop.load(Ordering::SeqCst) {
            return finish(sink, Ended::Stopped, stop);
        }
        if let Some(why) = cell.refused() {
            return refused(why);
        }
        if cell.run_over() {
            return finish(sink, Ended::RunOver, stop);
        }
        if let Some(why) = cell.lost() {
            return Ended::Lost(why);
        }
        if start.elapsed() > Duration::from_secs(30) {
            return Ended::Lost("no weights within 30 s".into());
        }
        std::thread::sleep(Duration::from_millis(2));
    };
    let mut rollout = VecRollout::new(RolloutConfig {
        envs: r.envs.max(1) as usize,
        max_steps: r.max_steps,
        layout,
        step_penalty: r.step_penalty,
        hint_bonus: r.hint_bonus,
        n_steps: r.n_steps.max(1) as usize,
        gamma: r.gamma,
        priorities: r.actor_priorities,
        seed: r.seed,
    });
    let batch = (r.batch_size.max(1) as usize).max(r.envs as usize);
    let mut transitions = Vec::with_capacity(batch + r.envs as usize);
    let mut episodes: Vec<EpisodeReport> = Vec::new();
    let mut oldest = u64::MAX;
    // The versions of the steps whose transitions may still be on their way
    // out (an n-step return's, one held for its priority): a batch reports
    // the oldest version among its transitions' actions.
    let lag = rollout.lag();
    let mut recent: std::collections::VecDeque<u64> =
        std::collections::VecDeque::with_capacity(lag);
    let mut seen = None;
    loop {
        if stop.load(Ordering::SeqCst) {
            return finish(sink, Ended::Stopped, stop);
        }
        // The locks only when something changed (most steps skip them).
        let generation = cell.generation();
        if seen != Some(generation) {
            seen = Some(generation);
            if let Some(why) = cell.refused() {
                return refused(why);
            }
            if let Some(why) = cell.lost() {
                return Ended::Lost(why);
            }
            if cell.run_over() {
                return finish(sink, Ended::RunOver, stop);
            }
            if let Some(p) = cell.get() {
                if let Err(e) = fits(&p) {
                    return e;
                }
                policy = p;
            }
        }
        oldest = oldest.min(policy.version);
        if lag > 0 {
            if recent.len() == lag {
                recent.pop_front();
            }
            recent.push_back(policy.version);
        }
        rollout.step(
            &policy.net,
            policy.version,
            policy.epsilon,
            &mut transitions,
            &mut episodes,
        );
        if transitions.len() >= batch {
            let out = OutBatch {
                weights_version: oldest,
                transitions: &transitions,
                episodes: &episodes,
            };
            match sink.send(&out) {
                Ok(()) => {
                    summary.sent_batches += 1;
                    summary.sent_transitions += transitions.len() as u64;
                    summary.episodes += episodes.len() as u64;
                }
                // A sink waiting for room gives up when asked to stop.
                Err(SinkError::Gone(_)) if stop.load(Ordering::SeqCst) => return Ended::Stopped,
                Err(SinkError::Gone(why)) => return Ended::Lost(why),
            }
            transitions.clear();
            episodes.clear();
            // The steps whose transitions are not out yet count for the next.
            oldest = recent.iter().copied().min().unwrap_or(u64::MAX);
        }
    }
}

/// Ends the stream with its last batch. An actor asked to stop has stopped,
/// and a run that is over is over, even where that last batch found no room
/// (a full shared-memory queue, a learner that stopped taking records): only
/// a session cut off otherwise is lost, and joined again.
fn finish(sink: Box<dyn Sink>, ended: Ended, stop: &AtomicBool) -> Ended {
    match sink.finish() {
        Ok(()) => ended,
        Err(_) if stop.load(Ordering::SeqCst) => Ended::Stopped,
        Err(SinkError::Gone(why)) if matches!(ended, Ended::RunOver) => {
            tracing::warn!(%why, "the run is over; its last batch did not get through");
            Ended::RunOver
        }
        Err(SinkError::Gone(why)) => Ended::Lost(why),
    }
}

/// Weights this actor cannot read: another build's format or model.
fn refused(why: String) -> Ended {
    Ended::Mismatch(format!(
        "the learner's weights cannot be used by this actor ({why}): is the learner \
         another version of sweep?"
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use proto::v1::{self as v1, learner_server::Learner};
    use std::sync::atomic::AtomicU32;
    use tonic::{Request, Response, Status, Streaming};

    /// A learner of another build: it registers actors, then sends weights
    /// in a format they cannot read.
    struct Skewed {
        registrations: Arc<AtomicU32>,
    }

    type Weights =
        std::pin::Pin<Box<dyn tokio_stream::Stream<Item = Result<v1::Weights, Status>> + Send>>;

    #[tonic::async_trait]
    impl Learner for Skewed {
        async fn register(
            &self,
            _: Request<v1::RegisterRequest>,
        ) -> Result<Response<v1::RegisterResponse>, Status> {
            let id = self.registrations.fetch_add(1, Ordering::SeqCst) + 1;
            Ok(Response::new(v1::RegisterResponse {
                run_id: "skewed".into(),
                actor_id: id,
                envs: 1,
                max_steps: 100,
                view: "egocentric".into(),
                batch_size: 64,
                n_steps: 1,
                gamma: 0.99,
                ..Default::default()
            }))
        }

        async fn stream_transitions(
            &self,
            request: Request<Streaming<v1::TransitionBatch>>,
        ) -> Result<Response<v1::StreamSummary>, Status> {
            let mut s = request.into_inner();
            while s.message().await?.is_some() {}
            Ok(Response::new(v1::StreamSummary::default()))
        }

        type StreamWeightsStream = Weights;

        async fn stream_weights(
            &self,
            _: Request<v1::WeightsRequest>,
        ) -> Result<Response<Weights>, Status> {
            use tokio_stream::StreamExt;
            let w = v1::Weights {
                version: 1,
                epsilon: 0.5,
                weights: b"SWEEPNET from a later format".to_vec().into(),
                run_over: false,
            };
            let stream = tokio_stream::once(Ok(w)).chain(tokio_stream::pending());
            Ok(Response::new(Box::pin(stream)))
        }

        async fn stats(
            &self,
            _: Request<v1::StatsRequest>,
        ) -> Result<Response<v1::StatsResponse>, Status> {
            Err(Status::unimplemented("stats"))
        }
    }

    #[derive(clap::Parser)]
    struct Cli {
        #[command(flatten)]
        actor: ActorArgs,
    }

    #[test]
    fn weights_it_cannot_read_end_the_actor_after_one_registration() {
        use clap::Parser;
        let rt = tokio::runtime::Runtime::new().unwrap();
        let listener = rt
            .block_on(tokio::net::TcpListener::bind("127.0.0.1:0"))
            .unwrap();
        let addr = listener.local_addr().unwrap();
        let registrations = Arc::new(AtomicU32::new(0));
        let learner = Skewed {
            registrations: registrations.clone(),
        };
        rt.spawn(
            tonic::transport::Server::builder()
                .add_service(v1::learner_server::LearnerServer::new(learner))
                .serve_with_incoming(tokio_stream::wrappers::TcpListenerStream::new(listener)),
        );
        let args = Cli::parse_from(["sweep-actor", "--learner", &format!("http://{addr}")]).actor;
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            let _ = tx.send(run(&args, &Arc::new(AtomicBool::new(false))));
        });
        // Before, the actor registered again at once, for ever.
        let ended = rx
            .recv_timeout(Duration::from_secs(20))
            .expect("the actor gives up");
        match ended {
            Err(ActorError::Mismatch(why)) => assert!(why.contains("cannot be used"), "{why}"),
            other => panic!("{other:?}"),
        }
        assert_eq!(registrations.load(Ordering::SeqCst), 1);
    }

    /// A sink whose last batch finds no room: a full shared-memory queue.
    struct Full;

    impl Sink for Full {
        fn send(&mut self, _: &OutBatch<'_>) -> Result<(), SinkError> {
            Err(SinkError::Gone("no room".into()))
        }
        fn finish(self: Box<Self>) -> Result<(), SinkError> {
            Err(SinkError::Gone("no room".into()))
        }
    }

    #[test]
    fn a_stop_is_a_stop_even_when_the_last_batch_finds_no_room() {
        let stop = AtomicBool::new(true);
        assert!(matches!(
            finish(Box::new(Full), Ended::Stopped, &stop),
            Ended::Stopped
        ));
        // The run is over: the actor is done, not cut off.
        let stop = AtomicBool::new(false);
        assert!(matches!(
            finish(Box::new(Full), Ended::RunOver, &stop),
            Ended::RunOver
        ));
        // Otherwise the learner is gone, and the actor joins again.
        assert!(matches!(
            finish(Box::new(Full), Ended::Lost("cut".into()), &stop),
            Ended::Lost(_)
        ));
    }
}
