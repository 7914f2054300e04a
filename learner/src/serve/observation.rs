//! Checks an observation from the wire and turns it into the network's input;
//! a bad one is refused with a message that names the field.

use proto::v1;
use shared::env::{OBS_LEN, WINDOW_CELLS};

/// Writes `obs` into `out` (the network's 82 inputs), or says what is wrong
/// with it; `field` names it in the message (`observation`,
/// `observations[3]`), and is only built when something is wrong.
pub fn fill<F: std::fmt::Display>(
    obs: Option<&v1::Observation>,
    field: impl Fn() -> F,
    out: &mut [f32],
) -> Result<(), String> {
    let field = || field().to_string();
    let Some(obs) = obs else {
        return Err(format!("{}: missing", field()));
    };
    if obs.cells.len() != WINDOW_CELLS {
        return Err(format!(
            "{}.cells: {} values, expected {WINDOW_CELLS} (the 9x9 window, row by row)",
            field(),
            obs.cells.len()
        ));
    }
    let out = &mut out[..OBS_LEN];
    let mut bad = false;
    for (d, &c) in out.iter_mut().zip(&obs.cells) {
        // One unsigned compare covers -1..=2.
        bad |= (c as u32).wrapping_add(1) > 3;
        *d = c as f32;
    }
    if bad {
        let (i, c) = obs
            .cells
            .iter()
            .enumerate()
            .find(|&(_, c)| !(-1..=2).contains(c))
            .expect("a bad cell was seen");
        return Err(format!("{}.cells[{i}]: {c} {NOT_A_CELL}", field()));
    }
    out[WINDOW_CELLS] = time(obs.time).map_err(|e| format!("{}.time: {e}", field()))?;
    Ok(())
}

const NOT_A_CELL: &str = "is not a cell value (-1 unknown, 0 free, 1 obstacle, 2 base)";

fn time(t: f32) -> Result<f32, String> {
    if !t.is_finite() {
        return Err(format!("{t} is not finite"));
    }
    if !(0.0..=1.0).contains(&t) {
        return Err(format!("{t} is not in [0, 1] (t / max_steps)"));
    }
    Ok(t)
}

/// How many observations `packed` holds, or what is wrong with its shape.
pub fn packed_len(packed: &v1::PackedObservations) -> Result<usize, String> {
    let n = packed.times.len();
    if packed.cells.len() != n * WINDOW_CELLS {
        return Err(format!(
            "packed.cells: {} bytes, expected {WINDOW_CELLS} for each of the {n} times",
            packed.cells.len()
        ));
    }
    Ok(n)
}

/// Writes the observations of `packed` (shape checked by [`packed_len`])
/// into `out`, 82 inputs each, or says which value is wrong.
pub fn fill_packed(packed: &v1::PackedObservations, out: &mut [f32]) -> Result<(), String> {
    let cells = packed.cells.chunks_exact(WINDOW_CELLS);
    for (k, ((c, &t), dst)) in cells
        .zip(&packed.times)
        .zip(out.chunks_exact_mut(OBS_LEN))
        .enumerate()
    {
        let mut bad = false;
        for (d, &b) in dst.iter_mut().zip(c) {
            let v = b as i8;
            // -1..=2 is 0xff, 0, 1, 2: one unsigned compare after adding 1.
            bad |= b.wrapping_add(1) > 3;
            *d = f32::from(v);
        }
        if bad {
            let j = c
                .iter()
                .position(|&b| b.wrapping_add(1) > 3)
                .expect("a bad cell was seen");
            return Err(format!(
                "packed.cells[{}] (observation {k}, cell {j}): {} {NOT_A_CELL}",
                k * WINDOW_CELLS + j,
                c[j] as i8
            ));
        }
        dst[WINDOW_CELLS] = time(t).map_err(|e| format!("packed.times[{k}]: {e}"))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn obs(cells: Vec<i32>, time: f32) -> v1::Observation {
        v1::Observation { cells, time }
    }

    fn err(o: Option<&v1::Observation>) -> String {
        fill(o, || "observation", &mut [0.0; OBS_LEN]).unwrap_err()
    }

    #[test]
    fn accepts_the_paper_observation() {
        let cells: Vec<i32> = (0..81).map(|i| i % 4 - 1).collect();
        let mut out = [9.0; OBS_LEN];
        fill(Some(&obs(cells.clone(), 0.25)), || "observation", &mut out).unwrap();
        assert!(cells.iter().zip(&out).all(|(&c, &x)| c as f32 == x));
        assert_eq!(out[81], 0.25);
        fill(Some(&obs(cells.clone(), 1.0)), || "o", &mut out).unwrap();
        fill(Some(&obs(cells.clone(), 0.0)), || "o", &mut out).unwrap();
        // Packed, the same two observations give the same inputs.
        let packed = v1::PackedObservations {
            cells: cells.iter().chain(&cells).map(|&c| c as i8 as u8).collect(),
            times: vec![0.25, 1.0],
        };
        assert_eq!(packed_len(&packed), Ok(2));
        let mut two = [0.0; 2 * OBS_LEN];
        fill_packed(&packed, &mut two).unwrap();
        fill(Some(&obs(cells.clone(), 0.25)), || "o", &mut out).unwrap();
        assert_eq!(two[..OBS_LEN], out);
        fill(Some(&obs(cells, 1.0)), || "o", &mut out).unwrap();
        assert_eq!(two[OBS_LEN..], out);
    }

    #[test]
    fn names_what_is_wrong() {
        assert_eq!(err(None), "observation: missing");
        let e = err(Some(&obs(vec![0; 80], 0.5)));
        assert!(
            e.starts_with("observation.cells: 80 values, expected 81"),
            "{e}"
        );
        let mut cells = vec![0; 81];
        cells[12] = 7;
        let e = err(Some(&obs(cells.clone(), 0.5)));
        assert!(e.starts_with("observation.cells[12]: 7 is not"), "{e}");
        cells[12] = -2;
        assert!(err(Some(&obs(cells.clone(), 0.5))).contains("[12]: -2"));
        cells[12] = i32::MIN;
        assert!(err(Some(&obs(cells, 0.5))).contains("[12]: -2147483648"));
        for (t, what) in [
            (f32::NAN, "NaN is not finite"),
            (f32::INFINITY, "inf is not finite"),
            (-0.5, "-0.5 is not in [0, 1]"),
            (1.01, "1.01 is not in [0, 1]"),
        ] {
            let e = fill(
                Some(&obs(vec![0; 81], t)),
                || format!("observations[{}]", 3),
                &mut [0.0; 82],
            )
            .unwrap_err();
            assert_eq!(
                e.split(" (").next().unwrap(),
                format!("observations[3].time: {what}")
            );
        }
    }

    #[test]
    fn names_what_is_wrong_in_packed_observations() {
        let mut p = v1::PackedObservations {
            cells: vec![0u8; 2 * 81 - 1].into(),
            times: vec![0.5, 0.5],
        };
        let e = packed_len(&p).unwrap_err();
        assert_eq!(
            e,
            "packed.cells: 161 bytes, expected 81 for each of the 2 times"
        );
        let mut cells = vec![0u8; 2 * 81];
        cells[81 + 5] = 7;
        p.cells = cells.clone().into();
        let e = fill_packed(&p, &mut [0.0; 2 * OBS_LEN]).unwrap_err();
        assert!(
            e.starts_with("packed.cells[86] (observation 1, cell 5): 7 is not"),
            "{e}"
        );
        cells[81 + 5] = 0xfe;
        p.cells = cells.into();
        let e = fill_packed(&p, &mut [0.0; 2 * OBS_LEN]).unwrap_err();
        assert!(e.contains(": -2 is not"), "{e}");
        p.cells = vec![0xffu8; 2 * 81].into();
        p.times[1] = f32::NAN;
        let e = fill_packed(&p, &mut [0.0; 2 * OBS_LEN]).unwrap_err();
        assert_eq!(e, "packed.times[1]: NaN is not finite");
    }
}
