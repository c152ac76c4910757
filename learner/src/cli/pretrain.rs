//! `prc-learner pretrain`: step 1 of PRC — the reward model and the behaviour clones.

use std::path::PathBuf;

use anyhow::Result;
use clap::{Args, ValueEnum};
use prc_common::env::EnvId;

use super::Verdict;
use crate::algo::bc::BcLoss;
use crate::algo::reward_model::RewardModelConfig;
use crate::datasets::pretrain::{BcConfig, pretrain_dir};
use crate::run::table;

#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum LossArg {
    /// The paper's unsquared Euclidean norm.
    L2,
    Mse,
}

#[derive(Clone, Copy, Debug, clap::ValueEnum)]
pub enum GaussianArg {
    Tanh,
    Linear,
}

/// What the reward model is fitted to.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum RewardTarget {
    /// Bradley–Terry on the preference pairs (step 1 of PRC), with the clones.
    Preferences,
    /// Regression on the dataset's true rewards mapped to [-1, 1] (the paper's Figure 3 control; no
    /// clones, no preferences needed).
    True,
}

#[derive(Debug, Args)]
pub struct PretrainArgs {
    #[arg(long)]
    pub dataset: PathBuf,
    /// Preference file from `prefs build` for this dataset (not used with --reward-target true).
    #[arg(long)]
    pub prefs: Option<PathBuf>,
    #[arg(long, value_enum, default_value = "preferences")]
    pub reward_target: RewardTarget,
    /// Output directory (created; must be new or an empty directory, unless --force).
    #[arg(long)]
    pub out_dir: PathBuf,
    /// Replace --out-dir if it exists (a directory only).
    #[arg(long)]
    pub force: bool,
    /// Env the models are for; default: the env recorded in the dataset.
    #[arg(long)]
    pub env: Option<EnvId>,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[arg(long, default_value_t = 20_000, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..))]
    pub reward_steps: usize,
    #[arg(long, default_value_t = 100_000, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..))]
    pub bc_steps: usize,
    #[arg(long, value_enum, default_value = "l2")]
    pub bc_loss: LossArg,
    /// The Gaussian clone π_b: tanh (a tanh-Gaussian, whose weights start the naive and KL agents
    /// exactly at π_b) or linear (a Gaussian with a linear mean, as the paper's text has it).
    #[arg(long, value_enum, default_value = "tanh")]
    pub gaussian_clone: GaussianArg,
}

pub fn run(a: &PretrainArgs) -> Result<Verdict> {
    let rm = RewardModelConfig {
        max_steps: a.reward_steps,
        ..Default::default()
    };
    let bc = BcConfig {
        max_steps: a.bc_steps,
        loss: match a.bc_loss {
            LossArg::L2 => BcLoss::L2,
            LossArg::Mse => BcLoss::Mse,
        },
        squashed_gaussian: matches!(a.gaussian_clone, GaussianArg::Tanh),
        ..Default::default()
    };
    if a.reward_target == RewardTarget::True {
        let fit = crate::datasets::pretrain::fit_true_reward_dir(
            &a.dataset, &a.out_dir, a.env, &rm, a.seed, a.force,
        )?;
        print!(
            "{}",
            table::render(
                &["true-reward fit", "value"],
                &[
                    vec![
                        "transitions train / held out".into(),
                        format!("{} / {}", fit.transitions_train, fit.transitions_heldout),
                    ],
                    vec!["steps".into(), fit.steps.to_string()],
                    vec!["held-out MSE".into(), format!("{:.5}", fit.heldout_mse)],
                    vec!["held-out R²".into(), format!("{:.3}", fit.heldout_r2)],
                ],
            )
        );
        println!(
            "wrote {}",
            a.out_dir.join("reward_model.safetensors").display()
        );
        return Ok(Verdict::Pass);
    }
    let Some(prefs) = &a.prefs else {
        anyhow::bail!("--prefs FILE (from `prefs build`) is needed unless --reward-target true");
    };
    let report = pretrain_dir(
        &a.dataset, prefs, &a.out_dir, a.env, &rm, &bc, a.seed, a.force,
    )?;
    let rows = report_rows(&report);
    print!(
        "{}",
        table::render(&["step 1", &a.out_dir.display().to_string()], &rows)
    );
    Ok(Verdict::Pass)
}

/// The step-1 report as the table's rows.
fn report_rows(report: &crate::datasets::pretrain::PretrainReport) -> Vec<Vec<String>> {
    vec![
        vec![
            "pairs train / held out".into(),
            format!("{} / {}", report.pairs_train, report.pairs_heldout),
        ],
        vec![
            "û held-out accuracy".into(),
            format!("{:.3}", report.reward_heldout_accuracy),
        ],
        vec![
            "true-reward ceiling".into(),
            report
                .true_reward_heldout_accuracy
                .map_or("-".into(), |a| format!("{a:.3}")),
        ],
        vec![
            "labels' agreement with the true reward".into(),
            report
                .labels_true_reward_agreement
                .map_or("- (synthetic labels)".into(), |a| format!("{a:.3}")),
        ],
        vec![
            "û held-out BT loss".into(),
            format!("{:.4}", report.reward_heldout_loss),
        ],
        vec![
            "π_b⁰ held-out ‖π(s) − a‖".into(),
            format!("{:.4}", report.clone_heldout_action_error),
        ],
        vec![
            "π_b held-out NLL".into(),
            format!("{:.4}", report.gaussian_heldout_nll),
        ],
    ]
}
