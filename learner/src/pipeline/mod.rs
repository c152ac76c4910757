//! The main job: one dataset, its preferences and step-1 models, then every method of the paper's
//! table on the same data, and the table itself.
//!
//! Stages, each skipped when it is finished with this run's settings and inputs (its record,
//! `run::stage`: a stopped or failed pipeline continues where it was, a damaged stage is made again,
//! one made with other settings is refused):
//! 1. the dataset: generated (a SAC behaviour run, snapshots, a rollout of the medium one) or given;
//! 2. preference pairs of 20-step clips with Bradley–Terry labels from the true rewards;
//! 3. step 1: the reward model û and the behaviour clones;
//! 4. BC: the deterministic clone evaluated on the true reward;
//! 5. the independent methods — PRC, naive and KL two-step (SAC, one actor each), RM+IQL, IPL and
//!    Oracle IQL — `jobs` at a time;
//! 6. the results: `results.json`, `comparison.svg`, `comparison.mp4` (or `.gif`: BC, PRC and the best
//!    baseline side by side, where rendering is available) and the printed table with the paper's row.
//!
//! Layout under `out_dir`: `data/` (generated datasets and their behaviour runs), and per dataset
//! `NAME/prefs.json`, `NAME/seedS/models/`, `NAME/seedS/<method>/`, `NAME/seedS/results.json`.
//! `data_seed` seeds the dataset and the preference sampling, `seed` everything trained on them.

pub mod paper;
pub mod report;
pub mod video;

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use prc_common::env::EnvId;
use prc_common::output::Existing;
use serde::{Deserialize, Serialize};

use crate::datasets::generate::{GenerateArgs, Kind};
use crate::offline::run::{Normalize, OfflineArgs, OfflineMethod};
use crate::online::config::{OnlineMethod, PrcSettings, TrainConfig, TwoStepSettings};
use crate::run::interrupt::Stopped;
use crate::run::progress::Bar;
use crate::run::stage::{Identity, Outputs, Stage};
use prc_common::wire::Algo;

/// Everything the main job does, with the defaults of `prc-learner pipeline`.
#[derive(Clone, Debug)]
pub struct PipelineConfig {
    pub env: EnvId,
    pub kind: Kind,
    /// A dataset to use instead of generating one (native, D4RL-layout HDF5).
    pub dataset: Option<PathBuf>,
    /// Preference labels of `dataset` to use instead of synthetic ones (people's labels).
    pub prefs: Option<PathBuf>,
    pub out_dir: PathBuf,
    pub seed: u64,
    pub data_seed: u64,
    /// Mean return that makes a snapshot "medium" (None: the env's D4RL level); with
    /// `budgets.medium_fraction` set, that fraction of the best snapshot instead.
    pub target_return: Option<f64>,
    pub budgets: Budgets,
    /// Independent stages run at once.
    pub jobs: usize,
}

/// Every budget of one dataset's stages: the main job's flags, a sweep preset's values (the same for
/// every dataset and seed of a sweep).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Budgets {
    /// Env steps of each env's behaviour SAC (the datasets' policies are its snapshots).
    pub behaviour_steps: u64,
    pub snapshot_every: u64,
    /// "Medium": the first snapshot reaching this fraction of the best one's return (None: D4RL's
    /// medium return levels, hopper 1400, halfcheetah 4700, walker2d 2900).
    pub medium_fraction: Option<f64>,
    /// Transitions of each generated dataset (medium-expert: of each half).
    pub transitions: u64,
    /// Preference pairs of 20-step clips (None: non-overlapping clips).
    pub pairs: Option<usize>,
    pub reward_steps: usize,
    pub bc_steps: usize,
    /// Env steps of PRC, naive and KL two-step.
    pub rl_steps: u64,
    pub radius: f32,
    pub kl_alpha: f64,
    /// Gradient steps of RM+IQL, IPL and Oracle IQL.
    pub offline_steps: usize,
    pub offline_eval_every: usize,
    pub eval_episodes: usize,
}

/// A method of the table.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    Bc,
    Naive,
    Kl,
    Ipl,
    RmIql,
    Prc,
    OracleIql,
    /// Figure 3: PPO on û (naive two-step with PPO, its policy started afresh).
    PpoPref,
    /// Figure 3: PPO on the reward model regressed on the true rewards.
    PpoTrue,
}

impl Method {
    /// The table's rows, in the paper's order of baselines, PRC, then the oracle.
    pub const TABLE: [Method; 7] = [
        Method::Bc,
        Method::Naive,
        Method::Kl,
        Method::Ipl,
        Method::RmIql,
        Method::Prc,
        Method::OracleIql,
    ];

    /// Figure 3's two runs (not columns of the table).
    pub const FIGURE3: [Method; 2] = [Method::PpoPref, Method::PpoTrue];

    /// The run directory's name and the paper table's column name.
    pub fn name(self) -> &'static str {
        match self {
            Method::Bc => "bc",
            Method::Naive => "naive",
            Method::Kl => "kl",
            Method::Ipl => "ipl",
            Method::RmIql => "rm-iql",
            Method::Prc => "prc",
            Method::OracleIql => "oracle-iql",
            Method::PpoPref => "ppo-pref",
            Method::PpoTrue => "ppo-true",
        }
    }

    pub fn label(self, cfg: &PipelineConfig) -> String {
        match self {
            Method::Bc => "BC (π_b⁰)".into(),
            Method::Naive => "naive two-step (SAC)".into(),
            Method::Kl => format!("KL two-step (SAC, α = {})", cfg.budgets.kl_alpha),
            Method::Ipl => "IPL".into(),
            Method::RmIql => "RM+IQL".into(),
            Method::Prc => format!("PRC (SAC, r = {})", cfg.budgets.radius),
            Method::OracleIql => "Oracle IQL (true rewards)".into(),
            Method::PpoPref => "PPO on û (preferences)".into(),
            Method::PpoTrue => "PPO on û regressed on the true rewards".into(),
        }
    }

    /// PRC, naive and KL two-step: SAC in the simulator on û.
    pub fn is_rl(self) -> bool {
        matches!(
            self,
            Method::Prc | Method::Naive | Method::Kl | Method::PpoPref | Method::PpoTrue
        )
    }
}

/// One row of the table: a method's scores, and where its run is.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct MethodResult {
    pub method: Method,
    pub label: String,
    pub best_score: f64,
    pub final_score: f64,
    /// The true score of the evaluation its own reward ranked highest (û for PRC, naive, KL and RM+IQL;
    /// IPL's implicit reward; the true reward for the oracle; BC has one policy).
    pub selected_score: f64,
    pub best_return: f64,
    pub final_return: f64,
    pub selected_return: f64,
    /// The paper's Table 1 score (mean, std) for this dataset, when it has one.
    pub paper: Option<(f64, f64)>,
    pub run_dir: Option<PathBuf>,
    /// A sweep's ablation value of the method's hyper-parameter (`r = 0.3`), when it ran at one; the
    /// report gives each value a column.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub variant: Option<String>,
}

/// A method run at one value of a sweep's list-valued axis (`sweep --radius 0.2,0.3,0.5`,
/// `--kl-alpha 0.01,0.1,1`) instead of the budgets' value; its run directory is `prc-r0.3`, `kl-a1`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Variant {
    Radius(f32),
    KlAlpha(f64),
}

impl Variant {
    /// The method whose hyper-parameter it sets.
    pub fn method(self) -> Method {
        match self {
            Variant::Radius(_) => Method::Prc,
            Variant::KlAlpha(_) => Method::Kl,
        }
    }

    /// The run directory's name.
    pub fn dir_name(self) -> String {
        match self {
            Variant::Radius(r) => format!("prc-r{r}"),
            Variant::KlAlpha(a) => format!("kl-a{a}"),
        }
    }

    /// What the report's column says.
    pub fn label(self) -> String {
        match self {
            Variant::Radius(r) => format!("r = {r}"),
            Variant::KlAlpha(a) => format!("α = {a}"),
        }
    }

    /// The budgets with this value.
    pub fn apply(self, b: &mut Budgets) {
        match self {
            Variant::Radius(r) => b.radius = r,
            Variant::KlAlpha(a) => b.kl_alpha = a,
        }
    }
}

/// `results.json`: the dataset, step 1's figures and the table.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Results {
    pub env: String,
    pub kind: String,
    pub seed: u64,
    pub data_seed: u64,
    pub dataset: PathBuf,
    pub dataset_transitions: usize,
    pub dataset_mean_return: f64,
    pub dataset_score: f64,
    pub reward_heldout_accuracy: f64,
    /// None when every held-out label is "equal".
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub true_reward_heldout_accuracy: Option<f64>,
    /// Given labels (`--prefs`, people's): how often the dataset's true reward agrees with them.
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub labels_true_reward_agreement: Option<f64>,
    pub rows: Vec<MethodResult>,
    /// Wall time of this invocation (stages reused from an earlier one cost nothing here).
    pub wall_seconds: f64,
    pub cpu: String,
    pub jobs: usize,
    /// The program that wrote these results (`crate::REVISION`), its kernels' instruction
    /// set and the command line; empty in files written before they were recorded.
    #[serde(default)]
    pub revision: String,
    #[serde(default)]
    pub isa: String,
    #[serde(default)]
    pub command: Vec<String>,
    /// Held-out R² of the reward model regressed on the true rewards (Figure 3), when it was fitted.
    #[serde(default)]
    pub true_reward_fit_r2: Option<f64>,
}

/// `--jobs N`, of the pipeline and of a local sweep: every job is a thread with its own processes, so
/// more than four per core only adds memory and contention (and past a few thousand, threads fail).
pub fn check_jobs(jobs: usize) -> Result<()> {
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    if jobs > 4 * cores {
        bail!(
            "--jobs {jobs}: expected at most {} (4 per core; this machine has {cores})",
            4 * cores
        );
    }
    Ok(())
}

impl Budgets {
    /// The one check of every budget, whoever set it (the pipeline's flags, a sweep's overrides, a
    /// preset), naming the flag: each count at least what its stage needs and small enough to be stored
    /// (a run's `config.toml` holds signed 64-bit integers).
    pub fn validate(&self) -> Result<()> {
        const STORED: u64 = i64::MAX as u64;
        let counts: [(&str, u64, u64); 9] = [
            ("--behaviour-steps", self.behaviour_steps, 1),
            ("--snapshot-every", self.snapshot_every, 1),
            ("--transitions", self.transitions, 1),
            ("--reward-steps", self.reward_steps as u64, 1),
            ("--bc-steps", self.bc_steps as u64, 1),
            ("--rl-steps", self.rl_steps, 5001),
            ("--offline-steps", self.offline_steps as u64, 1),
            ("--eval-episodes", self.eval_episodes as u64, 1),
            ("--pairs", self.pairs.map_or(1, |p| p as u64), 1),
        ];
        for (flag, value, least) in counts {
            if value < least {
                let why = if flag == "--rl-steps" {
                    "more than SAC's 5000 warm-up steps".to_string()
                } else {
                    format!("at least {least}")
                };
                bail!("{flag} {value}: expected {why}");
            }
            if value > STORED {
                bail!("{flag} {value}: expected at most {STORED}");
            }
        }
        if !(self.radius > 0.0 && self.radius <= 2.0) {
            bail!(
                "--radius {}: expected a radius in (0, 2] (from 2 on the box covers the whole action range)",
                self.radius
            );
        }
        if !(self.kl_alpha > 0.0 && self.kl_alpha.is_finite()) {
            bail!("--kl-alpha {}: expected a positive weight", self.kl_alpha);
        }
        if let Some(f) = self.medium_fraction
            && !(f > 0.0 && f <= 1.0)
        {
            bail!("--medium-fraction {f}: expected a fraction in (0, 1]");
        }
        if self.offline_eval_every == 0 || self.offline_eval_every > self.offline_steps {
            bail!(
                "--offline-eval-every {}: expected 1..={} (--offline-steps)",
                self.offline_eval_every,
                self.offline_steps
            );
        }
        Ok(())
    }
}

impl PipelineConfig {
    /// Every flag checked before the first stage writes anything.
    pub fn validate(&self) -> Result<()> {
        self.budgets.validate()?;
        if self.dataset.is_none() {
            crate::datasets::io::check_dataset_fits(
                "--transitions",
                self.budgets.transitions,
                self.env,
            )?;
        }
        if self.seed > i64::MAX as u64 || self.data_seed > i64::MAX as u64 {
            bail!(
                "--seed {} / --data-seed {}: expected at most {} (a run's config.toml stores signed 64-bit integers)",
                self.seed,
                self.data_seed,
                i64::MAX
            );
        }
        if self.dataset.is_none() && self.budgets.snapshot_every > self.budgets.behaviour_steps {
            bail!(
                "--snapshot-every {} is more than --behaviour-steps {}: no snapshot would be taken",
                self.budgets.snapshot_every,
                self.budgets.behaviour_steps
            );
        }
        // The preference stage's own bound (100 pairs per transition), known before the dataset exists.
        if let Some(pairs) = self.budgets.pairs
            && self.dataset.is_none()
            && pairs as u64 > 100 * self.budgets.transitions
        {
            bail!(
                "--pairs {pairs}: a dataset of --transitions {} holds at most {} pairs (100 per transition)",
                self.budgets.transitions,
                100 * self.budgets.transitions
            );
        }
        check_jobs(self.jobs)?;
        if self.jobs == 0 {
            bail!("--jobs 0: expected at least one job at a time");
        }
        if let Some(d) = &self.dataset
            && !d.exists()
        {
            bail!("--dataset {}: no such file or directory", d.display());
        }
        if let Some(p) = &self.prefs {
            if self.dataset.is_none() {
                bail!(
                    "--prefs {}: labels point into a given dataset; give it with --dataset",
                    p.display()
                );
            }
            if !p.is_file() {
                bail!("--prefs {}: no such file", p.display());
            }
        }
        Ok(())
    }

    /// The dataset's name in the layout: its file stem when given (`<stem>-data<data seed>` for a data
    /// seed other than 0: its preference pairs are others), else `<kind>-data<data seed>`.
    fn set_name(&self) -> String {
        let data = match &self.dataset {
            Some(d) => {
                let stem = d
                    .file_stem()
                    .map(|s| s.to_string_lossy().into_owned())
                    .unwrap_or_else(|| "dataset".into());
                if self.data_seed == 0 {
                    stem
                } else {
                    format!("{stem}-data{}", self.data_seed)
                }
            }
            None => format!("{}-data{}", self.kind.name(), self.data_seed),
        };
        // Given labels train models of their own, beside (not over) the synthetic labels' ones.
        match &self.prefs {
            Some(p) => format!(
                "{data}-labels-{}",
                p.file_stem()
                    .map_or("given".into(), |s| s.to_string_lossy())
            ),
            None => data,
        }
    }

    /// The dataset's kind in the results (the table's row): the generated kind, or the one a given
    /// file's name says (`hopper-medium-v2.hdf5`: medium, so the paper's row stands beside it), else
    /// the file's name.
    pub fn kind_label(&self) -> String {
        match &self.dataset {
            None => self.kind.name().to_string(),
            Some(_) => {
                let stem = self.set_name();
                crate::datasets::generate::Kind::in_name(&stem)
                    .map_or(stem, |k| k.name().to_string())
            }
        }
    }

    /// The directory of this seed's models, runs and results.
    pub fn seed_dir(&self) -> PathBuf {
        self.out_dir
            .join(self.set_name())
            .join(format!("seed{}", self.seed))
    }
}

pub use prc_common::machine::cpu_model;

/// Runs (or continues) the pipeline; returns its results, also written to `results.json`.
pub fn run(cfg: &PipelineConfig) -> Result<Results> {
    cfg.validate()?;
    // A given dataset is read and checked against --env before anything is written (not even the lock).
    let given = match &cfg.dataset {
        Some(d) => {
            let dataset = prc_common::data::read_any(d)?;
            crate::datasets::io::dataset_env(Some(cfg.env), &dataset, d)?;
            dataset.check_action_range(d)?;
            Some((d.clone(), dataset))
        }
        None => None,
    };
    let started = Instant::now();
    let set_dir = cfg.out_dir.join(cfg.set_name());
    let seed_dir = cfg.seed_dir();
    std::fs::create_dir_all(&seed_dir)
        .with_context(|| format!("--out-dir {}: cannot create", seed_dir.display()))?;
    let _lock = crate::run::lock::lock(&seed_dir, "pipeline")?;
    let mut overall = Bar::new("pipeline", 5 + Method::TABLE.len() as u64 - 1, "stages");
    overall.set(0);

    // 1. The dataset.
    let (data, dataset) = match given {
        Some(given) => given,
        None => {
            let data = generate(cfg)?;
            let dataset = prc_common::data::read_any(&data)?;
            (data, dataset)
        }
    };
    let env = crate::datasets::io::dataset_env(Some(cfg.env), &dataset, &data)?;
    overall.set(1);
    stop_if_signalled("dataset generation")?;

    // 2. Preferences.
    let prefs = preference_file(cfg, &data, &dataset, &set_dir)?;
    overall.set(2);

    // 3. Step 1.
    let models = seed_dir.join("models");
    let step1 = step_one(cfg, env, &data, &prefs, &models)?;
    overall.set(3);
    stop_if_signalled("pretrain")?;

    // 4. BC.
    let bc_return = bc(cfg, env, &models, &seed_dir)?;
    overall.set(4);

    // 5. The independent methods, `jobs` at a time.
    let ctx = StageInputs {
        cfg,
        env,
        data: &data,
        prefs: &prefs,
        models: &models,
        seed_dir: &seed_dir,
    };
    let finished = run_methods(&ctx, overall)?;

    // 6. The table.
    let results = table_of(
        cfg, env, &data, &dataset, &step1, bc_return, finished, started,
    );
    report::comparison_plot(&seed_dir.join("comparison.svg"), &results)?;
    match video::comparison_video(&seed_dir, env, &results) {
        Ok(path) => tracing::info!("comparison video: {}", path.display()),
        Err(e) => tracing::warn!("no comparison video: {e:#}"),
    }
    crate::run::report::write_json_atomic(
        &seed_dir.join("results.json"),
        &results,
        Existing::Replace,
    )?;
    Ok(results)
}

/// Stage 4: the deterministic clone's true return, evaluated once and kept in `SEED/bc/summary.json`.
pub(crate) fn bc(cfg: &PipelineConfig, env: EnvId, models: &Path, seed_dir: &Path) -> Result<f64> {
    #[derive(Serialize, Deserialize)]
    struct BcSummary {
        eval_return: f64,
        score: f64,
        eval_episodes: usize,
    }
    let file = seed_dir.join("bc").join("summary.json");
    let stage = bc_stage(cfg, models, seed_dir)?;
    let found: Option<BcSummary> = std::fs::read_to_string(&file)
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok());
    let legacy = found
        .as_ref()
        .is_some_and(|s| s.eval_episodes == cfg.budgets.eval_episodes);
    if stage.reuse(legacy)?
        && let Some(s) = found
    {
        return Ok(s.eval_return);
    }
    stage.remove()?;
    let eval_return = crate::run::eval::evaluate_clone(
        env,
        &models.join("clone.safetensors"),
        cfg.budgets.eval_episodes,
        cfg.seed,
    )?;
    std::fs::create_dir_all(file.parent().expect("a parent"))
        .with_context(|| format!("{}: cannot create", file.display()))?;
    crate::run::report::write_json_atomic(
        &file,
        &BcSummary {
            eval_return,
            score: prc_common::score::normalized_score(env.task, eval_return),
            eval_episodes: cfg.budgets.eval_episodes,
        },
        Existing::Replace,
    )?;
    stage.record()?;
    Ok(eval_return)
}

/// The stages of the layout with their identities (`run::stage`): what each is made from. The pipeline
/// makes them; a sweep's plan asks whether they are finished.
pub(crate) fn bc_stage(cfg: &PipelineConfig, models: &Path, seed_dir: &Path) -> Result<Stage> {
    let config = serde_json::json!({
        "env": cfg.env.to_string(),
        "seed": cfg.seed,
        "eval_episodes": cfg.budgets.eval_episodes,
    });
    let id = Identity::new("bc", config).input("clone", &models.join("clone.safetensors"))?;
    Ok(Stage::new(
        "BC's evaluation",
        Outputs::Dir(seed_dir.join("bc")),
        id,
    ))
}

/// The generated dataset: every setting of its generation (its behaviour run checks its own).
pub(crate) fn dataset_stage(cfg: &PipelineConfig) -> Stage {
    let a = generate_args(cfg);
    let config = serde_json::json!({
        "env": a.env.to_string(),
        "kind": a.kind.name(),
        "seed": a.seed,
        "transitions": a.transitions,
        "train_steps": a.train_steps,
        "target_return": a.target_return,
        "medium_fraction": a.medium_fraction,
        "medium_or_best": a.medium_or_best,
        "snapshot_every": a.snapshot_every,
        "snapshot_episodes": a.snapshot_episodes,
        "lr": a.lr,
        "hidden": a.hidden.0,
    });
    Stage::new(
        "the dataset",
        Outputs::File(a.out),
        Identity::new("dataset", config),
    )
}

/// The preference pairs: a given dataset's content is part of their settings (another file of the
/// same name is refused), a generated one is an input (made again, they are made again).
pub(crate) fn prefs_stage(cfg: &PipelineConfig, data: &Path, prefs: &Path) -> Result<Stage> {
    let mut config = serde_json::json!({
        "env": cfg.env.to_string(),
        "data_seed": cfg.data_seed,
        "pairs": cfg.budgets.pairs,
        "reward_scale": "min-max",
    });
    let mut id = Identity::new("prefs", serde_json::Value::Null);
    if cfg.dataset.is_some() {
        config["dataset"] = crate::run::stage::hash_of(data)?.into();
    } else {
        id = id.input("dataset", data)?;
    }
    id.config = config;
    Ok(Stage::new(
        "the preference pairs",
        Outputs::File(prefs.to_path_buf()),
        id,
    ))
}

pub(crate) fn step_one_stage(
    cfg: &PipelineConfig,
    data: &Path,
    prefs: &Path,
    models: &Path,
) -> Result<Stage> {
    let config = serde_json::json!({
        "env": cfg.env.to_string(),
        "seed": cfg.seed,
        "reward_steps": cfg.budgets.reward_steps,
        "bc_steps": cfg.budgets.bc_steps,
    });
    let id = Identity::new("step-1", config)
        .input("dataset", data)?
        .input("prefs", prefs)?;
    Ok(Stage::new("step 1", Outputs::Dir(models.to_path_buf()), id))
}

/// The preference file of the run: the given labels, checked against the dataset, or the synthetic
/// ones of stage 2 in `set_dir`.
fn preference_file(
    cfg: &PipelineConfig,
    data: &Path,
    dataset: &prc_common::data::D4rlDataset,
    set_dir: &Path,
) -> Result<PathBuf> {
    if let Some(given) = &cfg.prefs {
        crate::datasets::prefs::read_for(given, dataset)?;
        tracing::info!("preference labels: {} (given)", given.display());
        return Ok(given.clone());
    }
    let prefs = set_dir.join("prefs.json");
    preferences(cfg, data, &prefs)?;
    Ok(prefs)
}

/// Stage 2: the preference pairs of the dataset (reused when they are this run's, refused when they
/// are another's).
pub(crate) fn preferences(cfg: &PipelineConfig, data: &Path, prefs: &Path) -> Result<()> {
    // Another run's pairs are refused by name of what differs, before the record is asked.
    let readable = prefs.is_file() && crate::datasets::prefs::read(prefs).is_ok();
    if readable {
        prefs_are_this_runs(cfg, data, prefs)?;
    }
    let stage = prefs_stage(cfg, data, prefs)?;
    if stage.reuse(readable)? {
        return Ok(());
    }
    stage.remove()?;
    tracing::info!("preference pairs of {}", data.display());
    let built = crate::datasets::prefs::build_file(
        data,
        prefs,
        cfg.budgets.pairs,
        prc_common::data::prefs::RewardScale::MinMax,
        prc_common::data::prefs::CLIP_LEN,
        cfg.data_seed,
        Existing::Refuse,
        Some(cfg.env),
    )?;
    tracing::info!("{} pairs in {}", built.pairs, prefs.display());
    stage.record()
}

/// Whether the preference file in a run's layout is the one this run would build: from this dataset's
/// content (hash and length, not its name: another file of the same stem is another dataset), with
/// this run's data seed and pair count. The error names what differs and the way out.
pub(crate) fn prefs_are_this_runs(cfg: &PipelineConfig, data: &Path, prefs: &Path) -> Result<()> {
    let set = crate::datasets::prefs::read(prefs)?;
    let dataset = dataset_identity(data)?;
    let mut differs = vec![];
    if (set.dataset_hash.as_str(), set.dataset_len) != (dataset.0.as_str(), dataset.1) {
        differs.push(format!(
            "dataset hash {} ({} transitions), this run's {} is {} ({})",
            set.dataset_hash,
            set.dataset_len,
            data.display(),
            dataset.0,
            dataset.1
        ));
    }
    match set.seed {
        Some(seed) if seed == cfg.data_seed => {}
        Some(seed) => differs.push(format!("data seed {seed}, this run's {}", cfg.data_seed)),
        None => differs.push("labels that are not synthetic (no data seed)".into()),
    }
    if let Some(n) = cfg.budgets.pairs
        && set.pairs.len() != n
    {
        differs.push(format!("{} pairs, this run's {n}", set.pairs.len()));
    }
    if differs.is_empty() {
        return Ok(());
    }
    bail!(
        "{}: the preference pairs of another run ({}); its results are not this run's: use another --out-dir",
        prefs.display(),
        differs.join("; ")
    )
}

/// A dataset's content hash and length, computed once per file and process (a sweep asks for each
/// of its jobs).
fn dataset_identity(data: &Path) -> Result<(String, usize)> {
    use std::collections::HashMap;
    use std::sync::Mutex;
    static SEEN: Mutex<Option<HashMap<PathBuf, (String, usize)>>> = Mutex::new(None);
    let key = std::fs::canonicalize(data).unwrap_or_else(|_| data.to_path_buf());
    if let Some(id) = SEEN.lock().unwrap().get_or_insert_default().get(&key) {
        return Ok(id.clone());
    }
    let d = prc_common::data::read_any(data)
        .with_context(|| format!("{}: the dataset of the preference pairs", data.display()))?;
    let id = (d.content_hash(), d.len);
    SEEN.lock()
        .unwrap()
        .get_or_insert_default()
        .insert(key, id.clone());
    Ok(id)
}

/// Stage 3: the reward model and the clones in `models` (reused when finished), and their report.
pub(crate) fn step_one(
    cfg: &PipelineConfig,
    env: EnvId,
    data: &Path,
    prefs: &Path,
    models: &Path,
) -> Result<crate::datasets::pretrain::PretrainReport> {
    let stage = step_one_stage(cfg, data, prefs, models)?;
    let report = models.join("pretrain.json");
    if !stage.reuse(report.is_file())? {
        tracing::info!("step 1: reward model and behaviour clones");
        stage.remove()?;
        crate::datasets::pretrain::pretrain_dir(
            data,
            prefs,
            models,
            Some(env),
            &crate::algo::reward_model::RewardModelConfig {
                max_steps: cfg.budgets.reward_steps,
                ..Default::default()
            },
            &crate::datasets::pretrain::BcConfig {
                max_steps: cfg.budgets.bc_steps,
                ..Default::default()
            },
            cfg.seed,
            false,
        )?;
        stage.record()?;
    }
    serde_json::from_str(&std::fs::read_to_string(&report)?)
        .with_context(|| format!("{}: not a pretrain report", report.display()))
}

/// Stage 5: PRC, naive, KL and the offline methods, `jobs` at a time on a shared queue; the first
/// failure (after the others have finished) or a stop signal ends the pipeline.
fn run_methods(ctx: &StageInputs, overall: Bar) -> Result<Vec<MethodResult>> {
    let queue: Mutex<VecDeque<Method>> = Mutex::new(
        [
            Method::Prc,
            Method::RmIql,
            Method::Naive,
            Method::Ipl,
            Method::Kl,
            Method::OracleIql,
        ]
        .into(),
    );
    let done: Mutex<Vec<(Method, Result<MethodResult>)>> = Mutex::new(Vec::new());
    let overall = Mutex::new(overall);
    let jobs = ctx.cfg.jobs.min(6);
    crate::online::learner::set_concurrent_jobs(jobs);
    std::thread::scope(|scope| {
        for _ in 0..jobs {
            scope.spawn(|| {
                loop {
                    if crate::run::interrupt::requested().is_some() {
                        break;
                    }
                    let Some(method) = queue.lock().expect("queue").pop_front() else {
                        break;
                    };
                    let result = ctx.run_method(method);
                    let failed = result.is_err();
                    done.lock().expect("results").push((method, result));
                    let mut bar = overall.lock().expect("bar");
                    let n = 4 + done.lock().expect("results").len() as u64;
                    bar.set(n);
                    if failed {
                        tracing::error!("{} failed; the other stages go on", method.name());
                    }
                }
            });
        }
    });
    let mut finished = done.into_inner().expect("results");
    if let Some(signal) = crate::run::interrupt::requested() {
        return Err(Stopped::new(
            signal,
            "the pipeline; its progress is saved, and the same pipeline command continues it",
        )
        .into());
    }
    if let Some(pos) = finished.iter().position(|(_, r)| r.is_err()) {
        let (method, r) = finished.swap_remove(pos);
        return Err(r
            .expect_err("an error")
            .context(format!("pipeline stage {}", method.name())));
    }
    Ok(finished
        .into_iter()
        .map(|(_, r)| r.expect("errors returned above"))
        .collect())
}

/// Stage 6: the results table, BC's row first, the rows in the paper's order.
#[allow(clippy::too_many_arguments)] // the pipeline's stages' outputs, each used once
pub(crate) fn table_of(
    cfg: &PipelineConfig,
    env: EnvId,
    data: &Path,
    dataset: &prc_common::data::D4rlDataset,
    step1: &crate::datasets::pretrain::PretrainReport,
    bc_return: f64,
    finished: Vec<MethodResult>,
    started: Instant,
) -> Results {
    let task = env.task;
    let kind = cfg.kind_label();
    let bc_score = prc_common::score::normalized_score(task, bc_return);
    let mut rows = vec![MethodResult {
        method: Method::Bc,
        label: Method::Bc.label(cfg),
        best_score: bc_score,
        final_score: bc_score,
        selected_score: bc_score,
        best_return: bc_return,
        final_return: bc_return,
        selected_return: bc_return,
        paper: paper::score(task, &kind, "bc"),
        run_dir: None,
        variant: None,
    }];
    rows.extend(finished);
    rows.sort_by_key(|r| Method::TABLE.iter().position(|m| *m == r.method));
    let returns = prc_common::data::complete_episode_returns(
        &dataset.rewards,
        &dataset.terminals,
        &dataset.timeouts,
    );
    let mean_return = returns.iter().sum::<f64>() / returns.len().max(1) as f64;
    Results {
        env: env.to_string(),
        kind,
        seed: cfg.seed,
        data_seed: cfg.data_seed,
        dataset: data.to_path_buf(),
        dataset_transitions: dataset.len,
        dataset_mean_return: mean_return,
        dataset_score: prc_common::score::normalized_score(task, mean_return),
        reward_heldout_accuracy: step1.reward_heldout_accuracy,
        true_reward_heldout_accuracy: step1.true_reward_heldout_accuracy,
        labels_true_reward_agreement: step1.labels_true_reward_agreement,
        rows,
        wall_seconds: started.elapsed().as_secs_f64(),
        cpu: cpu_model(),
        jobs: cfg.jobs,
        revision: crate::REVISION.to_string(),
        isa: format!("{:?}", crate::nn::gemm::Isa::detect()),
        command: std::env::args().collect(),
        true_reward_fit_r2: std::fs::read_to_string(
            cfg.seed_dir().join("models-true/true-fit.json"),
        )
        .ok()
        .and_then(|t| serde_json::from_str::<crate::datasets::pretrain::TrueRewardFit>(&t).ok())
        .map(|f| f.heldout_r2),
    }
}

/// What every method's stage reads.
pub(crate) struct StageInputs<'a> {
    pub(crate) cfg: &'a PipelineConfig,
    pub(crate) env: EnvId,
    pub(crate) data: &'a Path,
    pub(crate) prefs: &'a Path,
    pub(crate) models: &'a Path,
    pub(crate) seed_dir: &'a Path,
}

impl StageInputs<'_> {
    pub(crate) fn run_method(&self, method: Method) -> Result<MethodResult> {
        self.run_method_as(method, None)
    }

    /// `method`, or with `variant` the method at that value of its hyper-parameter, in its own
    /// directory.
    pub(crate) fn run_method_as(
        &self,
        method: Method,
        variant: Option<Variant>,
    ) -> Result<MethodResult> {
        match variant {
            None => self.run_method_in(method, &self.seed_dir.join(method.name()), None),
            Some(v) => {
                let mut cfg = self.cfg.clone();
                v.apply(&mut cfg.budgets);
                let ctx = StageInputs { cfg: &cfg, ..*self };
                ctx.run_method_in(method, &self.seed_dir.join(v.dir_name()), Some(v.label()))
            }
        }
    }

    fn run_method_in(
        &self,
        method: Method,
        dir: &Path,
        variant: Option<String>,
    ) -> Result<MethodResult> {
        let dir = dir.to_path_buf();
        let task = self.env.task;
        let kind = self.cfg.kind_label();
        let s = if method.is_rl() {
            crate::online::ensure(&dir, method.name(), self.train_config(method))?.scores
        } else {
            self.offline(method, &dir)?.scores
        };
        Ok(MethodResult {
            method,
            label: method.label(self.cfg),
            best_score: s.best_score,
            final_score: s.final_score,
            selected_score: s.selected_score,
            best_return: s.best_eval_return,
            final_return: s.final_eval_return,
            selected_return: s.selected_eval_return,
            paper: paper::score(task, &kind, method.name()),
            run_dir: Some(dir),
            variant,
        })
    }

    /// PRC, naive or KL: SAC with one actor on û, the pipeline's budget.
    fn train_config(&self, method: Method) -> TrainConfig {
        let ppo = Method::FIGURE3.contains(&method);
        let mut cfg = TrainConfig::new(self.env, if ppo { Algo::Ppo } else { Algo::Sac });
        cfg.seed = self.cfg.seed;
        cfg.env_steps = self.cfg.budgets.rl_steps;
        cfg.eval_episodes = self.cfg.budgets.eval_episodes;
        let rm = self.models.join("reward_model.safetensors");
        let offset = crate::algo::reward_model::DEFAULT_REWARD_OFFSET;
        let two_step = |reward_model: PathBuf, init_policy: Option<PathBuf>| TwoStepSettings {
            reward_model,
            init_policy,
            reward_offset: offset,
        };
        cfg.method = match method {
            Method::Prc => OnlineMethod::Prc(PrcSettings {
                clone: self.models.join("clone.safetensors"),
                reward_model: rm,
                radius: self.cfg.budgets.radius,
                reward_offset: offset,
                start_at_clone: true,
                critic_prefit: None,
            }),
            // Figure 3: PPO from a fresh policy on û, or on the reward model fitted to the true rewards.
            Method::PpoPref => OnlineMethod::Naive(two_step(rm, None)),
            Method::PpoTrue => OnlineMethod::Naive(two_step(
                self.seed_dir
                    .join("models-true")
                    .join("reward_model.safetensors"),
                None,
            )),
            Method::Kl => OnlineMethod::Kl {
                alpha: self.cfg.budgets.kl_alpha,
                two_step: two_step(rm, Some(self.models.join("gaussian_clone.safetensors"))),
            },
            _ => OnlineMethod::Naive(two_step(
                rm,
                Some(self.models.join("gaussian_clone.safetensors")),
            )),
        };
        cfg
    }

    /// The stage of `method` (or its `variant`) in its run directory.
    pub(crate) fn method_stage(&self, method: Method, variant: Option<Variant>) -> Result<Stage> {
        let mut cfg = self.cfg.clone();
        let dir = match variant {
            None => self.seed_dir.join(method.name()),
            Some(v) => {
                v.apply(&mut cfg.budgets);
                self.seed_dir.join(v.dir_name())
            }
        };
        let ctx = StageInputs { cfg: &cfg, ..*self };
        if method.is_rl() {
            crate::online::stage_of(&dir, method.name(), &ctx.train_config(method))
        } else {
            ctx.offline_stage(method, &dir)
        }
    }

    /// Whether `method`'s run is finished as this sweep or pipeline would make it.
    pub(crate) fn method_is_finished(&self, method: Method, variant: Option<Variant>) -> bool {
        let Ok(stage) = self.method_stage(method, variant) else {
            return false;
        };
        let dir = stage.location();
        let legacy = if method.is_rl() {
            crate::online::finished_summary(dir).is_some()
        } else {
            crate::offline::run::finished_summary(dir).is_some()
        };
        stage.is_finished(legacy)
    }

    /// The arguments of RM+IQL, IPL or Oracle IQL in `dir`.
    fn offline_args(&self, method: Method, dir: &Path) -> OfflineArgs {
        OfflineArgs {
            method: match method {
                Method::RmIql => OfflineMethod::RmIql,
                Method::Ipl => OfflineMethod::Ipl,
                _ => OfflineMethod::OracleIql,
            },
            dataset: self.data.to_path_buf(),
            reward_model: (method == Method::RmIql)
                .then(|| self.models.join("reward_model.safetensors")),
            prefs: (method == Method::Ipl).then(|| self.prefs.to_path_buf()),
            run_dir: dir.to_path_buf(),
            env: Some(self.env),
            steps: self.cfg.budgets.offline_steps,
            eval_every: self.cfg.budgets.offline_eval_every,
            eval_episodes: self.cfg.budgets.eval_episodes,
            seed: self.cfg.seed,
            normalize_reward: Normalize::Auto,
            hidden: vec![256, 256],
            actor_schedule_steps: crate::algo::iql::IqlConfig::default().schedule_steps,
            reward_offset: crate::algo::reward_model::DEFAULT_REWARD_OFFSET,
            resume: true,
        }
    }

    /// An offline method's stage: its settings, and the dataset and models it reads.
    fn offline_stage(&self, method: Method, dir: &Path) -> Result<Stage> {
        crate::offline::run::stage_of(&self.offline_args(method, dir), dir)
    }

    /// RM+IQL, IPL or Oracle IQL, resumed from its checkpoint or reused when finished.
    fn offline(&self, method: Method, dir: &Path) -> Result<crate::offline::run::OfflineSummary> {
        let stage = self.offline_stage(method, dir)?;
        let found = crate::offline::run::finished_summary(dir);
        if stage.reuse(found.is_some())?
            && let Some(summary) = found
        {
            return Ok(summary);
        }
        if stage.record_path().is_file() {
            // Recorded, so finished once: damaged or made from other inputs (`reuse` said which).
            stage.remove()?;
        }
        let summary = crate::offline::run::train(&self.offline_args(method, dir)).map_err(|e| {
            match e.downcast_ref::<Stopped>() {
                Some(s) => Stopped {
                    signal: s.signal,
                    at: s.at.clone(),
                    what: format!(
                        "the pipeline in {}; the same pipeline command continues from its checkpoint",
                        dir.display()
                    ),
                }
                .into(),
                None => e,
            }
        })?;
        stage.record()?;
        Ok(summary)
    }
}

/// The dataset file: the given one, or where stage 1 writes the generated one.
pub(crate) fn dataset_file(cfg: &PipelineConfig) -> PathBuf {
    if let Some(given) = &cfg.dataset {
        return given.clone();
    }
    cfg.out_dir.join("data").join(format!(
        "{}-{}-data{}.prcd",
        cfg.env,
        cfg.kind.name(),
        cfg.data_seed
    ))
}

/// Stage 1: the generated dataset (reused when it exists).
pub(crate) fn generate(cfg: &PipelineConfig) -> Result<PathBuf> {
    let file = dataset_file(cfg);
    let stage = dataset_stage(cfg);
    if stage.reuse(file.is_file())? {
        return Ok(file);
    }
    stage.remove()?;
    tracing::info!(
        "dataset: a SAC behaviour policy, its snapshots, and a rollout of the {} one",
        cfg.kind.name()
    );
    crate::datasets::generate::run(&generate_args(cfg))?;
    stage.record()?;
    Ok(file)
}

/// The `dataset generate` call of stage 1; its behaviour run is shared by every kind of one env and
/// data seed.
pub(crate) fn generate_args(cfg: &PipelineConfig) -> GenerateArgs {
    let data_dir = cfg.out_dir.join("data");
    GenerateArgs {
        env: cfg.env,
        kind: cfg.kind,
        out: dataset_file(cfg),
        force: false,
        work_dir: Some(data_dir.join(format!("{}-behaviour-data{}", cfg.env, cfg.data_seed))),
        transitions: cfg.budgets.transitions,
        train_steps: cfg.budgets.behaviour_steps,
        target_return: cfg.target_return,
        medium_fraction: cfg.budgets.medium_fraction,
        medium_or_best: true,
        snapshot_every: cfg.budgets.snapshot_every,
        snapshot_episodes: 10,
        lr: 1e-3,
        hidden: "64,64,64".parse().expect("valid sizes"),
        seed: cfg.data_seed,
    }
}

/// Ends the pipeline when a signal stopped the stage that just returned: it left a checkpoint, and the
/// same command continues from it.
fn stop_if_signalled(stage: &str) -> Result<()> {
    match crate::run::interrupt::requested() {
        Some(signal) => Err(Stopped::new(
            signal,
            format!(
                "the pipeline during {stage}; its progress is saved, and the same pipeline command continues it"
            ),
        )
        .into()),
        None => Ok(()),
    }
}
