//! `prc-learner offline`: the offline baselines of the paper's table, on the same dataset as PRC.
//!
//! - `--method oracle-iql`: IQL on the dataset's true rewards (scaled as the IQL locomotion recipe does);
//!   the upper bound.
//! - `--method rm-iql`: IQL on the dataset relabelled with û (the same reward model PRC uses).
//! - `--method ipl`: IPL on the preference pairs, with the whole dataset (rewards unused) as unlabelled
//!   data.
//!
//! Evaluations (deterministic action, true reward) every `--eval-every` gradient steps. Everything is
//! written to a hidden directory `.NAME.partial` beside `--run-dir` and renamed to it when the run is
//! complete, so a run directory is always whole. Each evaluation also checkpoints the learner there
//! (networks, optimiser moments and counters, the evaluations so far), and SIGINT/SIGTERM checkpoints
//! and stops; `--resume` continues such a run to the same budget, bit for bit the run that was not
//! interrupted (every gradient step reseeds its random draws from (seed, step)).

use prc_common::output::Existing;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use clap::{Args, ValueEnum};
use plotters::style::RGBColor;
use prc_common::env::EnvId;
use prc_common::nets::file::{MlpFile, ModelKind};
use prc_common::nets::inference::MlpForward;
use prc_common::score::normalized_score;
use rand::SeedableRng;
use serde::{Deserialize, Serialize};

use crate::algo::ipl::{Clips, Ipl, IplConfig};
use crate::algo::iql::{Iql, IqlConfig, Nets, Transitions, locomotion_reward_scale};
use crate::nn::InitRng;
use crate::run::checkpoint::DEFAULT_CHECKPOINT_SECONDS;
use crate::run::eval_log::{EvalLog, EvalRecord};
use crate::run::interrupt::Stopped;
use crate::run::report::{MetricsLog, Series, line_plot, write_json_atomic};
use crate::run::schedule::EverySeconds;

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum, Serialize, Deserialize)]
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
    /// IQL (oracle, rm-iql): gradient steps over which the actor's rate decays to 0 (a cosine); the IQL
    /// authors' 1e6 whatever the run's length.
    #[arg(long, default_value_t = 1_000_000, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..))]
    pub actor_schedule_steps: usize,
    /// rm-iql: the reward is û + this, as for every method that learns from û (the same default).
    #[arg(long, default_value_t = crate::algo::reward_model::DEFAULT_REWARD_OFFSET, allow_negative_numbers = true)]
    pub reward_offset: f32,
    /// Continue the interrupted run of --run-dir (the same flags) from its checkpoint, if it has one.
    #[arg(long)]
    pub resume: bool,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct OfflineSummary {
    pub env: String,
    pub method: OfflineMethod,
    pub seed: u64,
    pub dataset: String,
    pub transitions: usize,
    pub reward_scale: f64,
    pub gradient_steps: usize,
    pub wall_seconds: f64,
    /// Gradient steps per second of the training loop (evaluations included, loading excluded).
    pub steps_per_second: f64,
    /// Best, final and selected evaluation (flattened: the same keys as before at the top level); the
    /// selected one by the method's own reward (û + offset for rm-iql, IPL's implicit Q(s,a) − γV(s'),
    /// the true reward for oracle-iql).
    #[serde(flatten)]
    pub scores: crate::run::eval_log::Scores,
    pub evaluations: usize,
    /// Continued from a checkpoint (`--resume`).
    pub resumed: bool,
    /// rm-iql: what was added to û.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reward_offset: Option<f32>,
    /// IQL's actor-rate cosine horizon (gradient steps).
    pub actor_schedule_steps: usize,
    /// Always false: a run that stops early leaves no summary. Kept for the pipeline's reader.
    pub stopped_early: bool,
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

    fn nets_mut(&mut self) -> &mut Nets {
        match self {
            Learner::Iql(l) => &mut l.nets,
            Learner::Ipl(l, _) => &mut l.nets,
        }
    }

    /// A resumed run's counters: gradient steps (IQL's actor schedule) and the optimisers' steps.
    fn restore_steps(&mut self, step: usize, opt_steps: [i64; 3]) {
        if let Learner::Iql(l) = self {
            l.step = step;
        }
        self.nets_mut().opt.set_steps(opt_steps);
    }
}

/// The reward an offline method learns from, as evaluation episodes are scored by it (what model
/// selection without the true reward can use).
enum OwnReward {
    /// oracle-iql: the true reward itself.
    True,
    /// rm-iql: û + offset.
    Model(MlpForward, f32),
    /// IPL: r(s_t, a_t) = Q(s_t, a_t) − γ V(s_{t+1}); an episode's sum is Σ_t min(Q1, Q2)(s_t, a_t)
    /// − γ Σ_{t≥1} V(s_t) (the last state's value dropped).
    Implicit(f32),
}

/// One evaluation of the current policy (deterministic action, true reward), scored by `own` beside.
fn evaluate(
    env_id: EnvId,
    nets: &Nets,
    own: &mut OwnReward,
    episodes: usize,
    seed: u64,
    step: usize,
) -> Result<EvalRecord> {
    let mut flat = vec![0f32; nets.num_policy_params()];
    nets.write_policy(&mut flat);
    let mut net = MlpForward::new(&nets.actor_spec, 1);
    net.load_flat(&flat)?;
    let mut sa = vec![0f32; env_id.obs_dim() + env_id.act_dim()];
    let (mut q1_tape, mut q2_tape, mut v_tape) = (nets.q1.tape(1), nets.q2.tape(1), nets.v.tape(1));
    let scored = !matches!(own, OwnReward::True);
    let mut score_step = |obs: &[f32], executed: &[f64], t: usize| -> f64 {
        let o = obs.len();
        sa[..o].copy_from_slice(obs);
        for (d, &e) in sa[o..].iter_mut().zip(executed) {
            *d = e as f32;
        }
        match own {
            OwnReward::True => 0.0,
            OwnReward::Model(model, offset) => (model.forward(&sa, 1)[0] + *offset) as f64,
            OwnReward::Implicit(gamma) => {
                let q = nets.q1.forward(&sa, 1, &mut q1_tape)[0]
                    .min(nets.q2.forward(&sa, 1, &mut q2_tape)[0]);
                let v = if t > 0 {
                    nets.v.forward(obs, 1, &mut v_tape)[0]
                } else {
                    0.0
                };
                (q - *gamma * v) as f64
            }
        }
    };
    let played = crate::run::eval::play(
        env_id,
        crate::run::eval::eval_env_seed(seed),
        episodes,
        |obs, exec| {
            for (e, &x) in exec.iter_mut().zip(net.forward(obs, 1)) {
                *e = x.clamp(-1.0, 1.0) as f64;
            }
        },
        scored.then_some(&mut score_step as crate::run::eval::LearnedReward<'_>),
    )?;
    let mean = played.return_mean();
    Ok(EvalRecord {
        steps: step as u64,
        updates: None,
        policy_version: None,
        episodes: episodes as u64,
        return_mean: mean,
        return_std: played.return_std(),
        length_mean: played.length_mean(),
        score: normalized_score(env_id.task, mean),
        learned_return_mean: if scored {
            played.learned_mean()
        } else {
            Some(mean)
        },
    })
}

/// The summary of a finished offline run in `dir`.
pub fn finished_summary(dir: &Path) -> Option<OfflineSummary> {
    let text = std::fs::read_to_string(dir.join("summary.json")).ok()?;
    serde_json::from_str(&text).ok()
}

/// The flags' own bounds, checked before any file is read.
fn check_args(a: &OfflineArgs) -> Result<()> {
    if a.steps == 0 || a.eval_every == 0 || a.eval_episodes == 0 || a.hidden.is_empty() {
        bail!("--steps, --eval-every, --eval-episodes and --hidden must be positive");
    }
    if !a.reward_offset.is_finite() {
        bail!(
            "--reward-offset {}: expected a finite number",
            a.reward_offset
        );
    }
    if a.hidden.contains(&0) {
        bail!(
            "--hidden {:?}: expected positive layer sizes such as 256,256",
            a.hidden
        );
    }
    // The same size check as every other network's (the memory the layers need).
    let sizes: Vec<String> = a.hidden.iter().map(|h| h.to_string()).collect();
    sizes
        .join(",")
        .parse::<prc_common::nets::LayerSizes>()
        .map_err(|e| anyhow::anyhow!("--hidden {e}"))?;
    if std::fs::symlink_metadata(&a.run_dir).is_ok_and(|m| !m.is_dir()) {
        bail!(
            "--run-dir {}: is not a directory; expected a new or empty directory for the run",
            a.run_dir.display()
        );
    }
    if a.run_dir.exists()
        && std::fs::read_dir(&a.run_dir)
            .with_context(|| format!("--run-dir {}: cannot list", a.run_dir.display()))?
            .next()
            .is_some()
    {
        bail!(
            "--run-dir {}: already holds files (a previous run?); choose a new directory",
            a.run_dir.display()
        );
    }
    Ok(())
}

/// The rewards the run trains on: true (oracle), û + offset (rm-iql); IPL reads none (they only fill
/// the unused column). Also whether the locomotion scaling applies by default, and the reward the run
/// selects its evaluations by.
fn rewards_for(
    a: &OfflineArgs,
    data: &prc_common::data::D4rlDataset,
    env: EnvId,
) -> Result<(Vec<f64>, bool, OwnReward)> {
    let mut own = OwnReward::True;
    let (rewards, normalize_default) = match a.method {
        OfflineMethod::OracleIql => (data.rewards.clone(), true),
        OfflineMethod::RmIql => {
            let path = a
                .reward_model
                .as_ref()
                .context("--method rm-iql needs --reward-model (from `pretrain`)")?;
            let model = MlpFile::load(path, ModelKind::RewardModel, env)?;
            let offset = a.reward_offset as f64;
            let rewards = crate::datasets::io::learned_rewards(data, &model)?
                .into_iter()
                .map(|r| r + offset)
                .collect();
            let mut net = MlpForward::new(&model.spec, 1);
            net.load_flat(&model.params)?;
            own = OwnReward::Model(net, a.reward_offset);
            (rewards, false)
        }
        OfflineMethod::Ipl => {
            own = OwnReward::Implicit(IplConfig::default().gamma as f32);
            (vec![0.0; data.len], false)
        }
    };
    Ok((rewards, normalize_default, own))
}

/// The method's learner, its initial weights drawn from `--seed`.
fn learner_for(
    a: &OfflineArgs,
    data: &prc_common::data::D4rlDataset,
    env: EnvId,
) -> Result<Learner> {
    Ok(match a.method {
        OfflineMethod::OracleIql | OfflineMethod::RmIql => Learner::Iql(Box::new(Iql::new(
            IqlConfig {
                hidden: a.hidden.clone(),
                schedule_steps: a.actor_schedule_steps,
                ..IqlConfig::default()
            },
            env.obs_dim(),
            env.act_dim(),
            &mut InitRng::new(a.seed),
        ))),
        OfflineMethod::Ipl => {
            let path = a
                .prefs
                .as_ref()
                .context("--method ipl needs --prefs (from `prefs build` for this dataset)")?;
            let prefs = crate::datasets::prefs::read_for(path, data)?;
            let clips = Clips::new(data, &prefs)
                .with_context(|| format!("{} with {}", path.display(), a.dataset.display()))?;
            let ipl = Ipl::new(
                IplConfig {
                    hidden: a.hidden.clone(),
                    ..IplConfig::default()
                },
                env.obs_dim(),
                env.act_dim(),
                &mut InitRng::new(a.seed),
            );
            Learner::Ipl(Box::new(ipl), clips)
        }
    })
}

/// Trains and writes the run directory; returns its summary. A run stopped by a signal checkpoints and
/// returns [`Stopped`].
pub fn train(a: &OfflineArgs) -> Result<OfflineSummary> {
    check_args(a)?;
    let data = prc_common::data::read_any(&a.dataset)?;
    data.check_action_range(&a.dataset)?;
    let env = crate::datasets::io::dataset_env(a.env, &data, &a.dataset)?;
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

    let (rewards, normalize_default, mut own) = rewards_for(a, &data, env)?;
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
    let mut learner = learner_for(a, &data, env)?;
    tracing::info!(
        method = a.method.name(),
        transitions = transitions.len,
        reward_scale = scale,
        "offline training on {}",
        a.dataset.display()
    );

    let identity = run_identity(a, env, &transitions, scale)?;
    let partial = partial_path(&a.run_dir)?;
    std::fs::create_dir_all(partial.join("plots"))
        .with_context(|| format!("{}: cannot create", partial.display()))?;
    let lock = lock_partial(&partial)?;
    let checkpoint = partial.join(CHECKPOINT);
    let progress = resume_point(a, &partial, &identity, &mut learner)?;
    let result = train_in(
        a,
        env,
        &partial,
        &transitions,
        &mut learner,
        &mut own,
        progress,
        &identity,
        scale,
    );
    match result {
        Ok(summary) => {
            drop(lock);
            let _ = std::fs::remove_file(partial.join(".lock"));
            stage_of(a, &partial)?.record()?;
            install(&partial, &a.run_dir)?;
            Ok(summary)
        }
        Err(e) if e.is::<Stopped>() => Err(e),
        Err(e) if checkpoint.is_file() => Err(e.context(format!(
            "the checkpoint in {} is kept: the same command with --resume continues from it",
            partial.display()
        ))),
        Err(e) => {
            let _ = std::fs::remove_dir_all(&partial);
            Err(e)
        }
    }
}

/// The stage of the run `a` describes, its outputs in `dir`: its settings and the dataset and models it
/// reads (`run::stage`); the run records it when it is installed, the pipeline asks it.
pub fn stage_of(a: &OfflineArgs, dir: &Path) -> Result<crate::run::stage::Stage> {
    use crate::run::stage::{Identity, Outputs, Stage};
    let config = serde_json::json!({
        "method": a.method.name(),
        "env": a.env.map(|e| e.to_string()),
        "steps": a.steps,
        "eval_every": a.eval_every,
        "eval_episodes": a.eval_episodes,
        "seed": a.seed,
        "normalize_reward": format!("{:?}", a.normalize_reward),
        "hidden": a.hidden,
        "actor_schedule_steps": a.actor_schedule_steps,
        "reward_offset": a.reward_offset,
    });
    let mut id = Identity::new(a.method.name(), config).input("dataset", &a.dataset)?;
    if let Some(rm) = &a.reward_model {
        id = id.input("reward_model", rm)?;
    }
    if let Some(prefs) = &a.prefs {
        id = id.input("prefs", prefs)?;
    }
    Ok(Stage::new(
        format!("the {} run", a.method.name()),
        Outputs::Dir(dir.to_path_buf()),
        id,
    ))
}

/// Where training starts: the interrupted run's checkpoint in `partial` (with `--resume`; refused
/// without it), or step 0.
fn resume_point(
    a: &OfflineArgs,
    partial: &Path,
    identity: &serde_json::Value,
    learner: &mut Learner,
) -> Result<Progress> {
    let checkpoint = partial.join(CHECKPOINT);
    let mut progress = Progress::default();
    if checkpoint.is_file() {
        if !a.resume {
            bail!(
                "{}: holds an interrupted run of --run-dir {}; the same command with --resume continues it, \
                 or remove {} to start over",
                checkpoint.display(),
                a.run_dir.display(),
                partial.display()
            );
        }
        progress = restore(&checkpoint, identity, learner)?;
        tracing::info!(
            "resuming the interrupted run at {} of {} gradient steps ({} evaluations so far)",
            progress.step,
            a.steps,
            progress.evals.len()
        );
    } else if a.resume {
        tracing::info!("{}: nothing to resume; starting", partial.display());
    }
    Ok(progress)
}

/// Where an unfinished run lives, beside `--run-dir`; renamed to it when complete.
fn partial_path(run_dir: &Path) -> Result<PathBuf> {
    let name = run_dir
        .file_name()
        .with_context(|| format!("--run-dir {}: expected a directory name", run_dir.display()))?;
    Ok(run_dir.with_file_name(format!(".{}.partial", name.to_string_lossy())))
}

const CHECKPOINT: &str = "checkpoint.safetensors";

/// One writer per partial directory: two runs of the same `--run-dir` would overwrite each other's
/// checkpoints. The lock goes with the process (a `kill -9` leaves none behind).
fn lock_partial(partial: &Path) -> Result<std::fs::File> {
    crate::run::lock::lock(partial, "`prc-learner offline`")
}

/// Everything that shapes a run's course: a checkpoint continues only a run with all of these equal.
fn run_identity(
    a: &OfflineArgs,
    env: EnvId,
    transitions: &Transitions,
    scale: f64,
) -> Result<serde_json::Value> {
    let canonical = |p: &Path| {
        std::fs::canonicalize(p)
            .with_context(|| format!("{}: cannot resolve", p.display()))
            .map(|p| p.display().to_string())
    };
    let rewards = &transitions.rewards;
    Ok(serde_json::json!({
        "method": a.method.name(),
        "env": env.to_string(),
        "dataset": canonical(&a.dataset)?,
        "reward_model": a.reward_model.as_deref().map(canonical).transpose()?,
        "prefs": a.prefs.as_deref().map(canonical).transpose()?,
        "transitions": transitions.len,
        "reward_scale": scale,
        "reward_sum": rewards.iter().map(|&r| r as f64).sum::<f64>(),
        "steps": a.steps,
        "eval_every": a.eval_every,
        "eval_episodes": a.eval_episodes,
        "seed": a.seed,
        "hidden": a.hidden,
        "actor_schedule_steps": a.actor_schedule_steps,
        "reward_offset": (a.method == OfflineMethod::RmIql).then_some(a.reward_offset),
    }))
}

/// Where a run stands: gradient steps taken, evaluations so far, seconds spent in the training loop.
#[derive(Default)]
struct Progress {
    step: usize,
    evals: Vec<EvalRecord>,
    loop_seconds: f64,
}

/// Writes the learner's tensors and the run's progress atomically (the previous checkpoint stays valid
/// until the new one is complete).
fn save(
    path: &Path,
    learner: &mut Learner,
    p: &Progress,
    identity: &serde_json::Value,
) -> Result<()> {
    let opt_steps = learner.nets().opt.steps();
    let mut file = crate::run::checkpoint::slots_file(learner.nets_mut().state_slots());
    let m = &mut file.metadata;
    m.insert("prc.kind".into(), "offline-checkpoint".into());
    m.insert("prc.gradient_steps".into(), p.step.to_string());
    m.insert(
        "prc.optimizer_steps".into(),
        opt_steps.map(|s| s.to_string()).join(","),
    );
    m.insert("prc.loop_seconds".into(), p.loop_seconds.to_string());
    m.insert("prc.evals".into(), serde_json::to_string(&p.evals)?);
    m.insert("prc.run".into(), identity.to_string());
    file.save(path, Existing::Replace)?;
    Ok(())
}

/// Reads a checkpoint into `learner`; one of another run, or a corrupt one, is an error naming it.
fn restore(path: &Path, identity: &serde_json::Value, learner: &mut Learner) -> Result<Progress> {
    let file = prc_common::nets::file::TensorFile::load(path)?;
    if file.metadata.get("prc.kind").map(String::as_str) != Some("offline-checkpoint") {
        bail!("{}: not an offline checkpoint", path.display());
    }
    let meta = |key: &str| -> Result<&str> { Ok(file.require(path, key)?) };
    let theirs: serde_json::Value = serde_json::from_str(meta("prc.run")?)
        .with_context(|| format!("{}: metadata prc.run", path.display()))?;
    let differing: Vec<String> = identity
        .as_object()
        .expect("an object")
        .iter()
        .filter(|(k, v)| theirs.get(k.as_str()) != Some(v))
        .map(|(k, v)| {
            format!(
                "{k} {v} here, {} there",
                theirs.get(k.as_str()).unwrap_or(&serde_json::Value::Null)
            )
        })
        .collect();
    if !differing.is_empty() {
        bail!(
            "{}: a checkpoint of a run with other inputs or settings ({}); remove its directory to start over",
            path.display(),
            differing.join("; ")
        );
    }
    let bad = |key: &str| format!("{}: metadata {key}", path.display());
    let step: usize = meta("prc.gradient_steps")?
        .parse()
        .with_context(|| bad("prc.gradient_steps"))?;
    let opt_steps: [i64; 3] =
        crate::run::checkpoint::numbers::<i64>(&file, path, "prc.optimizer_steps")?
            .try_into()
            .map_err(|_| anyhow::anyhow!(bad("prc.optimizer_steps (3 numbers)")))?;
    let progress = Progress {
        step,
        evals: serde_json::from_str(meta("prc.evals")?).with_context(|| bad("prc.evals"))?,
        loop_seconds: meta("prc.loop_seconds")?
            .parse()
            .with_context(|| bad("prc.loop_seconds"))?,
    };
    crate::run::checkpoint::fill_slots(learner.nets_mut().state_slots(), &file, path)?;
    learner.nets_mut().state_restored();
    learner.restore_steps(step, opt_steps);
    Ok(progress)
}

/// The training loop from `progress` to the budget, then the run's outputs, all inside `dir`.
#[allow(clippy::too_many_arguments)]
fn train_in(
    a: &OfflineArgs,
    env: EnvId,
    dir: &Path,
    transitions: &Transitions,
    learner: &mut Learner,
    own: &mut OwnReward,
    mut progress: Progress,
    identity: &serde_json::Value,
    scale: f64,
) -> Result<OfflineSummary> {
    let started = Instant::now();
    let first = progress.step;
    let loop_seconds = {
        let _graceful = crate::run::interrupt::Graceful::enter();
        let mut run = OfflineLoop::open(a, env, dir, identity, own, &progress)?;
        run.run_to_budget(transitions, learner, &mut progress)?;
        run.seconds()
    };
    let outputs = Outputs {
        a,
        env,
        dir,
        transitions: transitions.len,
        scale,
        resumed: first > 0,
    };
    outputs.write(learner, &progress.evals, started, loop_seconds)
}

/// The loop of an offline run: gradient steps to the budget, an evaluation every `--eval-every` steps,
/// a checkpoint after each evaluation, every minute of wall time, and on a signal.
struct OfflineLoop<'a> {
    a: &'a OfflineArgs,
    env: EnvId,
    dir: &'a Path,
    identity: &'a serde_json::Value,
    own: &'a mut OwnReward,
    metrics: MetricsLog,
    bar: crate::run::progress::Bar,
    /// Seconds in the loop before this process (a resumed run's).
    seconds_before: f64,
    loop_started: Instant,
    clock: EverySeconds,
}

impl<'a> OfflineLoop<'a> {
    fn open(
        a: &'a OfflineArgs,
        env: EnvId,
        dir: &'a Path,
        identity: &'a serde_json::Value,
        own: &'a mut OwnReward,
        progress: &Progress,
    ) -> Result<OfflineLoop<'a>> {
        // The log restarts from the checkpoint's evaluations: rows written after it are redone.
        let mut metrics = MetricsLog::create(&dir.join("metrics.jsonl"), None, "eval", "steps")?;
        for row in &progress.evals {
            metrics.write(row)?;
        }
        let label = dir
            .file_name()
            .map(|n| {
                n.to_string_lossy()
                    .trim_start_matches('.')
                    .trim_end_matches(".partial")
                    .to_string()
            })
            .unwrap_or_else(|| a.method.name().to_string());
        Ok(OfflineLoop {
            a,
            env,
            dir,
            identity,
            own,
            metrics,
            bar: crate::run::progress::Bar::new(label, a.steps as u64, "gradient steps"),
            seconds_before: progress.loop_seconds,
            loop_started: Instant::now(),
            clock: EverySeconds::new(Duration::from_secs(DEFAULT_CHECKPOINT_SECONDS)),
        })
    }

    fn seconds(&self) -> f64 {
        self.seconds_before + self.loop_started.elapsed().as_secs_f64()
    }

    fn run_to_budget(
        &mut self,
        transitions: &Transitions,
        learner: &mut Learner,
        progress: &mut Progress,
    ) -> Result<()> {
        let (a, first) = (self.a, progress.step);
        let evaluated =
            |p: &Progress, step: usize| p.evals.last().map(|e| e.steps) == Some(step as u64);
        while progress.step < a.steps {
            let step = progress.step;
            if step.is_multiple_of(a.eval_every) && !evaluated(progress, step) {
                self.record(progress, learner, step)?;
                if step > first {
                    self.save(learner, progress)?;
                }
            } else if self.clock.due() {
                self.save(learner, progress)?;
            }
            if let Some(signal) = crate::run::interrupt::requested() {
                tracing::warn!("{signal}: saving a checkpoint at {step} gradient steps");
                self.save(learner, progress)?;
                let what = format!(
                    "the checkpoint is in {}: the same command with --resume continues it",
                    self.dir.display()
                );
                return Err(Stopped::new(signal, what)
                    .at(format!("at {step} of {} gradient steps", a.steps))
                    .into());
            }
            // Every step reseeds from (seed, step): a resumed run draws what the uninterrupted one would.
            let seed = crate::run::checkpoint::update_seed(a.seed, step as u64);
            let mut rng = prc_common::rng::ChaCha12Rng::seed_from_u64(seed ^ 0x1b1);
            match learner {
                Learner::Iql(iql) => {
                    iql.step(transitions, &mut rng);
                }
                Learner::Ipl(ipl, clips) => {
                    ipl.update(clips, transitions, &mut rng);
                }
            }
            progress.step += 1;
            self.bar.set(progress.step as u64);
        }
        if !evaluated(progress, a.steps) {
            self.record(progress, learner, a.steps)?;
        }
        Ok(())
    }

    /// Evaluates the policy of `step`, logs it, and keeps it in `progress`.
    fn record(&mut self, progress: &mut Progress, learner: &Learner, step: usize) -> Result<()> {
        let a = self.a;
        let row = evaluate(
            self.env,
            learner.nets(),
            self.own,
            a.eval_episodes,
            a.seed,
            step,
        )?;
        tracing::info!(
            "eval at {step} gradient steps: return {:.1} ± {:.1}, length {:.0}, D4RL score {:.1}, own-reward return {:.1}",
            row.return_mean,
            row.return_std,
            row.length_mean,
            row.score,
            row.learned_return_mean.unwrap_or(f64::NAN)
        );
        self.metrics.write(&row)?;
        self.bar.note(format!("eval score {:.1}", row.score));
        progress.evals.push(row);
        Ok(())
    }

    fn save(&mut self, learner: &mut Learner, progress: &mut Progress) -> Result<()> {
        progress.loop_seconds = self.seconds();
        self.clock.reset();
        save(&self.dir.join(CHECKPOINT), learner, progress, self.identity)
    }
}

/// What a finished offline run writes into its directory: `eval.csv`, the policy, the plot and
/// `summary.json`.
struct Outputs<'a> {
    a: &'a OfflineArgs,
    env: EnvId,
    dir: &'a Path,
    transitions: usize,
    scale: f64,
    resumed: bool,
}

impl Outputs<'_> {
    fn write(
        &self,
        learner: &Learner,
        evals: &[EvalRecord],
        started: Instant,
        loop_seconds: f64,
    ) -> Result<OfflineSummary> {
        let (a, env, dir) = (self.a, self.env, self.dir);
        let mut eval_csv = EvalLog::create(&dir.join("eval.csv"), "gradient_steps", false)?;
        for e in evals {
            eval_csv.append(e)?;
        }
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
        .save(&dir.join("policy.safetensors"), Existing::Replace)?;
        self.plot(evals)?;
        let summary = OfflineSummary {
            env: env.to_string(),
            method: a.method,
            seed: a.seed,
            dataset: a.dataset.display().to_string(),
            transitions: self.transitions,
            reward_scale: self.scale,
            gradient_steps: a.steps,
            wall_seconds: started.elapsed().as_secs_f64(),
            steps_per_second: a.steps as f64 / loop_seconds,
            scores: crate::run::eval_log::Scores::of(evals),
            evaluations: evals.len(),
            resumed: self.resumed,
            reward_offset: (a.method == OfflineMethod::RmIql).then_some(a.reward_offset),
            actor_schedule_steps: a.actor_schedule_steps,
            stopped_early: false,
        };
        write_json_atomic(&dir.join("summary.json"), &summary, Existing::Replace)?;
        Ok(summary)
    }

    fn plot(&self, evals: &[EvalRecord]) -> Result<()> {
        line_plot(
            &self.dir.join("plots").join("eval_return.svg"),
            &format!(
                "{}: evaluation return (deterministic policy)",
                self.a.method.name()
            ),
            "gradient steps",
            "return",
            &[Series {
                name: "true return",
                points: evals
                    .iter()
                    .map(|e| (e.steps as f64, e.return_mean))
                    .collect(),
                color: RGBColor(31, 119, 180),
                dashed: false,
            }],
        )
    }
}

/// Renames the finished partial directory to the run directory (an empty one is replaced).
fn install(tmp: &Path, dir: &Path) -> Result<()> {
    if dir.exists() {
        std::fs::remove_dir(dir).with_context(|| format!("{}: cannot replace", dir.display()))?;
    }
    if let Some(parent) = dir.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent)
            .with_context(|| format!("{}: cannot create", parent.display()))?;
    }
    Ok(prc_common::output::install_dir(tmp, dir)?)
}
