//! Conversions between the actor's values and `sweep.v1` messages, and the
//! layout and settings hashes that registration compares.

use crate::EpisodeReport;
use proto::v1;
use shared::env::{OBS_LEN, View};
use shared::transition::{LAYOUT_VERSION, PACKED_SIZE};

/// The actor protocol of this build (`RegisterRequest.protocol`): 2 since
/// batches and weights requests carry the registration's session key.
pub const PROTOCOL: u32 = 2;

/// FNV-1a, 64 bits: stable across builds and machines, unlike `DefaultHasher`.
pub fn fnv1a(parts: &[&[u8]]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for part in parts {
        for &b in *part {
            h ^= u64::from(b);
            h = h.wrapping_mul(0x0000_0100_0000_01b3);
        }
        // A separator, so that ("ab", "c") and ("a", "bc") differ.
        h ^= 0xff;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

/// The packed-transition layout this build uses, for `view` (`None`: the
/// learner's view, whichever it is).
pub fn layout(view: Option<View>) -> v1::Layout {
    v1::Layout {
        transition_layout_version: LAYOUT_VERSION,
        transition_size: PACKED_SIZE as u32,
        observation_len: OBS_LEN as u32,
        view: view.map_or("", View::name).into(),
    }
}

pub fn layout_hash(l: &v1::Layout) -> u64 {
    fnv1a(&[
        &l.transition_layout_version.to_le_bytes(),
        &l.transition_size.to_le_bytes(),
        &l.observation_len.to_le_bytes(),
        l.view.as_bytes(),
    ])
}

pub fn settings_hash(s: &v1::ActorSettings) -> u64 {
    if s.envs.is_none() && s.max_steps.is_none() && s.view.is_none() {
        return 0;
    }
    fnv1a(&[
        &s.envs.map_or([0; 5], |v| some(v.to_le_bytes())),
        &s.max_steps.map_or([0; 5], |v| some(v.to_le_bytes())),
        s.view.as_deref().unwrap_or("").as_bytes(),
    ])
}

fn some(b: [u8; 4]) -> [u8; 5] {
    [1, b[0], b[1], b[2], b[3]]
}

pub fn episode_to_wire(r: &EpisodeReport) -> v1::EpisodeStats {
    v1::EpisodeStats {
        free: r.free,
        covered: r.covered,
        collisions: r.collisions,
        steps: r.steps,
        complete: r.complete,
        epsilon: r.epsilon,
        weights_version: r.weights_version,
        reward: r.reward,
    }
}

/// The report in `e`, or what is wrong with it.
pub fn episode_from_wire(e: &v1::EpisodeStats) -> Result<EpisodeReport, String> {
    if e.free == 0 || e.covered > e.free {
        return Err(format!(
            "episode covers {} of {} free cells",
            e.covered, e.free
        ));
    }
    if !(0.0..=1.0).contains(&e.epsilon) || !e.reward.is_finite() {
        return Err("episode epsilon or reward out of range".into());
    }
    Ok(EpisodeReport {
        free: e.free,
        covered: e.covered,
        collisions: e.collisions,
        steps: e.steps,
        complete: e.complete,
        epsilon: e.epsilon,
        weights_version: e.weights_version,
        reward: e.reward,
    })
}

/// Whether `r` can be an episode of a run of `max_steps`: one ends complete
/// (every free cell visited) or at `max_steps`, visits at most one new cell
/// a step, and bumps at most once a step. A buggy actor's report (or one
/// made up) must not count as training.
pub fn check_episode(r: &EpisodeReport, max_steps: u32) -> Result<(), String> {
    let bad = |why: String| {
        Err(format!(
            "episode of {} steps, {} of {} cells, {} collisions{}: {why}",
            r.steps,
            r.covered,
            r.free,
            r.collisions,
            if r.complete { ", complete" } else { "" }
        ))
    };
    if r.steps > max_steps {
        return bad(format!("the run's episodes end by step {max_steps}"));
    }
    if r.complete != (r.covered == r.free) {
        return bad("complete is every free cell visited, and only that".into());
    }
    if !r.complete && r.steps != max_steps {
        return bad(format!("an episode not complete ends at step {max_steps}"));
    }
    if r.collisions > r.steps || u64::from(r.covered) > u64::from(r.steps) + 1 {
        return bad("more collisions or cells than its steps allow".into());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hashes_tell_layouts_and_settings_apart() {
        let ego = layout(Some(View::Egocentric));
        let allo = layout(Some(View::Allocentric));
        assert_ne!(layout_hash(&ego), layout_hash(&allo));
        assert_ne!(layout_hash(&ego), layout_hash(&layout(None)));
        assert_eq!(
            layout_hash(&ego),
            layout_hash(&layout(Some(View::Egocentric)))
        );
        let none = v1::ActorSettings::default();
        assert_eq!(settings_hash(&none), 0);
        let a = v1::ActorSettings {
            envs: Some(4),
            ..none.clone()
        };
        let b = v1::ActorSettings {
            max_steps: Some(4),
            ..none
        };
        assert_ne!(settings_hash(&a), settings_hash(&b));
    }

    /// A sound report of an episode cut off at step 1800.
    fn report() -> EpisodeReport {
        EpisodeReport {
            free: 100,
            covered: 40,
            collisions: 3,
            steps: 1800,
            complete: false,
            epsilon: 0.5,
            weights_version: 7,
            reward: 37.0,
        }
    }

    #[test]
    fn episodes_round_trip_and_bad_ones_are_refused() {
        let r = report();
        assert_eq!(episode_from_wire(&episode_to_wire(&r)), Ok(r));
        let mut bad = episode_to_wire(&r);
        bad.covered = 101;
        assert!(episode_from_wire(&bad).is_err());
    }

    #[test]
    fn an_episode_is_checked_against_what_an_episode_can_be() {
        let r = report();
        assert_eq!(check_episode(&r, 1800), Ok(()));
        let done = EpisodeReport {
            covered: 100,
            steps: 700,
            complete: true,
            ..r
        };
        assert_eq!(check_episode(&done, 1800), Ok(()));
        for (bad, says) in [
            (EpisodeReport { steps: 1801, ..r }, "end by step 1800"),
            (EpisodeReport { steps: 10, ..r }, "ends at step 1800"),
            (
                EpisodeReport {
                    complete: true,
                    ..r
                },
                "only that",
            ),
            (
                EpisodeReport {
                    complete: false,
                    ..done
                },
                "only that",
            ),
            (
                EpisodeReport {
                    collisions: 1801,
                    ..r
                },
                "than its steps allow",
            ),
            (
                EpisodeReport {
                    covered: 100,
                    free: 100,
                    steps: 1,
                    complete: true,
                    ..r
                },
                "than its steps allow",
            ),
        ] {
            let e = check_episode(&bad, 1800).unwrap_err();
            assert!(e.ends_with(says), "{bad:?}: {e}");
        }
    }
}
