//! Preference labels from a trajectory dataset, the paper's construction (docs/methods.md): pairs of 20-step
//! clips inside one episode, rewards mapped to [-1, 1], a Bradley–Terry probability from the clip sums,
//! and a Bernoulli label drawn from it with a fixed seed. The set stores clip *start indices* into its
//! dataset, the labels, and the dataset's content hash — never copies of the clips.

use crate::rng::ChaCha12Rng;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

/// Steps per clip (the paper's 20).
pub const CLIP_LEN: usize = 20;

/// How many pairs, and how clips are chosen.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum PairMode {
    /// Every episode is cut into non-overlapping clips at a random offset; the shuffled clips are paired:
    /// ≈ N / 40 pairs, each transition in at most one clip (the default, "aligned with D4RL").
    NonOverlapping,
    /// This many independent pairs of uniformly drawn valid clips (the paper's literal 10^6).
    Count(usize),
}

/// How rewards are mapped to [-1, 1] before the Bradley–Terry sums.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum RewardScale {
    /// r̃ = 2 (r − r_min) / (r_max − r_min) − 1 over the dataset.
    MinMax,
    /// r̃ = r / max |r|.
    MaxAbs,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PreferenceSet {
    /// Content hash of the trajectory dataset the indices point into.
    pub dataset_hash: String,
    pub dataset_len: usize,
    pub clip_len: usize,
    /// (start of clip 1, start of clip 2) per pair.
    pub pairs: Vec<(u32, u32)>,
    /// 1 when clip 1 is preferred (drawn from `probabilities`), else 0.
    pub labels: Vec<u8>,
    /// Bradley–Terry P(clip 1 ≻ clip 2) from the true rewards.
    pub probabilities: Vec<f32>,
    pub mode: PairMode,
    pub scale: RewardScale,
    pub seed: u64,
}

/// The most pairs `prefs build --pairs` may ask of a dataset: 100 per transition (the paper's 10^6 on
/// D4RL's 10^6 steps is 1), and never more than the distinct pairs of valid clip starts.
pub fn max_pairs(terminals: &[bool], timeouts: &[bool]) -> usize {
    let starts: usize = episodes(terminals, timeouts)
        .iter()
        .filter(|(s, e)| e - s >= CLIP_LEN)
        .map(|(s, e)| e - s - CLIP_LEN + 1)
        .sum();
    let distinct = starts.saturating_mul(starts.saturating_sub(1)) / 2;
    distinct.min(terminals.len().saturating_mul(100))
}

impl PreferenceSet {
    /// What a set must satisfy on its own: matching lengths, labels 0 or 1, probabilities in [0, 1],
    /// clips of 2 steps or more inside the dataset. The error says which entry is wrong.
    pub fn validate(&self) -> Result<(), String> {
        let n = self.pairs.len();
        if self.labels.len() != n || self.probabilities.len() != n {
            return Err(format!(
                "{} pairs, {} labels and {} probabilities: expected one of each per pair",
                n,
                self.labels.len(),
                self.probabilities.len()
            ));
        }
        if n == 0 {
            return Err("no pairs".into());
        }
        if self.clip_len < 2 {
            return Err(format!(
                "clip_len {}: expected clips of 2 steps or more",
                self.clip_len
            ));
        }
        if let Some(i) = self.labels.iter().position(|&y| y > 1) {
            return Err(format!(
                "label {} of pair {i}: expected 0 or 1",
                self.labels[i]
            ));
        }
        if let Some(i) = self
            .probabilities
            .iter()
            .position(|p| !(0.0..=1.0).contains(p))
        {
            return Err(format!(
                "probability {} of pair {i}: expected a number in [0, 1]",
                self.probabilities[i]
            ));
        }
        if let Some((i, &(a, b))) = self.pairs.iter().enumerate().find(|(_, (a, b))| {
            ((*a).max(*b) as usize).saturating_add(self.clip_len) > self.dataset_len
        }) {
            return Err(format!(
                "clip ({a}, {b}) of pair {i} runs past the dataset's {} transitions",
                self.dataset_len
            ));
        }
        Ok(())
    }

    /// Every clip lies inside one episode of the dataset with these flags (no terminal or timeout
    /// before its last step).
    pub fn validate_episodes(&self, terminals: &[bool], timeouts: &[bool]) -> Result<(), String> {
        // ends[i]: episode ends up to index i (a prefix count), so a clip [s, s + L) crosses an end iff
        // an end lies in s..s + L − 1.
        let mut ends = vec![0u32; terminals.len() + 1];
        for i in 0..terminals.len() {
            ends[i + 1] = ends[i] + (terminals[i] || timeouts[i]) as u32;
        }
        for (i, &(a, b)) in self.pairs.iter().enumerate() {
            for s in [a as usize, b as usize] {
                let last = s + self.clip_len - 1;
                if last < ends.len() - 1 && ends[last] != ends[s] {
                    return Err(format!(
                        "the clip starting at {s} (pair {i}) crosses an episode end: expected clips inside one episode"
                    ));
                }
            }
        }
        Ok(())
    }
}

/// Start and end (exclusive) of each episode: ends at `terminals | timeouts` or at the array end.
pub fn episodes(terminals: &[bool], timeouts: &[bool]) -> Vec<(usize, usize)> {
    let mut out = vec![];
    let mut start = 0;
    for i in 0..terminals.len() {
        if terminals[i] || timeouts[i] {
            out.push((start, i + 1));
            start = i + 1;
        }
    }
    if start < terminals.len() {
        out.push((start, terminals.len()));
    }
    out
}

/// The reward map of `scale` over `rewards`.
pub fn reward_map(rewards: &[f64], scale: RewardScale) -> impl Fn(f64) -> f64 {
    let (lo, hi) = rewards
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &r| {
            (lo.min(r), hi.max(r))
        });
    let max_abs = lo.abs().max(hi.abs());
    move |r| match scale {
        RewardScale::MinMax if hi > lo => 2.0 * (r - lo) / (hi - lo) - 1.0,
        RewardScale::MaxAbs if max_abs > 0.0 => r / max_abs,
        _ => 0.0,
    }
}

fn sigmoid(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

/// Builds a preference set over a dataset's rewards and episode flags.
pub fn build(
    rewards: &[f64],
    terminals: &[bool],
    timeouts: &[bool],
    dataset_hash: &str,
    mode: PairMode,
    scale: RewardScale,
    seed: u64,
) -> PreferenceSet {
    let mut rng = ChaCha12Rng::seed_from_u64(seed);
    let eps = episodes(terminals, timeouts);
    let starts: Vec<usize> = match mode {
        PairMode::NonOverlapping => {
            let mut clips = vec![];
            for &(s, e) in &eps {
                let k = (e - s) / CLIP_LEN;
                if k == 0 {
                    continue;
                }
                let offset = rng.random_range(0..=(e - s) - k * CLIP_LEN);
                clips.extend((0..k).map(|j| s + offset + j * CLIP_LEN));
            }
            clips.shuffle(&mut rng);
            clips.truncate(clips.len() / 2 * 2);
            clips
        }
        PairMode::Count(n) => {
            // Valid starts: every index whose clip stays inside its episode.
            let valid: Vec<usize> = eps
                .iter()
                .filter(|(s, e)| e - s >= CLIP_LEN)
                .flat_map(|&(s, e)| s..=e - CLIP_LEN)
                .collect();
            if valid.is_empty() {
                vec![]
            } else {
                (0..2 * n)
                    .map(|_| valid[rng.random_range(0..valid.len())])
                    .collect()
            }
        }
    };
    let map = reward_map(rewards, scale);
    let clip_sum = |s: usize| {
        rewards[s..s + CLIP_LEN]
            .iter()
            .map(|&r| map(r))
            .sum::<f64>()
    };
    let mut pairs = Vec::with_capacity(starts.len() / 2);
    let mut labels = Vec::with_capacity(starts.len() / 2);
    let mut probabilities = Vec::with_capacity(starts.len() / 2);
    for c in starts.chunks_exact(2) {
        let p = sigmoid(clip_sum(c[0]) - clip_sum(c[1]));
        pairs.push((c[0] as u32, c[1] as u32));
        labels.push(u8::from(rng.random::<f64>() < p));
        probabilities.push(p as f32);
    }
    PreferenceSet {
        dataset_hash: dataset_hash.to_string(),
        dataset_len: rewards.len(),
        clip_len: CLIP_LEN,
        pairs,
        labels,
        probabilities,
        mode,
        scale,
        seed,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn episodes_end_at_flags_and_at_the_array_end() {
        let t = [false, true, false, false, false];
        let o = [false, false, false, true, false];
        assert_eq!(episodes(&t, &o), vec![(0, 2), (2, 4), (4, 5)]);
    }

    #[test]
    fn min_max_map_spans_minus_one_to_one() {
        let r = [-2.0, 0.0, 6.0];
        let f = reward_map(&r, RewardScale::MinMax);
        assert_eq!((f(-2.0), f(2.0), f(6.0)), (-1.0, 0.0, 1.0));
        let g = reward_map(&r, RewardScale::MaxAbs);
        assert_eq!(g(-3.0), -0.5);
    }

    #[test]
    fn clips_stay_inside_episodes_and_do_not_overlap() {
        // Episodes of 45, 19 (too short: no clip), 100 and a partial 36.
        let n = 45 + 19 + 100 + 36;
        let mut term = vec![false; n];
        term[44] = true;
        term[63] = true;
        let mut timeout = vec![false; n];
        timeout[163] = true;
        let rewards: Vec<f64> = (0..n).map(|i| (i % 7) as f64).collect();
        let set = build(
            &rewards,
            &term,
            &timeout,
            "h",
            PairMode::NonOverlapping,
            RewardScale::MinMax,
            3,
        );
        // Clips per episode: 2 + 0 + 5 + 1 = 8 → 4 pairs.
        assert_eq!(set.pairs.len(), 4);
        let eps = episodes(&term, &timeout);
        let mut covered = vec![false; n];
        for &(a, b) in &set.pairs {
            for s in [a as usize, b as usize] {
                assert!(
                    eps.iter().any(|&(e0, e1)| s >= e0 && s + CLIP_LEN <= e1),
                    "clip {s} crosses an episode end"
                );
                for c in &mut covered[s..s + CLIP_LEN] {
                    assert!(!*c, "clips overlap");
                    *c = true;
                }
            }
        }
        let again = build(
            &rewards,
            &term,
            &timeout,
            "h",
            PairMode::NonOverlapping,
            RewardScale::MinMax,
            3,
        );
        assert_eq!(set, again, "a fixed seed gives the same set");
    }

    #[test]
    fn labels_follow_the_bradley_terry_probability() {
        // Two kinds of episodes: reward 1 everywhere or 0 everywhere (min–max: +1 / −1 per step), so a
        // good-vs-bad pair has p = σ(40) ≈ 1 and a same-vs-same pair p = 0.5.
        let n = 40_000;
        let rewards: Vec<f64> = (0..n)
            .map(|i| if (i / 100) % 2 == 0 { 1.0 } else { 0.0 })
            .collect();
        let term: Vec<bool> = (0..n).map(|i| i % 100 == 99).collect();
        let set = build(
            &rewards,
            &term,
            &vec![false; n],
            "h",
            PairMode::Count(20_000),
            RewardScale::MinMax,
            1,
        );
        assert_eq!(set.pairs.len(), 20_000);
        let mut same = (0usize, 0usize);
        for ((&(a, b), &y), &p) in set.pairs.iter().zip(&set.labels).zip(&set.probabilities) {
            let (ga, gb) = (rewards[a as usize] > 0.5, rewards[b as usize] > 0.5);
            match (ga, gb) {
                (true, false) => assert!(p > 0.999 && y == 1),
                (false, true) => assert!(p < 0.001 && y == 0),
                _ => {
                    assert!((p - 0.5).abs() < 1e-6);
                    same.0 += y as usize;
                    same.1 += 1;
                }
            }
        }
        let rate = same.0 as f64 / same.1 as f64;
        assert!((rate - 0.5).abs() < 0.03, "Bernoulli(0.5) labels: {rate}");
    }
}
