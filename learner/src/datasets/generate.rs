//! `prc-learner dataset generate`: D4RL-style datasets made here (docs/methods.md), since D4RL's own files cannot
//! be downloaded.
//!
//! 1. Behaviour policies: SAC on the true reward through `prc-learner train` (real actor processes), with a
//!    policy snapshot saved at every evaluation (`WORK/behaviour/snapshots/`).
//! 2. Each snapshot is scored with sampled actions (as the data will be collected), cached in
//!    `WORK/snapshots.json`.
//! 3. "medium" is the first snapshot after step 0 whose mean return reaches the medium level of docs/methods.md (or `--target-return`);
//!    "expert" the best snapshot. They are rolled out with sampled actions, recording terminals, timeouts
//!    (t = 1000), log-probs and qpos/qvel.
//!
//! Kinds: random (uniform actions), medium, expert, medium-expert (medium cut at its last complete
//! episode, then expert), medium-replay. D4RL's medium-replay is the SAC replay buffer up to the medium
//! snapshot; here it is re-collected: each snapshot up to medium is rolled out for as many transitions as
//! training gathered between it and the next one, which reproduces the buffer's mix of policies (and so
//! its size) with states the env can verify.
//!
//! Resumable: a finished behaviour run and the snapshot scores are reused, so making all kinds of one env
//! trains once; an interrupted behaviour run continues from its checkpoint (`train --resume`).

use prc_common::output::Existing;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use clap::{Args, ValueEnum};
use prc_common::data::{D4rlDataset, complete_episode_returns, record_episodes};
use prc_common::env::{Env, EnvId, Task};
use prc_common::nets::file::{MlpFile, ModelKind};
use prc_common::policy::{Policy, PolicyKind};
use prc_common::rng::ChaCha12Rng;
use rand::SeedableRng;
use serde::{Deserialize, Serialize};

use super::io::{Format, rollout_uniform, write};
use crate::online::config::TrainConfig;
use prc_common::wire::Algo;

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Kind {
    Random,
    Medium,
    MediumReplay,
    Expert,
    MediumExpert,
}

impl Kind {
    pub fn name(self) -> &'static str {
        match self {
            Kind::Random => "random",
            Kind::Medium => "medium",
            Kind::MediumReplay => "medium-replay",
            Kind::Expert => "expert",
            Kind::MediumExpert => "medium-expert",
        }
    }

    /// The kind a dataset's name says, as D4RL's files (`hopper-medium-replay-v2.hdf5`) and Minari's
    /// datasets (`mujoco/hopper/medium-v0`) are named: the longest kind name in it, `_` read as `-`.
    pub fn in_name(name: &str) -> Option<Kind> {
        let name = name.to_ascii_lowercase().replace('_', "-");
        [
            Kind::MediumReplay,
            Kind::MediumExpert,
            Kind::Medium,
            Kind::Expert,
            Kind::Random,
        ]
        .into_iter()
        .find(|k| name.contains(k.name()))
    }
}

#[derive(Debug, Args)]
pub struct GenerateArgs {
    #[arg(long)]
    pub env: EnvId,
    #[arg(long, value_enum)]
    pub kind: Kind,
    /// Output file (`.prcd` native, else D4RL-layout HDF5); written atomically, never over a file
    /// (unless --force).
    #[arg(long)]
    pub out: PathBuf,
    /// Replace --out if it exists (a regular file only).
    #[arg(long)]
    pub force: bool,
    /// Where the behaviour run and snapshot scores live; reused across kinds and calls.
    /// Default: `<out's folder>/<env>-behaviour-seed<seed>`.
    #[arg(long)]
    pub work_dir: Option<PathBuf>,
    /// Transitions to record (medium-expert: this many of each part; medium-replay: at most this many).
    #[arg(long, default_value_t = 1_000_000, value_parser = clap::value_parser!(u64).range(1..))]
    pub transitions: u64,
    /// Env steps of behaviour-policy training.
    #[arg(long, default_value_t = 300_000, value_parser = clap::value_parser!(u64).range(1..))]
    pub train_steps: u64,
    /// Mean return (sampled actions) that makes a snapshot "medium". Default: the medium level of docs/methods.md
    /// (hopper 1400, halfcheetah 4700, walker2d 2900).
    #[arg(
        long,
        allow_negative_numbers = true,
        conflicts_with = "medium_fraction"
    )]
    pub target_return: Option<f64>,
    /// Instead of a fixed --target-return: "medium" is the first snapshot reaching this fraction of the
    /// best snapshot's return (D4RL's medium policies were trained to about 1/3 of their expert's score;
    /// with a short behaviour run whose best is the "expert", this keeps medium below expert).
    #[arg(long)]
    pub medium_fraction: Option<f64>,
    /// When no snapshot reaches --target-return, take the best one after step 0 as "medium" (with a
    /// warning; the dataset's metadata names the snapshot) instead of failing. The main job's small
    /// default uses it: 60k SAC steps land anywhere between 300 and 1000 on Hopper, seed to seed.
    #[arg(long)]
    pub medium_or_best: bool,
    /// Env steps between snapshots.
    #[arg(long, default_value_t = 10_000, value_parser = clap::value_parser!(u64).range(1..))]
    pub snapshot_every: u64,
    /// Episodes (sampled actions) scoring each snapshot.
    #[arg(long, default_value_t = 10, value_parser = clap::value_parser!(u64).range(1..))]
    pub snapshot_episodes: u64,
    /// SAC learning rate of the behaviour run.
    #[arg(long, default_value_t = 1e-3)]
    pub lr: f64,
    /// Hidden layers of the behaviour run's SAC networks (D4RL's behaviour policies were rlkit's
    /// 256,256; the default is the paper's RL size, which reaches Hopper's medium level quickly but
    /// Walker2d's slowly).
    #[arg(long, default_value = "64,64,64")]
    pub hidden: prc_common::nets::LayerSizes,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

/// A snapshot's score with sampled actions.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct SnapshotScore {
    env_steps: u64,
    file: PathBuf,
    return_mean: f64,
    return_std: f64,
    length_mean: f64,
}

fn default_target(task: Task) -> f64 {
    match task {
        Task::Hopper => 1400.0,
        Task::HalfCheetah => 4700.0,
        Task::Walker2d => 2900.0,
    }
}

pub fn run(a: &GenerateArgs) -> Result<()> {
    prc_common::output::check_file(&a.out, Existing::from_force(a.force), &[])?;
    if let Some(f) = a.medium_fraction
        && !(f > 0.0 && f <= 1.0)
    {
        bail!("--medium-fraction {f}: expected a fraction in (0, 1]");
    }
    if !(a.lr > 0.0 && a.lr.is_finite()) {
        bail!("--lr {}: expected a positive learning rate", a.lr);
    }
    crate::datasets::io::check_dataset_fits("--transitions", a.transitions, a.env)?;
    let format = Format::for_output(&a.out);
    let steps = a.transitions as usize;
    let mut meta = vec![
        ("env".to_string(), a.env.to_string()),
        ("kind".to_string(), a.kind.name().to_string()),
        ("seed".to_string(), a.seed.to_string()),
        ("mujoco_version".to_string(), "3.17.0".to_string()),
        (
            "d4rl_compat".to_string(),
            (a.env.variant == prc_common::env::Variant::D4rl).to_string(),
        ),
        (
            "writer".to_string(),
            format!("prc-learner {}", env!("CARGO_PKG_VERSION")),
        ),
    ];
    if a.kind == Kind::Random {
        let data = rollout_uniform(a.env, steps, a.seed)?;
        meta.push(("policy".into(), "uniform-random".into()));
        return finish(data, meta, &a.out, format, Existing::from_force(a.force));
    }

    let (_, run_dir, scores) = behaviour(a)?;
    let (best, medium) = choose_snapshots(a, &scores, &run_dir)?;
    let describe = |s: &SnapshotScore| {
        format!(
            "sac snapshot at {} env steps (return {:.1} ± {:.1} with sampled actions)",
            s.env_steps, s.return_mean, s.return_std
        )
    };
    let data = match a.kind {
        Kind::Random => unreachable!("handled above"),
        Kind::Medium => {
            let m = medium.expect("checked");
            meta.push(("policy".into(), describe(m)));
            meta.push(("snapshot_env_steps".into(), m.env_steps.to_string()));
            rollout_snapshot(a.env, &m.file, steps, a.seed)?
        }
        Kind::Expert => {
            meta.push(("policy".into(), describe(best)));
            meta.push(("snapshot_env_steps".into(), best.env_steps.to_string()));
            rollout_snapshot(a.env, &best.file, steps, a.seed)?
        }
        Kind::MediumExpert => {
            let m = medium.expect("checked");
            let mut data = rollout_snapshot(a.env, &m.file, steps, a.seed)?;
            data.truncate_to_complete_episodes();
            data.append(rollout_snapshot(a.env, &best.file, steps, a.seed ^ 0x5eed)?);
            meta.push((
                "policy".into(),
                format!("medium: {}; expert: {}", describe(m), describe(best)),
            ));
            data
        }
        Kind::MediumReplay => {
            let m = medium.expect("checked");
            meta.push((
                "policy".into(),
                format!(
                    "snapshots at 0..={} env steps, each for the steps it trained on",
                    m.env_steps
                ),
            ));
            replay_rollouts(a, &scores, m, steps)?
        }
    };
    finish(data, meta, &a.out, format, Existing::from_force(a.force))
}

/// Medium-replay: every snapshot up to the medium one, each for the env steps training gathered with it
/// (up to the next snapshot), `steps` transitions in all.
fn replay_rollouts(
    a: &GenerateArgs,
    scores: &[SnapshotScore],
    medium: &SnapshotScore,
    steps: usize,
) -> Result<D4rlDataset> {
    let upto: Vec<&SnapshotScore> = scores
        .iter()
        .take_while(|s| s.env_steps <= medium.env_steps)
        .collect();
    let mut data: Option<D4rlDataset> = None;
    let mut total = 0usize;
    for (i, s) in upto.iter().enumerate() {
        // The medium snapshot itself closes the buffer: it collected nothing before it.
        let next = upto.get(i + 1).map_or(s.env_steps, |n| n.env_steps);
        let n = ((next - s.env_steps) as usize).min(steps - total);
        if n == 0 {
            break;
        }
        let part = rollout_snapshot(a.env, &s.file, n, a.seed.wrapping_add(i as u64))?;
        total += part.len;
        match data.as_mut() {
            None => data = Some(part),
            Some(d) => d.append(part),
        }
    }
    data.context("no snapshot up to the medium one")
}

/// The best snapshot, and the "medium" one where the kind needs it: the first after step 0 reaching the
/// target (--target-return, the env's D4RL level, or --medium-fraction of the best), else with
/// --medium-or-best the best trained one, else an error.
fn choose_snapshots<'a>(
    a: &GenerateArgs,
    scores: &'a [SnapshotScore],
    run_dir: &Path,
) -> Result<(&'a SnapshotScore, Option<&'a SnapshotScore>)> {
    let best = scores
        .iter()
        .max_by(|x, y| x.return_mean.total_cmp(&y.return_mean))
        .context("the behaviour run saved no snapshots")?;
    let target = match a.medium_fraction {
        Some(f) if best.return_mean > 0.0 => f * best.return_mean,
        Some(_) => bail!(
            "--medium-fraction: the best snapshot of {} has return {:.1}; a fraction of it needs a positive return",
            run_dir.display(),
            best.return_mean
        ),
        None => a
            .target_return
            .unwrap_or_else(|| default_target(a.env.task)),
    };
    // The untrained step-0 snapshot is never "medium", whatever the target.
    let medium = scores
        .iter()
        .find(|s| s.env_steps > 0 && s.return_mean >= target);
    let need_medium = matches!(
        a.kind,
        Kind::Medium | Kind::MediumReplay | Kind::MediumExpert
    );
    let trained_best = scores
        .iter()
        .filter(|s| s.env_steps > 0)
        .max_by(|x, y| x.return_mean.total_cmp(&y.return_mean));
    let medium = match (medium, need_medium) {
        (Some(m), _) => Some(m),
        (None, false) => None,
        (None, true) if a.medium_or_best && trained_best.is_some() => {
            let m = trained_best.expect("checked");
            tracing::warn!(
                "no snapshot reached the medium level {target:.0}; taking the best one ({:.0} at {} env steps) as medium",
                m.return_mean,
                m.env_steps
            );
            Some(m)
        }
        (None, true) => bail!(
            "no snapshot of {} reached the medium level {target:.0} (best: {:.0} at {} env steps); \
             train longer with --train-steps or lower --target-return",
            run_dir.display(),
            best.return_mean,
            best.env_steps
        ),
    };
    Ok((best, medium))
}

/// The behaviour run and its snapshots' scores (each reused when there), without a dataset: a sweep
/// runs it once per env before the kinds that share it. Returns the work dir, the run and the scores.
pub fn behaviour(a: &GenerateArgs) -> Result<(PathBuf, PathBuf, Vec<SnapshotScore>)> {
    let work = a.work_dir.clone().unwrap_or_else(|| {
        let parent = a
            .out
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .unwrap_or(Path::new("."));
        parent.join(format!("{}-behaviour-seed{}", a.env, a.seed))
    });
    std::fs::create_dir_all(&work)
        .with_context(|| format!("--work-dir {}: cannot create", work.display()))?;
    let run_dir = work.join("behaviour");
    train_behaviour(a, &run_dir)?;
    let scores = score_snapshots(a, &work, &run_dir)?;
    Ok((work, run_dir, scores))
}

fn finish(
    mut data: D4rlDataset,
    meta: Vec<(String, String)>,
    out: &Path,
    format: Format,
    existing: Existing,
) -> Result<()> {
    data.metadata = meta;
    write(&data, out, format, existing)?;
    let returns = complete_episode_returns(&data.rewards, &data.terminals, &data.timeouts);
    let mean = returns.iter().sum::<f64>() / returns.len().max(1) as f64;
    println!(
        "wrote {} transitions ({} episodes, mean complete-episode return {:.1}) to {}",
        data.len,
        data.episode_count(),
        mean,
        out.display()
    );
    Ok(())
}

/// Trains the behaviour SAC unless a finished run is already there (an unfinished one is resumed).
fn train_behaviour(a: &GenerateArgs, run_dir: &Path) -> Result<()> {
    crate::online::ensure(run_dir, BEHAVIOUR, behaviour_config(a))?;
    Ok(())
}

/// What the behaviour run is called in its stage record and the log.
pub const BEHAVIOUR: &str = "behaviour policy";

/// The behaviour SAC's run config.
pub fn behaviour_config(a: &GenerateArgs) -> TrainConfig {
    let mut cfg = TrainConfig::new(a.env, Algo::Sac);
    cfg.env_steps = a.train_steps;
    // SAC's 5000 uniform warm-up steps, or half of a shorter run (so that it still learns).
    cfg.sac.warmup_steps = (a.train_steps / 2).clamp(1, 5000);
    cfg.eval_every = a.snapshot_every;
    cfg.eval_episodes = 5;
    cfg.seed = a.seed;
    cfg.sac.lr = a.lr;
    cfg.sac.hidden = a.hidden.0.clone();
    cfg.snapshots = true;
    cfg
}

/// Scores every snapshot with sampled actions; cached in WORK/snapshots.json.
fn score_snapshots(a: &GenerateArgs, work: &Path, run_dir: &Path) -> Result<Vec<SnapshotScore>> {
    let cache = work.join("snapshots.json");
    if let Ok(text) = std::fs::read_to_string(&cache)
        && let Ok(mut scores) = serde_json::from_str::<Vec<SnapshotScore>>(&text)
        && !scores.is_empty()
    {
        // The cache names each file as it was found; the work dir may since have moved or be reached
        // from another directory: the file is the one of that name in this run's snapshots.
        for s in &mut scores {
            if let Some(name) = s.file.file_name() {
                s.file = run_dir.join("snapshots").join(name);
            }
        }
        return Ok(scores);
    }
    let dir = run_dir.join("snapshots");
    let mut files: Vec<(u64, PathBuf)> = std::fs::read_dir(&dir)
        .with_context(|| format!("{}: no snapshots", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter_map(|p| {
            let steps = p
                .file_stem()?
                .to_str()?
                .strip_prefix("policy-")?
                .parse()
                .ok()?;
            Some((steps, p))
        })
        .collect();
    files.sort();
    let mut scores = vec![];
    let mut bar = crate::run::progress::Bar::drawn_only("snapshots", files.len() as u64, "scored");
    for (i, (steps, file)) in files.iter().enumerate() {
        bar.set(i as u64);
        let mut policy = load_policy(a.env, file)?;
        let mut rng = ChaCha12Rng::seed_from_u64(a.seed ^ *steps);
        let (mut act, mut lp) = (vec![0f32; a.env.act_dim()], [0f32]);
        let played = crate::run::eval::play(
            a.env,
            a.seed.wrapping_add(0x5c0e + i as u64),
            a.snapshot_episodes as usize,
            |obs, exec| {
                policy.act(obs, 1, false, &mut rng, &mut act, &mut lp);
                for (e, &x) in exec.iter_mut().zip(&act) {
                    *e = x as f64;
                }
            },
            None,
        )?;
        let (mean, std, length_mean) = (
            played.return_mean(),
            played.return_std(),
            played.length_mean(),
        );
        tracing::info!(
            "snapshot at {steps} env steps: return {mean:.1} ± {std:.1} (sampled actions)"
        );
        bar.note(format!("{steps} steps: {mean:.0}"));
        scores.push(SnapshotScore {
            env_steps: *steps,
            file: file.clone(),
            return_mean: mean,
            return_std: std,
            length_mean,
        });
    }
    prc_common::output::write_file(
        &cache,
        prc_common::output::Existing::Replace,
        serde_json::to_string_pretty(&scores)?.as_bytes(),
    )?;
    Ok(scores)
}

fn load_policy(env: EnvId, file: &Path) -> Result<Policy> {
    let m = MlpFile::load(file, ModelKind::SacPolicy, env)?;
    let mut policy = Policy::new(PolicyKind::TanhGaussian, &m.spec, env.act_dim(), 1.0, 1);
    policy.load_flat(&m.params)?;
    Ok(policy)
}

fn rollout_snapshot(env_id: EnvId, file: &Path, steps: usize, seed: u64) -> Result<D4rlDataset> {
    let mut policy = load_policy(env_id, file)?;
    let mut env = Env::new(env_id, seed)?;
    let mut rng = ChaCha12Rng::seed_from_u64(seed.wrapping_add(0xa11ce));
    let (mut obs32, mut act, mut lp) = (
        vec![0f32; env_id.obs_dim()],
        vec![0f32; env_id.act_dim()],
        [0f32],
    );
    let mut done = 0usize;
    let mut bar = crate::run::progress::Bar::new("rollout", steps as u64, "transitions");
    let rec = record_episodes(&mut env, steps, |obs, a| {
        for (d, &s) in obs32.iter_mut().zip(obs) {
            *d = s as f32;
        }
        policy.act(&obs32, 1, false, &mut rng, &mut act, &mut lp);
        for (d, &x) in a.iter_mut().zip(&act) {
            *d = x as f64;
        }
        done += 1;
        if done.is_multiple_of(256) {
            bar.set(done as u64);
        }
        lp[0] as f64
    })?;
    Ok(rec.finish(vec![]))
}
