//! One `Drive` session: a robot with no simulator reports what each command
//! did, and the server keeps its belief map and pose, builds the observation
//! (of any layout: the search hint's planner runs on the session's map) and
//! answers with the next command, until the episode is over.

use super::live::ServedRx;
use super::policy::Counters;
use proto::v1;
use proto::v1::drive_request::Kind as In;
use proto::v1::drive_response::Kind as Out;
use shared::agents::Percept;
use shared::env::DEFAULT_MAX_STEPS;
use shared::geometry::{Action, Heading};
use shared::observation::{Hint, Observer, choose, forward_blocked};
use shared::tracker::{Outcome, Tracker};
use shared::{Status as Episode, View};
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::{OwnedSemaphorePermit, mpsc, watch};
use tokio::time::Instant;
use tonic::metadata::MetadataMap;
use tonic::{Status, Streaming};

/// The longest episode a session may ask for.
pub use shared::env::MAX_STEPS;

/// The most cells a session's belief map may know: 256 x 256, a room 80 m
/// a side at a robot's 32 cm. The map grows a cell a step at most, and a
/// server holds `--max-sessions` of them, so this bounds its memory (about
/// 2 MB a session) where `MAX_STEPS` alone would allow 50.
pub const MAX_KNOWN_CELLS: usize = 1 << 16;

/// Refuses a map that has outgrown [`MAX_KNOWN_CELLS`].
fn map_fits(tracker: &Tracker) -> Result<(), Status> {
    let known = tracker.known_cells();
    if known > MAX_KNOWN_CELLS {
        return Err(Status::resource_exhausted(format!(
            "step {}: the robot's map knows {known} cells, and a session holds at most \
             {MAX_KNOWN_CELLS}",
            tracker.t() + 1
        )));
    }
    Ok(())
}

/// The widest map, in cells each way, that a search hint plans over: the
/// planner's breadth-first search over poses (four per cell) holds a few
/// bytes per pose, so a session costs at most a few MB and each step's plan
/// a bounded time. A room 126 cells a side is 40 m at a robot's 32 cm.
pub const HINT_MAP_SIDE: usize = 126;

type Tx = mpsc::Sender<Result<v1::DriveResponse, Status>>;

/// A session's settings, fixed when the call arrives.
#[derive(Debug)]
pub struct Session {
    pub served: ServedRx,
    pub idle: Duration,
    /// The call's deadline (`grpc-timeout`), which covers the whole stream.
    pub deadline: Option<Instant>,
    pub stopping: watch::Receiver<bool>,
    pub counters: Arc<Counters>,
    pub spinner: Option<Arc<super::spin::Spinner>>,
}

/// When a call with these headers must be over: see [`timeout`].
pub fn deadline(metadata: &MetadataMap) -> Option<Instant> {
    timeout(metadata).map(|d| Instant::now() + d)
}

/// How long a call with these headers may take: the `grpc-timeout` header,
/// up to 8 digits and a unit (H, M, S, m, u, n).
fn timeout(metadata: &MetadataMap) -> Option<Duration> {
    let v = metadata.get("grpc-timeout")?.to_str().ok()?;
    let (digits, unit) = v.split_at(v.len().checked_sub(1)?);
    if digits.is_empty() || digits.len() > 8 {
        return None;
    }
    let n: u64 = digits.parse().ok()?;
    let d = match unit {
        "H" => Duration::from_secs(n * 3600),
        "M" => Duration::from_secs(n * 60),
        "S" => Duration::from_secs(n),
        "m" => Duration::from_millis(n),
        "u" => Duration::from_micros(n),
        "n" => Duration::from_nanos(n),
        _ => return None,
    };
    Some(d)
}

/// An outcome as a `DriveReport` carries it (what a client simulating its
/// robot sends).
pub fn outcome_to_wire(o: Outcome) -> v1::Outcome {
    match o {
        Outcome::Moved => v1::Outcome::Moved,
        Outcome::Bumped => v1::Outcome::Bumped,
        Outcome::Turned => v1::Outcome::Turned,
    }
}

fn heading(h: v1::Heading) -> Heading {
    match h {
        v1::Heading::N => Heading::N,
        v1::Heading::E => Heading::E,
        v1::Heading::S => Heading::S,
        v1::Heading::W => Heading::W,
    }
}

impl Session {
    /// Runs the session to its end; what goes wrong goes to the client as a
    /// status, and a client that has gone just ends it. The session's place
    /// (`permit`) is given back before the last message goes out, so that a
    /// client told the session is over can open the next one at once.
    pub async fn run(
        mut self,
        mut requests: Streaming<v1::DriveRequest>,
        tx: Tx,
        permit: OwnedSemaphorePermit,
    ) {
        let last = match self.drive(&mut requests, &tx).await {
            Ok(Some(end)) => Ok(v1::DriveResponse {
                kind: Some(Out::End(end)),
            }),
            Ok(None) => return,
            Err(status) => Err(status),
        };
        drop(permit);
        let _ = tx.send(last).await;
    }

    fn invalid(&self, why: String) -> Status {
        self.counters.refuse(why)
    }

    /// The next message; `None` when the client has closed its side.
    async fn next(
        &mut self,
        requests: &mut Streaming<v1::DriveRequest>,
    ) -> Result<Option<v1::DriveRequest>, Status> {
        let deadline = self.deadline;
        let past_deadline = async move {
            match deadline {
                Some(d) => tokio::time::sleep_until(d).await,
                None => std::future::pending().await,
            }
        };
        let m = tokio::select! {
            m = requests.message() => m,
            () = tokio::time::sleep(self.idle) => Err(Status::deadline_exceeded(format!(
                "no message for {} s: the session is closed",
                self.idle.as_secs_f64()
            ))),
            () = past_deadline => Err(Status::deadline_exceeded("the call's deadline has passed")),
            () = super::stopped(&mut self.stopping) => Err(Status::unavailable("the server is shutting down")),
        };
        if let Some(s) = &self.spinner {
            s.poke();
        }
        m
    }

    async fn drive(
        &mut self,
        requests: &mut Streaming<v1::DriveRequest>,
        tx: &Tx,
    ) -> Result<Option<v1::DriveEnd>, Status> {
        let start = match self.next(requests).await? {
            None => return Ok(None),
            Some(v1::DriveRequest {
                kind: Some(In::Start(s)),
            }) => s,
            Some(_) => return Err(self.invalid("the first message must be start".into())),
        };
        // The network of the session's start answers the whole session, so
        // that an episode is one policy's.
        let served = self.served.borrow().clone();
        let layout = served.layout;
        let view = match start.view.as_str() {
            "" => served.layout.view,
            // Info.view, as a client may pass it on: the whole layout.
            v if v == layout.to_string() => served.layout.view,
            v => v.parse::<View>().map_err(|e| {
                self.invalid(format!(
                    "start.view: {e}, or the served layout {:?} (Info.view)",
                    layout.to_string()
                ))
            })?,
        };
        if view != served.layout.view {
            return Err(Status::failed_precondition(format!(
                "start.view: {}, but the served network ({}) takes {} observations",
                view.name(),
                served.source,
                served.layout.view.name()
            )));
        }
        let max_steps = match start.max_steps {
            0 => DEFAULT_MAX_STEPS,
            m if m > MAX_STEPS => {
                return Err(self.invalid(format!("start.max_steps: {m}, at most {MAX_STEPS}")));
            }
            m => m,
        };
        let h = v1::Heading::try_from(start.start_heading).map_err(|_| {
            self.invalid(format!(
                "start.start_heading: {} is not a heading (0 N, 1 E, 2 S, 3 W)",
                start.start_heading
            ))
        })?;
        if start.free_cells as usize > MAX_KNOWN_CELLS {
            return Err(self.invalid(format!(
                "start.free_cells: {}, but a session knows at most {MAX_KNOWN_CELLS} cells",
                start.free_cells
            )));
        }
        let free = (start.free_cells > 0).then_some(start.free_cells);
        let mut tracker = Tracker::new(heading(h), max_steps, free);
        // The observer is the simulator's: the same window, bump flag and
        // search hint, from the tracker's map instead of the room's.
        let mut observer = Observer::new(layout);
        observer.begin(&Percept::tracked(&tracker));
        let mut x = vec![0f32; layout.inputs()];
        loop {
            let reason = match tracker.status() {
                Episode::Running => None,
                Episode::Complete => Some(v1::EndReason::Complete),
                Episode::TimedOut => Some(v1::EndReason::MaxSteps),
            };
            if let Some(reason) = reason {
                return Ok(Some(end(&tracker, reason, served.version)));
            }
            map_fits(&tracker)?;
            if layout.features.hint != Hint::None {
                let (_, (rows, cols)) = tracker.frame();
                if rows.max(cols) > HINT_MAP_SIDE {
                    return Err(Status::resource_exhausted(format!(
                        "step {}: the robot's map spans {rows} x {cols} cells, and the served \
                         network's search hint plans over at most {HINT_MAP_SIDE} x \
                         {HINT_MAP_SIDE}",
                        tracker.t() + 1
                    )));
                }
            }
            let obs = observer.observe(&Percept::tracked(&tracker));
            layout.write_flat(&obs, &mut x);
            let q = served.net.q_values(&x);
            let a = choose(&q, forward_blocked(&layout, &obs));
            let action = Action::from_index(a).expect("three actions");
            observer.taken(action);
            let step = tracker.t() + 1;
            let command = v1::DriveResponse {
                kind: Some(Out::Command(v1::DriveCommand {
                    step,
                    action: a as u32,
                    q_values: q.to_vec(),
                    weights_version: served.version,
                })),
            };
            if tx.send(Ok(command)).await.is_err() {
                return Ok(None);
            }
            let report = match self.next(requests).await? {
                None => {
                    return Ok(Some(end(&tracker, v1::EndReason::Stopped, served.version)));
                }
                Some(v1::DriveRequest { kind }) => kind,
            };
            let r = match report {
                Some(In::Report(r)) => r,
                Some(In::Stop(_)) => {
                    return Ok(Some(end(&tracker, v1::EndReason::Stopped, served.version)));
                }
                Some(In::Start(_)) => {
                    return Err(self.invalid("start: the session has already started".into()));
                }
                None => {
                    return Err(self.invalid("a message with none of start, report or stop".into()));
                }
            };
            if r.step != step {
                return Err(self.invalid(format!(
                    "report.step: {}, but the command to report on is step {step}",
                    r.step
                )));
            }
            let outcome =
                match v1::Outcome::try_from(r.outcome) {
                    Ok(v1::Outcome::Moved) => Outcome::Moved,
                    Ok(v1::Outcome::Bumped) => Outcome::Bumped,
                    Ok(v1::Outcome::Turned) => Outcome::Turned,
                    Ok(v1::Outcome::Unspecified) => {
                        return Err(self
                            .invalid("report.outcome: missing (moved, bumped or turned)".into()));
                    }
                    Err(_) => {
                        return Err(self
                            .invalid(format!("report.outcome: {} is not an outcome", r.outcome)));
                    }
                };
            tracker
                .apply(action, outcome)
                .map_err(|e| self.invalid(format!("report.outcome at step {step}: {e}")))?;
        }
    }
}

fn end(t: &Tracker, reason: v1::EndReason, version: u64) -> v1::DriveEnd {
    v1::DriveEnd {
        reason: reason as i32,
        steps: t.t(),
        visited_cells: t.covered(),
        collisions: t.collisions(),
        coverage_percent: t.coverage().map_or(0.0, |c| 100.0 * c),
        weights_version: version,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn with_timeout(v: &str) -> MetadataMap {
        let mut m = MetadataMap::new();
        m.insert("grpc-timeout", v.parse().unwrap());
        m
    }

    #[test]
    fn a_map_past_its_bound_ends_the_session() {
        let mut t = Tracker::new(Heading::E, MAX_STEPS, None);
        while t.known_cells() <= MAX_KNOWN_CELLS {
            assert!(map_fits(&t).is_ok());
            t.apply(Action::Forward, Outcome::Moved).unwrap();
        }
        let e = map_fits(&t).unwrap_err();
        assert_eq!(e.code(), tonic::Code::ResourceExhausted);
        assert!(e.message().contains("at most 65536"), "{}", e.message());
    }

    #[tokio::test]
    async fn reads_grpc_timeouts() {
        let d = |v: &str| timeout(&with_timeout(v));
        let near = |got: Option<Duration>, want: Duration| assert_eq!(got, Some(want));
        near(d("3S"), Duration::from_secs(3));
        near(d("250m"), Duration::from_millis(250));
        near(d("2M"), Duration::from_secs(120));
        near(d("1H"), Duration::from_secs(3600));
        near(d("5000u"), Duration::from_millis(5));
        near(d("7n"), Duration::from_nanos(7));
        near(d("99999999S"), Duration::from_secs(99_999_999));
        let before = Instant::now();
        let at = deadline(&with_timeout("3S")).unwrap();
        assert!(
            at >= before + Duration::from_secs(3) && at <= Instant::now() + Duration::from_secs(3)
        );
        assert_eq!(d("123456789S"), None, "more than 8 digits");
        assert_eq!(d("S"), None);
        assert_eq!(d("10x"), None);
        assert_eq!(deadline(&MetadataMap::new()), None);
    }
}
