//! Preference sets over a trajectory dataset: pairs of clips inside one episode and a label per pair
//! (clip 1 preferred, clip 2 preferred, or equal). A set stores clip *start indices* into its dataset,
//! the labels, and the dataset's content hash — never copies of the clips.
//!
//! Synthetic labels are the paper's construction (docs/methods.md): 20-step clips, rewards mapped to
//! [-1, 1], a Bradley–Terry probability from the clip sums, and a Bernoulli label drawn from it with a
//! fixed seed. Labels from people (version 2 of the file) may have clips of their own length per pair,
//! ties, no probability, and who gave each label when. Version-1 files (synthetic only) still read.

use crate::rng::ChaCha12Rng;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

/// Steps per clip of the synthetic labels by default (the paper's 20).
pub const CLIP_LEN: usize = 20;

/// The version of the preference file this build writes; it reads 1 and 2.
pub const FORMAT_VERSION: u32 = 2;

/// Which clip of a pair is preferred. In a file: 1 (clip 1), 0 (clip 2) or "equal".
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Label {
    First,
    Second,
    Equal,
}

impl Label {
    /// The Bradley–Terry target P(clip 1 ≻ clip 2): 1, 0, or ½ for a tie (a soft label).
    pub fn target(self) -> f32 {
        match self {
            Label::First => 1.0,
            Label::Second => 0.0,
            Label::Equal => 0.5,
        }
    }

    /// The label as a file writes it.
    fn value(self) -> serde_json::Value {
        match self {
            Label::First => 1.into(),
            Label::Second => 0.into(),
            Label::Equal => "equal".into(),
        }
    }

    /// A file's label `v` of pair `i`, or an error that names both.
    fn from_value(v: &serde_json::Value, i: usize) -> Result<Self, String> {
        match v {
            serde_json::Value::Number(n) if n.as_u64() == Some(1) => Ok(Label::First),
            serde_json::Value::Number(n) if n.as_u64() == Some(0) => Ok(Label::Second),
            serde_json::Value::String(s) if s == "equal" => Ok(Label::Equal),
            _ => Err(format!(
                "label {v} of pair {i}: expected 1 (clip 1 preferred), 0 (clip 2) or \"equal\""
            )),
        }
    }
}

/// `labels` as numbers and "equal", each checked where it is read (its error names the pair).
mod labels {
    use super::Label;
    use serde::{Deserialize, Deserializer, Serializer, de::Error};

    pub fn serialize<S: Serializer>(labels: &[Label], s: S) -> Result<S::Ok, S::Error> {
        s.collect_seq(labels.iter().map(|l| l.value()))
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<Label>, D::Error> {
        let raw = Vec::<serde_json::Value>::deserialize(d)?;
        raw.iter()
            .enumerate()
            .map(|(i, v)| Label::from_value(v, i).map_err(D::Error::custom))
            .collect()
    }
}

fn version_1() -> u32 {
    1
}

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
    /// [`FORMAT_VERSION`] when written by this build; files without it are version 1.
    #[serde(default = "version_1")]
    pub format_version: u32,
    /// Content hash of the trajectory dataset the indices point into.
    pub dataset_hash: String,
    pub dataset_len: usize,
    /// Steps of every clip, unless `clip_lens` gives each pair its own.
    pub clip_len: usize,
    /// Steps of both clips of each pair, where pairs differ (labels from people).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub clip_lens: Option<Vec<u32>>,
    /// (start of clip 1, start of clip 2) per pair.
    pub pairs: Vec<(u32, u32)>,
    /// Which clip of each pair is preferred (synthetic labels: drawn from `probabilities`).
    #[serde(with = "labels")]
    pub labels: Vec<Label>,
    /// Bradley–Terry P(clip 1 ≻ clip 2) from the true rewards, where they are known.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub probabilities: Option<Vec<f32>>,
    /// Who gave each label (people's labels).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub annotators: Option<Vec<String>>,
    /// When each label was given (RFC 3339, UTC).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub labelled_at: Option<Vec<String>>,
    /// Where labels made elsewhere came from (`prefs import`: the format and file).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub source: Option<String>,
    /// How the synthetic pairs were drawn, their reward map and seed; none for people's labels.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mode: Option<PairMode>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scale: Option<RewardScale>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seed: Option<u64>,
}

/// The most pairs `prefs build --pairs` may ask of a dataset: 100 per transition (the paper's 10^6 on
/// D4RL's 10^6 steps is 1), and never more than the distinct pairs of valid starts of `clip_len`-step
/// clips.
pub fn max_pairs(terminals: &[bool], timeouts: &[bool], clip_len: usize) -> usize {
    let starts: usize = episodes(terminals, timeouts)
        .iter()
        .filter(|(s, e)| e - s >= clip_len)
        .map(|(s, e)| e - s - clip_len + 1)
        .sum();
    let distinct = starts.saturating_mul(starts.saturating_sub(1)) / 2;
    distinct.min(terminals.len().saturating_mul(100))
}

impl PreferenceSet {
    /// Steps of both clips of pair `i`.
    pub fn clip_len_of(&self, i: usize) -> usize {
        self.clip_lens
            .as_ref()
            .map_or(self.clip_len, |l| l[i] as usize)
    }

    /// Per pair, whether the dataset's true reward prefers clip 1: its Bradley–Terry probability above
    /// ½, from the file where it has one, else from the clips' `rewards` mapped as [`build`] maps them.
    pub fn true_reward_prefers_first(&self, rewards: &[f64]) -> Vec<bool> {
        if let Some(p) = &self.probabilities {
            return p.iter().map(|&p| p > 0.5).collect();
        }
        let map = reward_map(rewards, RewardScale::MinMax);
        let sum = |start: u32, len: usize| -> f64 {
            rewards[start as usize..start as usize + len]
                .iter()
                .map(|&r| map(r))
                .sum()
        };
        (0..self.pairs.len())
            .map(|i| {
                let ((a, b), len) = (self.pairs[i], self.clip_len_of(i));
                sum(a, len) > sum(b, len)
            })
            .collect()
    }

    /// Over the pairs `ids` with a preference (not "equal"), the share on which `first` (per pair:
    /// clip 1 is the better) agrees with the label; none without such a pair.
    pub fn agreement(&self, first: &[bool], ids: impl IntoIterator<Item = usize>) -> Option<f64> {
        let (mut right, mut strict) = (0usize, 0usize);
        for i in ids {
            if self.labels[i] != Label::Equal {
                strict += 1;
                right += usize::from(first[i] == (self.labels[i] == Label::First));
            }
        }
        (strict > 0).then(|| right as f64 / strict as f64)
    }

    /// The shortest and the longest clip of the set.
    pub fn clip_len_range(&self) -> (usize, usize) {
        match &self.clip_lens {
            Some(l) => l.iter().fold((usize::MAX, 0), |(lo, hi), &x| {
                (lo.min(x as usize), hi.max(x as usize))
            }),
            None => (self.clip_len, self.clip_len),
        }
    }

    /// What a set must satisfy on its own: a version this build reads, one label (and probability,
    /// annotator, time, clip length where there are any) per pair, probabilities in [0, 1], clips of 2
    /// steps or more inside the dataset. The error says which entry is wrong.
    pub fn validate(&self) -> Result<(), String> {
        if !(1..=FORMAT_VERSION).contains(&self.format_version) {
            return Err(format!(
                "format_version {}: this prc reads versions 1 to {FORMAT_VERSION}",
                self.format_version
            ));
        }
        let n = self.pairs.len();
        if n == 0 {
            return Err("no pairs".into());
        }
        let per_pair = [
            ("labels", Some(self.labels.len())),
            ("probabilities", self.probabilities.as_ref().map(Vec::len)),
            ("clip_lens", self.clip_lens.as_ref().map(Vec::len)),
            ("annotators", self.annotators.as_ref().map(Vec::len)),
            ("labelled_at", self.labelled_at.as_ref().map(Vec::len)),
        ];
        for (name, len) in per_pair {
            if let Some(len) = len.filter(|&len| len != n) {
                return Err(format!("{n} pairs and {len} {name}: expected one per pair"));
            }
        }
        if self.clip_len < 2 {
            return Err(format!(
                "clip_len {}: expected clips of 2 steps or more",
                self.clip_len
            ));
        }
        if let Some(i) = (0..n).find(|&i| self.clip_len_of(i) < 2) {
            return Err(format!(
                "clip length {} of pair {i}: expected clips of 2 steps or more",
                self.clip_len_of(i)
            ));
        }
        if let Some((i, p)) = self
            .probabilities
            .iter()
            .flatten()
            .enumerate()
            .find(|(_, p)| !(0.0..=1.0).contains(*p))
        {
            return Err(format!(
                "probability {p} of pair {i}: expected a number in [0, 1]"
            ));
        }
        if let Some((i, &(a, b))) = self.pairs.iter().enumerate().find(|&(i, (a, b))| {
            ((*a).max(*b) as usize).saturating_add(self.clip_len_of(i)) > self.dataset_len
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
        let ends = EpisodeEnds::new(terminals, timeouts);
        for (i, &(a, b)) in self.pairs.iter().enumerate() {
            for s in [a as usize, b as usize] {
                if !ends.holds(s, self.clip_len_of(i)) {
                    return Err(format!(
                        "the clip starting at {s} (pair {i}) crosses an episode end: expected clips inside one episode"
                    ));
                }
            }
        }
        Ok(())
    }
}

/// Where a dataset's episodes end, as a prefix count: `ends[i]` episode ends before row i.
pub struct EpisodeEnds(Vec<u32>);

impl EpisodeEnds {
    pub fn new(terminals: &[bool], timeouts: &[bool]) -> Self {
        let mut ends = vec![0u32; terminals.len() + 1];
        for i in 0..terminals.len() {
            ends[i + 1] = ends[i] + (terminals[i] || timeouts[i]) as u32;
        }
        EpisodeEnds(ends)
    }

    /// Whether the clip [s, s + len) lies inside one episode: no episode ends before its last row
    /// (a clip past the rows is the caller's to refuse).
    pub fn holds(&self, s: usize, len: usize) -> bool {
        let last = s + len - 1;
        last >= self.0.len() - 1 || self.0[last] == self.0[s]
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

/// Builds a synthetic preference set of `clip_len`-step clips over a dataset's rewards and episode
/// flags.
#[allow(clippy::too_many_arguments)]
pub fn build(
    rewards: &[f64],
    terminals: &[bool],
    timeouts: &[bool],
    dataset_hash: &str,
    mode: PairMode,
    scale: RewardScale,
    clip_len: usize,
    seed: u64,
) -> PreferenceSet {
    let mut rng = ChaCha12Rng::seed_from_u64(seed);
    let eps = episodes(terminals, timeouts);
    let starts: Vec<usize> = match mode {
        PairMode::NonOverlapping => {
            let mut clips = vec![];
            for &(s, e) in &eps {
                let k = (e - s) / clip_len;
                if k == 0 {
                    continue;
                }
                let offset = rng.random_range(0..=(e - s) - k * clip_len);
                clips.extend((0..k).map(|j| s + offset + j * clip_len));
            }
            clips.shuffle(&mut rng);
            clips.truncate(clips.len() / 2 * 2);
            clips
        }
        PairMode::Count(n) => {
            // Valid starts: every index whose clip stays inside its episode.
            let valid: Vec<usize> = eps
                .iter()
                .filter(|(s, e)| e - s >= clip_len)
                .flat_map(|&(s, e)| s..=e - clip_len)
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
        rewards[s..s + clip_len]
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
        labels.push(if rng.random::<f64>() < p {
            Label::First
        } else {
            Label::Second
        });
        probabilities.push(p as f32);
    }
    PreferenceSet {
        format_version: FORMAT_VERSION,
        dataset_hash: dataset_hash.to_string(),
        dataset_len: rewards.len(),
        clip_len,
        clip_lens: None,
        pairs,
        labels,
        probabilities: Some(probabilities),
        annotators: None,
        labelled_at: None,
        source: None,
        mode: Some(mode),
        scale: Some(scale),
        seed: Some(seed),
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
            CLIP_LEN,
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
            CLIP_LEN,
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
            CLIP_LEN,
            1,
        );
        assert_eq!(set.pairs.len(), 20_000);
        let mut same = (0usize, 0usize);
        let probabilities = set.probabilities.as_ref().unwrap();
        for ((&(a, b), &y), &p) in set.pairs.iter().zip(&set.labels).zip(probabilities) {
            let (ga, gb) = (rewards[a as usize] > 0.5, rewards[b as usize] > 0.5);
            match (ga, gb) {
                (true, false) => assert!(p > 0.999 && y == Label::First),
                (false, true) => assert!(p < 0.001 && y == Label::Second),
                _ => {
                    assert!((p - 0.5).abs() < 1e-6);
                    same.0 += (y == Label::First) as usize;
                    same.1 += 1;
                }
            }
        }
        let rate = same.0 as f64 / same.1 as f64;
        assert!((rate - 0.5).abs() < 0.03, "Bernoulli(0.5) labels: {rate}");
    }

    /// A version-1 file as earlier builds wrote it.
    const VERSION_1: &str = r#"{"dataset_hash":"h","dataset_len":100,"clip_len":20,
        "pairs":[[0,50],[10,60]],"labels":[1,0],"probabilities":[0.75,0.25],
        "mode":"NonOverlapping","scale":"MinMax","seed":3}"#;

    #[test]
    fn a_version_1_file_reads_as_a_synthetic_set() {
        let set: PreferenceSet = serde_json::from_str(VERSION_1).unwrap();
        set.validate().unwrap();
        assert_eq!(set.format_version, 1);
        assert_eq!(set.labels, vec![Label::First, Label::Second]);
        assert_eq!(set.probabilities, Some(vec![0.75, 0.25]));
        assert_eq!((set.seed, set.clip_len_of(1)), (Some(3), 20));
        assert_eq!(set.clip_len_range(), (20, 20));
        // Written again it is a version-2 file with the same content.
        let again = PreferenceSet {
            format_version: FORMAT_VERSION,
            ..set.clone()
        };
        let text = serde_json::to_string(&again).unwrap();
        assert!(text.starts_with(r#"{"format_version":2,"#), "{text}");
        assert!(text.contains(r#""labels":[1,0]"#), "{text}");
        assert!(
            !text.contains("annotators") && !text.contains("clip_lens"),
            "{text}"
        );
        let back: PreferenceSet = serde_json::from_str(&text).unwrap();
        assert_eq!(back, again);
    }

    #[test]
    fn a_version_2_file_keeps_ties_clip_lengths_and_who_labelled_when() {
        let set = PreferenceSet {
            format_version: 2,
            dataset_hash: "h".into(),
            dataset_len: 100,
            clip_len: 20,
            clip_lens: Some(vec![20, 30, 5]),
            pairs: vec![(0, 50), (10, 60), (90, 95)],
            labels: vec![Label::First, Label::Equal, Label::Second],
            probabilities: None,
            annotators: Some(vec!["ann".into(), "ann".into(), "bo".into()]),
            labelled_at: Some(vec!["2026-12-21T20:00:00Z".into(); 3]),
            source: Some("hand".into()),
            mode: None,
            scale: None,
            seed: None,
        };
        set.validate().unwrap();
        let text = serde_json::to_string(&set).unwrap();
        assert!(text.contains(r#""labels":[1,"equal",0]"#), "{text}");
        assert!(
            !text.contains("probabilities") && !text.contains("seed"),
            "{text}"
        );
        let back: PreferenceSet = serde_json::from_str(&text).unwrap();
        assert_eq!(back, set);
        assert_eq!((back.clip_len_of(1), back.clip_len_of(2)), (30, 5));
        assert_eq!(back.clip_len_range(), (5, 30));
        assert_eq!(
            back.labels.iter().map(|l| l.target()).collect::<Vec<_>>(),
            vec![1.0, 0.5, 0.0]
        );
        // Clip lengths per pair reach the episode check: pair 1's 30 steps from 10 cross an end at 35.
        let mut terminals = vec![false; 100];
        terminals[35] = true;
        let err = back
            .validate_episodes(&terminals, &[false; 100])
            .unwrap_err();
        assert!(err.contains("starting at 10 (pair 1)"), "{err}");
        terminals[35] = false;
        back.validate_episodes(&terminals, &[false; 100]).unwrap();
    }

    #[test]
    fn a_wrong_entry_is_named() {
        let err = |edit: &dyn Fn(&mut serde_json::Value)| {
            let mut v: serde_json::Value = serde_json::from_str(VERSION_1).unwrap();
            edit(&mut v);
            match serde_json::from_value::<PreferenceSet>(v) {
                Err(e) => e.to_string(),
                Ok(set) => set.validate().unwrap_err(),
            }
        };
        type Edit<'a> = &'a dyn Fn(&mut serde_json::Value);
        let cases: [(Edit, &str); 7] = [
            (
                &|v| v["labels"][1] = 2.into(),
                "label 2 of pair 1: expected 1",
            ),
            (
                &|v| v["labels"][0] = "same".into(),
                "label \"same\" of pair 0",
            ),
            (
                &|v| v["format_version"] = 3.into(),
                "format_version 3: this prc reads versions 1 to 2",
            ),
            (
                &|v| v["clip_lens"] = serde_json::json!([20]),
                "2 pairs and 1 clip_lens",
            ),
            (
                &|v| v["clip_lens"] = serde_json::json!([20, 1]),
                "clip length 1 of pair 1",
            ),
            (
                &|v| v["clip_lens"] = serde_json::json!([20, 41]),
                "clip (10, 60) of pair 1 runs past",
            ),
            (
                &|v| v["annotators"] = serde_json::json!(["a"]),
                "2 pairs and 1 annotators",
            ),
        ];
        for (edit, expect) in cases {
            let e = err(edit);
            assert!(e.contains(expect), "{e} (expected {expect})");
        }
    }

    #[test]
    fn the_clip_length_of_synthetic_labels_is_a_setting() {
        let n = 300;
        let term: Vec<bool> = (0..n).map(|i| i % 100 == 99).collect();
        let rewards: Vec<f64> = (0..n).map(|i| (i % 13) as f64).collect();
        let set = build(
            &rewards,
            &term,
            &vec![false; n],
            "h",
            PairMode::NonOverlapping,
            RewardScale::MinMax,
            30,
            0,
        );
        // 3 clips of 30 in each of 3 episodes of 100: 9 clips, 4 pairs.
        assert_eq!((set.clip_len, set.pairs.len()), (30, 4));
        set.validate().unwrap();
        set.validate_episodes(&term, &vec![false; n]).unwrap();
        assert_eq!(max_pairs(&term, &vec![false; n], 30), 213 * 212 / 2);
    }
}
