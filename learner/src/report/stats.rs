//! Aggregate scores over runs as the `rliable` library recommends (Agarwal et al., "Deep RL at the Edge
//! of the Statistical Precipice", NeurIPS 2021): the interquartile mean (the mean of the middle 50 %,
//! scipy's `trim_mean(x, 0.25)`) and percentile intervals from a stratified bootstrap, which resamples
//! runs with replacement within each task (here: each dataset's seeds).

use prc_common::rng::ChaCha12Rng;
use rand::{Rng, SeedableRng};
use serde::Serialize;

/// A column's aggregate over every (dataset, seed) score.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Aggregate {
    pub runs: usize,
    pub iqm: f64,
    pub iqm_ci: (f64, f64),
    pub mean: f64,
    pub mean_ci: (f64, f64),
}

/// The mean of `x` after cutting `floor(n / 4)` values from each end (scipy's `trim_mean(x, 0.25)`).
pub fn iqm(x: &[f64]) -> f64 {
    let mut v = x.to_vec();
    v.sort_by(f64::total_cmp);
    let cut = v.len() / 4;
    let middle = &v[cut..v.len() - cut];
    middle.iter().sum::<f64>() / middle.len().max(1) as f64
}

fn mean(x: &[f64]) -> f64 {
    x.iter().sum::<f64>() / x.len().max(1) as f64
}

/// The `q` quantile of sorted `v`, linearly interpolated (numpy's default).
fn quantile(v: &[f64], q: f64) -> f64 {
    let pos = q * (v.len() - 1) as f64;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    v[lo] + (v[hi] - v[lo]) * (pos - lo as f64)
}

/// IQM and mean of every score in `strata` (one vector per dataset), with 95 % percentile intervals from
/// `resamples` stratified bootstrap draws seeded by `seed`.
pub fn aggregate(strata: &[Vec<f64>], resamples: usize, seed: u64) -> Aggregate {
    let all: Vec<f64> = strata.iter().flatten().copied().collect();
    let mut rng = ChaCha12Rng::seed_from_u64(seed);
    let mut iqms = Vec::with_capacity(resamples);
    let mut means = Vec::with_capacity(resamples);
    let mut draw = Vec::with_capacity(all.len());
    for _ in 0..resamples {
        draw.clear();
        for s in strata {
            for _ in 0..s.len() {
                draw.push(s[rng.random_range(0..s.len())]);
            }
        }
        iqms.push(iqm(&draw));
        means.push(mean(&draw));
    }
    iqms.sort_by(f64::total_cmp);
    means.sort_by(f64::total_cmp);
    let ci = |v: &[f64]| {
        if v.is_empty() {
            (f64::NAN, f64::NAN)
        } else {
            (quantile(v, 0.025), quantile(v, 0.975))
        }
    };
    Aggregate {
        runs: all.len(),
        iqm: iqm(&all),
        iqm_ci: ci(&iqms),
        mean: mean(&all),
        mean_ci: ci(&means),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn iqm_cuts_a_quarter_from_each_end() {
        // 8 values, sorted -50, 1, 2, 3, 4, 5, 6, 100: 2 cut from each end, the mean of 2, 3, 4, 5.
        assert_eq!(iqm(&[100.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, -50.0]), 3.5);
        // 3 values: nothing cut (floor(3/4) = 0).
        assert_eq!(iqm(&[1.0, 2.0, 6.0]), 3.0);
        assert_eq!(quantile(&[0.0, 10.0], 0.25), 2.5);
    }

    #[test]
    fn bootstrap_intervals_hold_the_estimate_and_vanish_without_spread() {
        let strata = vec![
            vec![10.0, 12.0, 14.0],
            vec![40.0, 41.0, 45.0],
            vec![20.0, 20.0, 26.0],
        ];
        let a = aggregate(&strata, 2000, 0);
        assert_eq!(a.runs, 9);
        assert!((a.mean - 228.0 / 9.0).abs() < 1e-12);
        assert!(a.mean_ci.0 < a.mean && a.mean < a.mean_ci.1, "{a:?}");
        assert!(a.iqm_ci.0 <= a.iqm && a.iqm <= a.iqm_ci.1, "{a:?}");
        // Stratified: every draw keeps three scores per dataset, so the interval stays well inside
        // the range of all scores.
        assert!(a.mean_ci.0 > 20.0 && a.mean_ci.1 < 31.0, "{a:?}");
        let flat = aggregate(&[vec![5.0; 4], vec![7.0; 4]], 500, 1);
        assert_eq!((flat.mean, flat.mean_ci), (6.0, (6.0, 6.0)));
    }
}
