//! The IPL learner as it was written in libtorch's autograd (tch), before the native one in `ipl.rs`:
//! kept as the reference the equivalence test and the `offline_update` bench compare against.

use anyhow::{Result, bail};
use prc_common::data::D4rlDataset;
use prc_common::data::prefs::{Label, PreferenceSet};
use rand::Rng;
use tch::{Device, Kind, Tensor, no_grad};

use crate::algo::ipl::IplConfig;
use crate::algo::reference::iql::{Batch, Nets, Optimizers, Transitions, awr_weights};

/// `(1 − w) · ½ (mean(x[..n]) + mean(x[n..2n])) + w · mean(x[2n..])` of a flat per-sample tensor.
pub fn mix(x: &Tensor, n: i64, w: f64) -> Tensor {
    let total = x.size()[0];
    let m = |start: i64, len: i64| x.narrow(0, start, len).mean(Kind::Float);
    (m(0, n) + m(n, n)) * (0.5 * (1.0 - w)) + m(2 * n, total - 2 * n) * w
}

/// The IPL critic loss for one critic, from its implicit rewards: `r1`, `r2` [pairs, steps] on clips 1
/// and 2, `r_data` [B] on dataset transitions, `prefer_second` [pairs] (1 when clip 2 is preferred).
/// Bradley–Terry on the clip sums plus `chi2 · mix(r²)`.
pub fn critic_loss(
    r1: &Tensor,
    r2: &Tensor,
    r_data: &Tensor,
    prefer_second: &Tensor,
    chi2: f64,
    w: f64,
) -> Tensor {
    let z = r2.sum_dim_intlist([1i64].as_slice(), false, Kind::Float)
        - r1.sum_dim_intlist([1i64].as_slice(), false, Kind::Float);
    // BCE with logits: softplus(z) − y · z.
    let bce = (z.softplus() - &z * prefer_second).mean(Kind::Float);
    let pairs = r1.size()[0] * r1.size()[1];
    let all = Tensor::cat(
        &[r1.flatten(0, -1), r2.flatten(0, -1), r_data.shallow_clone()],
        0,
    );
    bce + mix(&all.square(), pairs, w) * chi2
}

/// The preference clips as (s, a, s') windows, gathered from the dataset's arrays.
pub struct Clips {
    obs: Tensor,
    actions: Tensor,
    starts: Vec<(i64, i64)>,
    prefer_second: Vec<f32>,
    clip_len: usize,
}

impl Clips {
    pub fn new(d: &D4rlDataset, prefs: &PreferenceSet) -> Result<Self> {
        if prefs.dataset_len != d.len || prefs.dataset_hash != d.content_hash() {
            bail!("the preference set was built from another dataset");
        }
        if prefs.pairs.is_empty() || prefs.clip_len_range().0 < 2 {
            bail!("the preference set has no pairs of clips of 2 steps or more");
        }
        if prefs
            .pairs
            .iter()
            .enumerate()
            .any(|(i, &(a, b))| a.max(b) as usize + prefs.clip_len_of(i) > d.len)
        {
            bail!("the preference set has clips past the dataset's end");
        }
        // Every window lies in the first steps of its clips, as many as the shortest clip has.
        Ok(Self::from_starts(
            d,
            &prefs.pairs,
            &prefs.labels,
            prefs.clip_len_range().0,
        ))
    }

    /// Clips of `clip_len` steps starting at `pairs` (the caller checks they lie inside `d`); `labels`
    /// as preference files say (1: clip 1 preferred; an equal pair is a target of ½).
    pub fn from_starts(
        d: &D4rlDataset,
        pairs: &[(u32, u32)],
        labels: &[Label],
        clip_len: usize,
    ) -> Self {
        let obs: Vec<f32> = d.observations.iter().map(|&x| x as f32).collect();
        const CLIP: f64 = 1.0 - 1e-5;
        let act: Vec<f32> = d
            .actions
            .iter()
            .map(|&x| x.clamp(-CLIP, CLIP) as f32)
            .collect();
        Clips {
            obs: Tensor::from_slice(&obs).view([d.len as i64, d.obs_dim as i64]),
            actions: Tensor::from_slice(&act).view([d.len as i64, d.act_dim as i64]),
            starts: pairs.iter().map(|&(a, b)| (a as i64, b as i64)).collect(),
            prefer_second: labels.iter().map(|&l| 1.0 - l.target()).collect(),
            clip_len,
        }
    }
}

/// A preference minibatch: clip 1 and clip 2 transitions flattened [pairs · steps, …], and the labels.
struct PrefBatch {
    obs: Tensor,
    actions: Tensor,
    next_obs: Tensor,
    prefer_second: Tensor,
    pairs: i64,
    steps: i64,
}

pub struct Ipl {
    pub cfg: IplConfig,
    pub nets: Nets,
    pub opt: Optimizers,
}

impl Ipl {
    pub fn new(cfg: IplConfig, obs_dim: usize, act_dim: usize) -> Self {
        let nets = Nets::new(&cfg.hidden, obs_dim, act_dim);
        Ipl {
            opt: Optimizers::new(&nets, cfg.lr),
            nets,
            cfg,
        }
    }

    fn pref_batch(&self, clips: &Clips, window: usize, picks: &[usize]) -> PrefBatch {
        let sub = self.cfg.subsample.min(clips.clip_len);
        let window = window as i64;
        let steps = (sub - 1) as i64;
        // Rows: every clip-1 window, then every clip-2 window.
        let rows = |second: bool, shift: i64| -> Tensor {
            let idx: Vec<i64> = picks
                .iter()
                .flat_map(|&p| {
                    let s = if second {
                        clips.starts[p].1
                    } else {
                        clips.starts[p].0
                    };
                    (0..steps).map(move |t| s + window + t + shift)
                })
                .collect();
            Tensor::from_slice(&idx)
        };
        let (i1, i2) = (rows(false, 0), rows(true, 0));
        let (n1, n2) = (rows(false, 1), rows(true, 1));
        let gather = |t: &Tensor, a: &Tensor, b: &Tensor| {
            Tensor::cat(&[t.index_select(0, a), t.index_select(0, b)], 0)
        };
        let labels: Vec<f32> = picks.iter().map(|&p| clips.prefer_second[p]).collect();
        PrefBatch {
            obs: gather(&clips.obs, &i1, &i2),
            actions: gather(&clips.actions, &i1, &i2),
            next_obs: gather(&clips.obs, &n1, &n2),
            prefer_second: Tensor::from_slice(&labels),
            pairs: picks.len() as i64,
            steps,
        }
    }

    /// One gradient step on a preference minibatch and a dataset minibatch; returns the critic loss.
    pub fn update(&mut self, clips: &Clips, data: &Transitions, rng: &mut impl Rng) -> f64 {
        let sub = self.cfg.subsample.min(clips.clip_len);
        let window = rng.random_range(0..=clips.clip_len - sub);
        let picks: Vec<usize> = (0..self.cfg.pref_batch)
            .map(|_| rng.random_range(0..clips.starts.len()))
            .collect();
        let b = data.sample(self.cfg.batch_size);
        self.update_with(clips, window, &picks, &b)
    }

    /// One gradient step on the given window start, picked pairs and dataset minibatch.
    pub fn update_with(&mut self, clips: &Clips, window: usize, picks: &[usize], b: &Batch) -> f64 {
        let c = self.cfg.clone();
        let p = self.pref_batch(clips, window, picks);
        let n_pref = p.pairs * p.steps;
        let obs = Tensor::cat(&[&p.obs, &b.obs], 0);
        let actions = Tensor::cat(&[&p.actions, &b.actions], 0);
        let next_obs = Tensor::cat(&[&p.next_obs, &b.next_obs], 0);
        // Preference transitions are never terminal; the dataset's are masked.
        let discount = Tensor::cat(
            &[
                Tensor::full([2 * n_pref], c.gamma, (Kind::Float, Device::Cpu)),
                b.masks.g_mul_scalar(c.gamma),
            ],
            0,
        );
        let n = &self.nets;

        // 1. Value: expectile of the target critics' minimum, sources mixed.
        let target_q = n.target_q(&obs, &actions);
        let u = &target_q - n.value(&obs);
        let weight = u
            .lt(0.0)
            .to_kind(Kind::Float)
            .g_mul_scalar(-1.0)
            .g_add_scalar(c.expectile)
            .abs();
        let value_loss = mix(&(weight * u.square()), n_pref, c.replay_weight);
        self.opt.v.zero_grad();
        value_loss.backward();
        self.opt.v.step();

        // 2. Critics: implicit rewards in the preference loss, with the χ² penalty; V(s') clipped to
        //    ±1/(λ(1 − γ)).
        let bound = 1.0 / (c.chi2_coeff * (1.0 - c.gamma));
        let next_v = no_grad(|| n.value(&next_obs).clamp(-bound, bound));
        let (q1, q2) = n.q(&obs, &actions);
        let mut critic = Tensor::zeros([], (Kind::Float, Device::Cpu));
        for q in [&q1, &q2] {
            let r = q - &discount * &next_v;
            let r1 = r.narrow(0, 0, n_pref).view([p.pairs, p.steps]);
            let r2 = r.narrow(0, n_pref, n_pref).view([p.pairs, p.steps]);
            let rd = r.narrow(0, 2 * n_pref, b.masks.size()[0]);
            critic += critic_loss(
                &r1,
                &r2,
                &rd,
                &p.prefer_second,
                c.chi2_coeff,
                c.replay_weight,
            ) * 0.5;
        }
        self.opt.q.zero_grad();
        critic.backward();
        self.opt.q.step();

        // 3. Actor: AWR with the new V, sources mixed.
        let adv = no_grad(|| &target_q - n.value(&obs));
        let w = awr_weights(&adv, 1.0 / c.beta);
        let actor_loss = mix(
            &(-(w * n.log_prob(&obs, &actions))),
            n_pref,
            c.replay_weight,
        );
        self.opt.actor.zero_grad();
        actor_loss.backward();
        self.opt.actor.step();

        // 4. Targets.
        self.nets.update_targets(c.tau);
        critic.double_value(&[])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_critic_loss_matches_hand_computation() {
        let _rng = crate::torch_rng_lock();
        // One pair of 2-step clips: sums 1 (clip 1) and 3 (clip 2), z = 2, clip 2 preferred.
        let r1 = Tensor::from_slice(&[0.5f32, 0.5]).view([1, 2]);
        let r2 = Tensor::from_slice(&[1.0f32, 2.0]).view([1, 2]);
        let rd = Tensor::from_slice(&[1.0f32, -1.0, 0.0]);
        let y = Tensor::from_slice(&[1.0f32]);
        // BCE = softplus(2) − 2 = ln(1 + e²) − 2 = 0.126928.
        // χ²: 0.5 · ½ (mean(0.25, 0.25) + mean(1, 4)) + 0.5 · mean(1, 1, 0) = 0.5 · 1.375 + 0.5 · ⅔ = 1.020833.
        let l = critic_loss(&r1, &r2, &rd, &y, 0.5, 0.5).double_value(&[]);
        let want = (1.0f64 + 2f64.exp()).ln() - 2.0 + 0.5 * 1.020_833_333;
        assert!((l - want).abs() < 1e-5, "{l} vs {want}");
        // Preferring clip 1 instead costs softplus(2) more than softplus(2) − 2: the label matters.
        let l1 =
            critic_loss(&r1, &r2, &rd, &Tensor::from_slice(&[0.0f32]), 0.5, 0.5).double_value(&[]);
        assert!((l1 - l - 2.0).abs() < 1e-5);
    }
}
