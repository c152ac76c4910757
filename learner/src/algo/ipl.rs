//! IPL, Inverse Preference Learning (Hejna & Sadigh, 2023), as the authors' `ipl_iql.py` does it
//! (docs/methods.md): no reward model. The critic's implicit reward `r_Q(s, a) = Q(s, a) − γ · V(s')`
//! goes straight into the Bradley–Terry loss of the preference pairs, with a χ² penalty on r_Q (over
//! preference clips and the unlabelled dataset alike) that keeps it bounded; V and the actor are IQL's
//! (expectile, AWR).
//!
//! Per gradient step: 8 preference pairs, each cropped to the same random 12-step window of its 20-step
//! clips (11 transitions), and 256 unlabelled transitions of the whole dataset. Every loss mixes the
//! sources as `(1 − w) · ½ (mean over clip 1 + mean over clip 2) + w · mean over the dataset`, w = 0.5:
//! here as one coefficient per row.
//!
//! Native ([`crate::nn`]), on IQL's networks and steps; `crate::algo::reference::ipl` is the libtorch reference.

use anyhow::{Result, bail};
use prc_common::data::D4rlDataset;
use prc_common::data::prefs::{Label, PreferenceSet};
use rand::Rng;

use crate::algo::iql::{Batch, Nets, Transitions};
use crate::nn::{FlushSubnormals, InitRng};

#[derive(Clone, Debug)]
pub struct IplConfig {
    pub hidden: Vec<usize>,
    pub lr: f64,
    pub batch_size: usize,
    pub pref_batch: usize,
    pub subsample: usize,
    pub gamma: f64,
    pub expectile: f64,
    /// AWR temperature as an inverse: weights exp(adv / beta).
    pub beta: f64,
    pub chi2_coeff: f64,
    /// The dataset's share w of every loss.
    pub replay_weight: f64,
    pub tau: f64,
}

impl Default for IplConfig {
    fn default() -> Self {
        IplConfig {
            hidden: vec![256, 256],
            lr: 3e-4,
            batch_size: 256,
            pref_batch: 8,
            subsample: 12,
            gamma: 0.99,
            expectile: 0.7,
            beta: 1.0 / 3.0,
            chi2_coeff: 0.5,
            replay_weight: 0.5,
            tau: 0.005,
        }
    }
}

/// The preference clips' (s, a) rows, gathered from the dataset's arrays.
pub struct Clips {
    pub obs_dim: usize,
    pub act_dim: usize,
    obs: Vec<f32>,
    actions: Vec<f32>,
    pub starts: Vec<(u32, u32)>,
    /// 1 when clip 2 is preferred (IPL's convention; preference files say 1 for clip 1).
    pub prefer_second: Vec<f32>,
    pub clip_len: usize,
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
    /// as preference files say (1: clip 1 preferred; an equal pair is a target of ½). Actions clipped to ±(1 − 1e-5).
    pub fn from_starts(
        d: &D4rlDataset,
        pairs: &[(u32, u32)],
        labels: &[Label],
        clip_len: usize,
    ) -> Self {
        const CLIP: f64 = 1.0 - 1e-5;
        Clips {
            obs_dim: d.obs_dim,
            act_dim: d.act_dim,
            obs: d.observations.iter().map(|&x| x as f32).collect(),
            actions: d
                .actions
                .iter()
                .map(|&x| x.clamp(-CLIP, CLIP) as f32)
                .collect(),
            starts: pairs.to_vec(),
            prefer_second: labels.iter().map(|&l| 1.0 - l.target()).collect(),
            clip_len,
        }
    }
}

/// One step's draw of preference data: the shared window's first step and the pairs picked.
#[derive(Clone, Debug, Default)]
pub struct PrefDraw {
    pub window: usize,
    pub picks: Vec<usize>,
}

pub struct Ipl {
    pub cfg: IplConfig,
    pub nets: Nets,
    batch: Batch,
    draw: PrefDraw,
    /// The step's rows: clip-1 windows, clip-2 windows, dataset transitions.
    obs: Vec<f32>,
    actions: Vec<f32>,
    next_obs: Vec<f32>,
    discount: Vec<f32>,
    next_v: Vec<f32>,
    /// The rows whose V(s') is computed (not read off the next row), their next states and values.
    rest: Vec<usize>,
    rest_obs: Vec<f32>,
    rest_v: Vec<f32>,
    /// Per pair: d BCE / d z.
    dz: Vec<f32>,
}

/// softplus as libtorch computes it (threshold 20).
fn softplus(z: f32) -> f32 {
    if z > 20.0 {
        z
    } else {
        prc_common::math::ln_1p(prc_common::math::exp(z))
    }
}

impl Ipl {
    pub fn new(cfg: IplConfig, obs_dim: usize, act_dim: usize, init: &mut InitRng) -> Self {
        let steps = cfg.subsample.max(2) - 1;
        let rows = 2 * cfg.pref_batch * steps + cfg.batch_size;
        Ipl {
            nets: Nets::new(&cfg.hidden, obs_dim, act_dim, cfg.lr, rows, init),
            batch: Batch::new(cfg.batch_size, obs_dim, act_dim),
            draw: PrefDraw::default(),
            obs: vec![0.0; rows * obs_dim],
            actions: vec![0.0; rows * act_dim],
            next_obs: vec![0.0; rows * obs_dim],
            discount: vec![0.0; rows],
            next_v: vec![0.0; rows],
            rest: Vec::with_capacity(rows),
            rest_obs: vec![0.0; rows * obs_dim],
            rest_v: vec![0.0; rows],
            dz: vec![0.0; cfg.pref_batch],
            cfg,
        }
    }

    /// One gradient step on a preference minibatch and a dataset minibatch drawn with `rng`; returns the
    /// critic loss.
    pub fn update(&mut self, clips: &Clips, data: &Transitions, rng: &mut impl Rng) -> f64 {
        let sub = self.cfg.subsample.min(clips.clip_len);
        let mut draw = std::mem::take(&mut self.draw);
        draw.window = rng.random_range(0..=clips.clip_len - sub);
        draw.picks.clear();
        for _ in 0..self.cfg.pref_batch {
            draw.picks.push(rng.random_range(0..clips.starts.len()));
        }
        let mut batch = std::mem::take(&mut self.batch);
        data.sample_into(rng, &mut batch);
        let loss = self.update_with(clips, &draw, &batch);
        (self.draw, self.batch) = (draw, batch);
        loss
    }

    /// One gradient step on the given draws, in the order of the authors' `ipl.py` update: the
    /// expectile value loss, the preference loss on implicit rewards with its χ² regulariser, the AWR
    /// actor, the targets.
    pub fn update_with(&mut self, clips: &Clips, draw: &PrefDraw, b: &Batch) -> f64 {
        let _flush = FlushSubnormals::on();
        let c = &self.cfg;
        let (expectile, beta, lr, tau) = (c.expectile as f32, c.beta, c.lr, c.tau as f32);
        let w = c.replay_weight as f32;
        let steps = c.subsample.min(clips.clip_len) - 1;
        let n_pref = draw.picks.len() * steps;
        let rows = self.gather(clips, draw, b, steps);
        let (o, at) = (clips.obs_dim, 2 * n_pref);
        let (clip_coef, data_coef) = ((1.0 - w) * 0.5 / n_pref as f32, w / b.len as f32);
        let coef = |i: usize| if i < at { clip_coef } else { data_coef };
        let (obs, actions) = (&self.obs[..rows * o], &self.actions[..rows * clips.act_dim]);

        // 1. Value: expectile of the target critics' minimum, sources mixed.
        self.nets.target_q(obs, actions, rows);
        self.nets.value_step(obs, rows, coef, expectile);

        // 2. V(s) with the new V, once: the actor's advantages (neither V nor the target critics change
        //    before the actor step) and V(s') of every clip step whose next state is the next row's.
        self.nets.advantages(obs, rows);
        self.next_values(rows, steps, at);

        // 3. Critics: implicit rewards in the preference loss, with the χ² penalty.
        let critic = self.critic_gradients(clips, draw, steps, rows, coef);
        self.nets.critic_backward(rows);

        // 4. Actor: AWR, sources mixed.
        let (obs, actions) = (&self.obs[..rows * o], &self.actions[..rows * clips.act_dim]);
        self.nets
            .actor_step(obs, actions, rows, (1.0 / beta) as f32, coef, lr);

        // 5. Targets.
        self.nets.update_targets(tau);
        critic
    }

    /// The step's rows: every clip-1 window, every clip-2 window, then the dataset rows, with their
    /// next states and discounts; returns the number of rows.
    fn gather(&mut self, clips: &Clips, draw: &PrefDraw, b: &Batch, steps: usize) -> usize {
        let (o, a) = (clips.obs_dim, clips.act_dim);
        let gamma = self.cfg.gamma as f32;
        let n_pref = draw.picks.len() * steps;
        let rows = 2 * n_pref + b.len;
        for (half, second) in [false, true].into_iter().enumerate() {
            for (k, &p) in draw.picks.iter().enumerate() {
                let (first, other) = clips.starts[p];
                let start = if second { other } else { first } as usize;
                for t in 0..steps {
                    let row = half * n_pref + k * steps + t;
                    let i = start + draw.window + t;
                    self.obs[row * o..(row + 1) * o]
                        .copy_from_slice(&clips.obs[i * o..(i + 1) * o]);
                    self.next_obs[row * o..(row + 1) * o]
                        .copy_from_slice(&clips.obs[(i + 1) * o..(i + 2) * o]);
                    self.actions[row * a..(row + 1) * a]
                        .copy_from_slice(&clips.actions[i * a..(i + 1) * a]);
                    // Preference transitions are never terminal.
                    self.discount[row] = gamma;
                }
            }
        }
        let at = 2 * n_pref;
        self.obs[at * o..rows * o].copy_from_slice(&b.obs);
        self.next_obs[at * o..rows * o].copy_from_slice(&b.next_obs);
        self.actions[at * a..rows * a].copy_from_slice(&b.actions);
        for (d, &m) in self.discount[at..rows].iter_mut().zip(&b.masks) {
            *d = m * gamma;
        }
        rows
    }

    /// V(s') of every row, clipped to ±1/(λ(1 − γ)), after [`Nets::advantages`] on the rows' states.
    /// Inside a window a step's next state is the following row's state, whose V the advantages just
    /// computed; V runs on the rest (a window's last step, the dataset rows). A row's V does not depend
    /// on the rows beside it, so this is the same arithmetic as V over every next state (160 of 432
    /// rows fewer at the default sizes).
    fn next_values(&mut self, rows: usize, steps: usize, at: usize) {
        let o = self.nets.obs_dim;
        let v_obs = self.nets.advantage_values();
        self.rest.clear();
        for row in 0..rows {
            if row < at && (row + 1) % steps != 0 {
                self.next_v[row] = v_obs[row + 1];
            } else {
                let r = self.rest.len();
                self.rest_obs[r * o..(r + 1) * o]
                    .copy_from_slice(&self.next_obs[row * o..(row + 1) * o]);
                self.rest.push(row);
            }
        }
        let n = self.rest.len();
        self.nets
            .values(&self.rest_obs[..n * o], n, &mut self.rest_v);
        for (&row, &v) in self.rest.iter().zip(&self.rest_v) {
            self.next_v[row] = v;
        }
        let bound = (1.0 / (self.cfg.chi2_coeff * (1.0 - self.cfg.gamma))) as f32;
        for v in &mut self.next_v[..rows] {
            *v = v.clamp(-bound, bound);
        }
    }

    /// Q1 and Q2 of the rows, their implicit rewards r = Q − discount · V(s'), the preference loss on
    /// them with the χ² penalty, and dL/dQ left for [`Nets::critic_backward`]; returns the critic loss.
    fn critic_gradients(
        &mut self,
        clips: &Clips,
        draw: &PrefDraw,
        steps: usize,
        rows: usize,
        coef: impl Fn(usize) -> f32,
    ) -> f64 {
        let pairs = draw.picks.len();
        let n_pref = pairs * steps;
        let chi2 = self.cfg.chi2_coeff as f32;
        let mut critic = 0.0f64;
        let (g1, g2) = self.nets.critics(rows);
        for g in [g1, g2] {
            // g holds Q on entry, the implicit reward r next, dL/dQ on exit.
            for (q, (&d, &v)) in g.iter_mut().zip(self.discount.iter().zip(&self.next_v)) {
                *q -= d * v;
            }
            let chi: f64 = g
                .iter()
                .enumerate()
                .map(|(i, &r)| (coef(i) * r * r) as f64)
                .sum();
            let mut bce = 0.0f64;
            for (k, &p) in draw.picks.iter().enumerate() {
                let sum = |half: usize| g[half * n_pref + k * steps..][..steps].iter().sum::<f32>();
                let z = sum(1) - sum(0);
                let y = clips.prefer_second[p];
                bce += (softplus(z) - y * z) as f64;
                // d/dz (softplus(z) − y z) = σ(z) − y, over the mean of the pairs.
                self.dz[k] = (1.0 / (1.0 + prc_common::math::exp(-z)) - y) / pairs as f32;
            }
            critic += 0.5 * (bce / pairs as f64 + chi2 as f64 * chi);
            for (i, r) in g.iter_mut().enumerate() {
                // z = Σ r(clip 2) − Σ r(clip 1).
                let d_bce = match i {
                    i if i < n_pref => -self.dz[i / steps],
                    i if i < 2 * n_pref => self.dz[(i - n_pref) / steps],
                    _ => 0.0,
                };
                *r = 0.5 * (d_bce + chi2 * 2.0 * coef(i) * *r);
            }
        }
        critic
    }
}

#[cfg(all(test, feature = "reference"))]
mod tests {
    use super::*;
    use crate::algo::iql::tests::{gap, random_batch, synchronise, tensor_batch};

    /// 20 steps of the native IPL and of the libtorch reference, each from the same state, preference
    /// draw and dataset batch: every network within 1e-5 (relative), the critic loss within 1e-5.
    #[test]
    fn each_native_step_matches_the_libtorch_reference() {
        let _rng = crate::torch_rng_lock();
        let (o, a) = (11, 3);
        let mut d = D4rlDataset {
            len: 400,
            obs_dim: o,
            act_dim: a,
            ..Default::default()
        };
        d.observations = (0..d.len * o)
            .map(|i| ((i * 7919) % 1000) as f64 / 500.0 - 1.0)
            .collect();
        d.actions = (0..d.len * a)
            .map(|i| ((i * 104_729) % 1000) as f64 / 500.0 - 1.0)
            .collect();
        let pairs: Vec<(u32, u32)> = (0..9).map(|i| (40 * i, 40 * i + 20)).collect();
        // Every kind of label, ties (a soft target of ½) among them.
        use prc_common::data::prefs::Label;
        let labels: Vec<Label> = (0..pairs.len())
            .map(|i| [Label::Second, Label::First, Label::Equal][i % 3])
            .collect();
        let clips = Clips::from_starts(&d, &pairs, &labels, 20);
        let ref_clips = crate::algo::reference::ipl::Clips::from_starts(&d, &pairs, &labels, 20);
        let cfg = IplConfig {
            hidden: vec![64, 64],
            batch_size: 64,
            ..IplConfig::default()
        };
        tch::manual_seed(6);
        let mut reference = crate::algo::reference::ipl::Ipl::new(cfg.clone(), o, a);
        let mut native = Ipl::new(cfg, o, a, &mut InitRng::new(6));
        use rand::SeedableRng;
        let mut rng = prc_common::rng::ChaCha12Rng::seed_from_u64(1);
        for step in 0..20 {
            synchronise(
                &mut native.nets,
                reference.opt.state_tensors(&reference.nets),
            );
            let draw = PrefDraw {
                window: rng.random_range(0..=8),
                picks: (0..8).map(|_| rng.random_range(0..pairs.len())).collect(),
            };
            let b = random_batch(64, o, a, step);
            let ours = native.update_with(&clips, &draw, &b);
            let theirs = reference.update_with(
                &ref_clips,
                draw.window,
                &draw.picks,
                &tensor_batch(&b, o, a),
            );
            assert!(
                (ours - theirs).abs() <= 1e-5 * (1.0 + theirs.abs()),
                "step {step}: critic loss {ours} vs {theirs}"
            );
            let (g, name) = gap(
                &mut native.nets,
                reference.opt.state_tensors(&reference.nets),
            );
            assert!(g <= 1e-5, "step {step}: {name} differs by {g:e}");
        }
    }
}
