//! The `Policy` gRPC service: greedy actions for observations (`Act`,
//! `ActBatch`), whole episodes for robots without a simulator (`Drive`).

use super::drive;
use super::live::ServedRx;
use super::observation::{fill, fill_packed, packed_len};
use super::spin::Spinner;
use proto::v1;
use proto::v1::policy_server::{Policy, PolicyServer};
use shared::env::OBS_LEN;
use shared::model::{ACTIONS, argmax};
use std::pin::Pin;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;
use tokio::sync::{Semaphore, watch};
use tokio_stream::Stream;
use tonic::{Request, Response, Status, Streaming};

/// What a Policy server allows.
#[derive(Debug, Clone, Copy)]
pub struct Limits {
    /// Observations in one `ActBatch`.
    pub max_batch: usize,
    /// Drive sessions open at once.
    pub max_sessions: usize,
    /// A Drive session whose client says nothing for this long is ended.
    pub session_idle: Duration,
}

impl Default for Limits {
    fn default() -> Limits {
        Limits {
            max_batch: MAX_BATCH,
            max_sessions: 1024,
            session_idle: Duration::from_secs(300),
        }
    }
}

/// The default and the most of [`Limits::max_batch`].
pub const MAX_BATCH: usize = 65_536;
/// The most of [`Limits::max_sessions`] (`Info` reports it as 32 bits).
pub const MAX_SESSIONS: usize = 1 << 20;

/// Largest request: `MAX_BATCH` observations of the paper's size take about
/// 6 MiB on the wire.
pub const MAX_MESSAGE: usize = 8 << 20;

/// The largest request a server that takes `max_batch` observations a call
/// decodes. A request is decoded whole before its size is checked, and in
/// memory it is many times its wire size (an empty observation is 2 bytes on
/// the wire, 32 decoded): a server with a small `--max-batch` must not decode
/// 8 MiB for anyone. A paper observation takes 90 bytes on the wire (85
/// in the packed form), 172 with its cells in proto3's unpacked encoding,
/// which parsers must accept; the slack covers Drive's messages.
pub fn decode_limit(max_batch: usize) -> usize {
    max_batch
        .saturating_mul(192)
        .saturating_add(64 << 10)
        .min(MAX_MESSAGE)
}

/// Calls served and refused, for `Info`.
#[derive(Debug, Default)]
pub struct Counters {
    requests: AtomicU64,
    invalid: AtomicU64,
}

impl Counters {
    /// Counts a malformed request, and refuses it with `why` (bounded).
    pub fn refuse(&self, why: String) -> Status {
        self.invalid.fetch_add(1, Ordering::Relaxed);
        tracing::debug!("invalid request: {why}");
        Status::invalid_argument(shared::error_text::status_message(why))
    }
}

#[derive(Debug, Clone)]
pub struct PolicyService {
    served: ServedRx,
    limits: Limits,
    sessions: Arc<Semaphore>,
    counters: Arc<Counters>,
    /// Turns true when the server stops: open Drive sessions end.
    stopping: watch::Receiver<bool>,
    spinner: Option<Arc<Spinner>>,
    /// Replaced checkpoints read and kept out, for `Info`.
    refused_reloads: Arc<AtomicU64>,
}

impl PolicyService {
    pub fn new(served: ServedRx, limits: Limits, stopping: watch::Receiver<bool>) -> Self {
        PolicyService {
            served,
            limits,
            sessions: Arc::new(Semaphore::new(limits.max_sessions)),
            counters: Arc::default(),
            stopping,
            spinner: None,
            refused_reloads: Arc::default(),
        }
    }

    /// Reports the watcher's count of refused reloads in `Info`.
    pub fn with_refused_reloads(mut self, refused: Arc<AtomicU64>) -> Self {
        self.refused_reloads = refused;
        self
    }

    /// Keeps a core awake while calls keep coming (see [`Spinner`]).
    pub fn with_spinner(mut self, spinner: Arc<Spinner>) -> Self {
        self.spinner = Some(spinner);
        self
    }

    fn arrived(&self) {
        self.counters.requests.fetch_add(1, Ordering::Relaxed);
        if let Some(s) = &self.spinner {
            s.poke();
        }
    }

    pub fn server(self) -> PolicyServer<PolicyService> {
        let decode = decode_limit(self.limits.max_batch);
        PolicyServer::new(self)
            .max_decoding_message_size(decode)
            .max_encoding_message_size(MAX_MESSAGE)
    }

    fn invalid(&self, why: String) -> Status {
        self.counters.refuse(why)
    }
}

/// Act and ActBatch carry the paper's observation (81 cells and the time);
/// a network trained on a wider layout cannot be asked with it (a search
/// hint needs the whole belief map). Drive sessions build any layout's.
pub fn paper_only(served: &super::live::Served, rpc: &str) -> Result<(), Status> {
    if served.layout.is_paper() {
        return Ok(());
    }
    Err(Status::failed_precondition(format!(
        "{rpc}: the served network ({}) takes the {} observation, and {rpc} carries only \
         the paper's (81 cells and the time); a Drive session builds it on the server",
        served.source, served.layout
    )))
}

type DriveStream = Pin<Box<dyn Stream<Item = Result<v1::DriveResponse, Status>> + Send>>;

#[tonic::async_trait]
impl Policy for PolicyService {
    async fn act(
        &self,
        request: Request<v1::ActRequest>,
    ) -> Result<Response<v1::ActResponse>, Status> {
        self.arrived();
        let r = request.into_inner();
        let mut x = [0f32; OBS_LEN];
        fill(r.observation.as_ref(), || "observation", &mut x).map_err(|e| self.invalid(e))?;
        let served = self.served.borrow().clone();
        paper_only(&served, "Act")?;
        let q = served.net.q_values(&x);
        Ok(Response::new(v1::ActResponse {
            action: argmax(&q) as u32,
            q_values: q.to_vec(),
            weights_version: served.version,
        }))
    }

    async fn act_batch(
        &self,
        request: Request<v1::ActBatchRequest>,
    ) -> Result<Response<v1::ActBatchResponse>, Status> {
        self.arrived();
        let r = request.into_inner();
        let n = match &r.packed {
            Some(_) if !r.observations.is_empty() => {
                return Err(
                    self.invalid("observations and packed: both given, give one of them".into())
                );
            }
            Some(p) => packed_len(p).map_err(|e| self.invalid(e))?,
            None => r.observations.len(),
        };
        if n > self.limits.max_batch {
            let field = if r.packed.is_some() {
                "packed.times"
            } else {
                "observations"
            };
            return Err(self.invalid(format!(
                "{field}: {n} observations in one call, at most {} (split the batch)",
                self.limits.max_batch
            )));
        }
        let mut x = vec![0f32; n * OBS_LEN];
        match &r.packed {
            Some(p) => fill_packed(p, &mut x).map_err(|e| self.invalid(e))?,
            None => {
                for (i, (o, dst)) in r
                    .observations
                    .iter()
                    .zip(x.chunks_exact_mut(OBS_LEN))
                    .enumerate()
                {
                    fill(Some(o), || format!("observations[{i}]"), dst)
                        .map_err(|e| self.invalid(e))?;
                }
            }
        }
        let served = self.served.borrow().clone();
        paper_only(&served, "ActBatch")?;
        let mut q = vec![0f32; n * ACTIONS];
        served.net.q_batch(&x, &mut q);
        Ok(Response::new(v1::ActBatchResponse {
            actions: q.chunks_exact(ACTIONS).map(|q| argmax(q) as u32).collect(),
            q_values: q,
            weights_version: served.version,
        }))
    }

    type DriveStream = DriveStream;

    async fn drive(
        &self,
        request: Request<Streaming<v1::DriveRequest>>,
    ) -> Result<Response<DriveStream>, Status> {
        self.arrived();
        let permit = self.sessions.clone().try_acquire_owned().map_err(|_| {
            Status::resource_exhausted(format!(
                "{} Drive sessions are open, the most this server takes; try again later",
                self.limits.max_sessions
            ))
        })?;
        let deadline = drive::deadline(request.metadata());
        let session = drive::Session {
            served: self.served.clone(),
            idle: self.limits.session_idle,
            deadline,
            stopping: self.stopping.clone(),
            counters: self.counters.clone(),
            spinner: self.spinner.clone(),
        };
        let (tx, rx) = tokio::sync::mpsc::channel(4);
        let requests = request.into_inner();
        tokio::spawn(session.run(requests, tx, permit));
        Ok(Response::new(Box::pin(
            tokio_stream::wrappers::ReceiverStream::new(rx),
        )))
    }

    async fn info(
        &self,
        _: Request<v1::InfoRequest>,
    ) -> Result<Response<v1::InfoResponse>, Status> {
        let served = self.served.borrow().clone();
        let open = self.limits.max_sessions - self.sessions.available_permits();
        Ok(Response::new(v1::InfoResponse {
            model: match served.net.kind() {
                shared::model::ModelKind::PaperMlp => "paper-mlp",
                shared::model::ModelKind::Cnn => "cnn",
            }
            .into(),
            view: served.layout.name(),
            weights_version: served.version,
            source: served.source.clone(),
            max_batch: self.limits.max_batch as u32,
            drive_sessions: open as u32,
            max_drive_sessions: self.limits.max_sessions as u32,
            requests: self.counters.requests.load(Ordering::Relaxed),
            invalid_requests: self.counters.invalid.load(Ordering::Relaxed),
            refused_reloads: self.refused_reloads.load(Ordering::Relaxed),
        }))
    }
}
