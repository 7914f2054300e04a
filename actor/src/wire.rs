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

    #[test]
    fn episodes_round_trip_and_bad_ones_are_refused() {
        let r = EpisodeReport {
            free: 100,
            covered: 40,
            collisions: 3,
            steps: 1800,
            complete: false,
            epsilon: 0.5,
            weights_version: 7,
            reward: 37.0,
        };
        assert_eq!(episode_from_wire(&episode_to_wire(&r)), Ok(r));
        let mut bad = episode_to_wire(&r);
        bad.covered = 101;
        assert!(episode_from_wire(&bad).is_err());
    }
}
