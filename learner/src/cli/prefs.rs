//! `prc-learner prefs …`: build a preference set from a trajectory dataset (SPEC §3.2).

use std::path::PathBuf;

use anyhow::Result;
use clap::{Args, Subcommand, ValueEnum};
use prc_common::data::prefs::{PairMode, RewardScale, build};
use prc_common::output::Existing;

use super::Verdict;

#[derive(Debug, Subcommand)]
pub enum PrefsCommand {
    /// Pairs of 20-step clips inside episodes with Bradley–Terry labels from the true rewards.
    Build(BuildArgs),
}

#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum ScaleArg {
    Minmax,
    Maxabs,
}

#[derive(Debug, Args)]
pub struct BuildArgs {
    /// Trajectory dataset (native .prcd or D4RL-layout HDF5).
    #[arg(long)]
    pub dataset: PathBuf,
    /// Output preference file (JSON: clip start indices, labels, the dataset's content hash).
    #[arg(long)]
    pub out: PathBuf,
    /// Independent random pairs to draw (the paper's 10^6); default: non-overlapping clips, ≈ N/40 pairs.
    #[arg(long)]
    pub pairs: Option<usize>,
    #[arg(long, value_enum, default_value = "minmax")]
    pub scale: ScaleArg,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Replace --out if it exists (a regular file only, never the dataset).
    #[arg(long)]
    pub force: bool,
}

pub fn run(cmd: PrefsCommand) -> Result<Verdict> {
    match cmd {
        PrefsCommand::Build(a) => build_set(&a),
    }
}

/// `prefs build`.
pub fn build_set(a: &BuildArgs) -> Result<Verdict> {
    let existing = Existing::from_force(a.force);
    prc_common::output::check_file(&a.out, existing, &[&a.dataset])?;
    let data = prc_common::data::read_any(&a.dataset)?;
    let mode = match a.pairs {
        Some(0) => anyhow::bail!("--pairs 0: expected a positive number of pairs"),
        Some(n) => {
            let max = prc_common::data::prefs::max_pairs(&data.terminals, &data.timeouts);
            if n > max {
                anyhow::bail!(
                    "--pairs {n}: {} ({} transitions) holds at most {max} (100 per transition, and no more than its distinct clip pairs)",
                    a.dataset.display(),
                    data.len
                );
            }
            PairMode::Count(n)
        }
        None => PairMode::NonOverlapping,
    };
    let scale = match a.scale {
        ScaleArg::Minmax => RewardScale::MinMax,
        ScaleArg::Maxabs => RewardScale::MaxAbs,
    };
    let set = build(
        &data.rewards,
        &data.terminals,
        &data.timeouts,
        &data.content_hash(),
        mode,
        scale,
        a.seed,
    );
    if set.pairs.is_empty() {
        anyhow::bail!(
            "{}: no episode of 20 or more steps, so no clip pairs",
            a.dataset.display()
        );
    }
    let ones = set.labels.iter().filter(|&&y| y == 1).count();
    crate::run::report::write_json_atomic(&a.out, &set, existing)?;
    println!(
        "wrote {} pairs ({:.1} % prefer the first clip) from {} transitions to {}",
        set.pairs.len(),
        100.0 * ones as f64 / set.pairs.len() as f64,
        data.len,
        a.out.display()
    );
    Ok(Verdict::Pass)
}
