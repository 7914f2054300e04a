//! The shared-memory transport (iceoryx2): the record actors publish, the
//! services of a run, and the actor's publishing side.
//!
//! Services, all under the run's own prefix (per user and run):
//! - `sweep/<run>/transitions`: fixed-size [`ShmRecord`]s, many actors to one
//!   learner, safe overflow off so that unread records are never overwritten;
//! - `sweep/<run>/weights`: the latest weights as a byte slice, history 1;
//! - `sweep/<run>/sent` and `sweep/<run>/drained`: events that wake the
//!   learner when records arrive, and actors when the learner made room.

use crate::EpisodeReport;
use crate::sink::{OutBatch, Sink, SinkError};
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use shared::transition::{LAYOUT_VERSION, Transition};
use std::time::{Duration, Instant};
use thiserror::Error;

pub type Service = ipc_threadsafe::Service;

/// Transitions per record (measured: batches of 64 move 17 to 36 M/s).
pub const RECORD_TRANSITIONS: usize = 64;
/// Episode reports per record: every environment of a step can end at once.
pub const RECORD_EPISODES: usize = 64;

/// One episode report, as a record carries it.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ShmEpisode {
    pub free: u32,
    pub covered: u32,
    pub collisions: u32,
    pub steps: u32,
    pub complete: u32,
    pub reward: f32,
    pub epsilon: f64,
    pub weights_version: u64,
}

/// A batch of transitions in shared memory.
#[repr(C)]
#[derive(Debug, Clone, Copy)]
pub struct ShmRecord {
    pub actor_id: u32,
    pub layout_version: u32,
    pub seq: u64,
    pub weights_version: u64,
    /// Transitions used, at most [`RECORD_TRANSITIONS`].
    pub count: u32,
    /// Episode reports used, at most [`RECORD_EPISODES`].
    pub episode_count: u32,
    /// Bit 0: the actor's last record (it is leaving).
    pub flags: u32,
    pub _reserved: u32,
    /// The `session_key` of the actor's registration: a record without it
    /// counts as a stranger's.
    pub session_key: u64,
    pub episodes: [ShmEpisode; RECORD_EPISODES],
    pub transitions: [Transition; RECORD_TRANSITIONS],
}

impl ShmRecord {
    pub const LAST: u32 = 1;
}

// SAFETY: `ShmRecord` is `#[repr(C)]` all the way down and holds only plain
// numbers (no pointers, references or heap data), so its bytes mean the same
// in every process that maps them. The type name is fixed so that actors and
// learners built apart still match.
#[allow(unsafe_code)]
unsafe impl ZeroCopySend for ShmRecord {
    unsafe fn type_name() -> &'static str {
        "sweep.v1.ShmRecord.4"
    }
}

impl ShmEpisode {
    pub fn of(r: &EpisodeReport) -> ShmEpisode {
        ShmEpisode {
            free: r.free,
            covered: r.covered,
            collisions: r.collisions,
            steps: r.steps,
            complete: u32::from(r.complete),
            reward: r.reward,
            epsilon: r.epsilon,
            weights_version: r.weights_version,
        }
    }

    /// The report, or what is wrong with it.
    pub fn report(&self) -> Result<EpisodeReport, String> {
        crate::wire::episode_from_wire(&proto::v1::EpisodeStats {
            free: self.free,
            covered: self.covered,
            collisions: self.collisions,
            steps: self.steps,
            complete: self.complete != 0,
            epsilon: self.epsilon,
            weights_version: self.weights_version,
            reward: self.reward,
        })
    }
}

#[derive(Debug, Error)]
pub enum ShmError {
    #[error("iceoryx2 {what}: {detail}")]
    Iceoryx { what: &'static str, detail: String },
    #[error("the learner gave an unusable shared-memory name {0:?}")]
    Name(String),
    #[error("{path}: {reason}")]
    Directory { path: String, reason: String },
}

/// Makes `dir` a directory only this user can enter: created with mode 0700,
/// or, if it exists, refused unless this user owns it, and tightened to 0700.
/// iceoryx2 keeps its node and service files there; its shared memory is
/// already owner-only (0600), and this keeps other users from even listing a
/// run's services.
fn private_dir(dir: &std::path::Path) -> Result<(), ShmError> {
    use std::os::unix::fs::{DirBuilderExt, MetadataExt, PermissionsExt};
    let bad = |reason: String| ShmError::Directory {
        path: dir.display().to_string(),
        reason,
    };
    match std::fs::DirBuilder::new().mode(0o700).create(dir) {
        Ok(()) => {}
        Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {}
        Err(e) => return Err(bad(format!("cannot create: {e}"))),
    }
    let meta = std::fs::symlink_metadata(dir).map_err(|e| bad(e.to_string()))?;
    if !meta.is_dir() {
        return Err(bad(
            "not a directory (a link or a file is in the way)".into()
        ));
    }
    if meta.uid() != uid() {
        return Err(bad(format!(
            "owned by user {}, not by this user ({}): refusing to put shared memory there",
            meta.uid(),
            uid()
        )));
    }
    if meta.mode() & 0o077 != 0 {
        std::fs::set_permissions(dir, std::fs::Permissions::from_mode(0o700))
            .map_err(|e| bad(format!("cannot make it private: {e}")))?;
    }
    Ok(())
}

/// Makes the run's iceoryx2 files in /dev/shm owner-only. iceoryx2 creates
/// its data segments 0600 already, but its small node-id counters
/// (`…global_mgmt`) world-writable (0666); they hold no data, but another user
/// could disturb the run's id allocation through them.
pub fn tighten(prefix: &str) {
    use std::os::unix::fs::PermissionsExt;
    let Ok(dir) = std::fs::read_dir("/dev/shm") else {
        return;
    };
    for e in dir.flatten() {
        let name = e.file_name();
        if !name.to_string_lossy().starts_with(prefix) {
            continue;
        }
        if let Ok(meta) = e.metadata()
            && meta.permissions().mode() & 0o077 != 0
        {
            let _ = std::fs::set_permissions(e.path(), std::fs::Permissions::from_mode(0o600));
        }
    }
}

/// Prepares a run's iceoryx2 root (see [`root_for`]) and the per-user
/// directory above it, both private to this user.
pub fn prepare_root(root: &str) -> Result<(), ShmError> {
    let root = std::path::Path::new(root.trim_end_matches('/'));
    if let Some(user) = root.parent() {
        private_dir(user)?;
    }
    private_dir(root)
}

/// Maps an iceoryx2 error to [`ShmError::Iceoryx`], saying which step failed.
pub fn ice<E: std::fmt::Debug>(what: &'static str) -> impl FnOnce(E) -> ShmError {
    move |e| ShmError::Iceoryx {
        what,
        detail: format!("{e:?}"),
    }
}

/// The user running this process, so that two users' runs never share names.
fn uid() -> u32 {
    use std::os::unix::fs::MetadataExt;
    std::fs::metadata("/proc/self").map_or(0, |m| m.uid())
}

/// Only letters, digits, `-` and `_` survive into iceoryx2 names.
fn clean(s: &str) -> String {
    s.chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' {
                c
            } else {
                '_'
            }
        })
        .collect()
}

/// The iceoryx2 prefix of a run: per user and run.
pub fn prefix_for(run_id: &str) -> String {
    format!("sweep_{}_{}_", uid(), clean(run_id))
}

/// The iceoryx2 root directory of a run (node and service files).
pub fn root_for(run_id: &str) -> String {
    format!("/tmp/sweep-iox2-{}/{}/", uid(), clean(run_id))
}

/// Removes what iceoryx2 left of a run named by `prefix` and `root` (its
/// files in /dev/shm and the root directory), once nothing of it is open.
pub fn remove_run_files(prefix: &str, root: &str) {
    let _ = std::fs::remove_dir_all(root.trim_end_matches('/'));
    if let Ok(dir) = std::fs::read_dir("/dev/shm") {
        for e in dir.flatten() {
            if e.file_name().to_string_lossy().starts_with(prefix) {
                let _ = std::fs::remove_file(e.path());
            }
        }
    }
}

/// An iceoryx2 configuration under `prefix` and `root`.
pub fn config(prefix: &str, root: &str) -> Result<Config, ShmError> {
    let mut cfg = Config::default();
    cfg.global.prefix =
        FileName::new(prefix.as_bytes()).map_err(|_| ShmError::Name(prefix.into()))?;
    cfg.global
        .set_root_path(&Path::new(root.as_bytes()).map_err(|_| ShmError::Name(root.into()))?);
    Ok(cfg)
}

/// A node that leaves SIGINT/SIGTERM to the process (iceoryx2 would catch them).
pub fn node(cfg: &Config, name: &str) -> Result<Node<Service>, ShmError> {
    set_log_level(LogLevel::Error);
    NodeBuilder::new()
        .name(&NodeName::new(name).map_err(ice("node name"))?)
        .config(cfg)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Service>()
        .map_err(ice("node"))
}

/// Limits of a run's services, sized from its actor count.
#[derive(Debug, Clone, Copy)]
pub struct Limits {
    /// Actor publishers at once (restarts and actors from elsewhere included).
    pub publishers: usize,
    /// Records the learner's subscriber holds before actors must wait.
    pub buffer: usize,
}

impl Limits {
    pub fn for_actors(actors: usize) -> Limits {
        Limits {
            publishers: actors * 2 + 8,
            buffer: (actors * 4).clamp(16, 1024),
        }
    }
}

fn service_name(root: &str, what: &str) -> Result<ServiceName, ShmError> {
    let run = root
        .trim_end_matches('/')
        .rsplit('/')
        .next()
        .unwrap_or("run");
    ServiceName::new(&format!("sweep/{run}/{what}")).map_err(ice("service name"))
}

/// The services of a run, opened or created.
pub struct Services {
    pub transitions:
        iceoryx2::service::port_factory::publish_subscribe::PortFactory<Service, ShmRecord, ()>,
    pub weights: iceoryx2::service::port_factory::publish_subscribe::PortFactory<Service, [u8], ()>,
    pub sent: iceoryx2::service::port_factory::event::PortFactory<Service>,
    pub drained: iceoryx2::service::port_factory::event::PortFactory<Service>,
}

impl std::fmt::Debug for Services {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Services")
    }
}

impl Services {
    /// Opens the run's services (the learner creates them with `limits`;
    /// an actor's open checks its needs against them).
    pub fn open(node: &Node<Service>, root: &str, limits: Limits) -> Result<Services, ShmError> {
        let transitions = node
            .service_builder(&service_name(root, "transitions")?)
            .publish_subscribe::<ShmRecord>()
            .enable_safe_overflow(false)
            .subscriber_max_buffer_size(limits.buffer)
            .history_size(0)
            .max_publishers(limits.publishers)
            .max_subscribers(1)
            .max_nodes(limits.publishers + 4)
            .open_or_create()
            .map_err(ice("transition service"))?;
        let weights = node
            .service_builder(&service_name(root, "weights")?)
            .publish_subscribe::<[u8]>()
            .enable_safe_overflow(true)
            .history_size(1)
            .subscriber_max_buffer_size(1)
            .max_publishers(1)
            .max_subscribers(limits.publishers)
            .max_nodes(limits.publishers + 4)
            .open_or_create()
            .map_err(ice("weights service"))?;
        let event = |what| -> Result<_, ShmError> {
            node.service_builder(&service_name(root, what)?)
                .event()
                .max_notifiers(limits.publishers + 1)
                .max_listeners(limits.publishers + 1)
                .max_nodes(limits.publishers + 4)
                .open_or_create()
                .map_err(ice("event service"))
        };
        Ok(Services {
            transitions,
            weights,
            sent: event("sent")?,
            drained: event("drained")?,
        })
    }
}

/// Weights as the slice service carries them: ε (f64), run over (u8), then
/// the versioned weights bytes.
pub fn weights_payload(epsilon: f64, run_over: bool, weights: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(9 + weights.len());
    out.extend_from_slice(&epsilon.to_le_bytes());
    out.push(u8::from(run_over));
    out.extend_from_slice(weights);
    out
}

/// The weights message in a slice-service payload.
pub fn weights_from_payload(p: &[u8]) -> Result<proto::v1::Weights, String> {
    let short = || format!("a weights sample of {} bytes: too short", p.len());
    let eps = p
        .get(..8)
        .and_then(|b| b.try_into().ok())
        .map(f64::from_le_bytes)
        .ok_or_else(short)?;
    let run_over = *p.get(8).ok_or_else(short)? != 0;
    let weights = &p[9..];
    // The network is decoded (and checked whole) once, by the policy cell.
    let version = shared::model::weights_version(weights)
        .map_err(|e| format!("weights over shared memory: {e}"))?;
    Ok(proto::v1::Weights {
        version,
        epsilon: eps,
        weights: weights.to_vec().into(),
        run_over,
    })
}

/// How long an actor waits for room before checking that the learner lives.
const ROOM_WAIT: Duration = Duration::from_millis(5);
/// How long a record may wait for room once the run is over: the learner
/// drains what is queued within its grace, then reads no more.
const RUN_OVER_WAIT: Duration = Duration::from_secs(2);

/// The actor's shared-memory side: publishes records, reads weights.
pub struct ShmSink {
    _node: Node<Service>,
    publisher: iceoryx2::port::publisher::Publisher<Service, ShmRecord, ()>,
    weights: iceoryx2::port::subscriber::Subscriber<Service, [u8], ()>,
    sent: iceoryx2::port::notifier::Notifier<Service>,
    drained: iceoryx2::port::listener::Listener<Service>,
    actor_id: u32,
    seq: u64,
    record: Box<ShmRecord>,
    alive: Box<dyn Fn() -> bool + Send>,
    policy: std::sync::Arc<crate::link::PolicyCell>,
}

impl std::fmt::Debug for ShmSink {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ShmSink")
            .field("actor_id", &self.actor_id)
            .finish_non_exhaustive()
    }
}

impl ShmSink {
    /// Opens the run's services named in the registration. `policy` receives
    /// the weights published over shared memory; waiting for room ends when
    /// the learner is lost or `stop` is set.
    pub fn open(
        r: &proto::v1::RegisterResponse,
        policy: std::sync::Arc<crate::link::PolicyCell>,
        stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    ) -> Result<ShmSink, ShmError> {
        let cfg = config(&r.shm_prefix, &r.shm_root)?;
        let node = node(&cfg, &format!("actor-{}", r.actor_id))?;
        tighten(&r.shm_prefix);
        // Actors open what the learner created; their own limits are minimal.
        let services = Services::open(
            &node,
            &r.shm_root,
            Limits {
                publishers: 1,
                buffer: 1,
            },
        )?;
        let publisher = services
            .transitions
            .publisher_builder()
            .backpressure_strategy(BackpressureStrategy::DiscardData)
            .max_loaned_samples(1)
            .create()
            .map_err(ice("publisher"))?;
        let weights = services
            .weights
            .subscriber_builder()
            .create()
            .map_err(ice("weights subscriber"))?;
        let sent = services
            .sent
            .notifier_builder()
            .create()
            .map_err(ice("notifier"))?;
        let drained = services
            .drained
            .listener_builder()
            .create()
            .map_err(ice("listener"))?;
        let lost = policy.clone();
        Ok(ShmSink {
            _node: node,
            publisher,
            weights,
            sent,
            drained,
            actor_id: r.actor_id,
            seq: 0,
            record: Box::new(ShmRecord {
                actor_id: r.actor_id,
                layout_version: LAYOUT_VERSION,
                seq: 0,
                weights_version: 0,
                count: 0,
                episode_count: 0,
                flags: 0,
                _reserved: 0,
                session_key: r.session_key,
                episodes: [ShmEpisode::default(); RECORD_EPISODES],
                transitions: [EMPTY; RECORD_TRANSITIONS],
            }),
            alive: Box::new(move || {
                lost.lost().is_none()
                    && lost.refused().is_none()
                    && !stop.load(std::sync::atomic::Ordering::SeqCst)
            }),
            policy,
        })
    }

    /// Takes the newest weights from shared memory into the policy cell.
    fn poll_weights(&mut self) {
        // Only the newest counts: the older ones are let go unread.
        let mut newest = None;
        while let Ok(Some(sample)) = self.weights.receive() {
            newest = Some(sample);
        }
        let Some(sample) = newest else { return };
        // Weights this actor cannot read are final: say so, rather than wait
        // for weights that will never come.
        let applied = weights_from_payload(sample.payload())
            .and_then(|w| self.policy.apply(&w).map_err(|e| e.to_string()));
        if let Err(why) = applied {
            self.policy.set_refused(why);
        }
    }

    /// Publishes the record as it stands, waiting (without spinning) while
    /// the learner's buffer is full.
    fn publish(&mut self) -> Result<(), SinkError> {
        self.record.seq = self.seq;
        let start = Instant::now();
        let mut over_since: Option<Instant> = None;
        loop {
            let sample = self
                .publisher
                .loan_uninit()
                .map_err(|e| SinkError::Gone(format!("shared memory loan: {e:?}")))?;
            let delivered = sample
                .write_payload(*self.record)
                .send()
                .map_err(|e| SinkError::Gone(format!("shared memory send: {e:?}")))?;
            if delivered > 0 {
                self.seq += 1;
                let _ = self.sent.notify();
                return Ok(());
            }
            // Full (or no learner yet): wait for the learner to make room,
            // and give up only if the learner is gone.
            if !(self.alive)() {
                return Err(SinkError::Gone("the learner's weights stream ended".into()));
            }
            // Once the run is over the learner stops reading: a record that
            // finds no room soon after will never find it.
            if self.policy.run_over()
                && over_since.get_or_insert_with(Instant::now).elapsed() > RUN_OVER_WAIT
            {
                return Err(SinkError::Gone(
                    "the run is over, and the learner took no more records".into(),
                ));
            }
            if start.elapsed() > Duration::from_secs(1) {
                // Pushes history and reconnects ports after a learner restart.
                let _ = self.publisher.update_connections();
            }
            let _ = self.drained.timed_wait(|_| {}, ROOM_WAIT);
        }
    }
}

/// A placeholder transition for unused record slots.
pub const EMPTY: Transition = Transition {
    window: [0; shared::observation::WINDOW_BYTES],
    next_window: [0; shared::observation::WINDOW_BYTES],
    maps: [0; shared::coarse::BYTES],
    next_maps: [0; shared::coarse::BYTES],
    extra: [0; shared::observation::EXTRA],
    next_extra: [0; shared::observation::EXTRA],
    action: 0,
    flags: 0,
    time: 0.0,
    next_time: 0.0,
    reward: 0.0,
    priority: 0.0,
};

impl Sink for ShmSink {
    fn send(&mut self, b: &OutBatch<'_>) -> Result<(), SinkError> {
        self.poll_weights();
        for (chunk, reports) in crate::sink::parts(b, RECORD_TRANSITIONS, RECORD_EPISODES) {
            self.record.count = chunk.len() as u32;
            self.record.transitions[..chunk.len()].copy_from_slice(chunk);
            self.record.weights_version = b.weights_version;
            self.record.flags = 0;
            for (slot, e) in self.record.episodes.iter_mut().zip(reports) {
                *slot = ShmEpisode::of(e);
            }
            self.record.episode_count = reports.len() as u32;
            self.publish()?;
        }
        Ok(())
    }

    fn poll(&mut self) {
        self.poll_weights();
    }

    fn finish(mut self: Box<Self>) -> Result<(), SinkError> {
        self.record.count = 0;
        self.record.episode_count = 0;
        self.record.flags = ShmRecord::LAST;
        self.publish()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A record that finds no room once the run is over is given up after
    /// [`RUN_OVER_WAIT`]: the learner reads no more then, so an actor
    /// waiting for room would wait for ever.
    #[test]
    fn a_record_without_room_after_the_run_is_over_is_given_up() {
        let run = format!("test-run-over-{}", std::process::id());
        let (prefix, root) = (prefix_for(&run), root_for(&run));
        prepare_root(&root).unwrap();
        let cfg = config(&prefix, &root).unwrap();
        // The learner's side: a subscriber with room for one record that
        // never takes it.
        let learner = node(&cfg, "learner").unwrap();
        let limits = Limits {
            publishers: 1,
            buffer: 1,
        };
        let services = Services::open(&learner, &root, limits).unwrap();
        let _reader = services
            .transitions
            .subscriber_builder()
            .buffer_size(1)
            .create()
            .unwrap();
        let r = proto::v1::RegisterResponse {
            actor_id: 1,
            shm_prefix: prefix.clone(),
            shm_root: root.clone(),
            session_key: 7,
            ..Default::default()
        };
        let policy = std::sync::Arc::new(crate::link::PolicyCell::default());
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let mut sink = ShmSink::open(&r, policy.clone(), stop.clone()).unwrap();
        // Were the record never given up, the test fails rather than hangs.
        std::thread::spawn(move || {
            std::thread::sleep(RUN_OVER_WAIT + Duration::from_secs(20));
            stop.store(true, std::sync::atomic::Ordering::SeqCst);
        });
        sink.publish().unwrap();
        policy
            .apply(&proto::v1::Weights {
                run_over: true,
                ..Default::default()
            })
            .unwrap();
        let start = Instant::now();
        let e = sink.publish().unwrap_err();
        let waited = start.elapsed();
        assert!(e.to_string().contains("the run is over"), "{e}");
        // It waited for room first: the learner drains what is queued then.
        assert!(waited >= RUN_OVER_WAIT, "gave up after {waited:?}");
        drop((sink, _reader, services, learner));
        remove_run_files(&prefix, &root);
    }

    #[test]
    fn names_are_per_user_and_run_and_clean() {
        let p = prefix_for("paper-1a2b/../x");
        assert!(p.starts_with("sweep_") && p.ends_with('_'));
        assert!(!p.contains('/') && !p.contains('.'));
        assert_ne!(prefix_for("a"), prefix_for("b"));
        assert!(root_for("a").contains(&format!("-{}/", uid())));
    }

    #[test]
    fn a_run_root_is_private_to_its_user() {
        use std::os::unix::fs::PermissionsExt;
        let base = tempfile::tempdir().unwrap();
        let user = base.path().join("sweep-iox2-test");
        // An existing directory open to others is tightened, not trusted as is.
        std::fs::create_dir(&user).unwrap();
        std::fs::set_permissions(&user, std::fs::Permissions::from_mode(0o777)).unwrap();
        let root = format!("{}/run-1/", user.display());
        prepare_root(&root).unwrap();
        for d in [user.clone(), user.join("run-1")] {
            let mode = std::fs::metadata(&d).unwrap().permissions().mode() & 0o777;
            assert_eq!(mode, 0o700, "{}", d.display());
        }
        prepare_root(&root).unwrap();
        // A file where the directory should be is refused with its path.
        let squat = base.path().join("squat");
        std::fs::write(&squat, "").unwrap();
        let e = prepare_root(&format!("{}/", squat.display())).unwrap_err();
        assert!(e.to_string().contains("squat: not a directory"), "{e}");
    }

    #[test]
    fn weights_payload_round_trips() {
        let net = shared::model::Network::from(shared::model::PaperMlp::init(1));
        let bytes = shared::model::encode(
            &net,
            shared::model::ObsLayout::paper(shared::View::Egocentric),
            42,
        );
        let w = weights_from_payload(&weights_payload(0.25, true, &bytes)).unwrap();
        assert_eq!((w.version, w.epsilon, w.run_over), (42, 0.25, true));
        assert_eq!(&w.weights[..], &bytes[..]);
        assert!(
            weights_from_payload(&[1, 2, 3])
                .unwrap_err()
                .contains("too short")
        );
    }
}
