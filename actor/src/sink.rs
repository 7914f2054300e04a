//! Where an actor's transition batches go: the gRPC client stream here, the
//! shared-memory publisher in `shm`.

use crate::EpisodeReport;
use crate::wire::episode_to_wire;
use proto::v1;
use proto::v1::learner_client::LearnerClient;
use shared::transition::{LAYOUT_VERSION, PACKED_SIZE, Transition};
use thiserror::Error;
use tokio::sync::mpsc;
use tonic::transport::Channel;

#[derive(Debug, Error)]
pub enum SinkError {
    #[error("the learner is gone: {0}")]
    Gone(String),
}

/// One batch as the rollout loop hands it over.
#[derive(Debug)]
pub struct OutBatch<'a> {
    /// The oldest weights version that acted in the batch.
    pub weights_version: u64,
    pub transitions: &'a [Transition],
    pub episodes: &'a [EpisodeReport],
}

pub trait Sink {
    /// Hands over one batch, waiting while the learner is behind (so the
    /// learner's replay ratio holds); an error means the learner is gone.
    fn send(&mut self, batch: &OutBatch<'_>) -> Result<(), SinkError>;
    /// Ends the stream and waits until the learner has taken all of it.
    fn finish(self: Box<Self>) -> Result<(), SinkError>;
    /// Takes in what the learner published on this transport's own path
    /// (shared memory carries the weights itself); `send` does it too.
    fn poll(&mut self) {}
}

/// Batches in flight between the rollout thread and the stream.
const IN_FLIGHT: usize = 4;

/// Most transitions in one message (5.8 MB): many environments ending
/// their episodes on one step flush more than the learner decodes at once.
pub const MESSAGE_TRANSITIONS: usize = 1 << 15;
/// Most episode reports in one message.
pub const MESSAGE_EPISODES: usize = 1 << 14;

/// The client-streamed `StreamTransitions` call.
#[derive(Debug)]
pub struct GrpcSink {
    tx: Option<mpsc::Sender<v1::TransitionBatch>>,
    call: tokio::task::JoinHandle<Result<v1::StreamSummary, tonic::Status>>,
    handle: tokio::runtime::Handle,
    actor_id: u32,
    session_key: u64,
    /// The next message's sequence number.
    seq: u64,
}

impl GrpcSink {
    pub fn open(
        rt: &tokio::runtime::Runtime,
        mut client: LearnerClient<Channel>,
        actor_id: u32,
        session_key: u64,
    ) -> GrpcSink {
        let (tx, rx) = mpsc::channel(IN_FLIGHT);
        let call = rt.spawn(async move {
            client
                .stream_transitions(crate::credentials::request(
                    tokio_stream::wrappers::ReceiverStream::new(rx),
                ))
                .await
                .map(tonic::Response::into_inner)
        });
        GrpcSink {
            tx: Some(tx),
            call,
            handle: rt.handle().clone(),
            actor_id,
            session_key,
            seq: 0,
        }
    }

    fn failure(&mut self) -> SinkError {
        // The call ended early; its status says why.
        self.tx = None;
        let why = match self.handle.block_on(&mut self.call) {
            Ok(Err(s)) => format!("{:?}: {}", s.code(), s.message()),
            Ok(Ok(_)) => "the learner closed the transition stream".into(),
            Err(e) => e.to_string(),
        };
        SinkError::Gone(why)
    }
}

/// A batch in messages the learner takes (at least one, empty or not).
fn messages<'a>(b: &OutBatch<'a>) -> Vec<(&'a [Transition], &'a [EpisodeReport])> {
    parts(b, MESSAGE_TRANSITIONS, MESSAGE_EPISODES)
}

/// A batch in parts of at most `transitions` and `episodes` each (at least
/// one part, empty or not). The episode reports go with the last of the
/// transitions and after them, never before: a learner that counts an
/// episode has its transitions, whatever it does next (end the run, save
/// its state).
pub fn parts<'a>(
    b: &OutBatch<'a>,
    transitions: usize,
    episodes: usize,
) -> Vec<(&'a [Transition], &'a [EpisodeReport])> {
    let mut out: Vec<(&[Transition], &[EpisodeReport])> = b
        .transitions
        .chunks(transitions)
        .map(|c| (c, &[][..]))
        .collect();
    let mut episodes = b.episodes.chunks(episodes);
    match out.last_mut() {
        Some(last) => last.1 = episodes.next().unwrap_or(&[]),
        None => out.push((&[], episodes.next().unwrap_or(&[]))),
    }
    out.extend(episodes.map(|e| (&[][..], e)));
    out
}

impl Sink for GrpcSink {
    fn send(&mut self, b: &OutBatch<'_>) -> Result<(), SinkError> {
        for (chunk, reports) in messages(b) {
            // Moved into the message: a fresh vector each time.
            let mut bytes = Vec::with_capacity(chunk.len() * PACKED_SIZE);
            for t in chunk {
                t.pack_into(&mut bytes);
            }
            let msg = v1::TransitionBatch {
                actor_id: self.actor_id,
                seq: self.seq,
                layout_version: LAYOUT_VERSION,
                count: chunk.len() as u32,
                transitions: bytes.into(),
                weights_version: b.weights_version,
                episodes: reports.iter().map(episode_to_wire).collect(),
                session_key: self.session_key,
            };
            let sent = match &self.tx {
                Some(tx) => tx.blocking_send(msg).is_ok(),
                None => false,
            };
            if !sent {
                return Err(self.failure());
            }
            self.seq += 1;
        }
        Ok(())
    }

    fn finish(mut self: Box<Self>) -> Result<(), SinkError> {
        self.tx = None;
        match self.handle.block_on(&mut self.call) {
            Ok(Ok(_)) => Ok(()),
            Ok(Err(s)) => Err(SinkError::Gone(format!("{:?}: {}", s.code(), s.message()))),
            Err(e) => Err(SinkError::Gone(e.to_string())),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_large_batch_goes_in_messages_the_learner_takes() {
        let ts = vec![crate::shm::EMPTY; 2 * MESSAGE_TRANSITIONS + 5];
        let e = EpisodeReport {
            free: 10,
            covered: 5,
            collisions: 0,
            steps: 1800,
            complete: false,
            epsilon: 0.5,
            weights_version: 1,
            reward: 5.0,
        };
        let es = vec![e; MESSAGE_EPISODES + 3];
        let b = OutBatch {
            weights_version: 1,
            transitions: &ts,
            episodes: &es,
        };
        let m = messages(&b);
        let sizes: Vec<(usize, usize)> = m.iter().map(|(t, e)| (t.len(), e.len())).collect();
        assert_eq!(
            sizes,
            [
                (MESSAGE_TRANSITIONS, 0),
                (MESSAGE_TRANSITIONS, 0),
                (5, MESSAGE_EPISODES),
                (0, 3)
            ]
        );
        // A small batch is one message, and an empty one is one too.
        let small = OutBatch {
            transitions: &ts[..3],
            episodes: &es[..2],
            ..b
        };
        assert_eq!(messages(&small).len(), 1);
        let empty = OutBatch {
            transitions: &[],
            episodes: &[],
            ..b
        };
        assert_eq!(messages(&empty), [(&[][..], &[][..])]);
    }
}
