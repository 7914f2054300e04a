//! A pool of threads that runs many episodes and returns their results in job order.

use shared::agents::Agent;
use shared::env::Env;
use shared::episode::{EpisodeStats, Trace, run_episode_until};
use shared::rng::derive_seed;
use shared::room::Room;
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

/// One episode to run: which room, and the seed of its agent's randomness.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EpisodeJob {
    pub room: usize,
    pub episode: u32,
    pub seed: u64,
}

impl EpisodeJob {
    /// The jobs of `episodes_per_room` episodes in each of `rooms` rooms, room
    /// by room. Seeds derive from `seed`, the room and the episode only, so a
    /// job's result does not depend on which thread runs it or when.
    pub fn grid(rooms: usize, episodes_per_room: u32, seed: u64) -> Vec<EpisodeJob> {
        (0..rooms)
            .flat_map(|room| {
                (0..episodes_per_room).map(move |episode| EpisodeJob {
                    room,
                    episode,
                    seed: derive_seed(seed, &[room as u64, u64::from(episode)]),
                })
            })
            .collect()
    }
}

/// Runs `jobs` on `threads` threads (at least one) and returns one result per
/// job, in job order: the output is the same whatever the thread count.
/// `make_agent` builds one agent per thread; `progress` is called after each
/// episode with the number finished so far. Setting `cancel` stops the pool
/// early; the episodes not run are then missing (`None`).
pub fn run_pool<F, P>(
    rooms: &[Room],
    jobs: &[EpisodeJob],
    max_steps: u32,
    threads: usize,
    make_agent: F,
    progress: P,
    cancel: &AtomicBool,
) -> Vec<Option<EpisodeStats>>
where
    F: Fn() -> Box<dyn Agent> + Sync,
    P: Fn(usize) + Sync,
{
    let pool = Pool {
        rooms,
        jobs,
        max_steps,
        threads,
    };
    pool.run(make_agent, progress, cancel, false, |stats, _| stats)
}

/// Episodes to run on a pool of threads, with what [`run_pool`] takes.
#[derive(Debug, Clone, Copy)]
pub struct Pool<'a> {
    pub rooms: &'a [Room],
    pub jobs: &'a [EpisodeJob],
    pub max_steps: u32,
    pub threads: usize,
}

impl Pool<'_> {
    /// As [`run_pool`], but each result is `record(stats, trace)`, where the
    /// trace of the episode is recorded when `traced` (and empty otherwise).
    pub fn run<F, P, R, T>(
        &self,
        make_agent: F,
        progress: P,
        cancel: &AtomicBool,
        traced: bool,
        record: R,
    ) -> Vec<Option<T>>
    where
        F: Fn() -> Box<dyn Agent> + Sync,
        P: Fn(usize) + Sync,
        R: Fn(EpisodeStats, &Trace) -> T + Sync,
        T: Send,
    {
        let jobs = self.jobs;
        let results: Vec<Mutex<Option<T>>> = jobs.iter().map(|_| Mutex::new(None)).collect();
        let next = AtomicUsize::new(0);
        let done = AtomicUsize::new(0);
        let threads = self.threads.clamp(1, jobs.len().max(1));
        let work = || {
            let mut agent = make_agent();
            let mut env: Option<Env> = None;
            let mut trace = Trace::default();
            loop {
                if cancel.load(Ordering::Relaxed) {
                    break;
                }
                let i = next.fetch_add(1, Ordering::Relaxed);
                let Some(job) = jobs.get(i) else { break };
                let room = &self.rooms[job.room];
                let env = env.get_or_insert_with(|| Env::new(room, self.max_steps));
                let tr = traced.then_some(&mut trace);
                let stop = || cancel.load(Ordering::Relaxed);
                let Some(stats) = run_episode_until(
                    env,
                    room,
                    self.max_steps,
                    agent.as_mut(),
                    job.seed,
                    tr,
                    &stop,
                ) else {
                    break;
                };
                let r = record(stats, &trace);
                *results[i].lock().unwrap_or_else(|e| e.into_inner()) = Some(r);
                progress(done.fetch_add(1, Ordering::Relaxed) + 1);
            }
        };
        std::thread::scope(|scope| {
            let mut spawned = 0;
            for _ in 0..threads {
                // Fewer threads than asked (a process or memory limit) only
                // take longer: the results do not depend on the count.
                match std::thread::Builder::new().spawn_scoped(scope, work) {
                    Ok(_) => spawned += 1,
                    Err(e) => {
                        tracing::warn!(asked = threads, spawned, error = %e, "fewer worker threads");
                        break;
                    }
                }
            }
            if spawned == 0 {
                work();
            }
        });
        results
            .into_iter()
            .map(|m| m.into_inner().unwrap_or_else(|e| e.into_inner()))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use shared::agents::ClassicalAgent;
    use shared::generator::generate;

    #[test]
    fn results_do_not_depend_on_the_thread_count() {
        let rooms: Vec<Room> = (0..6).map(|i| generate(3, i).room).collect();
        let jobs = EpisodeJob::grid(rooms.len(), 4, 9);
        let cancel = AtomicBool::new(false);
        let run = |threads| {
            run_pool(
                &rooms,
                &jobs,
                400,
                threads,
                || ClassicalAgent::Roomba.build(),
                |_| {},
                &cancel,
            )
        };
        let one = run(1);
        assert!(one.iter().all(Option::is_some));
        assert_eq!(one, run(3));
        // Traced, the same episodes, and their coverage curves end where they do.
        let pool = Pool {
            rooms: &rooms,
            jobs: &jobs,
            max_steps: 400,
            threads: 2,
        };
        let traced = pool.run(
            || ClassicalAgent::Roomba.build(),
            |_| {},
            &cancel,
            true,
            |s, t| (s, t.covered.len() as u32 - 1, *t.covered.last().unwrap()),
        );
        for (a, b) in one.iter().zip(&traced) {
            let (s, steps, covered) = b.unwrap();
            assert_eq!(a.unwrap(), s);
            assert_eq!((steps, covered), (s.steps, s.covered));
        }
        // Episodes of one room differ (their seeds do).
        assert!(one[..4].iter().any(|e| *e != one[0]), "{:?}", &one[..4]);
    }

    #[test]
    fn cancel_stops_before_any_work() {
        let rooms = vec![generate(1, 0).room];
        let jobs = EpisodeJob::grid(1, 4, 0);
        let cancel = AtomicBool::new(true);
        let out = run_pool(
            &rooms,
            &jobs,
            100,
            2,
            || ClassicalAgent::Random.build(),
            |_| {},
            &cancel,
        );
        assert!(out.iter().all(Option::is_none));
    }

    /// Turns for ever, and asks for a stop at its tenth step.
    struct StopsAtTen(&'static AtomicBool, u32);

    impl Agent for StopsAtTen {
        fn begin(&mut self, _: &shared::agents::Percept<'_>, _: u64) {}
        fn act(&mut self, _: &shared::agents::Percept<'_>) -> shared::geometry::Action {
            self.1 += 1;
            if self.1 == 10 {
                self.0.store(true, Ordering::Relaxed);
            }
            shared::geometry::Action::Left
        }
    }

    #[test]
    fn cancel_ends_an_episode_under_way() {
        let rooms = vec![generate(1, 0).room];
        let jobs = EpisodeJob::grid(1, 1, 0);
        // An agent is 'static.
        let cancel: &'static AtomicBool = Box::leak(Box::new(AtomicBool::new(false)));
        let pool = Pool {
            rooms: &rooms,
            jobs: &jobs,
            max_steps: 1800,
            threads: 1,
        };
        let out = pool.run(
            || Box::new(StopsAtTen(cancel, 0)),
            |_| {},
            cancel,
            true,
            |s, _| s,
        );
        // Before, the episode ran its 1800 steps first.
        assert_eq!(out, vec![None]);
    }
}
