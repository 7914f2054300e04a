//! The actor's gRPC link to the learner: connecting with raised HTTP/2
//! windows, registering with backoff, and following the weights stream.

use crate::wire;
use proto::v1;
use proto::v1::learner_client::LearnerClient;
use shared::View;
use shared::model::PaperMlp;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use thiserror::Error;
use tonic::transport::{Channel, Endpoint};

#[derive(Debug, Error)]
pub enum LinkError {
    #[error("bad learner address {addr:?}: {reason}")]
    Address { addr: String, reason: String },
    #[error("the learner at {addr} refused this actor ({code:?}): {message}")]
    Refused {
        addr: String,
        code: tonic::Code,
        message: String,
    },
    #[error("no learner at {addr} after trying for {secs} s: {last}")]
    GaveUp {
        addr: String,
        secs: u64,
        last: String,
    },
    #[error("the learner sent unusable weights: {0}")]
    Weights(String),
}

/// An endpoint tuned for streaming: the default 64 KiB windows cap a client
/// stream at about 0.4 M transitions/s (DESIGN.md).
pub fn endpoint(addr: &str) -> Result<Endpoint, LinkError> {
    let bad = |reason: String| LinkError::Address {
        addr: addr.into(),
        reason,
    };
    let uri = if addr.contains("://") {
        addr.to_string()
    } else {
        format!("http://{addr}")
    };
    Ok(Endpoint::from_shared(uri)
        .map_err(|e| bad(e.to_string()))?
        .connect_timeout(Duration::from_secs(2))
        .tcp_nodelay(true)
        .initial_stream_window_size(4 << 20)
        .initial_connection_window_size(8 << 20))
}

/// What the actor asks for when it registers.
#[derive(Debug, Clone)]
pub struct Registration {
    pub run_id: String,
    pub name: String,
    pub transport: &'static str,
    pub view: Option<View>,
    pub envs: Option<u32>,
    pub max_steps: Option<u32>,
}

impl Registration {
    fn request(&self) -> v1::RegisterRequest {
        let layout = wire::layout(self.view);
        let settings = v1::ActorSettings {
            envs: self.envs,
            max_steps: self.max_steps,
            view: self.view.map(|v| v.name().to_string()),
        };
        v1::RegisterRequest {
            run_id: self.run_id.clone(),
            actor_name: self.name.clone(),
            transport: self.transport.into(),
            layout_hash: wire::layout_hash(&layout),
            layout: Some(layout),
            config_hash: wire::settings_hash(&settings),
            settings: Some(settings),
        }
    }
}

/// Connects and registers, retrying with exponential backoff (0.1 s doubling
/// to 2 s) for up to `retry_for`; a refusal is final.
pub async fn register(
    addr: &str,
    reg: &Registration,
    retry_for: Duration,
    stop: &dyn Fn() -> bool,
) -> Result<(LearnerClient<Channel>, v1::RegisterResponse), LinkError> {
    let endpoint = endpoint(addr)?;
    let start = Instant::now();
    let mut delay = Duration::from_millis(100);
    loop {
        let last = match endpoint.connect().await {
            Ok(channel) => {
                let mut client = LearnerClient::new(channel)
                    .max_decoding_message_size(64 << 20)
                    .max_encoding_message_size(64 << 20);
                match client.register(reg.request()).await {
                    Ok(r) => return Ok((client, r.into_inner())),
                    Err(s) if s.code() == tonic::Code::Unavailable => s.message().to_string(),
                    Err(s) => {
                        return Err(LinkError::Refused {
                            addr: addr.into(),
                            code: s.code(),
                            message: s.message().into(),
                        });
                    }
                }
            }
            Err(e) => format!("{e}: {}", source_chain(&e)),
        };
        if start.elapsed() >= retry_for || stop() {
            return Err(LinkError::GaveUp {
                addr: addr.into(),
                secs: start.elapsed().as_secs(),
                last,
            });
        }
        tracing::debug!(%addr, %last, ?delay, "learner not reachable, retrying");
        tokio::time::sleep(delay).await;
        delay = (delay * 2).min(Duration::from_secs(2));
    }
}

fn source_chain(e: &dyn std::error::Error) -> String {
    let mut out = Vec::new();
    let mut cur = e.source();
    while let Some(s) = cur {
        out.push(s.to_string());
        cur = s.source();
    }
    out.join(": ")
}

/// The newest policy the learner published, as the rollout loop reads it.
#[derive(Debug, Clone)]
pub struct Policy {
    pub net: Arc<PaperMlp>,
    pub version: u64,
    pub epsilon: f64,
    pub run_over: bool,
}

/// Shared between the weights stream and the rollout loop.
#[derive(Debug, Default)]
pub struct PolicyCell {
    inner: Mutex<Option<Policy>>,
    /// Set when the weights stream broke: the learner is gone.
    lost: Mutex<Option<String>>,
}

impl PolicyCell {
    pub fn get(&self) -> Option<Policy> {
        self.inner.lock().unwrap_or_else(|e| e.into_inner()).clone()
    }

    pub fn lost(&self) -> Option<String> {
        self.lost.lock().unwrap_or_else(|e| e.into_inner()).clone()
    }

    /// Takes `w` unless it is older than what the cell holds (weights can
    /// arrive over two paths: the gRPC stream and shared memory).
    pub fn apply(&self, w: &v1::Weights) -> Result<(), LinkError> {
        let mut inner = self.inner.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(p) = inner.as_ref()
            && (w.version < p.version || (p.run_over && !w.run_over))
        {
            return Ok(());
        }
        let net = if w.weights.is_empty() {
            match inner.as_ref() {
                Some(p) => p.net.clone(),
                None => return Err(LinkError::Weights("ε without any weights".into())),
            }
        } else {
            let (_, net) =
                shared::model::decode(&w.weights).map_err(|e| LinkError::Weights(e.to_string()))?;
            Arc::new(net)
        };
        if !(0.0..=1.0).contains(&w.epsilon) {
            return Err(LinkError::Weights(format!("ε = {}", w.epsilon)));
        }
        *inner = Some(Policy {
            net,
            version: w.version,
            epsilon: w.epsilon,
            run_over: w.run_over,
        });
        Ok(())
    }

    pub fn set_lost(&self, why: String) {
        *self.lost.lock().unwrap_or_else(|e| e.into_inner()) = Some(why);
    }
}

/// Follows the weights stream into `cell` until it ends.
pub async fn follow_weights(
    mut client: LearnerClient<Channel>,
    actor_id: u32,
    cell: Arc<PolicyCell>,
) {
    let request = v1::WeightsRequest {
        actor_id,
        have_version: 0,
    };
    let why = match client.stream_weights(request).await {
        Ok(stream) => {
            let mut stream = stream.into_inner();
            loop {
                match stream.message().await {
                    Ok(Some(w)) => {
                        if let Err(e) = cell.apply(&w) {
                            break e.to_string();
                        }
                        if w.run_over {
                            return;
                        }
                    }
                    Ok(None) => break "the learner ended the weights stream".to_string(),
                    Err(s) => break format!("weights stream: {}", s.message()),
                }
            }
        }
        Err(s) => format!("weights stream refused: {}", s.message()),
    };
    cell.set_lost(why);
}
