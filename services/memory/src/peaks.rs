//! Peak cognition (paper, Results, SCM and Fig. 2b): the local maxima of a similarity map give
//! the observation state m_t = [n, v1, x1, y1, ..., vn, xn, yn].
//!
//! A block is a peak when its value is at least `min_value` and it dominates the square
//! neighbourhood of half-width `neighbourhood` around it: it is strictly greater than every
//! neighbour that comes earlier in row-major order and at least equal to every later one, so a
//! plateau yields exactly one peak (its first block). Peaks are ranked by value, highest first
//! (equal values: row-major order), and at most `MAX_PEAKS` = 8 are kept.
//!
//! Positions are block units with block centres at .5: x = column + 0.5, y = row + 0.5.
//!
//! Maximum n: a 15x15 map can hold up to ceil(15 / (r + 1))^2 local maxima (64 for the 3x3
//! neighbourhood r = 1), but m_t carries at most the 8 strongest, so n <= 8.

use crate::config::PeakConfig;
use shared_types::{Peak, PeakSet, GRID, GRID_CELLS, MAX_PEAKS};

/// Calls `f(index, value)` for every peak of `values` (row-major, `index = row * GRID + col`),
/// in row-major order, without any cap on their number.
pub fn for_each_peak(values: &[f32; GRID_CELLS], cfg: &PeakConfig, mut f: impl FnMut(usize, f32)) {
    let r = cfg.neighbourhood as isize;
    let g = GRID as isize;
    for row in 0..g {
        for col in 0..g {
            let idx = (row * g + col) as usize;
            let v = values[idx];
            if v.is_nan() || v < cfg.min_value || v <= 0.0 {
                continue;
            }
            let mut is_peak = true;
            'scan: for dr in -r..=r {
                let nr = row + dr;
                if nr < 0 || nr >= g {
                    continue;
                }
                for dc in -r..=r {
                    let nc = col + dc;
                    if nc < 0 || nc >= g || (dr == 0 && dc == 0) {
                        continue;
                    }
                    let n = values[(nr * g + nc) as usize];
                    let earlier = dr < 0 || (dr == 0 && dc < 0);
                    if (earlier && n >= v) || (!earlier && n > v) {
                        is_peak = false;
                        break 'scan;
                    }
                }
            }
            if is_peak {
                f(idx, v);
            }
        }
    }
}

/// m_t of `values`: its at most `MAX_PEAKS` strongest peaks, ranked by value.
pub fn peak_cognition(values: &[f32; GRID_CELLS], cfg: &PeakConfig, out: &mut PeakSet) {
    *out = PeakSet::default();
    let mut n = 0usize;
    for_each_peak(values, cfg, |idx, v| {
        // Insertion into the ranked list: after every value >= v (stable for ties).
        let mut pos = n;
        while pos > 0 && out.peaks[pos - 1].value < v {
            pos -= 1;
        }
        if pos >= MAX_PEAKS {
            return;
        }
        let last = n.min(MAX_PEAKS - 1);
        let mut i = last;
        while i > pos {
            out.peaks[i] = out.peaks[i - 1];
            i -= 1;
        }
        out.peaks[pos] = Peak {
            value: v,
            x: (idx % GRID) as f32 + 0.5,
            y: (idx / GRID) as f32 + 0.5,
        };
        n = (n + 1).min(MAX_PEAKS);
    });
    out.n = n as u32;
}

/// Index of the largest positive value (the first one on ties), or `None` for a map with
/// nothing above zero.
pub fn arg_max(values: &[f32; GRID_CELLS]) -> Option<usize> {
    let mut best: Option<(usize, f32)> = None;
    for (i, &v) in values.iter().enumerate() {
        if v > 0.0 && best.is_none_or(|(_, b)| v > b) {
            best = Some((i, v));
        }
    }
    best.map(|(i, _)| i)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn map_with(points: &[(usize, usize, f32)]) -> [f32; GRID_CELLS] {
        let mut m = [0.0; GRID_CELLS];
        for &(col, row, v) in points {
            m[row * GRID + col] = v;
        }
        m
    }

    #[test]
    fn peaks_are_the_local_maxima_ranked_by_value_at_block_centres() {
        let mut m = map_with(&[(2, 3, 0.6), (10, 12, 0.9), (7, 7, 0.75)]);
        // A shoulder next to the 0.9 peak is not a peak of its own.
        m[12 * GRID + 11] = 0.5;
        let mut out = PeakSet::default();
        peak_cognition(&m, &PeakConfig::default(), &mut out);
        assert_eq!(out.n, 3);
        let got: Vec<(f32, f32, f32)> =
            out.peaks[..3].iter().map(|p| (p.value, p.x, p.y)).collect();
        assert_eq!(
            got,
            vec![(0.9, 10.5, 12.5), (0.75, 7.5, 7.5), (0.6, 2.5, 3.5)]
        );
        assert_eq!(out.peaks[3], Peak::default(), "unused entries are zero");
    }

    #[test]
    fn peaks_below_the_minimum_value_are_ignored() {
        let m = map_with(&[(1, 1, 0.1), (5, 5, 0.4)]);
        let mut out = PeakSet::default();
        peak_cognition(
            &m,
            &PeakConfig {
                min_value: 0.3,
                neighbourhood: 1,
            },
            &mut out,
        );
        assert_eq!(out.n, 1);
        assert_eq!(out.peaks[0].value, 0.4);
    }

    #[test]
    fn at_most_max_peaks_are_kept_and_they_are_the_strongest() {
        // A checkerboard of isolated maxima: 64 peaks with distinct values.
        let mut m = [0.0; GRID_CELLS];
        let mut k = 0;
        for row in (0..GRID).step_by(2) {
            for col in (0..GRID).step_by(2) {
                m[row * GRID + col] = 0.3 + 0.01 * k as f32;
                k += 1;
            }
        }
        let mut all = 0;
        for_each_peak(&m, &PeakConfig::default(), |_, _| all += 1);
        assert_eq!(all, 64, "the documented maximum for a 3x3 neighbourhood");
        let mut out = PeakSet::default();
        peak_cognition(&m, &PeakConfig::default(), &mut out);
        assert_eq!(out.n as usize, MAX_PEAKS);
        let top = 0.3 + 0.01 * (k - 1) as f32;
        assert!((out.peaks[0].value - top).abs() < 1e-6);
        for w in out.peaks.windows(2) {
            assert!(w[0].value > w[1].value);
        }
    }

    #[test]
    fn a_plateau_gives_a_single_peak() {
        let m = map_with(&[(4, 4, 0.7), (5, 4, 0.7), (4, 5, 0.7), (5, 5, 0.7)]);
        let mut out = PeakSet::default();
        peak_cognition(&m, &PeakConfig::default(), &mut out);
        assert_eq!(out.n, 1);
        assert_eq!((out.peaks[0].x, out.peaks[0].y), (4.5, 4.5));
    }

    #[test]
    fn a_wider_neighbourhood_merges_close_peaks() {
        let m = map_with(&[(4, 4, 0.7), (6, 4, 0.6)]);
        let mut narrow = PeakSet::default();
        peak_cognition(&m, &PeakConfig::default(), &mut narrow);
        let mut wide = PeakSet::default();
        peak_cognition(
            &m,
            &PeakConfig {
                min_value: 0.2,
                neighbourhood: 2,
            },
            &mut wide,
        );
        assert_eq!((narrow.n, wide.n), (2, 1));
    }

    #[test]
    fn arg_max_of_an_empty_map_is_none() {
        assert_eq!(arg_max(&[0.0; GRID_CELLS]), None);
        assert_eq!(
            arg_max(&map_with(&[(3, 2, 0.5), (9, 9, 0.5)])),
            Some(2 * GRID + 3)
        );
    }
}
