//! What the transports and the trainer share: the run's identity, the actor
//! accounts, the ingress queue and the latest published weights.

use actor::EpisodeReport;
use bytes::Bytes;
use proto::v1;
use shared::model::ObsLayout;
use shared::transition::Transition;
use std::collections::BTreeMap;
use std::sync::atomic::{AtomicU32, Ordering};
use std::sync::{Arc, Mutex};
use tokio::sync::{mpsc, watch};

/// Why transitions were not inserted.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum DropReason {
    /// The bytes or the episode records failed validation.
    Malformed,
    /// The batch names an actor that never registered.
    UnknownActor,
    /// The batch arrived after training ended.
    RunOver,
    /// A batch with a sequence number already taken (sent twice).
    Duplicate,
    /// The actor's connection died while its batch waited for the trainer.
    Disconnected,
}

impl DropReason {
    pub fn name(self) -> &'static str {
        match self {
            DropReason::Malformed => "malformed",
            DropReason::UnknownActor => "unknown_actor",
            DropReason::RunOver => "run_over",
            DropReason::Duplicate => "duplicate",
            DropReason::Disconnected => "disconnected",
        }
    }
}

/// The account of every batch whose actor id nobody registered: one for
/// all of them, so that made-up ids cannot grow the books (real ids start
/// at 1).
pub const UNREGISTERED: u32 = 0;
/// Accounts a run holds. Actors restart and reconnect with new ids: when the
/// books are full, the accounts of actors long gone are folded into one,
/// [`RETIRED`]; only this many actors at once are refused.
pub const MAX_ACTORS: usize = 1 << 16;
/// The account that the counts of retired actors are added to.
pub const RETIRED: u32 = u32::MAX;
/// Accounts past which those of actors gone are folded into [`RETIRED`] as
/// the learner writes its accounting: each line holds every account, and a
/// run whose actors restart often would write ever longer ones.
pub const TIDY_ABOVE: usize = 1024;
/// How long an actor with nothing open must have been quiet to be taken for
/// gone: its records can still wait in the shared-memory queue a while
/// after it left, and a registration whose reply was lost opens nothing.
const SILENT_FOR: std::time::Duration = std::time::Duration::from_secs(60);
/// The longest `actor_name` a registration may give, in bytes.
pub const MAX_NAME: usize = 256;

/// Why a registration was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum RegisterError {
    #[error("actor_name: {0} bytes, at most {MAX_NAME}")]
    NameTooLong(usize),
    /// A name is printed in `sweep status`'s table and the logs: a newline
    /// or an escape sequence there would be the actor's to write.
    #[error("actor_name: a control character (U+{0:04X}); names are printable text")]
    NameControl(u32),
    #[error("this run has {MAX_ACTORS} actors at once, as many as it takes")]
    Full,
    #[error("the operating system gave no random bytes for a session key")]
    NoRandomness,
}

/// A registration's secret, shown with every batch and weights request.
#[derive(Clone, Copy, Default, PartialEq, Eq)]
pub struct SessionKey(pub u64);

impl std::fmt::Debug for SessionKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // Accounts are logged; their keys must not be.
        f.write_str("SessionKey(..)")
    }
}

impl SessionKey {
    /// A key no other client can guess: from the operating system, not the
    /// run's seed (a key decides nothing that is learnt or measured).
    fn new() -> Result<SessionKey, RegisterError> {
        loop {
            // 0 is what a client that shows no key sends.
            match getrandom::u64() {
                Ok(0) => continue,
                Ok(k) => return Ok(SessionKey(k)),
                Err(_) => return Err(RegisterError::NoRandomness),
            }
        }
    }
}

/// What a registration gives the actor: its id and the key that proves it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Session {
    pub actor_id: u32,
    pub key: SessionKey,
}

/// Why a client may not act as an actor.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum SessionError {
    #[error("actor_id {0} is not registered")]
    NotRegistered(u32),
    #[error("session_key is not that of actor_id {0}'s registration")]
    WrongKey(u32),
}

/// One actor's counters.
#[derive(Debug, Clone, Default)]
pub struct Account {
    /// The key its batches must show (none for [`UNREGISTERED`]).
    pub session_key: SessionKey,
    /// False for [`UNREGISTERED`] (its batches are dropped).
    pub registered: bool,
    pub name: String,
    pub transport: &'static str,
    pub connected: bool,
    /// Open gRPC transition streams that have named this actor: it is
    /// disconnected when the last of them ends, not the first.
    pub streams: u32,
    /// Open weights streams of its session (every transport's actor holds
    /// one for as long as it lives).
    pub weights_streams: u32,
    /// Its shared-memory session has ended (its last record came, or its
    /// control stream died): records still queued do not bring it back.
    pub ended: bool,
    pub received: u64,
    pub inserted: u64,
    pub dropped: BTreeMap<DropReason, u64>,
    pub staleness_sum: f64,
    pub staleness_max: u64,
    pub episodes: u64,
    /// Transitions accepted that end an episode (terminal or truncated,
    /// of one step), and the episode reports accepted against them: every
    /// episode ends in exactly one, sent before its report.
    pub ends: u64,
    pub reports: u64,
    /// The sequence number expected next, to notice lost batches.
    pub next_seq: u64,
    pub lost_batches: u64,
    /// When it was last heard from (its registration, a batch, a stream
    /// that ended); none for the books' own accounts.
    pub last_seen: Option<std::time::Instant>,
}

impl Account {
    pub fn dropped_total(&self) -> u64 {
        self.dropped.values().sum()
    }

    /// Whether the actor is gone for good: no stream of its session open,
    /// and nothing heard from it for [`SILENT_FOR`].
    fn gone(&self, now: std::time::Instant) -> bool {
        let quiet = self
            .last_seen
            .is_some_and(|at| now.saturating_duration_since(at) >= SILENT_FOR);
        self.registered
            && !self.connected
            && self.streams == 0
            && self.weights_streams == 0
            && quiet
    }

    /// Adds `other`'s counts to this account's.
    fn absorb(&mut self, other: &Account) {
        self.received += other.received;
        self.inserted += other.inserted;
        for (reason, n) in &other.dropped {
            *self.dropped.entry(*reason).or_default() += n;
        }
        self.staleness_sum += other.staleness_sum;
        self.staleness_max = self.staleness_max.max(other.staleness_max);
        self.episodes += other.episodes;
        self.lost_batches += other.lost_batches;
    }
}

/// Folds the accounts of gone actors, a quarter of the books at most and
/// the oldest first, into [`RETIRED`]; returns how many.
fn retire(accounts: &mut BTreeMap<u32, Account>) -> usize {
    let now = std::time::Instant::now();
    let gone: Vec<u32> = accounts
        .iter()
        .filter(|&(&id, a)| id != RETIRED && a.gone(now))
        .map(|(&id, _)| id)
        .take(MAX_ACTORS / 4)
        .collect();
    if gone.is_empty() {
        return 0;
    }
    let mut retired = accounts.remove(&RETIRED).unwrap_or_else(|| Account {
        name: "(retired actors)".into(),
        transport: "retired",
        ended: true,
        ..Account::default()
    });
    for id in &gone {
        if let Some(a) = accounts.remove(id) {
            retired.absorb(&a);
        }
    }
    accounts.insert(RETIRED, retired);
    gone.len()
}

/// Transitions on their way to the replay buffer.
#[derive(Debug)]
pub struct Ingress {
    pub actor_id: u32,
    pub weights_version: u64,
    pub transitions: Vec<Transition>,
    pub episodes: Vec<EpisodeReport>,
}

/// The learner's latest publication.
#[derive(Debug, Clone, Default)]
pub struct Published {
    pub version: u64,
    pub epsilon: f64,
    pub weights: Bytes,
    pub run_over: bool,
}

impl Published {
    pub fn to_wire(&self) -> v1::Weights {
        v1::Weights {
            version: self.version,
            epsilon: self.epsilon,
            weights: self.weights.clone(),
            run_over: self.run_over,
        }
    }
}

/// Where the shared-memory transport of a run lives.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ShmNames {
    pub prefix: String,
    pub root: String,
}

/// The training-side numbers `Stats` reports.
#[derive(Debug, Clone, Copy, Default)]
pub struct Progress {
    pub episodes: u64,
    pub target_episodes: u64,
    pub updates: u64,
    pub env_steps: u64,
    pub epsilon: f64,
    pub replay_len: u64,
}

/// What every actor of the run is told when it registers.
#[derive(Debug, Clone)]
pub struct RunInfo {
    pub run_id: String,
    pub seed: u64,
    pub layout: ObsLayout,
    /// Subtracted from every step's reward.
    pub step_penalty: f32,
    /// Added to the reward of a step that takes the search hint's action.
    pub hint_bonus: f32,
    /// n-step returns: steps per transition, and the discount.
    pub n_steps: u32,
    pub gamma: f32,
    /// Whether actors send their |TD errors| as initial priorities.
    pub actor_priorities: bool,
    pub envs: u32,
    pub max_steps: u32,
    /// Transitions per gRPC message.
    pub grpc_batch: u32,
    pub shm: Option<ShmNames>,
}

#[derive(Debug)]
pub struct Hub {
    pub info: RunInfo,
    next_actor: AtomicU32,
    accounts: Mutex<BTreeMap<u32, Account>>,
    /// When retiring last found no one gone: full books are not searched
    /// again, under the lock every batch takes, for a second.
    none_gone_at: Mutex<Option<std::time::Instant>>,
    pub ingress: mpsc::Sender<Ingress>,
    pub weights: watch::Sender<Published>,
    progress: Mutex<Progress>,
    /// Set once the run is ending: actors leaving then are expected.
    ending: std::sync::atomic::AtomicBool,
    /// The names of the actors this process starts, whose supervisor says
    /// what becomes of them.
    supervised: Mutex<std::collections::BTreeSet<String>>,
}

/// Batches waiting between the transports and the trainer.
pub const INGRESS_DEPTH: usize = 16;

impl Hub {
    pub fn new(info: RunInfo, first: Published) -> (Arc<Hub>, mpsc::Receiver<Ingress>) {
        let (tx, rx) = mpsc::channel(INGRESS_DEPTH);
        let (weights, _) = watch::channel(first);
        let hub = Hub {
            info,
            next_actor: AtomicU32::new(1),
            accounts: Mutex::new(BTreeMap::new()),
            none_gone_at: Mutex::new(None),
            ingress: tx,
            weights,
            progress: Mutex::new(Progress::default()),
            ending: std::sync::atomic::AtomicBool::new(false),
            supervised: Mutex::default(),
        };
        (Arc::new(hub), rx)
    }

    fn accounts(&self) -> std::sync::MutexGuard<'_, BTreeMap<u32, Account>> {
        self.accounts.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// A new actor id and its account. It counts as connected from its
    /// first batch on: an actor whose reply was lost registers again, and
    /// the id it never learnt must not hold the end of a run.
    pub fn register(&self, name: &str, transport: &'static str) -> Result<Session, RegisterError> {
        if name.len() > MAX_NAME {
            return Err(RegisterError::NameTooLong(name.len()));
        }
        if let Some(c) = name.chars().find(|c| c.is_control()) {
            return Err(RegisterError::NameControl(u32::from(c)));
        }
        let key = SessionKey::new()?;
        let mut accounts = self.accounts();
        if accounts.len() >= MAX_ACTORS {
            let mut none_gone = self.none_gone_at.lock().unwrap_or_else(|e| e.into_inner());
            if none_gone.is_some_and(|at| at.elapsed() < std::time::Duration::from_secs(1)) {
                return Err(RegisterError::Full);
            }
            if retire(&mut accounts) == 0 {
                *none_gone = Some(std::time::Instant::now());
                return Err(RegisterError::Full);
            }
        }
        // Ids are never given twice, and never the books' own (0, RETIRED).
        let id = self
            .next_actor
            .fetch_update(Ordering::SeqCst, Ordering::SeqCst, |n| {
                (n < RETIRED - 1).then_some(n + 1)
            })
            .map_err(|_| RegisterError::Full)?;
        accounts.insert(
            id,
            Account {
                session_key: key,
                registered: true,
                name: name.into(),
                transport,
                last_seen: Some(std::time::Instant::now()),
                ..Account::default()
            },
        );
        Ok(Session { actor_id: id, key })
    }

    /// Folds the accounts of actors gone into [`RETIRED`] once the books
    /// hold more than [`TIDY_ABOVE`].
    pub fn tidy(&self) {
        let mut accounts = self.accounts();
        if accounts.len() > TIDY_ABOVE {
            retire(&mut accounts);
        }
    }

    /// Whether `key` proves the registration of `actor_id`.
    pub fn check_session(&self, actor_id: u32, key: u64) -> Result<(), SessionError> {
        match self.accounts().get(&actor_id).filter(|a| a.registered) {
            None => Err(SessionError::NotRegistered(actor_id)),
            Some(a) if a.session_key != SessionKey(key) => Err(SessionError::WrongKey(actor_id)),
            Some(_) => Ok(()),
        }
    }

    /// The account `actor_id`'s batches go to: its own, or for an actor
    /// retired since its batch was received, the retired actors'.
    fn key(&self, accounts: &BTreeMap<u32, Account>, actor_id: u32) -> u32 {
        match accounts.get(&actor_id) {
            Some(a) if a.registered => actor_id,
            None if actor_id != UNREGISTERED
                && actor_id < self.next_actor.load(Ordering::SeqCst)
                && accounts.contains_key(&RETIRED) =>
            {
                RETIRED
            }
            _ => UNREGISTERED,
        }
    }

    pub fn is_registered(&self, actor_id: u32) -> bool {
        self.accounts().get(&actor_id).is_some_and(|a| a.registered)
    }

    /// Counts a batch that names `actor_id` and shows `key` as received, and
    /// notes a gap in its sequence numbers; returns the account it was
    /// counted on (the actor's own only with its key, so that no client can
    /// count, or take the sequence numbers of, another's batches) and `Err`
    /// where the caller must drop it instead of training on it: it is a
    /// stranger's (counted on [`UNREGISTERED`]), its sequence number was
    /// taken already (a batch sent twice must not be trained on twice), or
    /// is `u64::MAX`.
    pub fn received(
        &self,
        actor_id: u32,
        key: u64,
        seq: u64,
        n: u64,
    ) -> (u32, Result<(), DropReason>) {
        let mut accounts = self.accounts();
        let own = accounts
            .get(&actor_id)
            .is_some_and(|a| a.registered && a.session_key == SessionKey(key));
        let account = if own { actor_id } else { UNREGISTERED };
        (
            account,
            Self::count_received(&mut accounts, account, seq, n),
        )
    }

    fn count_received(
        accounts: &mut BTreeMap<u32, Account>,
        actor_id: u32,
        seq: u64,
        n: u64,
    ) -> Result<(), DropReason> {
        let a = accounts.entry(actor_id).or_insert_with(|| Account {
            name: "unregistered".into(),
            ..Account::default()
        });
        a.received += n;
        if !a.registered {
            return Err(DropReason::UnknownActor);
        }
        a.last_seen = Some(std::time::Instant::now());
        // No actor sends that many batches, and nothing could follow it:
        // a resend would look new.
        if seq == u64::MAX {
            return Err(DropReason::Malformed);
        }
        if seq < a.next_seq {
            tracing::warn!(actor_id, seq, expected = a.next_seq, "a batch came twice");
            return Err(DropReason::Duplicate);
        }
        // Batches lost with a connection are those in flight on it: a jump
        // past this is no actor's count, and taken would make every later
        // batch of the actor's look sent twice.
        if seq - a.next_seq > MAX_SEQ_GAP {
            return Err(DropReason::Malformed);
        }
        if seq != a.next_seq {
            a.lost_batches += seq - a.next_seq;
            tracing::warn!(actor_id, seq, expected = a.next_seq, "batches went missing");
        }
        a.next_seq = seq + 1;
        a.connected = !a.ended;
        Ok(())
    }

    pub fn dropped(&self, actor_id: u32, reason: DropReason, n: u64) {
        if n == 0 {
            return;
        }
        let mut accounts = self.accounts();
        let key = self.key(&accounts, actor_id);
        let a = accounts.entry(key).or_default();
        *a.dropped.entry(reason).or_default() += n;
    }

    /// Counts `n` transitions as inserted, made by `version` while the learner
    /// was at `learner_version`.
    pub fn inserted(
        &self,
        actor_id: u32,
        n: u64,
        episodes: u64,
        version: u64,
        learner_version: u64,
    ) {
        let mut accounts = self.accounts();
        let key = self.key(&accounts, actor_id);
        let a = accounts.entry(key).or_default();
        let stale = learner_version.saturating_sub(version);
        a.inserted += n;
        a.episodes += episodes;
        a.staleness_sum += stale as f64 * n as f64;
        a.staleness_max = a.staleness_max.max(stale);
    }

    /// Whether a batch of `actor_id` with `ends` transitions that end an
    /// episode and `reports` episode reports fits what the actor sent
    /// before (a report without the end of its episode is made up, or an
    /// actor's bug); counted if it does.
    fn reports_fit(&self, actor_id: u32, ends: u64, reports: u64) -> bool {
        let mut accounts = self.accounts();
        let Some(a) = accounts.get_mut(&actor_id) else {
            return reports == 0;
        };
        if a.reports + reports > a.ends + ends {
            return false;
        }
        a.ends += ends;
        a.reports += reports;
        true
    }

    /// `i` from actor `id`, if it is of this run: each episode report one
    /// the run can have ([`actor::wire::check_episode`]), each transition
    /// of the run's returns, rewards and priorities, and the reports backed
    /// by the ends of their episodes among what the actor sent
    /// ([`Hub::reports_fit`]).
    pub fn admit(&self, id: u32, i: Ingress) -> Result<Ingress, String> {
        let info = &self.info;
        for r in &i.episodes {
            actor::wire::check_episode(r, info.max_steps)?;
        }
        let n = info.n_steps.max(1);
        // Each step's reward is ±1 (a new cell, a bump) or 0, less the step
        // penalty, plus the hint bonus; discounted, no sum is larger.
        let most = n as f32 * (1.0 + info.step_penalty.abs() + info.hint_bonus.abs());
        let mut ends = 0u64;
        for (k, t) in i.transitions.iter().enumerate() {
            let foreign = if u32::from(t.steps()) > n {
                Some(format!("it sums {} steps, and the run {n}", t.steps()))
            } else if t.reward.abs() > most * 1.001 + 1e-3 {
                Some(format!("reward {}, beyond ±{most}", t.reward))
            } else if t.actor_priority().is_some() && !info.actor_priorities {
                Some("a priority, which this run's actors do not compute".into())
            } else {
                None
            };
            if let Some(why) = foreign {
                return Err(format!("transition {k}: {why}"));
            }
            // An episode's end flushes its pending n-step returns, each
            // flagged with the end; only the last sums one step: one end an
            // episode.
            ends += u64::from((t.terminal() || t.truncated()) && t.steps() == 1);
        }
        let reports = i.episodes.len() as u64;
        if self.reports_fit(id, ends, reports) {
            Ok(i)
        } else {
            Err(format!(
                "{reports} episode reports, more than the episodes its transitions ended"
            ))
        }
    }

    /// Changes the account of `actor_id` if it is a registered actor's.
    fn update_registered(&self, actor_id: u32, f: impl FnOnce(&mut Account)) {
        if let Some(a) = self.accounts().get_mut(&actor_id).filter(|a| a.registered) {
            f(a);
        }
    }

    /// The run is ending (over, stopped or failed): the actors that leave
    /// from now on are not reported lost.
    pub fn ending(&self) {
        self.ending.store(true, Ordering::SeqCst);
    }

    /// The actors registering under these names are this process's own.
    pub fn supervises(&self, names: impl IntoIterator<Item = String>) {
        self.supervised
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .extend(names);
    }

    /// Says that `a`, connected until now, is not, while the run goes on:
    /// an outside actor has no supervisor to say it.
    fn lost(&self, id: u32, a: &Account) {
        // A Ctrl-C reaches the actors of a terminal too, and they may leave
        // before the loop has seen it.
        if !a.connected {
            return;
        }
        let expected = self.ending.load(Ordering::SeqCst)
            || crate::signals::stop_requested()
            || self
                .supervised
                .lock()
                .unwrap_or_else(|e| e.into_inner())
                .contains(&a.name);
        if !expected {
            tracing::warn!(
                actor_id = id,
                name = %a.name,
                transport = a.transport,
                "an actor disconnected; the run goes on without it"
            );
        }
    }

    /// A shared-memory actor's session is over: disconnected for good.
    pub fn session_ended(&self, actor_id: u32) {
        self.update_registered(actor_id, |a| {
            self.lost(actor_id, a);
            a.connected = false;
            a.ended = true;
            a.last_seen = Some(std::time::Instant::now());
        });
    }

    /// A gRPC stream has named `actor_id` in its first accepted batch.
    pub fn stream_opened(&self, actor_id: u32) {
        self.update_registered(actor_id, |a| a.streams += 1);
    }

    /// A stream [`Hub::stream_opened`] counted has ended.
    pub fn stream_closed(&self, actor_id: u32) {
        self.update_registered(actor_id, |a| {
            a.streams = a.streams.saturating_sub(1);
            if a.streams == 0 {
                self.lost(actor_id, a);
                a.connected = false;
            }
            a.last_seen = Some(std::time::Instant::now());
        });
    }

    /// An actor's weights stream has opened (its session lives while it does).
    pub fn weights_stream_opened(&self, actor_id: u32) {
        self.update_registered(actor_id, |a| a.weights_streams += 1);
    }

    /// A stream [`Hub::weights_stream_opened`] counted has ended.
    pub fn weights_stream_closed(&self, actor_id: u32) {
        self.update_registered(actor_id, |a| {
            a.weights_streams = a.weights_streams.saturating_sub(1);
            a.last_seen = Some(std::time::Instant::now());
        });
    }

    /// gRPC transition streams open now, over every actor.
    pub fn open_streams(&self) -> u64 {
        self.accounts().values().map(|a| u64::from(a.streams)).sum()
    }

    pub fn connected(&self) -> usize {
        self.accounts().values().filter(|a| a.connected).count()
    }

    pub fn snapshot(&self) -> BTreeMap<u32, Account> {
        self.accounts().clone()
    }

    pub fn set_progress(&self, p: Progress) {
        *self.progress.lock().unwrap_or_else(|e| e.into_inner()) = p;
    }

    pub fn progress(&self) -> Progress {
        *self.progress.lock().unwrap_or_else(|e| e.into_inner())
    }

    pub fn publish(&self, p: Published) {
        self.weights.send_replace(p);
    }

    pub fn stats(&self) -> v1::StatsResponse {
        let p = self.progress();
        let mut idle = 0usize;
        let listed: Vec<(u32, Account)> = self
            .snapshot()
            .into_iter()
            .filter(|(id, a)| {
                // Such an account holds no count: leaving it out changes no
                // sum of the books.
                let empty =
                    a.received == 0 && !a.connected && ![UNREGISTERED, RETIRED].contains(id);
                idle += usize::from(empty);
                !empty || idle <= LISTED_IDLE
            })
            .collect();
        v1::StatsResponse {
            unlisted_idle: idle.saturating_sub(LISTED_IDLE) as u32,
            run_id: self.info.run_id.clone(),
            episodes: p.episodes,
            target_episodes: p.target_episodes,
            updates: p.updates,
            env_steps: p.env_steps,
            epsilon: p.epsilon,
            replay_len: p.replay_len,
            actors: listed
                .into_iter()
                .map(|(id, a)| v1::ActorStats {
                    actor_id: id,
                    name: a.name.clone(),
                    transport: a.transport.into(),
                    connected: a.connected,
                    received: a.received,
                    inserted: a.inserted,
                    dropped: a
                        .dropped
                        .iter()
                        .map(|(r, n)| (r.name().to_string(), *n))
                        .collect(),
                    staleness_mean: if a.inserted == 0 {
                        0.0
                    } else {
                        a.staleness_sum / a.inserted as f64
                    },
                    staleness_max: a.staleness_max,
                    episodes: a.episodes,
                    lost_batches: a.lost_batches,
                })
                .collect(),
        }
    }
}

/// The most batches an actor may have lost between two that arrive.
const MAX_SEQ_GAP: u64 = 1 << 20;

/// Registered actors with nothing sent yet that `Stats` lists.
const LISTED_IDLE: usize = 64;

/// The accounting as one JSON object, for metrics.jsonl.
pub fn accounting_json(stats: &v1::StatsResponse) -> serde_json::Value {
    let actors: Vec<_> = stats
        .actors
        .iter()
        .map(|a| {
            serde_json::json!({
                "actor_id": a.actor_id,
                "name": a.name,
                "transport": a.transport,
                "connected": a.connected,
                "received": a.received,
                "inserted": a.inserted,
                "dropped": a.dropped,
                "staleness_mean": a.staleness_mean,
                "staleness_max": a.staleness_max,
                "episodes": a.episodes,
                "lost_batches": a.lost_batches,
            })
        })
        .collect();
    let mut v = serde_json::json!({
        "kind": "actors",
        "episode": stats.episodes,
        "updates": stats.updates,
        "actors": actors,
    });
    if stats.unlisted_idle > 0 {
        v["unlisted_idle"] = stats.unlisted_idle.into();
    }
    v
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Moves `id`'s clock back by `by`, as if that much time had passed.
    fn age(hub: &Hub, id: u32, by: std::time::Duration) {
        let mut books = hub.accounts();
        let seen = books.get_mut(&id).unwrap().last_seen.as_mut().unwrap();
        *seen = seen.checked_sub(by).unwrap();
    }

    /// What the transports do with a batch of `id`, shown with its key.
    fn received(hub: &Hub, id: u32, seq: u64, n: u64) -> Result<(), DropReason> {
        let key = hub.snapshot().get(&id).map_or(0, |a| a.session_key.0);
        hub.received(id, key, seq, n).1
    }

    fn hub() -> Arc<Hub> {
        Hub::new(info(), Published::default()).0
    }

    /// A paper run's settings.
    fn info() -> RunInfo {
        RunInfo {
            run_id: "t".into(),
            seed: 0,
            layout: ObsLayout::paper(shared::View::Egocentric),
            step_penalty: 0.0,
            hint_bonus: 0.0,
            n_steps: 1,
            gamma: 0.99,
            actor_priorities: false,
            envs: 8,
            max_steps: 1800,
            grpc_batch: 256,
            shm: None,
        }
    }

    #[test]
    fn an_unregistered_actor_stays_unregistered_and_gaps_are_counted() {
        let hub = hub();
        assert_eq!(
            received(&hub, 7, 0, 64),
            Err(DropReason::UnknownActor),
            "nobody registered 7"
        );
        assert!(!hub.is_registered(7), "counting it must not register it");
        assert_eq!(received(&hub, 7, 1, 64), Err(DropReason::UnknownActor));
        hub.dropped(7, DropReason::UnknownActor, 128);
        let id = hub.register("a", "grpc").unwrap().actor_id;
        assert_eq!(received(&hub, id, 0, 10), Ok(()));
        assert_eq!(
            received(&hub, id, 3, 10),
            Ok(()),
            "seq 1 and 2 went missing"
        );
        // A batch sent again is refused, and the sequence stays where it was.
        assert_eq!(received(&hub, id, 3, 10), Err(DropReason::Duplicate));
        assert_eq!(received(&hub, id, 1, 10), Err(DropReason::Duplicate));
        hub.dropped(id, DropReason::Duplicate, 20);
        assert_eq!(received(&hub, id, 4, 10), Ok(()));
        hub.inserted(id, 30, 1, 5, 9);
        let stats = hub.stats();
        let a = stats.actors.iter().find(|a| a.actor_id == id).unwrap();
        assert_eq!((a.received, a.inserted, a.lost_batches), (50, 30, 2));
        assert_eq!(a.dropped["duplicate"], 20);
        assert_eq!((a.staleness_mean, a.staleness_max), (4.0, 4));
        let strangers = stats
            .actors
            .iter()
            .find(|a| a.actor_id == UNREGISTERED)
            .unwrap();
        assert_eq!(strangers.received, 128);
        assert_eq!(strangers.dropped["unknown_actor"], 128);
        assert!(!strangers.connected);
    }

    #[test]
    fn only_its_session_key_speaks_for_an_actor() {
        let hub = hub();
        let a = hub.register("a", "grpc").unwrap();
        let b = hub.register("b", "grpc").unwrap();
        assert_ne!(a.key, b.key);
        assert_ne!(
            a.key,
            SessionKey(0),
            "0 is what a client without a key shows"
        );
        assert_eq!(hub.check_session(a.actor_id, a.key.0), Ok(()));
        assert_eq!(
            hub.check_session(a.actor_id, b.key.0),
            Err(SessionError::WrongKey(a.actor_id))
        );
        assert_eq!(
            hub.check_session(a.actor_id, 0),
            Err(SessionError::WrongKey(a.actor_id))
        );
        assert_eq!(
            hub.check_session(99, a.key.0),
            Err(SessionError::NotRegistered(99))
        );
        assert_eq!(
            hub.received(a.actor_id, a.key.0, 0, 1),
            (a.actor_id, Ok(()))
        );
        // b's key in a's name: a stranger's batch, not a's.
        assert_eq!(
            hub.received(a.actor_id, b.key.0, 1, 1),
            (UNREGISTERED, Err(DropReason::UnknownActor))
        );
        assert!(
            !format!("{:?}", hub.snapshot()).contains(&a.key.0.to_string()),
            "keys stay out of logs"
        );
    }

    #[test]
    fn made_up_ids_share_one_account_and_registrations_are_bounded() {
        let hub = hub();
        for id in 100..1100 {
            assert_eq!(received(&hub, id, 0, 1), Err(DropReason::UnknownActor));
            hub.dropped(id, DropReason::UnknownActor, 1);
        }
        let stats = hub.stats();
        assert_eq!(stats.actors.len(), 1, "one account for every made-up id");
        assert_eq!(stats.actors[0].dropped["unknown_actor"], 1000);

        let long = "x".repeat(MAX_NAME + 1);
        assert_eq!(
            hub.register(&long, "grpc").map(|s| s.actor_id),
            Err(RegisterError::NameTooLong(MAX_NAME + 1))
        );
        let id = hub.register("a", "grpc").unwrap().actor_id;
        assert_eq!(hub.connected(), 0, "not before its first batch");
        assert_eq!(received(&hub, id, u64::MAX, 1), Err(DropReason::Malformed));
        assert_eq!(hub.connected(), 0, "nor after a bad one");
        assert_eq!(received(&hub, id, 0, 1), Ok(()));
        assert_eq!(hub.connected(), 1);
        assert_eq!(received(&hub, id, 0, 1), Err(DropReason::Duplicate));
        for _ in hub.snapshot().len()..MAX_ACTORS {
            hub.register("a", "grpc").unwrap();
        }
        assert_eq!(
            hub.register("one more", "grpc").map(|s| s.actor_id),
            Err(RegisterError::Full)
        );
        let e = hub.register("a\u{1b}[31mred", "grpc").map(|s| s.actor_id);
        assert_eq!(e, Err(RegisterError::NameControl(0x1b)));
        assert!(
            e.unwrap_err().to_string().contains("U+001B"),
            "the character is named"
        );
    }

    #[test]
    fn full_books_retire_the_accounts_of_actors_gone() {
        let hub = hub();
        let gone = hub.register("gone", "grpc").unwrap().actor_id;
        received(&hub, gone, 0, 5).unwrap();
        hub.stream_opened(gone);
        hub.stream_closed(gone);
        let live = hub.register("live", "grpc").unwrap().actor_id;
        received(&hub, live, 0, 3).unwrap();
        hub.stream_opened(live);
        // Between its transition streams, but its session (its weights
        // stream) lives.
        let between = hub.register("between", "grpc").unwrap().actor_id;
        received(&hub, between, 0, 2).unwrap();
        hub.weights_stream_opened(between);
        hub.stream_opened(between);
        hub.stream_closed(between);
        // Left a moment ago: its last records may still be queued.
        let just_left = hub.register("just left", "shm").unwrap().actor_id;
        received(&hub, just_left, 0, 1).unwrap();
        hub.session_ended(just_left);
        let minute = SILENT_FOR + std::time::Duration::from_secs(1);
        for id in [gone, live, between] {
            age(&hub, id, minute);
        }
        for _ in hub.snapshot().len()..MAX_ACTORS {
            hub.register("new", "grpc").unwrap();
        }
        // Full: the gone actor's account is folded into the retired one,
        // counts and all; the live one and those just registered stay.
        let next = hub.register("one more", "grpc").unwrap().actor_id;
        let books = hub.snapshot();
        assert!(!books.contains_key(&gone));
        for id in [live, between, just_left, next] {
            assert!(books.contains_key(&id), "{id}");
        }
        assert_eq!(books[&RETIRED].received, 5);
        assert_eq!(books.values().map(|a| a.received).sum::<u64>(), 11);
        // Its batches received before and inserted after go to the same
        // account.
        hub.inserted(gone, 5, 1, 0, 0);
        assert_eq!(hub.snapshot()[&RETIRED].inserted, 5);
        // What the gone actor still sends is a stranger's.
        assert_eq!(received(&hub, gone, 1, 1), Err(DropReason::UnknownActor));
        assert_eq!(hub.snapshot()[&RETIRED].received, 5);
    }

    #[test]
    fn tidying_folds_gone_accounts_only_past_its_threshold() {
        let hub = hub();
        let gone = |hub: &Hub| {
            let id = hub.register("gone", "grpc").unwrap().actor_id;
            received(hub, id, 0, 1).unwrap();
            hub.stream_opened(id);
            hub.stream_closed(id);
            age(hub, id, SILENT_FOR + std::time::Duration::from_secs(1));
            id
        };
        let first = gone(&hub);
        hub.tidy();
        assert!(
            hub.snapshot().contains_key(&first),
            "small books stay as they are"
        );
        for _ in hub.snapshot().len()..TIDY_ABOVE {
            hub.register("new", "grpc").unwrap();
        }
        let second = gone(&hub);
        hub.tidy();
        let books = hub.snapshot();
        assert!(!books.contains_key(&first) && !books.contains_key(&second));
        assert_eq!(books[&RETIRED].received, 2);
        assert_eq!(books.len(), TIDY_ABOVE);
    }

    /// What `f` logs at warn and above.
    fn warnings(f: impl FnOnce()) -> String {
        #[derive(Clone, Default)]
        struct Log(Arc<Mutex<Vec<u8>>>);
        impl std::io::Write for Log {
            fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
                self.0.lock().unwrap().extend_from_slice(b);
                Ok(b.len())
            }
            fn flush(&mut self) -> std::io::Result<()> {
                Ok(())
            }
        }
        let log = Log::default();
        let writer = log.clone();
        let subscriber = tracing_subscriber::fmt()
            .with_max_level(tracing::Level::WARN)
            .with_ansi(false)
            .with_writer(move || writer.clone())
            .finish();
        tracing::subscriber::with_default(subscriber, f);
        String::from_utf8(log.0.lock().unwrap().clone()).unwrap()
    }

    #[test]
    fn an_actor_lost_while_the_run_goes_on_is_said_and_one_leaving_at_its_end_is_not() {
        let hub = hub();
        let connected = |name: &str, transport| {
            let id = hub.register(name, transport).unwrap().actor_id;
            received(&hub, id, 0, 1).unwrap();
            id
        };
        let (g, s) = (connected("far-1", "grpc"), connected("near-1", "shm"));
        hub.stream_opened(g);
        let said = warnings(|| {
            hub.stream_closed(g);
            hub.session_ended(s);
            // Already gone: said once.
            hub.session_ended(s);
        });
        assert_eq!(said.matches("an actor disconnected").count(), 2, "{said}");
        assert!(said.contains("far-1") && said.contains("near-1"), "{said}");
        // One of this process's own: its supervisor speaks for it.
        hub.supervises(["local-0".to_string()]);
        let own = connected("local-0", "shm");
        assert_eq!(warnings(|| hub.session_ended(own)), "");
        let late = connected("late", "grpc");
        hub.stream_opened(late);
        hub.ending();
        assert_eq!(warnings(|| hub.stream_closed(late)), "");
    }

    #[test]
    fn a_sequence_number_past_any_loss_is_malformed_and_changes_nothing() {
        let hub = hub();
        let id = hub.register("a", "grpc").unwrap().actor_id;
        assert_eq!(received(&hub, id, 0, 1), Ok(()));
        assert_eq!(
            received(&hub, id, u64::MAX - 1, 1),
            Err(DropReason::Malformed)
        );
        assert_eq!(
            received(&hub, id, 2 + MAX_SEQ_GAP, 1),
            Err(DropReason::Malformed)
        );
        assert_eq!(received(&hub, id, 1 + MAX_SEQ_GAP, 1), Ok(()));
        assert_eq!(hub.snapshot()[&id].lost_batches, MAX_SEQ_GAP);
    }

    #[test]
    fn an_episode_flushing_its_n_step_returns_ends_once() {
        let hub = Hub::new(
            RunInfo {
                n_steps: 3,
                ..info()
            },
            Published::default(),
        )
        .0;
        let id = hub.register("a", "grpc").unwrap().actor_id;
        let s = shared::observation::PackedObs {
            window: [0; shared::env::WINDOW_CELLS],
            maps: [0; shared::coarse::BYTES],
            extra: [0; shared::observation::EXTRA],
            time: 0.5,
        };
        let flags = |steps| Transition::TRUNCATED | Transition::steps_flags(steps);
        let t = |steps| Transition::between(&s, 0, flags(steps), 1.0, &s);
        let report = EpisodeReport {
            free: 10,
            covered: 5,
            collisions: 0,
            steps: 1800,
            complete: false,
            epsilon: 0.1,
            weights_version: 0,
            reward: 4.0,
        };
        // The end of one episode: its last three steps, 3, 2 and 1 long.
        let batch = |reports: usize| Ingress {
            actor_id: id,
            weights_version: 0,
            transitions: vec![t(3), t(2), t(1)],
            episodes: vec![report; reports],
        };
        assert!(
            hub.admit(id, batch(2)).is_err(),
            "one episode ended, not two"
        );
        assert!(hub.admit(id, batch(1)).is_ok());
        // A report no episode of the run can be: checked here too.
        let short = Ingress {
            episodes: vec![EpisodeReport { steps: 4, ..report }],
            ..batch(0)
        };
        assert!(
            hub.admit(id, short)
                .unwrap_err()
                .ends_with("ends at step 1800")
        );
        // A return of more steps than the run's.
        let long = Ingress {
            transitions: vec![t(4)],
            ..batch(0)
        };
        let e = hub.admit(id, long).unwrap_err();
        assert!(
            e.starts_with("transition 0: it sums 4 steps, and the run 3"),
            "{e}"
        );
    }

    #[test]
    fn registrations_that_sent_nothing_are_counted_past_the_first_few() {
        let hub = hub();
        let busy = hub.register("busy", "grpc").unwrap().actor_id;
        received(&hub, busy, 0, 3).unwrap();
        for _ in 0..LISTED_IDLE + 36 {
            hub.register("idle", "grpc").unwrap();
        }
        let stats = hub.stats();
        assert_eq!(stats.unlisted_idle, 36);
        assert_eq!(stats.actors.len(), 1 + LISTED_IDLE);
        assert!(stats.actors.iter().any(|a| a.actor_id == busy));
        let line = accounting_json(&stats);
        assert_eq!(line["unlisted_idle"], 36);
    }

    #[test]
    fn an_episode_report_needs_the_end_of_its_episode_first() {
        let hub = hub();
        let id = hub.register("a", "grpc").unwrap().actor_id;
        assert!(!hub.reports_fit(id, 0, 1), "no episode has ended");
        // Two episodes end in a batch whose last part reports one of them;
        // the next part reports the other.
        assert!(hub.reports_fit(id, 2, 1));
        assert!(hub.reports_fit(id, 0, 1));
        assert!(!hub.reports_fit(id, 0, 1), "a third, never ended");
        // A refused batch counted nothing: its ends do not back later reports.
        assert!(!hub.reports_fit(id, 1, 3));
        assert!(hub.reports_fit(id, 1, 1));
        assert!(!hub.reports_fit(9999, 0, 1) && hub.reports_fit(9999, 5, 0));
    }

    #[test]
    fn an_actor_stays_connected_while_any_of_its_streams_is_open() {
        let hub = hub();
        let id = hub.register("a", "grpc").unwrap().actor_id;
        for seq in 0..2 {
            received(&hub, id, seq, 1).unwrap();
            hub.stream_opened(id);
        }
        hub.stream_closed(id);
        assert_eq!(hub.connected(), 1, "one stream is still open");
        assert_eq!(hub.open_streams(), 1);
        hub.stream_closed(id);
        assert_eq!(hub.connected(), 0);
        hub.stream_closed(id);
        assert_eq!(hub.snapshot()[&id].streams, 0, "a stray close is ignored");
    }

    #[test]
    fn a_shared_memory_actor_whose_session_ended_stays_disconnected() {
        let hub = hub();
        let id = hub.register("a", "shm").unwrap().actor_id;
        received(&hub, id, 0, 1).unwrap();
        assert_eq!(hub.connected(), 1);
        hub.session_ended(id);
        // A record it published before it died, taken from the queue late.
        received(&hub, id, 1, 1).unwrap();
        assert_eq!(hub.connected(), 0);
        assert_eq!(hub.snapshot()[&id].received, 2, "still counted");
    }
}
