//! One step of experience, packed: what actors send and the learner replays.

use crate::coarse;
use crate::observation::{EXTRA, ObsLayout, PackedObs, WINDOW_BYTES, pack_window, unpack_window};

/// A transition (s, a, r, s', terminal, truncated) with each observation
/// packed as the 81 window cells (two bits each), the coarse maps (a nibble
/// a block; zero without them), the layout's extra bytes (bump flag, search
/// hint; zero in the paper's layout) and the time input, and the actor's
/// estimate of its priority where it made one.
/// Fixed-size and `#[repr(C)]` (no padding) so that it can travel as plain
/// bytes.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Transition {
    pub window: [u8; WINDOW_BYTES],
    pub next_window: [u8; WINDOW_BYTES],
    pub maps: [u8; coarse::BYTES],
    pub next_maps: [u8; coarse::BYTES],
    pub extra: [i8; EXTRA],
    pub next_extra: [i8; EXTRA],
    pub action: u8,
    /// Bit 0: terminal (the room is covered); bit 1: truncated (time ran
    /// out); bits 2 to 5: steps between s and s', minus one; bit 6: the
    /// actor computed `priority`.
    pub flags: u8,
    pub time: f32,
    pub next_time: f32,
    pub reward: f32,
    /// |TD error| by the actor's copy of the network (Ape-X's initial
    /// priority) where bit 6 of `flags` says so; 0 otherwise.
    pub priority: f32,
}

impl Transition {
    pub const TERMINAL: u8 = 1;
    pub const TRUNCATED: u8 = 2;
    /// Bit 6: `priority` holds the actor's estimate.
    pub const PRIORITIZED: u8 = 64;
    /// Bits 2 to 5: the steps the reward sums, minus one (n-step returns).
    const STEPS_SHIFT: u8 = 2;
    /// The most steps one transition may sum.
    pub const MAX_STEPS: usize = 16;

    /// The flag bits saying that a transition sums `steps` rewards.
    pub fn steps_flags(steps: usize) -> u8 {
        assert!((1..=Self::MAX_STEPS).contains(&steps), "1 to 16 steps");
        ((steps - 1) as u8) << Self::STEPS_SHIFT
    }

    /// Steps between `s` and `s'`: the reward is their discounted sum, and
    /// the bootstrap is discounted by γ to this power.
    pub fn steps(&self) -> u8 {
        1 + ((self.flags >> Self::STEPS_SHIFT) & 15)
    }

    /// The actor's initial priority, if it computed one.
    pub fn actor_priority(&self) -> Option<f32> {
        (self.flags & Self::PRIORITIZED != 0).then_some(self.priority)
    }

    /// Records the actor's initial priority `p` (finite, >= 0).
    pub fn set_priority(&mut self, p: f32) {
        self.priority = p;
        self.flags |= Self::PRIORITIZED;
    }

    /// The transition from `s` by `action` to `s'`.
    pub fn between(
        s: &PackedObs,
        action: u8,
        flags: u8,
        reward: f32,
        next: &PackedObs,
    ) -> Transition {
        Transition {
            window: pack_window(&s.window),
            next_window: pack_window(&next.window),
            maps: s.maps,
            next_maps: next.maps,
            extra: s.extra,
            next_extra: next.extra,
            action,
            flags,
            time: s.time,
            next_time: next.time,
            reward,
            priority: 0.0,
        }
    }

    pub fn terminal(&self) -> bool {
        self.flags & Self::TERMINAL != 0
    }

    pub fn truncated(&self) -> bool {
        self.flags & Self::TRUNCATED != 0
    }

    /// The packed `s`.
    pub fn obs(&self) -> PackedObs {
        PackedObs {
            window: unpack_window(&self.window),
            maps: self.maps,
            extra: self.extra,
            time: self.time,
        }
    }

    /// The packed `s'`.
    pub fn next_obs(&self) -> PackedObs {
        PackedObs {
            window: unpack_window(&self.next_window),
            maps: self.next_maps,
            extra: self.next_extra,
            time: self.next_time,
        }
    }

    /// Writes the flat observation of `s` in `layout` into `out`.
    pub fn write_obs(&self, layout: &ObsLayout, out: &mut [f32]) {
        layout.write_flat(&self.obs(), out);
    }

    /// Writes the flat observation of `s'` into `out`.
    pub fn write_next_obs(&self, layout: &ObsLayout, out: &mut [f32]) {
        layout.write_flat(&self.next_obs(), out);
    }
}

/// Version of the packed byte layout below (and of the `#[repr(C)]` record).
pub const LAYOUT_VERSION: u32 = 3;
/// Bytes per packed transition.
pub const PACKED_SIZE: usize = 176;

const MAPS_AT: usize = 2 * WINDOW_BYTES;
const EXTRA_AT: usize = MAPS_AT + 2 * coarse::BYTES;
const ACTION_AT: usize = EXTRA_AT + 2 * EXTRA;
const TIME_AT: usize = ACTION_AT + 2;

/// Why bytes are not a transition.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DecodeError {
    #[error("{len} bytes is not a whole number of {PACKED_SIZE}-byte transitions")]
    Length { len: usize },
    #[error("transition {index}: {field} is {value}, {expected}")]
    Field {
        index: usize,
        field: &'static str,
        value: String,
        expected: &'static str,
    },
}

impl Transition {
    /// Appends the little-endian packed form (the wire layout documented in
    /// `proto/sweep/v1/learner.proto`).
    pub fn pack_into(&self, out: &mut Vec<u8>) {
        out.extend_from_slice(&self.window);
        out.extend_from_slice(&self.next_window);
        out.extend_from_slice(&self.maps);
        out.extend_from_slice(&self.next_maps);
        out.extend(self.extra.iter().map(|&c| c as u8));
        out.extend(self.next_extra.iter().map(|&c| c as u8));
        out.push(self.action);
        out.push(self.flags);
        out.extend_from_slice(&self.time.to_le_bytes());
        out.extend_from_slice(&self.next_time.to_le_bytes());
        out.extend_from_slice(&self.reward.to_le_bytes());
        out.extend_from_slice(&self.priority.to_le_bytes());
    }

    /// The transitions packed in `bytes`, each checked: no stray bits past
    /// the window's last cell, coarse map blocks of a known level, an
    /// action below 3, known flags, times in [0, 1], a finite reward and a
    /// priority that is finite and >= 0 (0 unless flagged).
    pub fn unpack_all(bytes: &[u8], out: &mut Vec<Transition>) -> Result<(), DecodeError> {
        if !bytes.len().is_multiple_of(PACKED_SIZE) {
            return Err(DecodeError::Length { len: bytes.len() });
        }
        out.reserve(bytes.len() / PACKED_SIZE);
        for (index, b) in bytes.chunks_exact(PACKED_SIZE).enumerate() {
            out.push(Self::unpack(b, index)?);
        }
        Ok(())
    }

    fn unpack(b: &[u8], index: usize) -> Result<Transition, DecodeError> {
        let bytes = |at: usize| -> [u8; WINDOW_BYTES] { std::array::from_fn(|i| b[at + i]) };
        let maps = |at: usize| -> [u8; coarse::BYTES] { std::array::from_fn(|i| b[at + i]) };
        let f32_at = |at: usize| f32::from_le_bytes([b[at], b[at + 1], b[at + 2], b[at + 3]]);
        let extra = |at: usize| -> [i8; EXTRA] { std::array::from_fn(|i| b[at + i] as i8) };
        let t = Transition {
            window: bytes(0),
            next_window: bytes(WINDOW_BYTES),
            maps: maps(MAPS_AT),
            next_maps: maps(MAPS_AT + coarse::BYTES),
            extra: extra(EXTRA_AT),
            next_extra: extra(EXTRA_AT + EXTRA),
            action: b[ACTION_AT],
            flags: b[ACTION_AT + 1],
            time: f32_at(TIME_AT),
            next_time: f32_at(TIME_AT + 4),
            reward: f32_at(TIME_AT + 8),
            priority: f32_at(TIME_AT + 12),
        };
        t.check(index)?;
        Ok(t)
    }

    /// Checks the fields of a transition that arrived from elsewhere.
    pub fn check(&self, index: usize) -> Result<(), DecodeError> {
        let t = self;
        let bad = |field, value: String, expected| DecodeError::Field {
            index,
            field,
            value,
            expected,
        };
        for (field, w) in [("window", &t.window), ("next_window", &t.next_window)] {
            // Every two bits are a cell; only the last byte has spare bits.
            if w[WINDOW_BYTES - 1] >> 2 != 0 {
                return Err(bad(
                    field,
                    format!("{:#04x} in its last byte", w[WINDOW_BYTES - 1]),
                    "expected bits 0-1 only (the 81st cell)",
                ));
            }
        }
        for (field, m) in [("maps", &t.maps), ("next_maps", &t.next_maps)] {
            if let Err((value, expected)) = coarse::check(m) {
                return Err(bad(field, value, expected));
            }
        }
        for (field, e) in [("extra", &t.extra), ("next_extra", &t.next_extra)] {
            let (bump, hint, dist, reserved) = (e[0], e[1], e[2], e[3]);
            if !(0..=1).contains(&bump) {
                return Err(bad(
                    field,
                    bump.to_string(),
                    "expected a bump flag 0 or 1 first",
                ));
            }
            if !(-1..=2).contains(&hint) {
                return Err(bad(
                    field,
                    hint.to_string(),
                    "expected a hint action in -1..=2 second",
                ));
            }
            if dist < 0 {
                return Err(bad(
                    field,
                    dist.to_string(),
                    "expected a hint distance in 0..=127 third",
                ));
            }
            if reserved != 0 {
                return Err(bad(
                    field,
                    reserved.to_string(),
                    "expected 0 fourth (reserved)",
                ));
            }
        }
        if usize::from(t.action) >= crate::Action::ALL.len() {
            return Err(bad("action", t.action.to_string(), "expected 0, 1 or 2"));
        }
        if t.flags >> 7 != 0 {
            return Err(bad(
                "flags",
                t.flags.to_string(),
                "expected bits 0 to 6 only",
            ));
        }
        if t.terminal() && t.truncated() {
            return Err(bad(
                "flags",
                t.flags.to_string(),
                "expected terminal (bit 0) or truncated (bit 1), not both: an episode ends one way",
            ));
        }
        for (field, v) in [("time", t.time), ("next_time", t.next_time)] {
            if !(0.0..=1.0).contains(&v) {
                return Err(bad(field, v.to_string(), "expected a number in [0, 1]"));
            }
        }
        if !t.reward.is_finite() {
            return Err(bad(
                "reward",
                t.reward.to_string(),
                "expected a finite number",
            ));
        }
        let p = t.priority;
        if t.actor_priority().is_some() {
            if !(p >= 0.0 && p.is_finite()) {
                return Err(bad(
                    "priority",
                    p.to_string(),
                    "expected a finite number >= 0",
                ));
            }
        } else if p.to_bits() != 0 {
            return Err(bad(
                "priority",
                p.to_string(),
                "expected 0 where flags bit 6 is not set",
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::Env;
    use crate::env::WINDOW_CELLS;
    use crate::generator::generate;

    #[test]
    fn packed_observation_unpacks_to_the_observers_observation() {
        use crate::agents::Percept;
        use crate::observation::Observer;
        let room = generate(1, 0).room;
        let mut env = Env::new(&room, 1800);
        let layout: ObsLayout = "egocentric+split+bump+hint=planner+coarse=2"
            .parse()
            .unwrap();
        let mut o = Observer::new(layout);
        o.begin(&Percept::new(&env));
        let s = o.observe(&Percept::new(&env));
        o.taken(crate::Action::Forward);
        env.step(crate::Action::Forward).unwrap();
        let next = o.observe(&Percept::new(&env));
        let t = Transition::between(&s, 0, Transition::TRUNCATED, 1.0, &next);
        let mut a = vec![0f32; layout.inputs()];
        let mut b = vec![0f32; layout.inputs()];
        t.write_next_obs(&layout, &mut a);
        layout.write_flat(&next, &mut b);
        assert_eq!(a, b);
        assert_eq!(t.obs(), s);
        assert!(s.maps.iter().any(|&m| m != 0));
        assert!(t.truncated() && !t.terminal());
        assert_eq!(size_of::<Transition>(), PACKED_SIZE);
        let mut bytes = Vec::new();
        t.pack_into(&mut bytes);
        let mut back = Vec::new();
        Transition::unpack_all(&bytes, &mut back).unwrap();
        assert_eq!(back, [t]);
    }

    #[test]
    fn bad_bytes_are_refused_with_the_field() {
        let t = Transition {
            window: pack_window(&[1; WINDOW_CELLS]),
            next_window: pack_window(&[0; WINDOW_CELLS]),
            maps: std::array::from_fn(|i| if i + 1 < coarse::BYTES { 0x21 } else { 0 }),
            next_maps: [0; coarse::BYTES],
            extra: [1, 2, 30, 0],
            next_extra: [0, -1, 0, 0],
            action: 2,
            flags: 0,
            time: 0.5,
            next_time: 0.6,
            reward: -1.0,
            priority: 0.0,
        };
        let mut good = Vec::new();
        t.pack_into(&mut good);
        t.pack_into(&mut good);
        let err = |bytes: &[u8]| {
            Transition::unpack_all(bytes, &mut Vec::new())
                .unwrap_err()
                .to_string()
        };
        assert!(err(&good[..200]).contains("200 bytes"));
        let mut b = good.clone();
        b[PACKED_SIZE + WINDOW_BYTES - 1] |= 0x10;
        assert_eq!(
            err(&b),
            "transition 1: window is 0x12 in its last byte, expected bits 0-1 only (the 81st cell)"
        );
        let mut b = good.clone();
        b[MAPS_AT + coarse::BYTES + 3] = 0x30;
        assert_eq!(
            err(&b),
            "transition 0: next_maps is 0x3 in block 7, expected an unknown level \
             (bits 0-1) of 0, 1 or 2"
        );
        let mut b = good.clone();
        b[ACTION_AT] = 3;
        assert!(err(&b).contains("action is 3"));
        let mut b = good.clone();
        b[ACTION_AT + 1] = Transition::TERMINAL | Transition::TRUNCATED;
        assert!(err(&b).contains("flags is 3, expected terminal (bit 0) or truncated"));
        let mut b = good.clone();
        b[EXTRA_AT + 1] = 5;
        assert!(err(&b).contains("extra is 5, expected a hint action"));
        let mut b = good.clone();
        b[EXTRA_AT + EXTRA + 3] = 1;
        assert!(err(&b).contains("next_extra is 1, expected 0 fourth"));
        let mut b = good.clone();
        b[TIME_AT..TIME_AT + 4].copy_from_slice(&f32::NAN.to_le_bytes());
        assert!(err(&b).contains("time is NaN"));
        let mut b = good.clone();
        b[TIME_AT + 8..TIME_AT + 12].copy_from_slice(&f32::INFINITY.to_le_bytes());
        assert!(err(&b).contains("reward is inf"));
        let mut b = good.clone();
        b[TIME_AT + 12..TIME_AT + 16].copy_from_slice(&0.5f32.to_le_bytes());
        assert!(err(&b).contains("priority is 0.5, expected 0 where flags bit 6"));
        b[ACTION_AT + 1] = Transition::PRIORITIZED;
        let mut back = Vec::new();
        Transition::unpack_all(&b, &mut back).unwrap();
        assert_eq!(back[0].actor_priority(), Some(0.5));
        assert_eq!(back[1].actor_priority(), None);
        b[TIME_AT + 12..TIME_AT + 16].copy_from_slice(&(-0.5f32).to_le_bytes());
        assert!(err(&b).contains("priority is -0.5, expected a finite number >= 0"));
    }

    fn any_transition() -> impl Strategy<Value = Transition> {
        let window = proptest::collection::vec(-1i8..=2, WINDOW_CELLS)
            .prop_map(|w| pack_window(&w.try_into().unwrap()));
        let maps = proptest::collection::vec((0u8..3, 0u8..4), coarse::BLOCKS).prop_map(|b| {
            let mut m = [0u8; coarse::BYTES];
            for (k, (level, bits)) in b.into_iter().enumerate() {
                m[k / 2] |= (level | bits << 2) << (4 * (k % 2));
            }
            m
        });
        let extra = (0i8..=1, -1i8..=2, 0i8..=127).prop_map(|(b, h, d)| [b, h, d, 0]);
        (
            (window.clone(), maps.clone(), extra.clone()),
            (window, maps, extra),
            0u8..3,
            // Never both ends of an episode.
            (0u8..128).prop_map(|f| if f & 3 == 3 { f & !2 } else { f }),
            (0.0f32..=1.0, 0.0f32..=1.0),
            -1.0f32..=1.0,
            0.0f32..1e6,
        )
            .prop_map(
                |((w, m, e), (nw, nm, ne), action, flags, (time, next_time), reward, priority)| {
                    Transition {
                        window: w,
                        next_window: nw,
                        maps: m,
                        next_maps: nm,
                        extra: e,
                        next_extra: ne,
                        action,
                        flags,
                        time,
                        next_time,
                        reward,
                        priority: if flags & Transition::PRIORITIZED != 0 {
                            priority
                        } else {
                            0.0
                        },
                    }
                },
            )
    }

    use proptest::prelude::*;

    proptest! {
        /// Whatever arrives, the decoder answers; what it accepts is valid.
        #[test]
        fn arbitrary_bytes_are_refused_or_valid(bytes in proptest::collection::vec(any::<u8>(), 0..4 * PACKED_SIZE)) {
            let mut out = Vec::new();
            if Transition::unpack_all(&bytes, &mut out).is_ok() {
                prop_assert_eq!(out.len(), bytes.len() / PACKED_SIZE);
                for (i, t) in out.iter().enumerate() {
                    prop_assert!(t.check(i).is_ok());
                }
            }
        }

        /// One damaged byte in the second of two valid records: refused,
        /// naming that record, or taken as exactly what arrived.
        #[test]
        fn a_damaged_byte_is_refused_by_record_or_decodes_to_itself(
            t in any_transition(),
            at in 0..PACKED_SIZE,
            value in any::<u8>(),
        ) {
            let mut bytes = Vec::new();
            t.pack_into(&mut bytes);
            t.pack_into(&mut bytes);
            bytes[PACKED_SIZE + at] = value;
            let mut out = Vec::new();
            match Transition::unpack_all(&bytes, &mut out) {
                Ok(()) => {
                    let mut again = Vec::new();
                    out.iter().for_each(|t| t.pack_into(&mut again));
                    prop_assert_eq!(again, bytes);
                }
                Err(e) => prop_assert!(e.to_string().starts_with("transition 1: "), "{}", e),
            }
        }

        /// Valid transitions survive the wire; an out-of-range value in
        /// any field of any record is refused, naming the record and field.
        #[test]
        fn packing_round_trips_and_every_bad_field_is_refused_by_name(
            ts in proptest::collection::vec(any_transition(), 1..4),
            which in any::<prop::sample::Index>(),
            field in 0usize..9,
            block in 0usize..coarse::BLOCKS,
            bad_action in 3u8..=255,
            bad_flags in 128u8..=255,
            bad_float in prop_oneof![
                Just(f32::NAN), Just(f32::INFINITY), Just(f32::NEG_INFINITY),
                1.0001f32..1e30, -1e30f32..-0.0001,
            ],
        ) {
            let mut bytes = Vec::new();
            for t in &ts {
                t.pack_into(&mut bytes);
            }
            let mut back = Vec::new();
            Transition::unpack_all(&bytes, &mut back).unwrap();
            prop_assert_eq!(&back, &ts);
            let k = which.index(ts.len());
            let at = k * PACKED_SIZE;
            let name = match field {
                // Stray bits past the last cell.
                0 => { bytes[at + WINDOW_BYTES - 1] |= bad_flags; "window" }
                1 => { bytes[at + 2 * WINDOW_BYTES - 1] |= bad_flags; "next_window" }
                // An unknown level of 3.
                7 => { bytes[at + MAPS_AT + block / 2] |= 3 << (4 * (block % 2)); "maps" }
                2 => { bytes[at + ACTION_AT] = bad_action; "action" }
                3 => { bytes[at + ACTION_AT + 1] = bad_flags; "flags" }
                4 => { bytes[at + TIME_AT..at + TIME_AT + 4].copy_from_slice(&bad_float.to_le_bytes()); "time" }
                5 => { bytes[at + EXTRA_AT + 3] = bad_flags; "extra" }
                6 => {
                    // Negative (or NaN): refused flagged or not.
                    let v = -bad_float.abs() - 1.0;
                    bytes[at + TIME_AT + 12..at + TIME_AT + 16].copy_from_slice(&v.to_le_bytes());
                    "priority"
                }
                _ => {
                    // Any finite reward is allowed; only NaN and inf are not.
                    let v = if bad_float.is_finite() { f32::NAN } else { bad_float };
                    bytes[at + TIME_AT + 8..at + TIME_AT + 12].copy_from_slice(&v.to_le_bytes());
                    "reward"
                }
            };
            let e = Transition::unpack_all(&bytes, &mut Vec::new()).unwrap_err().to_string();
            let expected = format!("transition {k}: {name} is ");
            prop_assert!(e.starts_with(&expected), "{}", e);
        }
    }
}
