//! `prc-learner label …`: people's labels, given on a local web page.

use std::net::IpAddr;
use std::path::PathBuf;

use anyhow::Result;
use clap::{Args, Subcommand};
use prc_common::env::EnvId;

use super::Verdict;
use crate::label::session::QueryRule;

#[derive(Debug, Subcommand)]
pub enum LabelCommand {
    /// Serve a page (loopback only by default, behind a random token in the URL it prints) that shows
    /// pairs of the dataset's clips side by side and takes left / right / equal / skip / undo by key;
    /// each answer is saved to --out at once, and the same command started again goes on.
    Serve(ServeArgs),
}

#[derive(Debug, Args)]
pub struct ServeArgs {
    /// The dataset whose clips are shown (D4RL-layout HDF5, native .prcd, Minari); its recorded
    /// states (infos/qpos, infos/qvel) are replayed, or else its observations.
    #[arg(long)]
    pub dataset: PathBuf,
    /// The env to render in (default: the dataset's).
    #[arg(long)]
    pub env: Option<EnvId>,
    /// Labels wanted, of random pairs of clips inside episodes.
    #[arg(long, conflicts_with = "queries", required_unless_present = "queries")]
    pub pairs: Option<usize>,
    /// Ask exactly the pairs of this file (a preference file, or JSON with "pairs" and "clip_len" or
    /// "clip_lens").
    #[arg(long)]
    pub queries: Option<PathBuf>,
    /// The preference file the labels are written to (version 2: annotator and time per label);
    /// the session beside it is <stem>.session.json.
    #[arg(long)]
    pub out: PathBuf,
    /// Steps per clip of the random pairs (the paper's 20).
    #[arg(long, default_value_t = prc_common::data::prefs::CLIP_LEN,
          value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(2..))]
    pub clip_len: usize,
    /// Seed of the random pairs and of the ensemble.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Which pair to ask next: the pool's random order, or the one an ensemble of reward models
    /// fitted to the labels so far disagrees on most.
    #[arg(long, value_enum, default_value = "uniform")]
    pub query: QueryRule,
    /// With --query disagreement and --pairs N: candidates drawn per label wanted.
    #[arg(long, default_value_t = 10,
          value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..=1000))]
    pub pool_factor: usize,
    /// Reward models in the ensemble (refitted every --refit-every labels from the 10th; 0: none).
    #[arg(long, default_value_t = 3,
          value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(0..=16))]
    pub ensemble: usize,
    #[arg(long, default_value_t = 10,
          value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..))]
    pub refit_every: usize,
    /// A step-1 reward model whose clip returns the page shows (instead of the ensemble's).
    #[arg(long)]
    pub reward_model: Option<PathBuf>,
    /// The address to listen on; anything but loopback makes the page reachable from other machines.
    #[arg(long, default_value = "127.0.0.1")]
    pub bind: IpAddr,
    /// The port (0: a free one, printed).
    #[arg(long, default_value_t = 0)]
    pub port: u16,
    /// Clip width and height in pixels.
    #[arg(long, default_value_t = 320, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(16..=1920))]
    pub width: usize,
    #[arg(long, default_value_t = 240, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(16..=1080))]
    pub height: usize,
}

pub fn run(cmd: LabelCommand) -> Result<Verdict> {
    match cmd {
        LabelCommand::Serve(a) => {
            crate::label::serve(&crate::label::ServeSettings {
                dataset: a.dataset,
                env: a.env,
                pairs: a.pairs,
                queries: a.queries,
                clip_len: a.clip_len,
                seed: a.seed,
                rule: a.query,
                pool_factor: a.pool_factor,
                members: a.ensemble,
                refit_every: a.refit_every,
                reward_model: a.reward_model,
                out: a.out,
                bind: a.bind,
                port: a.port,
                width: a.width,
                height: a.height,
            })?;
            Ok(Verdict::Pass)
        }
    }
}
