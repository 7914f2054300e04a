//! Checks an observation from the wire and turns it into the network's input;
//! a bad one is refused with a message that names the field.

use proto::v1;
use shared::env::{OBS_LEN, WINDOW_CELLS};

/// Writes `obs` into `out` (the network's 82 inputs), or says what is wrong
/// with it; `field` names it in the message (`observation`,
/// `observations[3]`).
pub fn fill(obs: Option<&v1::Observation>, field: &str, out: &mut [f32]) -> Result<(), String> {
    let Some(obs) = obs else {
        return Err(format!("{field}: missing"));
    };
    if obs.cells.len() != WINDOW_CELLS {
        return Err(format!(
            "{field}.cells: {} values, expected {WINDOW_CELLS} (the 9x9 window, row by row)",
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
        return Err(format!(
            "{field}.cells[{i}]: {c} is not a cell value (-1 unknown, 0 free, 1 obstacle, 2 base)"
        ));
    }
    let t = obs.time;
    if !t.is_finite() {
        return Err(format!("{field}.time: {t} is not finite"));
    }
    if !(0.0..=1.0).contains(&t) {
        return Err(format!(
            "{field}.time: {t} is not in [0, 1] (t / max_steps)"
        ));
    }
    out[WINDOW_CELLS] = t;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn obs(cells: Vec<i32>, time: f32) -> v1::Observation {
        v1::Observation { cells, time }
    }

    fn err(o: Option<&v1::Observation>) -> String {
        fill(o, "observation", &mut [0.0; OBS_LEN]).unwrap_err()
    }

    #[test]
    fn accepts_the_paper_observation() {
        let cells: Vec<i32> = (0..81).map(|i| i % 4 - 1).collect();
        let mut out = [9.0; OBS_LEN];
        fill(Some(&obs(cells.clone(), 0.25)), "observation", &mut out).unwrap();
        assert!(cells.iter().zip(&out).all(|(&c, &x)| c as f32 == x));
        assert_eq!(out[81], 0.25);
        fill(Some(&obs(cells.clone(), 1.0)), "o", &mut out).unwrap();
        fill(Some(&obs(cells, 0.0)), "o", &mut out).unwrap();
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
                "observations[3]",
                &mut [0.0; 82],
            )
            .unwrap_err();
            assert_eq!(
                e.split(" (").next().unwrap(),
                format!("observations[3].time: {what}")
            );
        }
    }
}
