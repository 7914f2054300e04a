//! One step of experience, packed: what actors send and the learner replays.

use crate::env::{Env, OBS_LEN, View, WINDOW_CELLS};

/// A transition (s, a, r, s', terminal, truncated) with the paper's
/// observation packed as the 81 window values (i8) and the time input.
/// Fixed-size and `#[repr(C)]` so that it can travel as plain bytes.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Transition {
    pub window: [i8; WINDOW_CELLS],
    pub next_window: [i8; WINDOW_CELLS],
    pub action: u8,
    /// Bit 0: terminal (the room is covered); bit 1: truncated (time ran out).
    pub flags: u8,
    pub time: f32,
    pub next_time: f32,
    pub reward: f32,
}

impl Transition {
    pub const TERMINAL: u8 = 1;
    pub const TRUNCATED: u8 = 2;

    pub fn terminal(&self) -> bool {
        self.flags & Self::TERMINAL != 0
    }

    pub fn truncated(&self) -> bool {
        self.flags & Self::TRUNCATED != 0
    }

    /// Writes the flat observation of `s` (window, then time) into `out`.
    pub fn write_obs(&self, out: &mut [f32]) {
        write_flat(&self.window, self.time, out);
    }

    /// Writes the flat observation of `s'` into `out`.
    pub fn write_next_obs(&self, out: &mut [f32]) {
        write_flat(&self.next_window, self.next_time, out);
    }
}

fn write_flat(window: &[i8; WINDOW_CELLS], time: f32, out: &mut [f32]) {
    let out = &mut out[..OBS_LEN];
    for (o, &w) in out.iter_mut().zip(window) {
        *o = f32::from(w);
    }
    out[WINDOW_CELLS] = time;
}

/// Version of the packed byte layout below (and of the `#[repr(C)]` record).
pub const LAYOUT_VERSION: u32 = 1;
/// Bytes per packed transition.
pub const PACKED_SIZE: usize = 176;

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
        out.extend(self.window.iter().map(|&c| c as u8));
        out.extend(self.next_window.iter().map(|&c| c as u8));
        out.push(self.action);
        out.push(self.flags);
        out.extend_from_slice(&self.time.to_le_bytes());
        out.extend_from_slice(&self.next_time.to_le_bytes());
        out.extend_from_slice(&self.reward.to_le_bytes());
    }

    /// The transitions packed in `bytes`, each checked: cells in -1..=2, an
    /// action below 3, known flags, times in [0, 1] and a finite reward.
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
        let cells = |at: usize| -> [i8; WINDOW_CELLS] {
            let mut w = [0i8; WINDOW_CELLS];
            for (dst, &src) in w.iter_mut().zip(&b[at..at + WINDOW_CELLS]) {
                *dst = src as i8;
            }
            w
        };
        let f32_at = |at: usize| f32::from_le_bytes([b[at], b[at + 1], b[at + 2], b[at + 3]]);
        let t = Transition {
            window: cells(0),
            next_window: cells(WINDOW_CELLS),
            action: b[162],
            flags: b[163],
            time: f32_at(164),
            next_time: f32_at(168),
            reward: f32_at(172),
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
            // A branch-free scan first (it vectorises); find the culprit only
            // when there is one.
            let out_of_range = w
                .iter()
                .fold(0u8, |acc, &c| acc | u8::from((c as u8).wrapping_add(1) > 3));
            if out_of_range != 0
                && let Some(c) = w.iter().find(|c| !(-1..=2).contains(*c))
            {
                return Err(bad(field, c.to_string(), "expected a cell in -1..=2"));
            }
        }
        if usize::from(t.action) >= crate::Action::ALL.len() {
            return Err(bad("action", t.action.to_string(), "expected 0, 1 or 2"));
        }
        if t.flags & !(Self::TERMINAL | Self::TRUNCATED) != 0 {
            return Err(bad(
                "flags",
                t.flags.to_string(),
                "expected bits 0 and 1 only",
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
        Ok(())
    }
}

/// The packed observation of `env` now, in `view`.
pub fn packed_obs(env: &Env, view: View) -> ([i8; WINDOW_CELLS], f32) {
    let mut w = [0i8; WINDOW_CELLS];
    env.window(view, &mut w);
    (w, env.time_input())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::generator::generate;

    #[test]
    fn packed_observation_unpacks_to_the_env_observation() {
        let room = generate(1, 0).room;
        let mut env = Env::new(&room, 1800);
        env.step(crate::Action::Forward).unwrap();
        let (window, time) = packed_obs(&env, View::Egocentric);
        let t = Transition {
            window,
            next_window: window,
            action: 0,
            flags: Transition::TRUNCATED,
            time,
            next_time: time,
            reward: 1.0,
        };
        let mut a = [0f32; OBS_LEN];
        let mut b = [0f32; OBS_LEN];
        t.write_obs(&mut a);
        env.observe(View::Egocentric, &mut b);
        assert_eq!(a, b);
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
            window: [1; WINDOW_CELLS],
            next_window: [0; WINDOW_CELLS],
            action: 2,
            flags: 0,
            time: 0.5,
            next_time: 0.6,
            reward: -1.0,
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
        b[PACKED_SIZE + 5] = 7;
        assert_eq!(
            err(&b),
            "transition 1: window is 7, expected a cell in -1..=2"
        );
        let mut b = good.clone();
        b[162] = 3;
        assert!(err(&b).contains("action is 3"));
        let mut b = good.clone();
        b[164..168].copy_from_slice(&f32::NAN.to_le_bytes());
        assert!(err(&b).contains("time is NaN"));
        let mut b = good.clone();
        b[172..176].copy_from_slice(&f32::INFINITY.to_le_bytes());
        assert!(err(&b).contains("reward is inf"));
    }

    fn any_transition() -> impl Strategy<Value = Transition> {
        let window = proptest::collection::vec(-1i8..=2, WINDOW_CELLS);
        (
            window.clone(),
            window,
            0u8..3,
            0u8..4,
            0.0f32..=1.0,
            0.0f32..=1.0,
            -1.0f32..=1.0,
        )
            .prop_map(
                |(w, nw, action, flags, time, next_time, reward)| Transition {
                    window: w.try_into().unwrap(),
                    next_window: nw.try_into().unwrap(),
                    action,
                    flags,
                    time,
                    next_time,
                    reward,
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

        /// Valid transitions survive the wire; an out-of-range value in
        /// any field of any record is refused, naming the record and field.
        #[test]
        fn packing_round_trips_and_every_bad_field_is_refused_by_name(
            ts in proptest::collection::vec(any_transition(), 1..4),
            which in any::<prop::sample::Index>(),
            field in 0usize..6,
            cell in 0usize..WINDOW_CELLS,
            bad_cell in prop_oneof![-128i8..=-2, 3i8..=127],
            bad_action in 3u8..=255,
            bad_flags in 4u8..=255,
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
                0 => { bytes[at + cell] = bad_cell as u8; "window" }
                1 => { bytes[at + WINDOW_CELLS + cell] = bad_cell as u8; "next_window" }
                2 => { bytes[at + 162] = bad_action; "action" }
                3 => { bytes[at + 163] = bad_flags; "flags" }
                4 => { bytes[at + 164..at + 168].copy_from_slice(&bad_float.to_le_bytes()); "time" }
                _ => {
                    // Any finite reward is allowed; only NaN and inf are not.
                    let v = if bad_float.is_finite() { f32::NAN } else { bad_float };
                    bytes[at + 172..at + 176].copy_from_slice(&v.to_le_bytes());
                    "reward"
                }
            };
            let e = Transition::unpack_all(&bytes, &mut Vec::new()).unwrap_err().to_string();
            let expected = format!("transition {k}: {name} is ");
            prop_assert!(e.starts_with(&expected), "{}", e);
        }
    }
}
