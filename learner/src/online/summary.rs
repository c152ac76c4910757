//! What an online run leaves when it ends: `summary.json` and its plots.

use std::path::Path;

use anyhow::{Context, Result};
use plotters::style::RGBColor;
use serde::{Deserialize, Serialize};

use crate::online::checkpoint::Counters;
use crate::online::config::TrainConfig;
use crate::online::intake::Intake;
use crate::run::eval_log::EvalRecord;
use crate::run::report::{Series, line_plot};

/// One actor incarnation's rows, as `summary.json` lists them.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct IncarnationSummary {
    pub actor: usize,
    /// Its process id.
    pub incarnation: u32,
    /// Rows it wrote into messages (from its headers, and from its progress file once it exited).
    pub rows_written: u64,
    pub rows_received: u64,
    /// It exited while the run went on (killed, crashed or restarted).
    pub exited: bool,
}

/// `summary.json`. The evaluation figures are NaN (null in the file) for a run without evaluations.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Summary {
    pub env: String,
    pub algo: String,
    pub method: String,
    pub seed: u64,
    pub actors: usize,
    pub env_steps: u64,
    pub updates: u64,
    pub policy_version: u64,
    pub wall_seconds: f64,
    pub env_steps_per_second: f64,
    pub updates_per_second: f64,
    /// Best, final and selected evaluation (flattened: the same keys as before at the top level).
    #[serde(flatten)]
    pub scores: crate::run::eval_log::Scores,
    pub evaluations: usize,
    pub train_episodes: u64,
    pub transitions_lost: u64,
    pub actor_restarts: u64,
    pub mean_policy_lag: f64,
    /// This learner process's actor incarnations (a resumed run lists those since the resume).
    pub actor_incarnations: Vec<IncarnationSummary>,
    /// Stopped before its budget (signal or failure); `train --resume` continues it.
    pub stopped_early: bool,
    /// Why the run failed, when it did (the process then exits non-zero).
    pub failure: Option<String>,
}

/// The summary of a run that ended at `c` after `wall` seconds.
pub fn summarise(
    cfg: &TrainConfig,
    c: Counters,
    wall: f64,
    evals: &[EvalRecord],
    intake: &Intake,
    stopped_early: bool,
    failure: Option<String>,
) -> Summary {
    Summary {
        // The env's canonical name (the config may hold an alias).
        env: cfg
            .env_id()
            .map_or_else(|_| cfg.env.clone(), |e| e.to_string()),
        algo: cfg.algo.name().into(),
        method: cfg.method.name().into(),
        seed: cfg.seed,
        actors: cfg.actors,
        env_steps: c.env_steps,
        updates: c.updates,
        policy_version: c.version,
        wall_seconds: wall,
        env_steps_per_second: c.env_steps as f64 / wall,
        updates_per_second: c.updates as f64 / wall,
        scores: crate::run::eval_log::Scores::of(evals),
        evaluations: evals.len(),
        train_episodes: c.episodes,
        transitions_lost: c.lost,
        actor_restarts: c.actor_restarts,
        mean_policy_lag: intake.mean_policy_lag(),
        actor_incarnations: intake
            .ledger
            .rows()
            .map(
                |(actor, incarnation, rows_written, rows_received, exited)| IncarnationSummary {
                    actor,
                    incarnation,
                    rows_written,
                    rows_received,
                    exited,
                },
            )
            .collect(),
        stopped_early,
        failure,
    }
}

/// `plots/eval_return.svg` (true and learned-reward return of the evaluations) and
/// `plots/train_return.svg` (the training episodes').
pub fn write_plots(run_dir: &Path, evals: &[EvalRecord], train: &[(f64, f64, f64)]) -> Result<()> {
    let plots = run_dir.join("plots");
    std::fs::create_dir_all(&plots)
        .with_context(|| format!("{}: cannot create", plots.display()))?;
    let eval_points: Vec<(f64, f64)> = evals
        .iter()
        .map(|e| (e.steps as f64, e.return_mean))
        .collect();
    let mut series = vec![Series {
        name: "true return",
        points: eval_points,
        color: RGBColor(31, 119, 180),
        dashed: false,
    }];
    // PRC runs: the same evaluation episodes scored by the learned reward (the paper's Figure 1).
    let learned_points: Vec<(f64, f64)> = evals
        .iter()
        .filter_map(|e| Some((e.steps as f64, e.learned_return_mean?)))
        .filter(|(_, v)| v.is_finite())
        .collect();
    if !learned_points.is_empty() {
        series.push(Series {
            name: "learned-reward return",
            points: learned_points,
            color: RGBColor(44, 160, 44),
            dashed: false,
        });
    }
    line_plot(
        &plots.join("eval_return.svg"),
        "Evaluation return (deterministic policy)",
        "env steps",
        "return",
        &series,
    )?;
    // Training episodes, each curve a moving mean over 20 episodes.
    let smooth = |pick: fn(&(f64, f64, f64)) -> f64| -> Vec<(f64, f64)> {
        let w = 20.min(train.len().max(1));
        train
            .windows(w)
            .map(|win| (win[w - 1].0, win.iter().map(pick).sum::<f64>() / w as f64))
            .collect()
    };
    line_plot(
        &plots.join("train_return.svg"),
        "Training episode return (moving mean of 20 episodes)",
        "env steps",
        "return",
        &[
            Series {
                name: "true return",
                points: smooth(|p| p.1),
                color: RGBColor(214, 39, 40),
                dashed: false,
            },
            Series {
                name: "learned-reward return",
                points: smooth(|p| p.2),
                color: RGBColor(44, 160, 44),
                dashed: false,
            },
        ],
    )?;
    Ok(())
}
