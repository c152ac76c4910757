//! Step 1 of PRC (docs/methods.md): from a trajectory dataset and its preference set, fit the reward model
//! û, the deterministic clone π_b⁰ and the Gaussian clone π_b, each with a held-out split and early
//! stopping, and report their validation figures. One reward model per (dataset, seed) serves PRC and the
//! baselines.

use std::path::Path;

use anyhow::{Context, Result, bail};
use prc_common::data::D4rlDataset;
use prc_common::data::prefs::PreferenceSet;
use prc_common::env::EnvId;
use prc_common::nets::file::{MlpFile, ModelKind};
use prc_common::output::Existing;
use prc_common::rng::ChaCha12Rng;
use rand::SeedableRng;
use rand::seq::SliceRandom;
use serde::{Deserialize, Serialize};

use crate::algo::bc::{BcLoss, BehaviourClone, CloneKind};
use crate::algo::reward_model::{RewardModel, RewardModelConfig};
use crate::nn::InitRng;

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

#[derive(Clone, Debug, Serialize, serde::Deserialize)]
pub struct PretrainReport {
    pub env: String,
    pub dataset_hash: String,
    pub pairs_train: usize,
    pub pairs_heldout: usize,
    pub reward_steps: usize,
    pub reward_heldout_loss: f64,
    /// Preference accuracy of û on held-out pairs.
    pub reward_heldout_accuracy: f64,
    /// Accuracy of the true-reward Bradley–Terry predictor on the same pairs (the ceiling); none when
    /// every held-out label is "equal".
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub true_reward_heldout_accuracy: Option<f64>,
    /// For labels that are not the dataset's own synthetic ones (no probabilities: people's), the
    /// share of all pairs with a preference on which the dataset's true reward agrees with them.
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub labels_true_reward_agreement: Option<f64>,
    pub clone_steps: usize,
    /// Mean ‖π_b⁰(s) − a‖₂ on held-out transitions.
    pub clone_heldout_action_error: f64,
    pub gaussian_steps: usize,
    pub gaussian_heldout_nll: f64,
}

/// The dataset's [s, a] rows in f32 (clip rows are consecutive rows), and its observations and
/// actions apart (for the clones).
struct Rows {
    sa: Vec<f32>,
    obs: Vec<f32>,
    act: Vec<f32>,
    width: usize,
}

impl Rows {
    fn new(d: &D4rlDataset) -> Self {
        Rows {
            sa: crate::datasets::io::sa_rows(d),
            obs: d.observations.iter().map(|&x| x as f32).collect(),
            act: d.actions.iter().map(|&x| x as f32).collect(),
            width: d.obs_dim + d.act_dim,
        }
    }

    /// Appends to `out` the rows of clip 1 of every pair in `ids`, then those of clip 2.
    fn clip_pairs(&self, prefs: &PreferenceSet, ids: &[usize], out: &mut Vec<f32>) {
        let w = self.width;
        for second in [false, true] {
            for &i in ids {
                let s = if second {
                    prefs.pairs[i].1
                } else {
                    prefs.pairs[i].0
                } as usize;
                out.extend_from_slice(&self.sa[s * w..(s + prefs.clip_len_of(i)) * w]);
            }
        }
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
    let hash = check_inputs(data, prefs, env)?;
    let mut rng = ChaCha12Rng::seed_from_u64(seed);
    // The three models' initial weights, drawn in turn.
    let mut init = InitRng::new(seed);
    let rows = Rows::new(data);
    let save = |kind: ModelKind, spec: &prc_common::nets::MlpSpec, params: Vec<f32>, name: &str| {
        MlpFile {
            kind,
            env: env.to_string(),
            obs_dim: data.obs_dim,
            act_dim: data.act_dim,
            spec: spec.clone(),
            params,
        }
        .save(&out_dir.join(name), Existing::Refuse)
        .with_context(|| format!("save {name}"))
    };

    let reward = fit_reward_model(data, prefs, &rows, rm_cfg, &mut rng, &mut init);
    save(
        ModelKind::RewardModel,
        &reward.spec,
        reward.best.2,
        "reward_model.safetensors",
    )?;
    let clones = fit_clones(data, &rows, bc_cfg, &mut rng, &mut init);
    save(
        ModelKind::DeterministicClone,
        &clones.det_spec,
        clones.det_best.2,
        "clone.safetensors",
    )?;
    let g_kind = if bc_cfg.squashed_gaussian {
        ModelKind::TanhGaussianClone
    } else {
        ModelKind::GaussianClone
    };
    save(
        g_kind,
        &clones.g_spec,
        clones.g_best.2,
        "gaussian_clone.safetensors",
    )?;

    let report = PretrainReport {
        env: env.to_string(),
        dataset_hash: hash,
        pairs_train: reward.pairs_train,
        pairs_heldout: reward.pairs_heldout,
        reward_steps: reward.steps,
        reward_heldout_loss: reward.best.0,
        reward_heldout_accuracy: reward.best.1,
        true_reward_heldout_accuracy: reward.true_acc,
        labels_true_reward_agreement: reward.agreement,
        clone_steps: clones.det_steps,
        clone_heldout_action_error: clones.det_best.0,
        gaussian_steps: clones.g_steps,
        gaussian_heldout_nll: clones.g_best.0,
    };
    crate::run::report::write_json_atomic(
        &out_dir.join("pretrain.json"),
        &report,
        Existing::Refuse,
    )?;
    Ok(report)
}

/// The preference set was drawn from this dataset, has enough pairs to hold some out, and both are of
/// `env`'s dimensions; returns the dataset's content hash.
fn check_inputs(data: &D4rlDataset, prefs: &PreferenceSet, env: EnvId) -> Result<String> {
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
    Ok(hash)
}

/// A fitted model: the best held-out check's (figure, second figure, parameters).
type Best = (f64, f64, Vec<f32>);

struct RewardFit {
    spec: prc_common::nets::MlpSpec,
    best: Best,
    steps: usize,
    pairs_train: usize,
    pairs_heldout: usize,
    /// The true reward's accuracy on the held-out pairs: the ceiling û is measured against.
    true_acc: Option<f64>,
    agreement: Option<f64>,
}

/// The true reward's accuracy on the held-out pairs (the ceiling), and, for labels from elsewhere
/// (no probabilities: people's), how often it agrees with them over every pair.
fn true_reward_checks(
    data: &D4rlDataset,
    prefs: &PreferenceSet,
    held: &[usize],
) -> (Option<f64>, Option<f64>) {
    let first = prefs.true_reward_prefers_first(&data.rewards);
    let agreement = match prefs.probabilities {
        Some(_) => None,
        None => prefs.agreement(&first, 0..prefs.pairs.len()),
    };
    (prefs.agreement(&first, held.iter().copied()), agreement)
}

/// The reward model on a shuffled train / held-out split of the pairs, early-stopped on held-out loss.
fn fit_reward_model(
    data: &D4rlDataset,
    prefs: &PreferenceSet,
    rows: &Rows,
    rm_cfg: &RewardModelConfig,
    rng: &mut ChaCha12Rng,
    init: &mut InitRng,
) -> RewardFit {
    let mut order: Vec<usize> = (0..prefs.pairs.len()).collect();
    order.shuffle(rng);
    let n_hold = ((order.len() as f64 * rm_cfg.holdout).round() as usize).max(1);
    let (held, train) = order.split_at(n_hold);
    let (true_acc, agreement) = true_reward_checks(data, prefs, held);
    let held_labels: Vec<f32> = held.iter().map(|&i| prefs.labels[i].target()).collect();
    let len_of = |i: usize| prefs.clip_len_of(i) as u32;
    let held_lens: Vec<u32> = held.iter().map(|&i| len_of(i)).collect();
    let mut rm = RewardModel::new(
        rm_cfg,
        data.obs_dim,
        data.act_dim,
        prefs.clip_len_range().1,
        rm_cfg.batch_pairs,
        init,
    );
    let mut batch = Vec::with_capacity(train.len());
    let mut batch_rows = vec![];
    let mut labels = vec![];
    let mut lens = vec![];
    let (best, steps) = fit(
        Budget {
            label: "reward model",
            max_steps: rm_cfg.max_steps,
            eval_every: rm_cfg.eval_every,
            patience: rm_cfg.patience,
        },
        rng,
        |rm: &mut RewardModel, rng| {
            batch.clear();
            batch.extend(
                (0..rm_cfg.batch_pairs)
                    .map(|_| train[rand::Rng::random_range(rng, 0..train.len())]),
            );
            labels.clear();
            labels.extend(batch.iter().map(|&i| prefs.labels[i].target()));
            lens.clear();
            lens.extend(batch.iter().map(|&i| len_of(i)));
            batch_rows.clear();
            rows.clip_pairs(prefs, &batch, &mut batch_rows);
            rm.step(&batch_rows, &lens, &labels);
        },
        |step, rm: &mut RewardModel| {
            let (loss, acc) = rm.evaluate(&held_lens, &held_labels, |first, count, out| {
                out.clear();
                rows.clip_pairs(prefs, &held[first..first + count], out);
            });
            tracing::info!(
                step,
                heldout_loss = loss,
                heldout_accuracy = acc,
                "reward model"
            );
            (loss, acc, rm.params().to_vec())
        },
        &mut rm,
    );
    RewardFit {
        spec: rm.spec.clone(),
        best,
        steps,
        pairs_train: train.len(),
        pairs_heldout: held.len(),
        true_acc,
        agreement,
    }
}

struct CloneFits {
    det_spec: prc_common::nets::MlpSpec,
    det_best: Best,
    det_steps: usize,
    g_spec: prc_common::nets::MlpSpec,
    g_best: Best,
    g_steps: usize,
}

/// The deterministic and the Gaussian clone on all transitions, with a held-out share.
fn fit_clones(
    data: &D4rlDataset,
    rows: &Rows,
    bc_cfg: &BcConfig,
    rng: &mut ChaCha12Rng,
    init: &mut InitRng,
) -> CloneFits {
    let mut idx: Vec<usize> = (0..data.len).collect();
    idx.shuffle(rng);
    let n_hold = ((idx.len() as f64 * bc_cfg.holdout).round() as usize).max(1);
    let (held_idx, train_idx) = idx.split_at(n_hold);
    let (o, a) = (data.obs_dim, data.act_dim);
    let gather = |ids: &[usize], obs: &mut Vec<f32>, act: &mut Vec<f32>| {
        obs.clear();
        act.clear();
        for &i in ids {
            obs.extend_from_slice(&rows.obs[i * o..(i + 1) * o]);
            act.extend_from_slice(&rows.act[i * a..(i + 1) * a]);
        }
    };
    let (mut ho, mut ha) = (vec![], vec![]);
    gather(held_idx, &mut ho, &mut ha);
    let fit_clone = |label: &str, kind: CloneKind, rng: &mut ChaCha12Rng, init: &mut InitRng| {
        let mut clone = BehaviourClone::new(
            kind,
            &bc_cfg.hidden,
            o,
            a,
            bc_cfg.lr,
            bc_cfg.batch_size,
            init,
        );
        let (mut bo, mut ba, mut ids) = (vec![], vec![], vec![]);
        let (best, steps) = fit(
            Budget {
                label,
                max_steps: bc_cfg.max_steps,
                eval_every: bc_cfg.eval_every,
                patience: bc_cfg.patience,
            },
            rng,
            |clone: &mut BehaviourClone, rng| {
                ids.clear();
                ids.extend(
                    (0..bc_cfg.batch_size)
                        .map(|_| train_idx[rand::Rng::random_range(rng, 0..train_idx.len())]),
                );
                gather(&ids, &mut bo, &mut ba);
                clone.step(&bo, &ba, bc_cfg.batch_size);
            },
            |_, c: &mut BehaviourClone| (c.heldout(&ho, &ha), 0.0, c.params().to_vec()),
            &mut clone,
        );
        (clone.spec.clone(), best, steps)
    };
    let (det_spec, det_best, det_steps) =
        fit_clone("clone", CloneKind::Deterministic(bc_cfg.loss), rng, init);
    let squashed = bc_cfg.squashed_gaussian;
    let (g_spec, g_best, g_steps) = fit_clone(
        "gaussian clone",
        CloneKind::Gaussian { squashed },
        rng,
        init,
    );
    CloneFits {
        det_spec,
        det_best,
        det_steps,
        g_spec,
        g_best,
        g_steps,
    }
}

/// How long one model of step 1 trains: at most `max_steps`, checked every `eval_every`, stopped after
/// `patience` checks without improvement; `label` names its progress bar.
struct Budget<'a> {
    label: &'a str,
    max_steps: usize,
    eval_every: usize,
    patience: usize,
}

/// Steps `step` until `max_steps` or until the held-out figure (the first of what `heldout` returns
/// every `eval_every` steps) stops improving for `patience` checks; returns the best check's
/// (figure, second figure, parameters) and the steps taken.
fn fit<M>(
    budget: Budget,
    rng: &mut ChaCha12Rng,
    mut step: impl FnMut(&mut M, &mut ChaCha12Rng),
    mut heldout: impl FnMut(usize, &mut M) -> (f64, f64, Vec<f32>),
    model: &mut M,
) -> ((f64, f64, Vec<f32>), usize)
where
    M: ?Sized,
{
    let Budget {
        label,
        max_steps,
        eval_every,
        patience,
    } = budget;
    let mut best = (f64::INFINITY, 0.0, vec![]);
    let (mut since_best, mut steps) = (0, 0);
    // Drawn only: the held-out checks already log a line each.
    let mut bar = crate::run::progress::Bar::drawn_only(label, max_steps as u64, "steps");
    while steps < max_steps {
        step(model, rng);
        steps += 1;
        if steps % 64 == 0 {
            bar.set(steps as u64);
        }
        if steps % eval_every == 0 || steps == max_steps {
            let check = heldout(steps, model);
            bar.note(format!("held-out {:.4}", check.0));
            if check.0 < best.0 {
                best = check;
                since_best = 0;
            } else {
                since_best += 1;
                if since_best >= patience {
                    break;
                }
            }
        }
    }
    if best.2.is_empty() {
        best = heldout(steps, model);
    }
    (best, steps)
}

/// The marker kinds of step 1's directory and of the true-reward fit's (`prc_common::output::MARKER`).
const MODELS_KIND: &str = "step1-models";
const TRUE_FIT_KIND: &str = "true-reward-fit";

/// Step 1 from files: reads `dataset` and its preference file, trains, and writes the models and
/// `pretrain.json` to `out_dir` (a new or empty directory, or any directory with `force`), all at once:
/// a failure leaves no half-written model set.
#[allow(clippy::too_many_arguments)]
pub fn pretrain_dir(
    dataset: &std::path::Path,
    prefs: &std::path::Path,
    out_dir: &std::path::Path,
    env: Option<prc_common::env::EnvId>,
    rm: &RewardModelConfig,
    bc: &BcConfig,
    seed: u64,
    force: bool,
) -> Result<PretrainReport> {
    use prc_common::output::{Existing, PendingDir};
    // An empty directory (made by the user for the models) may be filled; a step-1 directory made
    // before is replaced only when forced; anything else is refused, before any work.
    let existing = Existing::from_force(force);
    prc_common::output::check_dir(out_dir, existing, MODELS_KIND, &[dataset, prefs])?;
    let data = prc_common::data::read_any(dataset)?;
    data.check_action_range(dataset)?;
    let set = crate::datasets::prefs::read_for(prefs, &data)?;
    let env = crate::datasets::io::dataset_env(env, &data, dataset)?;
    let out = PendingDir::create(out_dir, existing, MODELS_KIND)?;
    let report = pretrain(&data, &set, env, rm, bc, seed, out.path())
        .with_context(|| format!("pretrain on {} with {}", dataset.display(), prefs.display()))?;
    out.commit()?;
    Ok(report)
}

/// `true-fit.json`: how well the reward model regressed on the true rewards fits held-out transitions.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct TrueRewardFit {
    pub env: String,
    pub dataset_hash: String,
    pub transitions_train: usize,
    pub transitions_heldout: usize,
    pub steps: usize,
    /// Mean squared error on held-out transitions, in the [-1, 1] scale of the targets.
    pub heldout_mse: f64,
    /// 1 − MSE / variance of the held-out targets.
    pub heldout_r2: f64,
}

/// The paper's Figure 3 control: the reward model's network (same spec and initialisation) fitted by
/// regression to the dataset's true rewards mapped to [-1, 1] with the dataset's min and max (the scale
/// the preference labels use), on a shuffled 90 / 10 split of the transitions, early-stopped on held-out
/// error. Writes `reward_model.safetensors` and `true-fit.json` into `out_dir` (new or empty, or any
/// directory with `force`), all at once.
pub fn fit_true_reward_dir(
    dataset: &Path,
    out_dir: &Path,
    env: Option<EnvId>,
    rm_cfg: &RewardModelConfig,
    seed: u64,
    force: bool,
) -> Result<TrueRewardFit> {
    use prc_common::output::PendingDir;
    let existing = Existing::from_force(force);
    prc_common::output::check_dir(out_dir, existing, TRUE_FIT_KIND, &[dataset])?;
    let data = prc_common::data::read_any(dataset)?;
    let env = crate::datasets::io::dataset_env(env, &data, dataset)?;
    if data.len < 20 {
        bail!(
            "{}: {} transitions; at least 20 are needed for a held-out split",
            dataset.display(),
            data.len
        );
    }
    let out = PendingDir::create(out_dir, existing, TRUE_FIT_KIND)?;
    let fit = fit_true_reward(&data, env, rm_cfg, seed, out.path())
        .with_context(|| format!("true-reward fit on {}", dataset.display()))?;
    out.commit()?;
    Ok(fit)
}

/// The true rewards mapped to [-1, 1] by the dataset's min and max, on a shuffled train / held-out split
/// of the transitions.
struct RewardTargets {
    y: Vec<f32>,
    train: Vec<usize>,
    held_rows: Vec<f32>,
    held_y: Vec<f32>,
    held_variance: f64,
}

impl RewardTargets {
    fn split(data: &D4rlDataset, rows: &Rows, holdout: f64, rng: &mut ChaCha12Rng) -> Self {
        let (lo, hi) = data
            .rewards
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &r| {
                (lo.min(r), hi.max(r))
            });
        let span = if hi > lo { hi - lo } else { 1.0 };
        let y: Vec<f32> = data
            .rewards
            .iter()
            .map(|&r| (2.0 * (r - lo) / span - 1.0) as f32)
            .collect();
        let mut order: Vec<usize> = (0..data.len).collect();
        order.shuffle(rng);
        let n_hold = ((data.len as f64 * holdout).round() as usize).max(1);
        let (held, train) = order.split_at(n_hold);
        let w = rows.width;
        let held_rows: Vec<f32> = held
            .iter()
            .flat_map(|&i| rows.sa[i * w..(i + 1) * w].iter().copied())
            .collect();
        let held_y: Vec<f32> = held.iter().map(|&i| y[i]).collect();
        let mean_y = held_y.iter().map(|&v| v as f64).sum::<f64>() / held_y.len() as f64;
        let held_variance = held_y
            .iter()
            .map(|&v| (v as f64 - mean_y).powi(2))
            .sum::<f64>()
            / held_y.len() as f64;
        RewardTargets {
            y,
            train: train.to_vec(),
            held_rows,
            held_y,
            held_variance,
        }
    }
}

fn fit_true_reward(
    data: &D4rlDataset,
    env: EnvId,
    rm_cfg: &RewardModelConfig,
    seed: u64,
    out_dir: &Path,
) -> Result<TrueRewardFit> {
    let mut rng = ChaCha12Rng::seed_from_u64(seed);
    let rows = Rows::new(data);
    let targets = RewardTargets::split(data, &rows, rm_cfg.holdout, &mut rng);
    let (train, w) = (&targets.train, rows.width);
    // Minibatches of as many transitions as a preference minibatch has clip steps on one side.
    let batch = rm_cfg.batch_pairs * 20;
    let mut rm = RewardModel::new(
        rm_cfg,
        data.obs_dim,
        data.act_dim,
        20,
        rm_cfg.batch_pairs,
        &mut InitRng::new(seed),
    );
    let (mut batch_rows, mut batch_y) = (Vec::with_capacity(batch * w), Vec::with_capacity(batch));
    let (best, steps) = fit(
        Budget {
            label: "true-reward fit",
            max_steps: rm_cfg.max_steps,
            eval_every: rm_cfg.eval_every,
            patience: rm_cfg.patience,
        },
        &mut rng,
        |rm: &mut RewardModel, rng| {
            batch_rows.clear();
            batch_y.clear();
            for _ in 0..batch {
                let i = train[rand::Rng::random_range(rng, 0..train.len())];
                batch_rows.extend_from_slice(&rows.sa[i * w..(i + 1) * w]);
                batch_y.push(targets.y[i]);
            }
            rm.regress_step(&batch_rows, &batch_y);
        },
        |step, rm: &mut RewardModel| {
            let mse = rm.regression_error(&targets.held_rows, &targets.held_y);
            let r2 = 1.0 - mse / targets.held_variance.max(1e-12);
            tracing::info!(step, heldout_mse = mse, heldout_r2 = r2, "true-reward fit");
            (mse, r2, rm.params().to_vec())
        },
        &mut rm,
    );
    MlpFile {
        kind: ModelKind::RewardModel,
        env: env.to_string(),
        obs_dim: data.obs_dim,
        act_dim: data.act_dim,
        spec: rm.spec.clone(),
        params: best.2,
    }
    .save(&out_dir.join("reward_model.safetensors"), Existing::Refuse)
    .context("save reward_model.safetensors")?;
    let report = TrueRewardFit {
        env: env.to_string(),
        dataset_hash: data.content_hash(),
        transitions_train: train.len(),
        transitions_heldout: targets.held_y.len(),
        steps,
        heldout_mse: best.0,
        heldout_r2: best.1,
    };
    crate::run::report::write_json_atomic(
        &out_dir.join("true-fit.json"),
        &report,
        Existing::Refuse,
    )?;
    Ok(report)
}
