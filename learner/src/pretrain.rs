//! Step 1 of PRC (SPEC §3.3–3.4): from a trajectory dataset and its preference set, fit the reward model
//! û, the deterministic clone π_b⁰ and the Gaussian clone π_b, each with a held-out split and early
//! stopping, and report their validation figures. One reward model per (dataset, seed) serves PRC and the
//! baselines.

use prc_common::output::Existing;
use std::path::Path;

use anyhow::{Context, Result, bail};
use prc_common::data::D4rlDataset;
use prc_common::data::prefs::PreferenceSet;
use prc_common::env::EnvId;
use prc_common::nets::file::{MlpFile, ModelKind};
use prc_common::nets::torch::write_flat;
use rand::SeedableRng;
use rand::rngs::StdRng;
use rand::seq::SliceRandom;
use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor, no_grad};

use crate::adam::Adam;
use crate::bc::{BcLoss, DeterministicClone, GaussianClone, deterministic_loss};
use crate::reward_model::{RewardModel, RewardModelConfig, accuracy, bt_loss};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BcConfig {
    pub hidden: Vec<usize>,
    pub lr: f64,
    pub batch_size: usize,
    pub max_steps: usize,
    pub holdout: f64,
    pub eval_every: usize,
    pub patience: usize,
    pub loss: BcLoss,
    /// The Gaussian clone as a tanh-Gaussian (its weights then start a SAC actor exactly at π_b).
    pub squashed_gaussian: bool,
}

impl Default for BcConfig {
    fn default() -> Self {
        BcConfig {
            hidden: vec![64, 64, 64],
            lr: 1e-3,
            batch_size: 256,
            max_steps: 100_000,
            holdout: 0.1,
            eval_every: 1000,
            patience: 10,
            loss: BcLoss::L2,
            squashed_gaussian: true,
        }
    }
}

#[derive(Clone, Debug, Serialize)]
pub struct PretrainReport {
    pub env: String,
    pub dataset_hash: String,
    pub pairs_train: usize,
    pub pairs_heldout: usize,
    pub reward_steps: usize,
    pub reward_heldout_loss: f64,
    /// Preference accuracy of û on held-out pairs.
    pub reward_heldout_accuracy: f64,
    /// Accuracy of the true-reward Bradley–Terry predictor on the same pairs (the ceiling).
    pub true_reward_heldout_accuracy: f64,
    pub clone_steps: usize,
    /// Mean ‖π_b⁰(s) − a‖₂ on held-out transitions.
    pub clone_heldout_action_error: f64,
    pub gaussian_steps: usize,
    pub gaussian_heldout_nll: f64,
}

/// Dataset arrays as f32 tensors, for gathering minibatches.
struct Arrays {
    obs: Tensor,
    act: Tensor,
    obs_dim: i64,
    act_dim: i64,
}

impl Arrays {
    fn new(d: &D4rlDataset) -> Self {
        let obs: Vec<f32> = d.observations.iter().map(|&x| x as f32).collect();
        let act: Vec<f32> = d.actions.iter().map(|&x| x as f32).collect();
        Arrays {
            obs: Tensor::from_slice(&obs).view([d.len as i64, d.obs_dim as i64]),
            act: Tensor::from_slice(&act).view([d.len as i64, d.act_dim as i64]),
            obs_dim: d.obs_dim as i64,
            act_dim: d.act_dim as i64,
        }
    }

    /// [pairs, clip, obs + act] for clips starting at `starts`.
    fn clips(&self, starts: &[i64], clip: i64) -> Tensor {
        let idx: Vec<i64> = starts.iter().flat_map(|&s| s..s + clip).collect();
        let idx = Tensor::from_slice(&idx);
        let sa = Tensor::cat(
            &[
                self.obs.index_select(0, &idx),
                self.act.index_select(0, &idx),
            ],
            1,
        );
        sa.view([starts.len() as i64, clip, self.obs_dim + self.act_dim])
    }
}

/// Runs step 1 and writes `reward_model.safetensors`, `clone.safetensors`, `gaussian_clone.safetensors`
/// and `pretrain.json` into `out_dir`.
pub fn pretrain(
    data: &D4rlDataset,
    prefs: &PreferenceSet,
    env: EnvId,
    rm_cfg: &RewardModelConfig,
    bc_cfg: &BcConfig,
    seed: u64,
    out_dir: &Path,
) -> Result<PretrainReport> {
    let hash = data.content_hash();
    if prefs.dataset_hash != hash {
        bail!(
            "the preference set was built from another dataset (hash {}), not this one (hash {hash})",
            prefs.dataset_hash
        );
    }
    if prefs.pairs.len() < 10 {
        bail!(
            "the preference set has {} pairs; at least 10 are needed for a held-out split",
            prefs.pairs.len()
        );
    }
    if data.obs_dim != env.obs_dim() || data.act_dim != env.act_dim() {
        bail!(
            "the dataset has obs/act dims {}/{}, {env} has {}/{}",
            data.obs_dim,
            data.act_dim,
            env.obs_dim(),
            env.act_dim()
        );
    }
    tch::manual_seed(seed as i64);
    let mut rng = StdRng::seed_from_u64(seed);
    let arrays = Arrays::new(data);
    let clip = prefs.clip_len as i64;

    // Reward model.
    let mut order: Vec<usize> = (0..prefs.pairs.len()).collect();
    order.shuffle(&mut rng);
    let n_hold = ((order.len() as f64 * rm_cfg.holdout).round() as usize).max(1);
    let (held, train) = order.split_at(n_hold);
    let gather = |ids: &[usize]| {
        let s1: Vec<i64> = ids.iter().map(|&i| prefs.pairs[i].0 as i64).collect();
        let s2: Vec<i64> = ids.iter().map(|&i| prefs.pairs[i].1 as i64).collect();
        let y: Vec<f32> = ids.iter().map(|&i| prefs.labels[i] as f32).collect();
        (
            arrays.clips(&s1, clip),
            arrays.clips(&s2, clip),
            Tensor::from_slice(&y),
        )
    };
    let (h1, h2, hy) = gather(held);
    let true_acc = held
        .iter()
        .filter(|&&i| (prefs.probabilities[i] > 0.5) == (prefs.labels[i] == 1))
        .count() as f64
        / held.len() as f64;
    let rm = RewardModel::new(&rm_cfg.hidden, data.obs_dim, data.act_dim);
    let mut opt = Adam::new(rm.params(), rm_cfg.lr);
    let heldout = |rm: &RewardModel| {
        no_grad(|| {
            let (a, b) = (rm.clip_sums(&h1), rm.clip_sums(&h2));
            (
                bt_loss(&a, &b, &hy).double_value(&[]),
                accuracy(&a, &b, &hy),
            )
        })
    };
    let mut best = (f64::INFINITY, 0.0, vec![0f32; rm.spec.num_params()]);
    let (mut since_best, mut steps) = (0, 0);
    while steps < rm_cfg.max_steps {
        let batch: Vec<usize> = (0..rm_cfg.batch_pairs)
            .map(|_| train[rand::Rng::random_range(&mut rng, 0..train.len())])
            .collect();
        let (a, b, y) = gather(&batch);
        rm.step(&mut opt, &a, &b, &y);
        steps += 1;
        if steps % rm_cfg.eval_every == 0 {
            let (loss, acc) = heldout(&rm);
            tracing::info!(
                step = steps,
                heldout_loss = loss,
                heldout_accuracy = acc,
                "reward model"
            );
            if loss < best.0 {
                write_flat(&rm.params(), &mut best.2)?;
                best.0 = loss;
                best.1 = acc;
                since_best = 0;
            } else {
                since_best += 1;
                if since_best >= rm_cfg.patience {
                    break;
                }
            }
        }
    }
    if best.0.is_infinite() {
        let (loss, acc) = heldout(&rm);
        write_flat(&rm.params(), &mut best.2)?;
        best = (loss, acc, best.2);
    }
    let env_name = env.to_string();
    let save = |kind: ModelKind,
                spec: &prc_common::nets::MlpSpec,
                params: Vec<f32>,
                name: &str|
     -> Result<()> {
        MlpFile {
            kind,
            env: env_name.clone(),
            obs_dim: data.obs_dim,
            act_dim: data.act_dim,
            spec: spec.clone(),
            params,
        }
        .save(&out_dir.join(name), Existing::Refuse)
        .with_context(|| format!("save {name}"))
    };
    save(
        ModelKind::RewardModel,
        &rm.spec,
        best.2.clone(),
        "reward_model.safetensors",
    )?;
    let reward_steps = steps;

    // Behaviour clones on all transitions, with a held-out share.
    let mut idx: Vec<i64> = (0..data.len as i64).collect();
    idx.shuffle(&mut rng);
    let n_hold = ((idx.len() as f64 * bc_cfg.holdout).round() as usize).max(1);
    let (held_idx, train_idx) = idx.split_at(n_hold);
    let held_t = Tensor::from_slice(held_idx);
    let (ho, ha) = (
        arrays.obs.index_select(0, &held_t),
        arrays.act.index_select(0, &held_t),
    );
    let sample = |rng: &mut StdRng| {
        let b: Vec<i64> = (0..bc_cfg.batch_size)
            .map(|_| train_idx[rand::Rng::random_range(rng, 0..train_idx.len())])
            .collect();
        let t = Tensor::from_slice(&b);
        (
            arrays.obs.index_select(0, &t),
            arrays.act.index_select(0, &t),
        )
    };
    let det = DeterministicClone::new(&bc_cfg.hidden, data.obs_dim, data.act_dim);
    let mut opt = Adam::new(det.params(), bc_cfg.lr);
    let (det_best, det_steps) = fit(
        bc_cfg,
        &mut rng,
        &det.params(),
        |rng| {
            let (o, a) = sample(rng);
            det.step(&mut opt, &o, &a, bc_cfg.loss);
        },
        || no_grad(|| deterministic_loss(&det.forward(&ho), &ha, BcLoss::L2).double_value(&[])),
    )?;
    save(
        ModelKind::DeterministicClone,
        &det.spec,
        det_best.1,
        "clone.safetensors",
    )?;

    let gauss = GaussianClone::new(
        &bc_cfg.hidden,
        data.obs_dim,
        data.act_dim,
        bc_cfg.squashed_gaussian,
    );
    let mut opt = Adam::new(gauss.params(), bc_cfg.lr);
    let (g_best, g_steps) = fit(
        bc_cfg,
        &mut rng,
        &gauss.params(),
        |rng| {
            let (o, a) = sample(rng);
            gauss.step(&mut opt, &o, &a);
        },
        || no_grad(|| gauss.nll(&ho, &ha).double_value(&[])),
    )?;
    save(
        if gauss.squashed {
            ModelKind::TanhGaussianClone
        } else {
            ModelKind::GaussianClone
        },
        &gauss.spec,
        g_best.1,
        "gaussian_clone.safetensors",
    )?;

    let report = PretrainReport {
        env: env.to_string(),
        dataset_hash: hash,
        pairs_train: train.len(),
        pairs_heldout: held.len(),
        reward_steps,
        reward_heldout_loss: best.0,
        reward_heldout_accuracy: best.1,
        true_reward_heldout_accuracy: true_acc,
        clone_steps: det_steps,
        clone_heldout_action_error: det_best.0,
        gaussian_steps: g_steps,
        gaussian_heldout_nll: g_best.0,
    };
    crate::report::write_json_atomic(&out_dir.join("pretrain.json"), &report, Existing::Refuse)?;
    let _ = (Kind::Float, Device::Cpu);
    Ok(report)
}

/// Steps `step` until `max_steps` or until the held-out figure stops improving; returns the best
/// (held-out figure, flat parameters) and the steps taken.
fn fit(
    cfg: &BcConfig,
    rng: &mut StdRng,
    params: &[Tensor],
    mut step: impl FnMut(&mut StdRng),
    heldout: impl Fn() -> f64,
) -> Result<((f64, Vec<f32>), usize)> {
    let n: usize = params.iter().map(|p| p.numel()).sum();
    let mut best = (f64::INFINITY, vec![0f32; n]);
    let (mut since_best, mut steps) = (0, 0);
    while steps < cfg.max_steps {
        step(rng);
        steps += 1;
        if steps % cfg.eval_every == 0 || steps == cfg.max_steps {
            let v = heldout();
            if v < best.0 {
                best.0 = v;
                write_flat(params, &mut best.1)?;
                since_best = 0;
            } else {
                since_best += 1;
                if since_best >= cfg.patience {
                    break;
                }
            }
        }
    }
    Ok((best, steps))
}
