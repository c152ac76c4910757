//! Which pairs a labelling session may ask (the pool), and the scores that order them: the
//! disagreement of an ensemble of reward models fitted to the labels so far (PEBBLE's rule: the
//! standard deviation over members of P(clip 1 ≻ clip 2)), and each clip's learned-reward return.

use std::path::Path;

use anyhow::{Context, Result, bail};
use prc_common::data::D4rlDataset;
use prc_common::data::prefs::{EpisodeEnds, PairMode, RewardScale, build, max_pairs};
use prc_common::nets::MlpSpec;
use prc_common::nets::inference::MlpForward;
use rand::{Rng, SeedableRng};
use serde::Deserialize;

use super::session::{Query, QueryRule};
use crate::algo::reward_model::{RewardModel, RewardModelConfig};
use crate::nn::InitRng;

/// Where the pairs come from.
pub enum PoolSource<'a> {
    /// `n` labels wanted from random pairs of `clip_len`-step clips (`pool_factor` × n candidates
    /// when the rule is disagreement).
    Random {
        n: usize,
        clip_len: usize,
        seed: u64,
        pool_factor: usize,
    },
    /// The pairs of a file (a preference file, or any JSON with `pairs` and `clip_len` or
    /// `clip_lens`), each asked once.
    File(&'a Path),
}

/// The pairs of a query file; other fields (labels of a preference file) are ignored.
#[derive(Deserialize)]
struct QueryFile {
    pairs: Vec<(u32, u32)>,
    clip_len: Option<usize>,
    clip_lens: Option<Vec<u32>>,
    dataset_hash: Option<String>,
}

/// The pool of `data` and the labels wanted.
pub fn pool(
    data: &D4rlDataset,
    source: &PoolSource,
    rule: QueryRule,
) -> Result<(Vec<Query>, usize)> {
    match *source {
        PoolSource::Random {
            n,
            clip_len,
            seed,
            pool_factor,
        } => {
            if n == 0 {
                bail!("--pairs 0: expected a positive number of labels");
            }
            if clip_len < 2 {
                bail!("--clip-len {clip_len}: expected clips of 2 steps or more");
            }
            let max = max_pairs(&data.terminals, &data.timeouts, clip_len);
            if n > max {
                bail!(
                    "--pairs {n}: the dataset holds at most {max} pairs of {clip_len}-step clips"
                );
            }
            let size = match rule {
                QueryRule::Uniform => n,
                QueryRule::Disagreement => n.saturating_mul(pool_factor).min(max),
            };
            let set = build(
                &data.rewards,
                &data.terminals,
                &data.timeouts,
                "",
                PairMode::Count(size),
                RewardScale::MinMax,
                clip_len,
                seed,
            );
            let len = clip_len as u32;
            let pool = set
                .pairs
                .iter()
                .map(|&(first, second)| Query { first, second, len })
                .collect();
            Ok((pool, n))
        }
        PoolSource::File(path) => {
            let pool = read_queries(path, data)?;
            let n = pool.len();
            Ok((pool, n))
        }
    }
}

fn read_queries(path: &Path, data: &D4rlDataset) -> Result<Vec<Query>> {
    let text = prc_common::input::read_to_string(path)?;
    let f: QueryFile = serde_json::from_str(&text).with_context(|| {
        format!(
            "{}: expected a JSON object with \"pairs\" ([start 1, start 2] each) and \"clip_len\" or \"clip_lens\"",
            path.display()
        )
    })?;
    let fail = |what: String| anyhow::anyhow!("{}: {what}", path.display());
    if let Some(h) = &f.dataset_hash
        && *h != data.content_hash()
    {
        return Err(fail(format!(
            "made for another dataset (hash {h}; this one {})",
            data.content_hash()
        )));
    }
    if f.pairs.is_empty() {
        return Err(fail("no pairs".into()));
    }
    let lens: Vec<u32> = match (&f.clip_lens, f.clip_len) {
        (Some(l), _) if l.len() == f.pairs.len() => l.clone(),
        (Some(l), _) => {
            return Err(fail(format!(
                "{} pairs and {} clip_lens: expected one per pair",
                f.pairs.len(),
                l.len()
            )));
        }
        (None, Some(l)) => vec![l as u32; f.pairs.len()],
        (None, None) => return Err(fail("neither clip_len nor clip_lens".into())),
    };
    let ends = EpisodeEnds::new(&data.terminals, &data.timeouts);
    f.pairs
        .iter()
        .zip(&lens)
        .enumerate()
        .map(|(i, (&(first, second), &len))| {
            for s in [first, second] {
                let (s, l) = (s as usize, len as usize);
                if l < 2 || s + l > data.len || !ends.holds(s, l) {
                    return Err(fail(format!(
                        "the {l}-step clip at {s} of pair {i} is not inside one episode of the dataset's {} transitions",
                        data.len
                    )));
                }
            }
            Ok(Query { first, second, len })
        })
        .collect()
}

/// Σ û over both clips of every query, by the MLP (`spec`, `params`).
pub fn clip_returns(
    spec: &MlpSpec,
    params: &[f32],
    sa: &[f32],
    pool: &[Query],
) -> Result<Vec<(f64, f64)>> {
    let w = spec.input;
    let longest = pool.iter().map(|q| q.len as usize).max().unwrap_or(1);
    let mut net = MlpForward::new(spec, longest);
    net.load_flat(params)?;
    let mut sum = |s: u32, len: u32| -> f64 {
        let (s, len) = (s as usize, len as usize);
        net.forward(&sa[s * w..(s + len) * w], len)
            .iter()
            .map(|&u| u as f64)
            .sum()
    };
    Ok(pool
        .iter()
        .map(|q| (sum(q.first, q.len), sum(q.second, q.len)))
        .collect())
}

/// An ensemble's view of the pool.
pub struct Scores {
    /// Per query: the standard deviation over members of σ(Σ clip 1 − Σ clip 2).
    pub disagreement: Vec<f64>,
    /// Per query: the members' mean return of each clip.
    pub returns: Vec<(f64, f64)>,
    /// Labels the members were fitted to.
    pub labels: usize,
}

/// Gradient steps per member: a few passes over a few hundred labels.
const MEMBER_STEPS: usize = 400;
const MEMBER_BATCH: usize = 32;

/// Fits `members` reward models, each to a bootstrap resample of `labelled` ((query, target) pairs),
/// and scores the pool with them.
pub fn fit_ensemble(
    sa: &[f32],
    obs_dim: usize,
    act_dim: usize,
    pool: &[Query],
    labelled: &[(usize, f32)],
    members: usize,
    seed: u64,
) -> Result<Scores> {
    let cfg = RewardModelConfig::default();
    let longest = pool.iter().map(|q| q.len as usize).max().unwrap_or(2);
    let w = obs_dim + act_dim;
    let mut per_member = Vec::with_capacity(members);
    for m in 0..members {
        let member_seed = seed ^ ((m as u64 + 1) << 32) ^ labelled.len() as u64;
        let mut rng = prc_common::rng::ChaCha12Rng::seed_from_u64(member_seed);
        let mut rm = RewardModel::new(
            &cfg,
            obs_dim,
            act_dim,
            longest,
            MEMBER_BATCH,
            &mut InitRng::new(member_seed),
        );
        let sample: Vec<(usize, f32)> = (0..labelled.len())
            .map(|_| labelled[rng.random_range(0..labelled.len())])
            .collect();
        let (mut rows, mut lens, mut targets) = (vec![], vec![], vec![]);
        for _ in 0..MEMBER_STEPS {
            let batch: Vec<(usize, f32)> = (0..MEMBER_BATCH.min(sample.len()))
                .map(|_| sample[rng.random_range(0..sample.len())])
                .collect();
            rows.clear();
            for second in [false, true] {
                for &(q, _) in &batch {
                    let q = pool[q];
                    let s = if second { q.second } else { q.first } as usize;
                    rows.extend_from_slice(&sa[s * w..(s + q.len as usize) * w]);
                }
            }
            lens.clear();
            lens.extend(batch.iter().map(|&(q, _)| pool[q].len));
            targets.clear();
            targets.extend(batch.iter().map(|&(_, y)| y));
            rm.step(&rows, &lens, &targets);
        }
        per_member.push(clip_returns(&rm.spec, rm.params(), sa, pool)?);
    }
    let k = members as f64;
    let (mut disagreement, mut returns) = (vec![], vec![]);
    for q in 0..pool.len() {
        let p: Vec<f64> = per_member
            .iter()
            .map(|r| 1.0 / (1.0 + (r[q].1 - r[q].0).exp()))
            .collect();
        let mean = p.iter().sum::<f64>() / k;
        disagreement.push((p.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / k).sqrt());
        returns.push((
            per_member.iter().map(|r| r[q].0).sum::<f64>() / k,
            per_member.iter().map(|r| r[q].1).sum::<f64>() / k,
        ));
    }
    Ok(Scores {
        disagreement,
        returns,
        labels: labelled.len(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_ensemble_fitted_to_a_rule_agrees_where_the_rule_is_plain_and_scores_every_query() {
        // One-dimensional states and actions; the labels prefer the clip with the larger state sum.
        let n = 400;
        let sa: Vec<f32> = (0..n)
            .flat_map(|i| [((i % 40) as f32) / 20.0 - 1.0, 0.0])
            .collect();
        let pool: Vec<Query> = (0..60)
            .map(|i| Query {
                first: (i * 6) % 380,
                second: (i * 17 + 3) % 380,
                len: 5,
            })
            .collect();
        let sum = |s: u32| (s..s + 5).map(|r| sa[2 * r as usize] as f64).sum::<f64>();
        let labelled: Vec<(usize, f32)> = (0..40)
            .map(|q| (q, (sum(pool[q].first) > sum(pool[q].second)) as u8 as f32))
            .collect();
        let s = fit_ensemble(&sa, 1, 1, &pool, &labelled, 3, 7).unwrap();
        assert_eq!(
            (s.disagreement.len(), s.returns.len(), s.labels),
            (60, 60, 40)
        );
        assert!(s.disagreement.iter().all(|d| (0.0..=0.5).contains(d)));
        // The members' returns order the labelled pairs as the labels do, on most of them.
        let agree = labelled
            .iter()
            .filter(|&&(q, y)| ((s.returns[q].0 > s.returns[q].1) as u8 as f32) == y)
            .count();
        assert!(agree >= 34, "{agree} of 40");
    }
}
