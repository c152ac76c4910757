//! `prc-learner offline`: the offline baselines of the paper's table, on the same dataset as PRC.
//!
//! - `--method oracle-iql`: IQL on the dataset's true rewards (scaled as the IQL locomotion recipe does);
//!   the upper bound.
//! - `--method rm-iql`: IQL on the dataset relabelled with û (the same reward model PRC uses).
//! - `--method ipl`: IPL on the preference pairs, with the whole dataset (rewards unused) as unlabelled
//!   data.
//!
//! Evaluations (deterministic action, true reward) every `--eval-every` gradient steps. Everything is
//! written to a hidden temporary directory and renamed to `--run-dir` when the run is complete, so a run
//! directory with a `summary.json` is always whole.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::{Args, ValueEnum};
use plotters::style::RGBColor;
use prc_common::data::D4rlDataset;
use prc_common::env::{Env, EnvId};
use prc_common::nets::file::{MlpFile, ModelKind};
use prc_common::nets::inference::MlpForward;
use prc_common::score::normalized_score;
use rand::SeedableRng;
use serde::Serialize;

use super::Verdict;
use crate::eval::play_episodes;
use crate::ipl::{Clips, Ipl, IplConfig};
use crate::iql::{Iql, IqlConfig, Nets, Transitions, locomotion_reward_scale};
use crate::report::{MetricsLog, Series, line_plot, write_json_atomic};
use crate::table;

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum OfflineMethod {
    /// IQL on the true rewards (upper bound).
    OracleIql,
    /// IQL on the dataset relabelled with the reward model û.
    RmIql,
    /// Inverse Preference Learning on the preference pairs (no reward model).
    Ipl,
}

impl OfflineMethod {
    pub fn name(self) -> &'static str {
        match self {
            OfflineMethod::OracleIql => "oracle-iql",
            OfflineMethod::RmIql => "rm-iql",
            OfflineMethod::Ipl => "ipl",
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Normalize {
    /// The IQL recipe for the oracle's true rewards; none for û (already O(1)).
    Auto,
    On,
    Off,
}

#[derive(Debug, Args)]
pub struct OfflineArgs {
    #[arg(long, value_enum)]
    pub method: OfflineMethod,
    #[arg(long)]
    pub dataset: PathBuf,
    /// û from `pretrain` (rm-iql).
    #[arg(long)]
    pub reward_model: Option<PathBuf>,
    /// Preference file of the dataset (ipl).
    #[arg(long)]
    pub prefs: Option<PathBuf>,
    /// Output directory (created; must be new or empty).
    #[arg(long)]
    pub run_dir: PathBuf,
    /// Env to evaluate on; default: the env recorded in the dataset.
    #[arg(long)]
    pub env: Option<EnvId>,
    /// Gradient steps (the IQL recipe runs 1M).
    #[arg(long, default_value_t = 50_000)]
    pub steps: usize,
    #[arg(long, default_value_t = 5_000)]
    pub eval_every: usize,
    #[arg(long, default_value_t = 10)]
    pub eval_episodes: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Reward scaling 1000 / (max − min episode return) of the IQL recipe (iql methods).
    #[arg(long, value_enum, default_value = "auto")]
    pub normalize_reward: Normalize,
    /// Hidden layers of every network.
    #[arg(long, value_delimiter = ',', default_value = "256,256")]
    pub hidden: Vec<usize>,
}

#[derive(Debug, Serialize)]
struct EvalRow {
    gradient_steps: usize,
    return_mean: f64,
    return_std: f64,
    length_mean: f64,
    score: f64,
}

#[derive(Debug, Serialize)]
pub struct OfflineSummary {
    env: String,
    method: OfflineMethod,
    seed: u64,
    dataset: String,
    transitions: usize,
    reward_scale: f64,
    gradient_steps: usize,
    wall_seconds: f64,
    /// Gradient steps per second of the training loop (evaluations included, loading excluded).
    steps_per_second: f64,
    best_eval_return: f64,
    final_eval_return: f64,
    best_score: f64,
    final_score: f64,
    evaluations: usize,
    /// Always false: a run that stops early leaves no summary. Kept for the pipeline's reader.
    stopped_early: bool,
}

enum Learner {
    Iql(Box<Iql>),
    Ipl(Box<Ipl>, Clips),
}

impl Learner {
    fn nets(&self) -> &Nets {
        match self {
            Learner::Iql(l) => &l.nets,
            Learner::Ipl(l, _) => &l.nets,
        }
    }
}

/// û(s, a) for every step of the dataset (batched native forward pass).
fn relabel(d: &D4rlDataset, model: &MlpFile) -> Result<Vec<f64>> {
    const CHUNK: usize = 1024;
    let mut net = MlpForward::new(&model.spec, CHUNK);
    net.load_flat(&model.params)?;
    let width = d.obs_dim + d.act_dim;
    let mut sa = vec![0f32; CHUNK * width];
    let mut out = Vec::with_capacity(d.len);
    for start in (0..d.len).step_by(CHUNK) {
        let n = CHUNK.min(d.len - start);
        for (k, row) in sa.chunks_exact_mut(width).take(n).enumerate() {
            let i = start + k;
            for (x, &v) in row
                .iter_mut()
                .zip(d.observation(i).iter().chain(d.action(i)))
            {
                *x = v as f32;
            }
        }
        out.extend(net.forward(&sa[..n * width], n).iter().map(|&r| r as f64));
    }
    Ok(out)
}

fn evaluate(env_id: EnvId, nets: &Nets, episodes: usize, seed: u64) -> Result<(f64, f64, f64)> {
    let mut flat = vec![0f32; nets.num_policy_params()];
    nets.write_policy(&mut flat);
    let mut net = MlpForward::new(&nets.actor_spec, 1);
    net.load_flat(&flat)?;
    let mut env = Env::new(env_id, seed)?;
    let eps = play_episodes(&mut env, episodes, |obs, exec| {
        for (e, &x) in exec.iter_mut().zip(net.forward(obs, 1)) {
            *e = x.clamp(-1.0, 1.0) as f64;
        }
    });
    let n = eps.len().max(1) as f64;
    let mean = eps.iter().map(|e| e.0).sum::<f64>() / n;
    let std = (eps.iter().map(|e| (e.0 - mean).powi(2)).sum::<f64>() / n).sqrt();
    let len = eps.iter().map(|e| e.1 as f64).sum::<f64>() / n;
    Ok((mean, std, len))
}

pub fn run(a: &OfflineArgs) -> Result<Verdict> {
    if a.steps == 0 || a.eval_every == 0 || a.eval_episodes == 0 || a.hidden.is_empty() {
        bail!("--steps, --eval-every, --eval-episodes and --hidden must be positive");
    }
    let summary = train(a)?;
    let mut rows = vec![
        vec!["method".into(), a.method.name().into()],
        vec![
            "gradient steps".into(),
            format!(
                "{} ({:.0}/s)",
                summary.gradient_steps, summary.steps_per_second
            ),
        ],
    ];
    rows.extend(super::eval_rows(
        (summary.best_eval_return, summary.best_score),
        (summary.final_eval_return, summary.final_score),
    ));
    print!(
        "{}",
        table::render(&["run", &a.run_dir.display().to_string()], &rows)
    );
    Ok(Verdict::Pass)
}

/// Trains and writes the run directory; returns its summary.
pub fn train(a: &OfflineArgs) -> Result<OfflineSummary> {
    let started = Instant::now();
    if a.run_dir.exists() && std::fs::read_dir(&a.run_dir)?.next().is_some() {
        bail!(
            "--run-dir {}: already holds files (a previous run?); choose a new directory",
            a.run_dir.display()
        );
    }
    let data = prc_common::data::read_any(&a.dataset)?;
    let env = super::dataset_env(a.env, &data, &a.dataset)?;
    if data.obs_dim != env.obs_dim() || data.act_dim != env.act_dim() {
        bail!(
            "{}: observations of {} and actions of {} values, {env} has {} and {}",
            a.dataset.display(),
            data.obs_dim,
            data.act_dim,
            env.obs_dim(),
            env.act_dim()
        );
    }
    tch::manual_seed(a.seed as i64);

    // Rewards: true (oracle), û (rm-iql); IPL reads none (they only fill the unused column).
    let (rewards, normalize_default) = match a.method {
        OfflineMethod::OracleIql => (data.rewards.clone(), true),
        OfflineMethod::RmIql => {
            let path = a
                .reward_model
                .as_ref()
                .context("--method rm-iql needs --reward-model (from `pretrain`)")?;
            let model = MlpFile::load(path, ModelKind::RewardModel, env)?;
            (relabel(&data, &model)?, false)
        }
        OfflineMethod::Ipl => (vec![0.0; data.len], false),
    };
    let normalize = match a.normalize_reward {
        Normalize::Auto => normalize_default,
        Normalize::On => true,
        Normalize::Off => false,
    } && a.method != OfflineMethod::Ipl;
    let scale = if normalize {
        locomotion_reward_scale(&rewards, &data.terminals, &data.timeouts)
    } else {
        1.0
    };
    let scaled: Vec<f64> = rewards.iter().map(|r| r * scale).collect();
    let transitions = Transitions::from_dataset(&data, &scaled)
        .with_context(|| format!("{}", a.dataset.display()))?;
    let mut learner = match a.method {
        OfflineMethod::OracleIql | OfflineMethod::RmIql => Learner::Iql(Box::new(Iql::new(
            IqlConfig {
                hidden: a.hidden.clone(),
                steps: a.steps,
                ..IqlConfig::default()
            },
            env.obs_dim(),
            env.act_dim(),
        ))),
        OfflineMethod::Ipl => {
            let path = a
                .prefs
                .as_ref()
                .context("--method ipl needs --prefs (from `prefs build` for this dataset)")?;
            let prefs = super::prefs::read(path)?;
            let clips = Clips::new(&data, &prefs)
                .with_context(|| format!("{} with {}", path.display(), a.dataset.display()))?;
            Learner::Ipl(
                Box::new(Ipl::new(
                    IplConfig {
                        hidden: a.hidden.clone(),
                        ..IplConfig::default()
                    },
                    env.obs_dim(),
                    env.act_dim(),
                )),
                clips,
            )
        }
    };
    tracing::info!(
        method = a.method.name(),
        transitions = transitions.len,
        reward_scale = scale,
        "offline training on {}",
        a.dataset.display()
    );

    let tmp = prc_common::data::d4rl::temp_path(&a.run_dir);
    remove_stale_temps(&a.run_dir);
    std::fs::create_dir_all(tmp.join("plots"))
        .with_context(|| format!("{}: cannot create", tmp.display()))?;
    let result = (|| -> Result<OfflineSummary> {
        let mut metrics = MetricsLog::create(&tmp.join("metrics.jsonl"), false)?;
        let mut evals: Vec<EvalRow> = vec![];
        let mut rng = rand::rngs::StdRng::seed_from_u64(a.seed ^ 0x1b1);
        let mut last_log = Instant::now();
        let mut record = |evals: &mut Vec<EvalRow>, learner: &Learner, step: usize| -> Result<()> {
            let (mean, std, len) = evaluate(
                env,
                learner.nets(),
                a.eval_episodes,
                a.seed ^ 0xe7a1 ^ step as u64,
            )?;
            let row = EvalRow {
                gradient_steps: step,
                return_mean: mean,
                return_std: std,
                length_mean: len,
                score: normalized_score(env.task, mean),
            };
            tracing::info!(
                "eval at {step} gradient steps: return {mean:.1} ± {std:.1}, length {len:.0}, D4RL score {:.1}",
                row.score
            );
            metrics.write(&row)?;
            evals.push(row);
            Ok(())
        };
        let loop_started = Instant::now();
        for step in 0..a.steps {
            if step % a.eval_every == 0 {
                record(&mut evals, &learner, step)?;
            }
            match &mut learner {
                Learner::Iql(iql) => {
                    let b = transitions.sample(iql.cfg.batch_size);
                    iql.update(&b);
                }
                Learner::Ipl(ipl, clips) => {
                    ipl.update(clips, &transitions, &mut rng);
                }
            }
            if last_log.elapsed().as_secs_f64() >= 5.0 {
                last_log = Instant::now();
                tracing::info!(
                    "{} gradient steps of {} ({:.0}%), {:.0} steps/s",
                    step + 1,
                    a.steps,
                    100.0 * (step + 1) as f64 / a.steps as f64,
                    (step + 1) as f64 / loop_started.elapsed().as_secs_f64()
                );
            }
        }
        record(&mut evals, &learner, a.steps)?;
        let loop_seconds = loop_started.elapsed().as_secs_f64();

        let mut csv = String::from("gradient_steps,return_mean,return_std,length_mean,score\n");
        for e in &evals {
            csv += &format!(
                "{},{},{},{},{}\n",
                e.gradient_steps, e.return_mean, e.return_std, e.length_mean, e.score
            );
        }
        prc_common::fsutil::write_atomic(&tmp.join("eval.csv"), csv.as_bytes())
            .with_context(|| format!("{}: cannot write", tmp.join("eval.csv").display()))?;
        let nets = learner.nets();
        let mut flat = vec![0f32; nets.num_policy_params()];
        nets.write_policy(&mut flat);
        MlpFile {
            kind: ModelKind::OfflinePolicy,
            env: env.to_string(),
            obs_dim: env.obs_dim(),
            act_dim: env.act_dim(),
            spec: nets.actor_spec.clone(),
            params: flat,
        }
        .save(&tmp.join("policy.safetensors"))?;
        line_plot(
            &tmp.join("plots").join("eval_return.svg"),
            &format!(
                "{}: evaluation return (deterministic policy)",
                a.method.name()
            ),
            "gradient steps",
            "return",
            &[Series {
                name: "true return",
                points: evals
                    .iter()
                    .map(|e| (e.gradient_steps as f64, e.return_mean))
                    .collect(),
                color: RGBColor(31, 119, 180),
            }],
        )?;
        let best = evals
            .iter()
            .max_by(|x, y| x.return_mean.total_cmp(&y.return_mean))
            .expect("at least two evaluations");
        let last = evals.last().expect("at least two evaluations");
        let wall = started.elapsed().as_secs_f64();
        let summary = OfflineSummary {
            env: env.to_string(),
            method: a.method,
            seed: a.seed,
            dataset: a.dataset.display().to_string(),
            transitions: transitions.len,
            reward_scale: scale,
            gradient_steps: a.steps,
            wall_seconds: wall,
            steps_per_second: a.steps as f64 / loop_seconds,
            best_eval_return: best.return_mean,
            final_eval_return: last.return_mean,
            best_score: best.score,
            final_score: last.score,
            evaluations: evals.len(),
            stopped_early: false,
        };
        write_json_atomic(&tmp.join("summary.json"), &summary)?;
        Ok(summary)
    })();
    match result {
        Ok(summary) => {
            install(&tmp, &a.run_dir)?;
            Ok(summary)
        }
        Err(e) => {
            let _ = std::fs::remove_dir_all(&tmp);
            Err(e)
        }
    }
}

/// Removes what an interrupted run of the same directory left (`.NAME.tmp-PID` beside it): the run
/// directory is new or empty, so nobody else is writing it.
fn remove_stale_temps(dir: &Path) {
    let (Some(parent), Some(name)) = (dir.parent(), dir.file_name()) else {
        return;
    };
    let parent = if parent.as_os_str().is_empty() {
        Path::new(".")
    } else {
        parent
    };
    let prefix = format!(".{}.tmp-", name.to_string_lossy());
    if let Ok(entries) = std::fs::read_dir(parent) {
        for e in entries.flatten() {
            if e.file_name().to_string_lossy().starts_with(&prefix) {
                let _ = std::fs::remove_dir_all(e.path());
            }
        }
    }
}

/// Renames the finished temporary directory to the run directory (an empty one is replaced).
fn install(tmp: &Path, dir: &Path) -> Result<()> {
    if dir.exists() {
        std::fs::remove_dir(dir).with_context(|| format!("{}: cannot replace", dir.display()))?;
    }
    if let Some(parent) = dir.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent)
            .with_context(|| format!("{}: cannot create", parent.display()))?;
    }
    std::fs::rename(tmp, dir).with_context(|| format!("{}: cannot create", dir.display()))
}
