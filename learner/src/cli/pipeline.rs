//! `prc-learner pipeline`: the main job (see [`crate::pipeline`]): a dataset, its preferences and step-1
//! models, every method of the paper's table on them, and the table.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use prc_common::env::EnvId;

use super::Verdict;
use crate::pipeline::{Budgets, PipelineConfig};

#[derive(Debug, Args)]
pub struct PipelineArgs {
    /// Start from these budgets (TOML: every key of `deploy/presets/main-job.toml`, the defaults; a
    /// stray key is refused): the budget flags given on the command line are set on top.
    #[arg(long, value_name = "FILE.toml")]
    pub budgets: Option<PathBuf>,
    /// The flags given on the command line (their ids), filled in by `main`: with --budgets, only
    /// these override the file.
    #[arg(skip)]
    pub given: Vec<String>,
    /// The env. The default, HalfCheetah medium-replay, is the small dataset on which the paper's
    /// methods separate within the built-in budgets (docs/results/issue9.md).
    #[arg(long, default_value = "halfcheetah-v5")]
    pub env: EnvId,
    /// Dataset kind to generate (D4RL's names).
    #[arg(long, value_enum, default_value = "medium-replay")]
    pub kind: crate::datasets::generate::Kind,
    /// Use this dataset (native `.prcd`, D4RL-layout HDF5) instead of generating one; --env names the
    /// env it is evaluated in.
    #[arg(long)]
    pub dataset: Option<PathBuf>,
    /// Preference labels of --dataset to train on instead of synthetic ones (people's labels, a file
    /// as docs/preference-files.md describes); their results go to `<dataset>-labels-<file stem>/`.
    #[arg(long, requires = "dataset")]
    pub prefs: Option<PathBuf>,
    /// Where everything goes; default `runs/pipeline-<env>`.
    #[arg(long)]
    pub out_dir: Option<PathBuf>,
    /// Seed of everything trained on the dataset (step 1, the RL and offline runs).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Seed of the dataset (its behaviour run and rollout) and of the preference pairs: seeds then vary
    /// training on one fixed dataset, as in the paper's protocol.
    #[arg(long, default_value_t = 0)]
    pub data_seed: u64,
    /// Env steps of the behaviour run the dataset's policy comes from. HalfCheetah's SAC reached the
    /// medium level (4700) at 80k steps in one run and not by 100k in another (asynchronous runs of an
    /// earlier prc, which differed from run to run); 150k leaves a margin.
    #[arg(long, default_value_t = 150_000, value_parser = clap::value_parser!(u64).range(1..))]
    pub behaviour_steps: u64,
    /// Mean return (sampled actions) that makes a behaviour snapshot "medium"; default: the env's
    /// medium level (hopper 1400, halfcheetah 4700, walker2d 2900); the best snapshot when none reaches it.
    #[arg(long, allow_negative_numbers = true)]
    pub target_return: Option<f64>,
    #[arg(long, default_value_t = 10_000, value_parser = clap::value_parser!(u64).range(1..))]
    pub snapshot_every: u64,
    /// Transitions of the generated dataset.
    #[arg(long, default_value_t = 200_000, value_parser = clap::value_parser!(u64).range(1..))]
    pub transitions: u64,
    /// Preference pairs of 20-step clips (independent random pairs); 0: non-overlapping clips, ≈ N/40.
    #[arg(long, default_value_t = 50_000)]
    pub pairs: usize,
    /// Most gradient steps of the reward model (early-stopped on held-out pairs).
    #[arg(long, default_value_t = 20_000, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..))]
    pub reward_steps: usize,
    /// Most gradient steps of each behaviour clone (early-stopped on held-out transitions).
    #[arg(long, default_value_t = 100_000, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..))]
    pub bc_steps: usize,
    /// Env steps of each RL method (PRC, naive, KL).
    #[arg(long, default_value_t = 100_000, value_parser = clap::value_parser!(u64).range(5001..))]
    pub rl_steps: u64,
    /// PRC's box radius r (the paper leaves it open). 0.5 here: on the default dataset PRC's best was
    /// 38.7 / 42.4 / 45.7 with r = 0.2 / 0.3 / 0.5 (3 seeds, 100k env steps; docs/results/issue9.md);
    /// `train --radius` keeps 0.2.
    #[arg(long, default_value_t = 0.5, allow_negative_numbers = true)]
    pub radius: f32,
    /// KL two-step's weight α of KL(π ‖ π_b) (the paper leaves it open). On the default dataset KL's
    /// best was 16.1 / 39.5 / 38.3 with α = 0.01 / 0.1 / 1 (docs/results/issue9.md).
    #[arg(long, default_value_t = 0.1)]
    pub kl_alpha: f64,
    /// Gradient steps of each offline method (RM+IQL, IPL, Oracle IQL).
    #[arg(long, default_value_t = 10_000, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..))]
    pub offline_steps: usize,
    /// Gradient steps between the offline methods' evaluations; default: a tenth of --offline-steps.
    #[arg(long)]
    pub offline_eval_every: Option<usize>,
    /// Episodes of every evaluation.
    #[arg(long, default_value_t = 10, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..))]
    pub eval_episodes: usize,
    /// Independent stages at once (after step 1); default: the number of cores.
    #[arg(long)]
    pub jobs: Option<usize>,
}

/// Budgets read from `path` (a TOML table of [`Budgets`]' keys), named in any error.
pub fn read_budgets(path: &std::path::Path) -> Result<Budgets> {
    let text = prc_common::input::read_to_string(path)
        .with_context(|| format!("--budgets {}", path.display()))?;
    toml::from_str(&text)
        .with_context(|| format!("--budgets {}: not a table of budgets", path.display()))
}

impl PipelineArgs {
    /// The main job's configuration: the flags', or with --budgets the file's budgets with the budget
    /// flags given on top.
    pub fn config(&self) -> Result<PipelineConfig> {
        let mut cfg = self.flags_config();
        if let Some(path) = &self.budgets {
            let flags = cfg.budgets.clone();
            let mut b = read_budgets(path)?;
            let given = |id: &str| self.given.iter().any(|g| g == id);
            macro_rules! given {
                ($($field:ident),*) => {$(
                    if given(stringify!($field)) { b.$field = flags.$field; }
                )*};
            }
            given!(
                behaviour_steps,
                snapshot_every,
                transitions,
                pairs,
                reward_steps,
                bc_steps,
                rl_steps,
                radius,
                kl_alpha,
                offline_steps,
                offline_eval_every,
                eval_episodes
            );
            b.validate()
                .with_context(|| format!("--budgets {}", path.display()))?;
            cfg.budgets = b;
        }
        Ok(cfg)
    }

    fn flags_config(&self) -> PipelineConfig {
        PipelineConfig {
            env: self.env,
            kind: self.kind,
            dataset: self.dataset.clone(),
            prefs: self.prefs.clone(),
            out_dir: self
                .out_dir
                .clone()
                .unwrap_or_else(|| PathBuf::from(format!("runs/pipeline-{}", self.env))),
            seed: self.seed,
            data_seed: self.data_seed,
            target_return: self.target_return,
            budgets: crate::pipeline::Budgets {
                behaviour_steps: self.behaviour_steps,
                snapshot_every: self.snapshot_every,
                medium_fraction: None,
                transitions: self.transitions,
                pairs: (self.pairs > 0).then_some(self.pairs),
                reward_steps: self.reward_steps,
                bc_steps: self.bc_steps,
                rl_steps: self.rl_steps,
                radius: self.radius,
                kl_alpha: self.kl_alpha,
                offline_steps: self.offline_steps,
                offline_eval_every: self
                    .offline_eval_every
                    .unwrap_or((self.offline_steps / 10).max(1)),
                eval_episodes: self.eval_episodes,
            },
            jobs: self
                .jobs
                .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get())),
        }
    }
}

pub fn run(a: &PipelineArgs) -> Result<Verdict> {
    let cfg = a.config()?;
    crate::run::interrupt::on_stop_say(
        "the finished stages are kept: the same command continues from them",
    );
    let results = crate::pipeline::run(&cfg)?;
    print!("{}", crate::pipeline::report::table(&results));
    let dir = cfg.seed_dir();
    println!(
        "{:.0} s on {} ({} jobs at a time); figure: {}; results: {}",
        results.wall_seconds,
        results.cpu,
        results.jobs,
        dir.join("comparison.svg").display(),
        dir.join("results.json").display()
    );
    Ok(Verdict::Pass)
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::{CommandFactory, FromArgMatches, Parser};

    #[derive(Parser)]
    struct Pipeline {
        #[command(flatten)]
        args: PipelineArgs,
    }

    fn parse(argv: &[&str]) -> PipelineArgs {
        let m = Pipeline::command()
            .get_matches_from(std::iter::once("pipeline").chain(argv.iter().copied()));
        let mut args = Pipeline::from_arg_matches(&m).unwrap().args;
        args.given = crate::cli::given_flags(&m);
        args
    }

    /// The shipped file is the main job's budgets: `--budgets deploy/presets/main-job.toml` changes
    /// nothing.
    #[test]
    fn the_main_jobs_budgets_file_holds_the_defaults() {
        let file = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../deploy/presets/main-job.toml");
        let defaults = parse(&[]).config().unwrap().budgets;
        assert_eq!(read_budgets(&file).unwrap(), defaults);
        let f = file.to_str().unwrap();
        assert_eq!(parse(&["--budgets", f]).config().unwrap().budgets, defaults);
    }

    #[test]
    fn given_budget_flags_go_on_top_of_the_file_and_bad_files_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("b.toml");
        let mut b = parse(&[]).config().unwrap().budgets;
        b.rl_steps = 20_000;
        b.radius = 0.3;
        std::fs::write(&path, toml::to_string(&b).unwrap()).unwrap();
        let p = path.to_str().unwrap();
        let cfg = parse(&["--budgets", p, "--radius", "0.5", "--seed", "2"])
            .config()
            .unwrap();
        assert_eq!(
            (cfg.budgets.rl_steps, cfg.budgets.radius, cfg.seed),
            (20_000, 0.5, 2)
        );
        // A flag left at its default does not undo the file.
        assert_eq!(
            parse(&["--budgets", p]).config().unwrap().budgets.radius,
            0.3
        );
        for (bad, want) in [
            (
                format!("bogus = 1\n{}", toml::to_string(&b).unwrap()),
                "bogus",
            ),
            (
                toml::to_string(&b)
                    .unwrap()
                    .replace("radius = 0.3", "radius = 9.0"),
                "--radius",
            ),
            ("rl_steps = 1".to_string(), "missing field"),
        ] {
            std::fs::write(&path, bad).unwrap();
            let e = format!("{:#}", parse(&["--budgets", p]).config().unwrap_err());
            assert!(e.contains("b.toml") && e.contains(want), "{e}");
        }
    }
}
