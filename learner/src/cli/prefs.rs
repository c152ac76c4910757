//! `prc-learner prefs …`: build a preference set from a trajectory dataset (docs/methods.md).

use std::path::PathBuf;

use anyhow::Result;
use clap::{Args, Subcommand, ValueEnum};
use prc_common::data::prefs::RewardScale;
use prc_common::output::Existing;

use super::Verdict;

#[derive(Debug, Subcommand)]
pub enum PrefsCommand {
    /// Pairs of clips (20 steps by default) inside episodes with Bradley–Terry labels from the true
    /// rewards.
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
    /// Steps per clip (the paper's 20).
    #[arg(long, default_value_t = prc_common::data::prefs::CLIP_LEN,
          value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(2..))]
    pub clip_len: usize,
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
    let scale = match a.scale {
        ScaleArg::Minmax => RewardScale::MinMax,
        ScaleArg::Maxabs => RewardScale::MaxAbs,
    };
    let built = crate::datasets::prefs::build_file(
        &a.dataset,
        &a.out,
        a.pairs,
        scale,
        a.clip_len,
        a.seed,
        Existing::from_force(a.force),
        None,
    )?;
    println!(
        "wrote {} pairs ({:.1} % prefer the first clip) from {} transitions to {}",
        built.pairs,
        100.0 * built.first_preferred,
        built.transitions,
        a.out.display()
    );
    Ok(Verdict::Pass)
}
