//! `prc-learner pipeline`: the main job, PRC end to end on one env with its small built-in defaults.
//!
//! 1. `dataset generate --kind medium`: SAC behaviour policy on the true reward, medium snapshot rolled out.
//! 2. `prefs build`: non-overlapping 20-step clip pairs with Bradley–Terry labels.
//! 3. `pretrain`: reward model û, deterministic clone π_b⁰, Gaussian clone π_b.
//! 4. BC: π_b⁰ evaluated on the true reward (deterministic, as every method here).
//! 5. `train --method prc`: SAC in the box of radius r around π_b⁰ on û, one actor process.
//! 6. Naive two-step baseline: SAC on the whole action box on û, its actor started from π_b.
//! 7. KL two-step baseline: as naive, with −α KL(π ‖ π_b) in place of the entropy bonus (α = 0.1).
//! 8. Offline baselines on the same data: RM+IQL (û), IPL (the preference pairs), Oracle IQL (true
//!    rewards, the upper bound).
//! 9. A results table (also `results.json`), with the runs' plots.
//!
//! Each stage's output lives under OUT_DIR and is reused when present, so an interrupted pipeline
//! continues where it stopped. Defaults take about 12 minutes on two cores; the presets under
//! `deploy/presets/` run the paper's datasets at full size.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::Args;
use prc_common::env::EnvId;
use prc_common::nets::file::{MlpFile, ModelKind};
use prc_common::nets::inference::MlpForward;
use prc_common::score::normalized_score;
use serde::Serialize;

use super::Verdict;
use crate::run::table;

#[derive(Debug, Args)]
pub struct PipelineArgs {
    #[arg(long, default_value = "hopper-v5")]
    pub env: EnvId,
    /// Dataset kind to generate (`dataset generate --kind`).
    #[arg(long, value_enum, default_value = "medium")]
    pub kind: crate::datasets::generate::Kind,
    /// Where every stage writes (reused on a second call). Default: runs/pipeline-ENV-seedSEED.
    #[arg(long)]
    pub out_dir: Option<PathBuf>,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Env steps of behaviour-policy training (dataset generation).
    #[arg(long, default_value_t = 60_000, value_parser = clap::value_parser!(u64).range(1..))]
    pub behaviour_steps: u64,
    /// Return (sampled actions) that makes a snapshot the dataset's "medium" policy (if none reaches it,
    /// the best trained snapshot is taken, with a warning).
    #[arg(long, default_value_t = 400.0, allow_negative_numbers = true)]
    pub target_return: f64,
    /// Env steps between behaviour-policy snapshots.
    #[arg(long, default_value_t = 5_000, value_parser = clap::value_parser!(u64).range(1..))]
    pub snapshot_every: u64,
    /// Transitions in the dataset.
    #[arg(long, default_value_t = 50_000, value_parser = clap::value_parser!(u64).range(1..))]
    pub transitions: u64,
    #[arg(long, default_value_t = 5_000, value_parser = clap::value_parser!(u64).range(1..))]
    pub reward_steps: u64,
    #[arg(long, default_value_t = 20_000, value_parser = clap::value_parser!(u64).range(1..))]
    pub bc_steps: u64,
    /// Env steps of the PRC RL step (and of the naive and KL baselines); above SAC's 5000 warm-up steps.
    #[arg(long, default_value_t = 40_000, value_parser = clap::value_parser!(u64).range(5001..))]
    pub prc_steps: u64,
    #[arg(long, default_value_t = 0.2, allow_negative_numbers = true)]
    pub radius: f32,
    /// Gradient steps of each offline baseline (RM+IQL, IPL, Oracle IQL).
    #[arg(long, default_value_t = 20_000, value_parser = clap::value_parser!(u64).range(1..))]
    pub offline_steps: u64,
    /// Evaluation episodes of BC and of each PRC evaluation.
    #[arg(long, default_value_t = 10, value_parser = clap::value_parser!(u64).range(1..))]
    pub eval_episodes: u64,
}

#[derive(Debug, Serialize)]
struct Row {
    method: String,
    best_return: f64,
    best_score: f64,
    final_return: f64,
    final_score: f64,
}

#[derive(Debug, Serialize)]
struct Results {
    env: String,
    seed: u64,
    dataset: String,
    kind: String,
    dataset_transitions: u64,
    dataset_mean_return: f64,
    reward_heldout_accuracy: f64,
    true_reward_heldout_accuracy: f64,
    rows: Vec<Row>,
    prc_run: String,
}

fn stage(n: usize, what: &str) {
    tracing::info!("[{n}/9] {what}");
}

pub fn run(a: &PipelineArgs) -> Result<Verdict> {
    // Every flag is checked before the first stage writes anything.
    if !(a.radius > 0.0 && a.radius <= 2.0) {
        anyhow::bail!(
            "--radius {}: expected a radius in (0, 2] (from 2 on the box covers the whole action range)",
            a.radius
        );
    }
    if a.snapshot_every > a.behaviour_steps {
        anyhow::bail!(
            "--snapshot-every {} is more than --behaviour-steps {}: no snapshot would be taken",
            a.snapshot_every,
            a.behaviour_steps
        );
    }
    let out = a
        .out_dir
        .clone()
        .unwrap_or_else(|| PathBuf::from(format!("runs/pipeline-{}-seed{}", a.env, a.seed)));
    std::fs::create_dir_all(&out)
        .with_context(|| format!("--out-dir {}: cannot create", out.display()))?;
    // The dataset and its behaviour run are shared by the kinds of one env; the rest is per kind.
    let data = out
        .join("data")
        .join(format!("{}-{}.prcd", a.env, a.kind.name()));
    let kind_dir = out.join(a.kind.name());
    let p = |name: &str| kind_dir.join(name).display().to_string();
    for d in [out.join("data"), kind_dir.clone()] {
        std::fs::create_dir_all(&d).with_context(|| format!("{}: cannot create", d.display()))?;
    }

    stage(
        1,
        "dataset generate (SAC behaviour policy, snapshots, sampled-action rollout)",
    );
    if data.is_file() {
        tracing::info!(file = %data.display(), "reusing the dataset");
    } else {
        let args: crate::datasets::generate::GenerateArgs = super::parse_flags(vec![
            format!("--env={}", a.env),
            format!("--kind={}", a.kind.name()),
            format!("--out={}", data.display()),
            format!("--transitions={}", a.transitions),
            format!("--train-steps={}", a.behaviour_steps),
            format!("--target-return={}", a.target_return),
            format!("--snapshot-every={}", a.snapshot_every),
            format!("--seed={}", a.seed),
            "--medium-or-best".into(),
        ])?;
        crate::datasets::generate::run(&args)?;
    }
    stop_if_signalled("dataset generation")?;

    stage(2, "prefs build (20-step clips, Bradley–Terry labels)");
    let prefs = kind_dir.join("prefs.json");
    if !prefs.is_file() {
        let args: super::prefs::BuildArgs = super::parse_flags(vec![
            format!("--dataset={}", data.display()),
            format!("--out={}", prefs.display()),
            format!("--seed={}", a.seed),
        ])?;
        super::prefs::build_set(&args)?;
    }
    stop_if_signalled("prefs build")?;

    stage(3, "pretrain (reward model, behaviour clones)");
    let models = kind_dir.join("models");
    if !models.join("pretrain.json").is_file() {
        let args: super::pretrain::PretrainArgs = super::parse_flags(vec![
            format!("--dataset={}", data.display()),
            format!("--prefs={}", prefs.display()),
            format!("--out-dir={}", models.display()),
            format!("--seed={}", a.seed),
            format!("--reward-steps={}", a.reward_steps),
            format!("--bc-steps={}", a.bc_steps),
        ])?;
        super::pretrain::run(&args)?;
    }
    stop_if_signalled("pretrain")?;
    let report: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(models.join("pretrain.json")).context("pretrain.json")?,
    )?;

    stage(4, "BC: the deterministic clone on the true reward");
    let bc = evaluate_clone(
        a.env,
        &models.join("clone.safetensors"),
        a.eval_episodes as usize,
        a.seed,
    )?;

    stage(
        5,
        "PRC: SAC in the constrained action space on û, one actor process",
    );
    let prc_dir = kind_dir.join("prc");
    let summary = rl_stage(
        &prc_dir,
        a,
        vec![
            "--method=prc".into(),
            format!("--radius={}", a.radius),
            format!("--clone={}", p("models/clone.safetensors")),
            format!("--reward-model={}", p("models/reward_model.safetensors")),
        ],
    )?;

    stage(
        6,
        "naive two-step: SAC on the whole action box on û, started from π_b",
    );
    let naive_dir = kind_dir.join("naive");
    let naive = rl_stage(
        &naive_dir,
        a,
        vec![
            "--method=naive".into(),
            format!("--init-policy={}", p("models/gaussian_clone.safetensors")),
            format!("--reward-model={}", p("models/reward_model.safetensors")),
        ],
    )?;

    stage(7, "KL two-step: as naive, penalised by 0.1 · KL(π ‖ π_b)");
    let kl_dir = kind_dir.join("kl");
    let kl = rl_stage(
        &kl_dir,
        a,
        vec![
            "--method=kl".into(),
            "--kl-alpha=0.1".into(),
            format!("--init-policy={}", p("models/gaussian_clone.safetensors")),
            format!("--reward-model={}", p("models/reward_model.safetensors")),
        ],
    )?;

    stage(
        8,
        "offline baselines: RM+IQL (û), IPL (preferences), Oracle IQL (true rewards)",
    );
    let offline = |method: &str, extra: Vec<String>| -> Result<(PathBuf, serde_json::Value)> {
        let dir = kind_dir.join(method);
        let mut flags = vec![
            format!("--method={method}"),
            format!("--dataset={}", data.display()),
            format!("--run-dir={}", dir.display()),
            format!("--steps={}", a.offline_steps),
            format!("--eval-every={}", (a.offline_steps / 8).max(1)),
            format!("--eval-episodes={}", a.eval_episodes),
            format!("--seed={}", a.seed),
            "--resume".into(),
        ];
        flags.extend(extra);
        Ok((dir.clone(), offline_stage(&dir, flags)?))
    };
    let (rm_iql_dir, rm_iql) = offline(
        "rm-iql",
        vec![format!(
            "--reward-model={}",
            p("models/reward_model.safetensors")
        )],
    )?;
    let (ipl_dir, ipl) = offline("ipl", vec![format!("--prefs={}", prefs.display())])?;
    let (oracle_dir, oracle) = offline("oracle-iql", vec![])?;

    stage(9, "results");
    let info = dataset_mean_return(&data)?;
    let f = |k: &str| summary[k].as_f64().unwrap_or(f64::NAN);
    let g = |k: &str| naive[k].as_f64().unwrap_or(f64::NAN);
    let h = |k: &str| kl[k].as_f64().unwrap_or(f64::NAN);
    let row = |method: &str, sm: &serde_json::Value| {
        let v = |k: &str| sm[k].as_f64().unwrap_or(f64::NAN);
        Row {
            method: method.into(),
            best_return: v("best_eval_return"),
            best_score: v("best_score"),
            final_return: v("final_eval_return"),
            final_score: v("final_score"),
        }
    };
    let results = Results {
        env: a.env.to_string(),
        seed: a.seed,
        dataset: data.display().to_string(),
        kind: a.kind.name().into(),
        dataset_transitions: info.1,
        dataset_mean_return: info.0,
        reward_heldout_accuracy: report["reward_heldout_accuracy"]
            .as_f64()
            .unwrap_or(f64::NAN),
        true_reward_heldout_accuracy: report["true_reward_heldout_accuracy"]
            .as_f64()
            .unwrap_or(f64::NAN),
        rows: vec![
            Row {
                method: "BC".into(),
                best_return: bc,
                best_score: normalized_score(a.env.task, bc),
                final_return: bc,
                final_score: normalized_score(a.env.task, bc),
            },
            Row {
                method: "naive two-step (SAC)".into(),
                best_return: g("best_eval_return"),
                best_score: g("best_score"),
                final_return: g("final_eval_return"),
                final_score: g("final_score"),
            },
            Row {
                method: "KL two-step (SAC, α = 0.1)".into(),
                best_return: h("best_eval_return"),
                best_score: h("best_score"),
                final_return: h("final_eval_return"),
                final_score: h("final_score"),
            },
            row("IPL", &ipl),
            row("RM+IQL", &rm_iql),
            Row {
                method: format!("PRC (SAC, r = {})", a.radius),
                best_return: f("best_eval_return"),
                best_score: f("best_score"),
                final_return: f("final_eval_return"),
                final_score: f("final_score"),
            },
            row("Oracle IQL (true rewards)", &oracle),
        ],
        prc_run: prc_dir.display().to_string(),
    };
    crate::run::report::write_json_atomic(
        &kind_dir.join("results.json"),
        &results,
        prc_common::output::Existing::Replace,
    )?;
    println!(
        "{} {} dataset: {} transitions, mean episode return {:.1} (score {:.1})",
        results.env,
        results.kind,
        results.dataset_transitions,
        results.dataset_mean_return,
        normalized_score(a.env.task, results.dataset_mean_return)
    );
    println!(
        "reward model: held-out preference accuracy {:.1} % (true-reward ceiling {:.1} %)",
        100.0 * results.reward_heldout_accuracy,
        100.0 * results.true_reward_heldout_accuracy
    );
    let rows: Vec<Vec<String>> = results
        .rows
        .iter()
        .map(|r| {
            vec![
                r.method.clone(),
                format!("{:.1}", r.best_score),
                format!("{:.1}", r.final_score),
                format!("{:.1}", r.best_return),
            ]
        })
        .collect();
    print!(
        "{}",
        table::render(
            &["method", "best score", "final score", "best return"],
            &rows
        )
    );
    println!(
        "plots: {}/plots/, {}/plots/, {}/plots/ (eval_return.svg, train_return.svg); {}/plots/, {}/plots/, {}/plots/ (eval_return.svg); results: {}",
        prc_dir.display(),
        naive_dir.display(),
        kl_dir.display(),
        rm_iql_dir.display(),
        ipl_dir.display(),
        oracle_dir.display(),
        kind_dir.join("results.json").display()
    );
    Ok(Verdict::Pass)
}

/// One RL run of the pipeline (SAC, one actor, the pipeline's budget) with `method` flags; returns its
/// summary (reused, resumed or trained: `train::ensure_run`).
/// Ends the pipeline when a signal stopped the stage that just returned: it left a checkpoint, and the
/// same command continues from it.
fn stop_if_signalled(stage: &str) -> Result<()> {
    match crate::run::interrupt::requested() {
        Some(signal) => Err(crate::run::interrupt::Stopped {
            signal,
            what: format!(
                "the pipeline during {stage}; its progress is saved, and the same pipeline command continues it"
            ),
        }
        .into()),
        None => Ok(()),
    }
}

fn rl_stage(dir: &Path, a: &PipelineArgs, method: Vec<String>) -> Result<serde_json::Value> {
    let mut flags = method;
    flags.extend([
        format!("--env={}", a.env),
        "--algo=sac".into(),
        format!("--env-steps={}", a.prc_steps),
        "--eval-every=5000".into(),
        format!("--eval-episodes={}", a.eval_episodes),
        format!("--seed={}", a.seed),
        format!("--run-dir={}", dir.display()),
    ]);
    let cfg = super::train::resolve(&super::parse_flags::<super::train::TrainArgs>(flags)?);
    let summary = crate::online::ensure(dir, "run", cfg).and_then(|s| Ok(serde_json::to_value(s)?));
    stop_if_signalled(&format!("the run in {}", dir.display()))?;
    summary
}

/// One offline baseline of the pipeline; returns its summary (a finished run is reused). It runs alone,
/// so it uses both cores (the RL stages keep the learner to one thread beside its actor).
fn offline_stage(dir: &Path, flags: Vec<String>) -> Result<serde_json::Value> {
    if let Some(summary) = crate::offline::run::finished_summary(dir) {
        tracing::info!(run = %dir.display(), "reusing the finished offline run");
        return Ok(serde_json::to_value(summary)?);
    }
    if dir.exists() {
        std::fs::remove_dir_all(dir)
            .with_context(|| format!("{}: cannot remove", dir.display()))?;
    }
    let threads = tch::get_num_threads();
    tch::set_num_threads(threads.max(2));
    let result = crate::offline::run::train(&super::parse_flags(flags)?);
    tch::set_num_threads(threads);
    result.map_err(|e| match e.downcast_ref::<crate::offline::run::Stopped>() {
        Some(s) => crate::run::interrupt::Stopped {
            signal: s.signal,
            what: format!(
                "the pipeline in {} at {} of {} gradient steps; the same pipeline command continues from its checkpoint",
                dir.display(),
                s.step,
                s.steps
            ),
        }
        .into(),
        None => e,
    })?;
    let summary = crate::offline::run::finished_summary(dir)
        .with_context(|| format!("{}: no summary after training", dir.display()))?;
    Ok(serde_json::to_value(summary)?)
}

/// Mean return of the dataset's complete episodes, and its size.
fn dataset_mean_return(path: &Path) -> Result<(f64, u64)> {
    let d = prc_common::data::NativeDataset::open(path)?;
    let returns =
        prc_common::data::complete_episode_returns(d.rewards(), d.terminals(), d.timeouts());
    let mean = returns.iter().sum::<f64>() / returns.len().max(1) as f64;
    Ok((mean, d.len() as u64))
}

/// Mean true return of the deterministic clone π_b⁰ over `episodes` episodes.
pub fn evaluate_clone(env_id: EnvId, file: &Path, episodes: usize, seed: u64) -> Result<f64> {
    let m = MlpFile::load(file, ModelKind::DeterministicClone, env_id)?;
    let mut net = MlpForward::new(&m.spec, 1);
    net.load_flat(&m.params)?;
    let played = crate::run::eval::play(
        env_id,
        crate::run::eval::eval_env_seed(seed),
        episodes,
        |obs, exec| {
            for (e, &x) in exec.iter_mut().zip(net.forward(obs, 1)) {
                *e = x.clamp(-1.0, 1.0) as f64;
            }
        },
        None,
    )?;
    Ok(played.return_mean())
}
