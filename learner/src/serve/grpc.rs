//! The `Learner` gRPC service: registration, transition streams, weights
//! streams and stats, with health and reflection beside it.

use super::hub::{DropReason, Hub, Ingress, RegisterError, SessionError};
use super::server::{drained, health_and_reflection, incoming, secured};
use actor::wire;
use proto::v1;
use proto::v1::learner_server::{Learner, LearnerServer};
use shared::env::OBS_LEN;
use shared::error_text::quoted;
use shared::transition::{LAYOUT_VERSION, PACKED_SIZE, Transition};
use std::pin::Pin;
use std::sync::Arc;
use tokio_stream::Stream;
use tonic::{Request, Response, Status, Streaming};

#[derive(Debug, Clone)]
pub struct LearnerService {
    hub: Arc<Hub>,
    /// Turns true when the server shuts down: open streams end then, since
    /// an actor's would hold the graceful shutdown open for good.
    stopping: tokio::sync::watch::Receiver<bool>,
}

/// A received batch on its way into the ingress queue; if the stream's
/// future is dropped before it gets there (the actor's connection died), it
/// is counted as dropped, so that every received transition is accounted for.
struct Pending<'a> {
    hub: &'a Hub,
    actor_id: u32,
    n: u64,
}

/// The actors a transition stream carries batches of (the shipped actor's:
/// one), each counted once its first batch is accepted.
struct Connected<'a> {
    hub: &'a Hub,
    ids: Vec<u32>,
}

impl Connected<'_> {
    fn named(&mut self, id: u32) {
        if !self.ids.contains(&id) {
            self.ids.push(id);
            self.hub.stream_opened(id);
        }
    }
}

impl Drop for Connected<'_> {
    fn drop(&mut self) {
        for &id in &self.ids {
            self.hub.stream_closed(id);
        }
    }
}

impl Drop for Pending<'_> {
    fn drop(&mut self) {
        self.hub
            .dropped(self.actor_id, DropReason::Disconnected, self.n);
    }
}

/// Largest message sent or (but by the Learner service) accepted.
pub const MAX_MESSAGE: usize = 16 << 20;

/// Largest message the Learner service accepts: an actor's largest (32 Ki
/// transitions of 176 bytes, 16 Ki episode reports) is under 7 MiB, and
/// each open stream may hold one while the trainer is behind.
pub const MAX_ACTOR_MESSAGE: usize = 8 << 20;

impl LearnerService {
    /// The service over `hub`; its streams end when `stopping` turns true
    /// (never, if its sender is gone).
    pub fn server(
        hub: Arc<Hub>,
        stopping: tokio::sync::watch::Receiver<bool>,
    ) -> LearnerServer<LearnerService> {
        LearnerServer::new(LearnerService { hub, stopping })
            .max_decoding_message_size(MAX_ACTOR_MESSAGE)
            .max_encoding_message_size(MAX_MESSAGE)
    }
}

/// Compares what an actor asks for with what the learner runs.
fn check_registration(hub: &Hub, r: &v1::RegisterRequest) -> Result<&'static str, Status> {
    let info = &hub.info;
    let transport = match r.transport.as_str() {
        "grpc" => "grpc",
        "shm" if info.shm.is_some() => "shm",
        "shm" => {
            return Err(Status::failed_precondition(
                "this learner has no shared-memory transport (it runs with --transport grpc)",
            ));
        }
        other => {
            return Err(Status::invalid_argument(format!(
                "transport: {} is not grpc or shm",
                quoted(other)
            )));
        }
    };
    if r.protocol != wire::PROTOCOL {
        return Err(Status::failed_precondition(format!(
            "the actor speaks protocol {} and this learner {} (a session key with every batch): \
             run actors of the learner's build",
            r.protocol,
            wire::PROTOCOL
        )));
    }
    if !r.run_id.is_empty() && r.run_id != info.run_id {
        return Err(Status::failed_precondition(format!(
            "run id differs: the actor wants {}, this learner runs {:?}",
            quoted(&r.run_id),
            info.run_id
        )));
    }
    let layout = r
        .layout
        .as_ref()
        .ok_or_else(|| Status::invalid_argument("layout: missing"))?;
    if wire::layout_hash(layout) != r.layout_hash {
        return Err(Status::invalid_argument(
            "layout_hash does not match layout (a damaged or foreign client)",
        ));
    }
    let mut differs = Vec::new();
    if layout.transition_layout_version != LAYOUT_VERSION {
        differs.push(format!(
            "transition layout version {} (learner: {LAYOUT_VERSION})",
            layout.transition_layout_version
        ));
    }
    if layout.transition_size as usize != PACKED_SIZE {
        differs.push(format!(
            "transition size {} bytes (learner: {PACKED_SIZE})",
            layout.transition_size
        ));
    }
    if layout.observation_len as usize != OBS_LEN {
        differs.push(format!(
            "observation length {} (learner: {OBS_LEN})",
            layout.observation_len
        ));
    }
    if !layout.view.is_empty() && layout.view != info.layout.view.name() {
        differs.push(format!(
            "view {} (learner: {})",
            quoted(&layout.view),
            info.layout.view.name()
        ));
    }
    let settings = r.settings.clone().unwrap_or_default();
    if wire::settings_hash(&settings) != r.config_hash {
        return Err(Status::invalid_argument(
            "config_hash does not match settings (a damaged or foreign client)",
        ));
    }
    if let Some(envs) = settings.envs
        && envs != info.envs
    {
        differs.push(format!("envs {envs} (learner: {})", info.envs));
    }
    if let Some(m) = settings.max_steps
        && m != info.max_steps
    {
        differs.push(format!("max_steps {m} (learner: {})", info.max_steps));
    }
    // Said once where the layout already said it (as this project's actors
    // send it).
    if let Some(v) = &settings.view
        && v != info.layout.view.name()
        && *v != layout.view
    {
        differs.push(format!(
            "settings.view {} (learner: {})",
            quoted(v),
            info.layout.view.name()
        ));
    }
    if !differs.is_empty() {
        return Err(Status::failed_precondition(format!(
            "the actor does not match this learner's run: {}",
            differs.join("; ")
        )));
    }
    Ok(transport)
}

/// Checks and unpacks one batch; `Err` says what is wrong.
fn unpack(b: &v1::TransitionBatch) -> Result<Ingress, String> {
    if b.layout_version != LAYOUT_VERSION {
        return Err(format!(
            "layout_version {} (expected {LAYOUT_VERSION})",
            b.layout_version
        ));
    }
    if b.transitions.len() != b.count as usize * PACKED_SIZE {
        return Err(format!(
            "count {} does not match {} bytes of transitions",
            b.count,
            b.transitions.len()
        ));
    }
    // What an actor puts in one message at most (a batch is sent in parts).
    let (most, most_episodes) = (
        actor::sink::MESSAGE_TRANSITIONS,
        actor::sink::MESSAGE_EPISODES,
    );
    if b.count as usize > most || b.episodes.len() > most_episodes {
        return Err(format!(
            "{} transitions and {} episodes, where a message carries at most {most} and \
             {most_episodes}",
            b.count,
            b.episodes.len()
        ));
    }
    let mut transitions = Vec::new();
    Transition::unpack_all(&b.transitions, &mut transitions).map_err(|e| e.to_string())?;
    let episodes = b
        .episodes
        .iter()
        .map(wire::episode_from_wire)
        .collect::<Result<Vec<_>, _>>()?;
    Ok(Ingress {
        actor_id: b.actor_id,
        weights_version: b.weights_version,
        transitions,
        episodes,
    })
}

type WeightsStream = Pin<Box<dyn Stream<Item = Result<v1::Weights, Status>> + Send>>;

#[tonic::async_trait]
impl Learner for LearnerService {
    async fn register(
        &self,
        request: Request<v1::RegisterRequest>,
    ) -> Result<Response<v1::RegisterResponse>, Status> {
        let r = request.into_inner();
        // Bounded as every message the Policy service sends: a refusal
        // lists what differs, and a value sent can be long.
        let transport = check_registration(&self.hub, &r).map_err(|s| {
            Status::new(
                s.code(),
                shared::error_text::status_message(s.message().to_string()),
            )
        })?;
        let info = &self.hub.info;
        let session = self
            .hub
            .register(&r.actor_name, transport)
            .map_err(|e| match e {
                RegisterError::NameTooLong(_) | RegisterError::NameControl(_) => {
                    Status::invalid_argument(e.to_string())
                }
                RegisterError::Full => Status::resource_exhausted(e.to_string()),
                // The server's fault, but passing (the OS's source of
                // randomness failed once): an actor retries UNAVAILABLE.
                RegisterError::NoRandomness => Status::unavailable(e.to_string()),
            })?;
        let id = session.actor_id;
        tracing::info!(actor_id = id, name = %r.actor_name, transport, "actor registered");
        let (prefix, root) = info
            .shm
            .as_ref()
            .map(|s| (s.prefix.clone(), s.root.clone()))
            .unwrap_or_default();
        Ok(Response::new(v1::RegisterResponse {
            run_id: info.run_id.clone(),
            actor_id: id,
            envs: info.envs,
            max_steps: info.max_steps,
            view: info.layout.name(),
            step_penalty: info.step_penalty,
            hint_bonus: info.hint_bonus,
            n_steps: info.n_steps,
            gamma: info.gamma,
            actor_priorities: info.actor_priorities,
            seed: shared::rng::derive_seed(info.seed, &[0x6163_746f, u64::from(id)]),
            batch_size: if transport == "shm" {
                actor::shm::RECORD_TRANSITIONS as u32
            } else {
                info.grpc_batch
            },
            shm_prefix: prefix,
            shm_root: root,
            session_key: session.key.0,
        }))
    }

    async fn stream_transitions(
        &self,
        request: Request<Streaming<v1::TransitionBatch>>,
    ) -> Result<Response<v1::StreamSummary>, Status> {
        let mut stream = request.into_inner();
        let hub = &self.hub;
        let mut summary = v1::StreamSummary::default();
        // Marks the actor disconnected however the stream ends, also when
        // its connection dies and this future is dropped mid-wait.
        let mut actor = Connected {
            hub,
            ids: Vec::new(),
        };
        let mut stopping = self.stopping.clone();
        let mut warned = false;
        let result = loop {
            let next = tokio::select! {
                m = stream.message() => m,
                () = super::stopped(&mut stopping) => {
                    break Err(Status::unavailable("the learner is shutting down"));
                }
            };
            let b = match next {
                Ok(Some(b)) => b,
                Ok(None) => break Ok(()),
                Err(s) => break Err(s),
            };
            // Counted by what came, not by what the batch says came (a
            // count of 0 would hide real records, a huge one invent some).
            let n = (b.transitions.len() / PACKED_SIZE) as u64;
            summary.received += n;
            // From here on, a batch without its actor's key is a stranger's.
            let (id, counted) = hub.received(b.actor_id, b.session_key, b.seq, n);
            if let Err(why) = counted {
                if id != b.actor_id && !warned && hub.is_registered(b.actor_id) {
                    warned = true;
                    tracing::warn!(
                        actor_id = b.actor_id,
                        "a transition stream's batches name an actor without its session key: \
                         they count as a stranger's"
                    );
                }
                hub.dropped(id, why, n);
                summary.dropped += n;
                continue;
            }
            // `received` marked it connected; the guard marks the end.
            actor.named(id);
            match unpack(&b).and_then(|i| hub.admit(id, i)) {
                Ok(ingress) => {
                    // Waits while the trainer is behind: HTTP/2 flow control
                    // then holds the actor back, and nothing is lost. If the
                    // actor's connection dies meanwhile, this future is
                    // dropped mid-wait: the guard counts the batch then.
                    let mut pending = Pending {
                        hub,
                        actor_id: id,
                        n,
                    };
                    if let Err(lost) = hub.ingress.send(ingress).await {
                        // The trainer has gone: the run is over.
                        let n = lost.0.transitions.len() as u64;
                        hub.dropped(id, DropReason::RunOver, n);
                        summary.dropped += n;
                    } else {
                        summary.inserted += n;
                    }
                    pending.n = 0;
                }
                Err(why) => {
                    tracing::warn!(actor_id = id, seq = b.seq, %why, "malformed batch");
                    hub.dropped(id, DropReason::Malformed, n);
                    summary.dropped += n;
                }
            }
        };
        drop(actor);
        result.map(|()| Response::new(summary))
    }

    type StreamWeightsStream = WeightsStream;

    async fn stream_weights(
        &self,
        request: Request<v1::WeightsRequest>,
    ) -> Result<Response<WeightsStream>, Status> {
        let r = request.into_inner();
        self.hub
            .check_session(r.actor_id, r.session_key)
            .map_err(|e| match e {
                SessionError::NotRegistered(_) => Status::not_found(e.to_string()),
                SessionError::WrongKey(_) => Status::permission_denied(e.to_string()),
            })?;
        let mut rx = self.hub.weights.subscribe();
        let (have, control_only) = (r.have_version, r.control_only);
        let mut stopping = self.stopping.clone();
        let (hub, actor_id) = (self.hub.clone(), r.actor_id);
        // Counted closed however the stream ends (or is dropped).
        let open = WeightsStreamOpen::count(hub.clone(), actor_id);
        let stream = async_stream(move |tx| async move {
            let _open = open;
            let mut first = true;
            loop {
                let p = rx.borrow_and_update().clone();
                let wanted = !first || have == 0 || p.version > have || p.run_over;
                let mut msg = p.to_wire();
                if control_only {
                    msg.weights = bytes::Bytes::new();
                }
                if wanted {
                    if tx.send(Ok(msg)).await.is_err() {
                        // A shared-memory actor says goodbye with its last
                        // record; one that died never will, and this stream
                        // is how the learner sees it gone.
                        if control_only {
                            hub.session_ended(actor_id);
                        }
                        return;
                    }
                    if p.run_over {
                        return;
                    }
                }
                first = false;
                tokio::select! {
                    changed = rx.changed() => {
                        if changed.is_err() {
                            return;
                        }
                    }
                    // The client went away: seen now, not at the next
                    // publication (which may be long in coming).
                    () = tx.closed() => {
                        if control_only {
                            hub.session_ended(actor_id);
                        }
                        return;
                    }
                    () = super::stopped(&mut stopping) => {
                        // The actor reconnects, to a resumed run if one comes.
                        let _ = tx
                            .send(Err(Status::unavailable("the learner is shutting down")))
                            .await;
                        // In a session of its next registration: this one
                        // is over, or a stopping learner would wait for a
                        // shared-memory actor to say goodbye (it never does
                        // when told this) until its drain ran out.
                        if control_only {
                            hub.session_ended(actor_id);
                        }
                        return;
                    }
                }
            }
        });
        Ok(Response::new(Box::pin(stream)))
    }

    async fn stats(
        &self,
        _request: Request<v1::StatsRequest>,
    ) -> Result<Response<v1::StatsResponse>, Status> {
        Ok(Response::new(self.hub.stats()))
    }
}

/// An open weights stream of an actor, as its account counts it.
struct WeightsStreamOpen(Arc<Hub>, u32);

impl WeightsStreamOpen {
    fn count(hub: Arc<Hub>, actor_id: u32) -> Self {
        hub.weights_stream_opened(actor_id);
        Self(hub, actor_id)
    }
}

impl Drop for WeightsStreamOpen {
    fn drop(&mut self) {
        self.0.weights_stream_closed(self.1);
    }
}

/// A stream fed by a task through a small channel.
fn async_stream<F, Fut>(f: F) -> tokio_stream::wrappers::ReceiverStream<Result<v1::Weights, Status>>
where
    F: FnOnce(tokio::sync::mpsc::Sender<Result<v1::Weights, Status>>) -> Fut,
    Fut: Future<Output = ()> + Send + 'static,
{
    let (tx, rx) = tokio::sync::mpsc::channel(2);
    tokio::spawn(f(tx));
    tokio_stream::wrappers::ReceiverStream::new(rx)
}

/// Serves the learner and, with its live weights, the Policy service on
/// `listener` until `shutdown` resolves, with TLS and the token check that
/// `security` asks for (health stays open, for probes).
pub async fn serve(
    hub: Arc<Hub>,
    listener: tokio::net::TcpListener,
    shutdown: impl Future<Output = ()> + Send + 'static,
    security: super::security::Security,
) -> Result<(), tonic::transport::Error> {
    use tonic::server::NamedService;
    use tonic::service::interceptor::InterceptedService;
    let served = super::live::follow_training(hub.weights.subscribe(), hub.info.layout);
    let (stop_tx, stopping) = tokio::sync::watch::channel(false);
    let policy = super::policy::PolicyService::new(served, Default::default(), stopping.clone());
    let (health, reflection, reflection_alpha, reporter) = health_and_reflection(&[
        "",
        LearnerServer::<LearnerService>::NAME,
        v1::policy_server::PolicyServer::<super::policy::PolicyService>::NAME,
    ])
    .await;
    let (mut server, auth) = secured(security)?;
    let server = server
        .add_service(health)
        .add_service(InterceptedService::new(reflection, auth.clone()))
        .add_service(InterceptedService::new(reflection_alpha, auth.clone()))
        .add_service(InterceptedService::new(
            LearnerService::server(hub, stopping.clone()),
            auth.clone(),
        ))
        .add_service(InterceptedService::new(policy.server(), auth))
        .serve_with_incoming_shutdown(incoming(listener), async move {
            shutdown.await;
            reporter.stopping().await;
            // Drive sessions and actors' streams would hold the graceful
            // shutdown open.
            let _ = stop_tx.send(true);
        });
    drained(server, stopping).await
}
