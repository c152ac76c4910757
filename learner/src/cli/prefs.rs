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
    /// Labels made elsewhere (Uni-RLHF's crowd-sourced sets, a Mini-Uni-RLHF export) as a preference
    /// file of the dataset they label.
    Import(ImportArgs),
}

#[derive(Debug, Args)]
pub struct ImportArgs {
    #[arg(long, value_enum)]
    pub format: crate::datasets::import_prefs::Format,
    /// The labels: a Uni-RLHF label directory (or one of its files), a Mini-Uni-RLHF CSV export.
    #[arg(long)]
    pub from: PathBuf,
    /// The dataset the labels are of (D4RL-layout HDF5, native .prcd, Minari).
    #[arg(long)]
    pub dataset: PathBuf,
    /// Output preference file.
    #[arg(long)]
    pub out: PathBuf,
    /// Uni-RLHF: steps per segment, where the file names do not say (`len_<L>`; 200 by default).
    #[arg(long)]
    pub len_query: Option<usize>,
    /// Replace --out if it exists.
    #[arg(long)]
    pub force: bool,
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
        PrefsCommand::Import(a) => import_set(&a),
    }
}

/// `prefs import`.
pub fn import_set(a: &ImportArgs) -> Result<Verdict> {
    use crate::datasets::import_prefs::{Format, mini_uni_rlhf, uni_rlhf};
    use prc_common::data::prefs::Label;
    let existing = Existing::from_force(a.force);
    prc_common::output::check_file(&a.out, existing, &[&a.dataset, &a.from])?;
    let data = prc_common::data::read_any(&a.dataset)?;
    let imported = match a.format {
        Format::UniRlhf => uni_rlhf(&a.from, &data, a.len_query)?,
        Format::MiniUniRlhf => mini_uni_rlhf(&a.from, &data)?,
    };
    let set = &imported.set;
    crate::run::report::write_json_atomic(&a.out, set, existing)?;
    let equal = set.labels.iter().filter(|&&l| l == Label::Equal).count();
    let (short, long) = set.clip_len_range();
    let lengths = if short == long {
        format!("{short}-step clips")
    } else {
        format!("clips of {short} to {long} steps")
    };
    println!(
        "wrote {} pairs of {lengths} ({equal} equal) to {}{}",
        set.pairs.len(),
        a.out.display(),
        if imported.dropped > 0 {
            format!(
                "; left out {} whose segments cross an episode end of {}",
                imported.dropped,
                a.dataset.display()
            )
        } else {
            String::new()
        }
    );
    let first = set.true_reward_prefers_first(&data.rewards);
    if let Some(agree) = set.agreement(&first, 0..set.pairs.len()) {
        println!(
            "the labels agree with the dataset's true reward on {:.1} % of the pairs with a preference",
            100.0 * agree
        );
    }
    Ok(Verdict::Pass)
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
