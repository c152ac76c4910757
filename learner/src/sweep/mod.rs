//! The sweep: datasets × methods × seeds as a graph of jobs, run here `jobs` at a time or written out as
//! Slurm job arrays ([`slurm`]).
//!
//! The graph, per env: its behaviour run; per dataset (env × kind): its file, then its preference
//! pairs; per dataset and seed: step 1 (û, the clones, BC's score); then one job per method; then the
//! seed's `results.json`. Each env's directory `OUT/<env>/` is laid out as a `pipeline --out-dir`
//! (see [`crate::pipeline`]), so a pipeline and a sweep reuse each other's stages.
//!
//! Every job writes only its own outputs, skips itself when they are finished, resumes from its
//! checkpoint when they are not, and holds a lock (`OUT/.jobs/<id>.lock`) while it runs, so any two
//! jobs, of one sweep or of several processes (Slurm array tasks, a second `sweep` on the same
//! directory), can run at the same time.

pub mod presets;
pub mod slurm;

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::sync::{Condvar, Mutex};
use std::time::Instant;

use crate::run::stage::{Identity, Outputs, Stage};
use anyhow::{Context, Result, bail};
use prc_common::env::EnvId;
use prc_common::output::Existing;
use serde::{Deserialize, Serialize};

use crate::datasets::generate::Kind;
use crate::pipeline::{Method, PipelineConfig, StageInputs, Variant};
use crate::run::interrupt::Stopped;
use crate::run::progress::Bar;
pub use presets::Budgets;

/// What a sweep covers; saved as `OUT/sweep.json` (the Slurm tasks read it back).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SweepPlan {
    pub preset: String,
    pub out_dir: PathBuf,
    /// Env names (`hopper-v5`, …).
    pub envs: Vec<String>,
    pub kinds: Vec<Kind>,
    /// The table's methods to run (BC always comes with step 1).
    pub methods: Vec<Method>,
    pub seeds: Vec<u64>,
    /// Seed of every dataset and its preference pairs (seeds vary training on fixed data, as in the
    /// paper's protocol).
    pub data_seed: u64,
    pub budgets: Budgets,
    /// Given dataset files (`--dataset ENV=FILE`): where there are any, they are the sweep's datasets
    /// (no behaviour run, no generation; `envs` and `kinds` unused), each one's kind read from its name.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub datasets: Vec<GivenDataset>,
    /// An ablation's values (`--radius 0.2,0.3,0.5`, `--kl-alpha 0.01,0.1,1`): their method runs once
    /// per value, each in its own directory and column, instead of at the budgets' value.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub variants: Vec<Variant>,
}

/// A dataset file the sweep is given (D4RL HDF5, Minari directory, native) and the env it is of.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GivenDataset {
    pub env: String,
    pub file: PathBuf,
}

impl GivenDataset {
    /// The kind its file's name says ([`Kind::in_name`]).
    fn kind(&self) -> Option<Kind> {
        Kind::in_name(&self.file.file_stem().unwrap_or_default().to_string_lossy())
    }
}

/// One dataset of the sweep (generated, or a given file when the sweep has any).
#[derive(Clone, Copy, Debug, PartialEq)]
struct Cell {
    env: EnvId,
    kind: Kind,
}

/// One node of the graph.
#[derive(Clone, Debug, PartialEq)]
pub enum Job {
    Behaviour {
        env: EnvId,
    },
    Dataset {
        env: EnvId,
        kind: Kind,
    },
    Prefs {
        env: EnvId,
        kind: Kind,
    },
    StepOne {
        env: EnvId,
        kind: Kind,
        seed: u64,
    },
    Method {
        env: EnvId,
        kind: Kind,
        seed: u64,
        method: Method,
        variant: Option<Variant>,
    },
    Results {
        env: EnvId,
        kind: Kind,
        seed: u64,
    },
}

/// The stages in order; every job depends only on jobs of earlier stages (which is what lets Slurm run
/// one array per stage, each after the previous one).
pub const STAGES: [&str; 6] = [
    "behaviour",
    "dataset",
    "prefs",
    "step1",
    "method",
    "results",
];

impl Job {
    pub fn stage(&self) -> usize {
        match self {
            Job::Behaviour { .. } => 0,
            Job::Dataset { .. } => 1,
            Job::Prefs { .. } => 2,
            Job::StepOne { .. } => 3,
            Job::Method { .. } => 4,
            Job::Results { .. } => 5,
        }
    }

    /// A name unique in the sweep, also its lock file's name: `stage/env[/kind[/seedS[/method]]]`.
    pub fn id(&self) -> String {
        match self {
            Job::Behaviour { env } => format!("behaviour/{env}"),
            Job::Dataset { env, kind } => format!("dataset/{env}/{}", kind.name()),
            Job::Prefs { env, kind } => format!("prefs/{env}/{}", kind.name()),
            Job::StepOne { env, kind, seed } => format!("step1/{env}/{}/seed{seed}", kind.name()),
            Job::Method {
                env,
                kind,
                seed,
                method,
                variant,
            } => format!(
                "method/{env}/{}/seed{seed}/{}",
                kind.name(),
                variant.map_or_else(|| method.name().to_string(), |v| v.dir_name())
            ),
            Job::Results { env, kind, seed } => {
                format!("results/{env}/{}/seed{seed}", kind.name())
            }
        }
    }

    /// Cores the job keeps busy: an RL run is a learner and an actor process.
    pub fn cpus(&self) -> usize {
        match self {
            Job::Behaviour { .. } => 2,
            Job::Method { method, .. } if method.is_rl() => 2,
            _ => 1,
        }
    }
}

/// A job and the indices (into the graph) of the jobs it needs.
pub struct Node {
    pub job: Job,
    pub needs: Vec<usize>,
}

impl SweepPlan {
    /// Every check that can fail before anything is written.
    pub fn validate(&self) -> Result<()> {
        self.cells().map(|_| ())
    }

    /// The sweep's datasets: the given files, or every env × kind generated; checked.
    fn cells(&self) -> Result<Vec<Cell>> {
        for (what, empty) in [
            ("--methods", self.methods.is_empty()),
            ("--seeds", self.seeds.is_empty()),
        ] {
            if empty {
                bail!("{what}: expected at least one");
            }
        }
        // A repeated entry would be two jobs of one run racing each other.
        fn once<T: PartialEq + std::fmt::Debug>(what: &str, list: &[T]) -> Result<()> {
            if let Some((i, v)) = list
                .iter()
                .enumerate()
                .find(|(i, v)| list[..*i].contains(v))
            {
                bail!(
                    "{what}: {v:?} is given twice (entry {}); list each once",
                    i + 1
                );
            }
            Ok(())
        }
        once("--seeds", &self.seeds)?;
        once("--methods", &self.methods)?;
        once("--envs", &self.envs)?;
        once("--kinds", &self.kinds)?;
        once(
            "--dataset",
            &self.datasets.iter().map(|d| &d.file).collect::<Vec<_>>(),
        )?;
        if let Some(seed) = self.seeds.iter().find(|&&s| s > i64::MAX as u64) {
            bail!("--seeds {seed}: expected at most {}", i64::MAX);
        }
        let cells = if self.datasets.is_empty() {
            self.generated_cells()?
        } else {
            self.given_cells()?
        };
        for c in &cells {
            self.pipeline(c.env, c.kind, self.seeds[0]).validate()?;
        }
        Ok(cells)
    }

    fn generated_cells(&self) -> Result<Vec<Cell>> {
        let envs = self
            .envs
            .iter()
            .map(|e| {
                e.parse::<EnvId>()
                    .map_err(|err| anyhow::anyhow!("--envs {e}: {err}"))
            })
            .collect::<Result<Vec<_>>>()?;
        for (what, empty) in [
            ("--envs", envs.is_empty()),
            ("--kinds", self.kinds.is_empty()),
        ] {
            if empty {
                bail!("{what}: expected at least one");
            }
        }
        if self.kinds.contains(&Kind::Random) {
            bail!(
                "--kinds random: the sweep's datasets come from a behaviour run; generate random data with `dataset generate`"
            );
        }
        Ok(envs
            .iter()
            .flat_map(|&env| self.kinds.iter().map(move |&kind| Cell { env, kind }))
            .collect())
    }

    fn given_cells(&self) -> Result<Vec<Cell>> {
        let mut cells: Vec<Cell> = vec![];
        for g in &self.datasets {
            let what = format!("--dataset {}={}", g.env, g.file.display());
            let env: EnvId = g
                .env
                .parse()
                .map_err(|err| anyhow::anyhow!("{what}: {err}"))?;
            if !g.file.exists() {
                bail!("{what}: no such file or directory");
            }
            let kind = g.kind().with_context(|| {
                format!(
                    "{what}: its name says no kind; expected one of medium, medium-replay, medium-expert, expert, random in it, as D4RL's and Minari's names have (hopper-medium-v2.hdf5)"
                )
            })?;
            if cells.iter().any(|c| c.env == env && c.kind == kind) {
                bail!(
                    "{what}: a second {env} {} dataset; give one per env and kind",
                    kind.name()
                );
            }
            cells.push(Cell { env, kind });
        }
        Ok(cells)
    }

    /// The given file of (env, kind), if the sweep has one.
    fn given_file(&self, env: EnvId, kind: Kind) -> Option<PathBuf> {
        self.datasets
            .iter()
            .find(|g| g.env.parse::<EnvId>().ok() == Some(env) && g.kind() == Some(kind))
            .map(|g| g.file.clone())
    }

    /// The pipeline configuration of one dataset and seed: the layout and budgets every job uses.
    pub fn pipeline(&self, env: EnvId, kind: Kind, seed: u64) -> PipelineConfig {
        PipelineConfig {
            env,
            kind,
            dataset: self.given_file(env, kind),
            prefs: None,
            out_dir: self.out_dir.join(env.to_string()),
            seed,
            data_seed: self.data_seed,
            target_return: None,
            budgets: self.budgets.clone(),
            jobs: 1,
        }
    }

    /// The graph in stage order. Within a stage, seed 0 of every dataset comes before seed 1 (a sweep
    /// stopped early has one seed everywhere rather than three somewhere), and in the method stage the
    /// RL methods first (they are the longest).
    pub fn graph(&self) -> Result<Vec<Node>> {
        let cells = self.cells()?;
        let mut nodes: Vec<Node> = Vec::new();
        let find = |nodes: &[Node], job: &Job| nodes.iter().position(|n| &n.job == job);
        let push = |nodes: &mut Vec<Node>, job: Job, needs: Vec<Option<usize>>| {
            nodes.push(Node {
                job,
                needs: needs.into_iter().flatten().collect(),
            })
        };
        // Generated datasets need a behaviour run and a dataset job; given files, none.
        let generated: &[Cell] = if self.datasets.is_empty() {
            &cells
        } else {
            &[]
        };
        for c in generated {
            if find(&nodes, &Job::Behaviour { env: c.env }).is_none() {
                push(&mut nodes, Job::Behaviour { env: c.env }, vec![]);
            }
        }
        for &Cell { env, kind } in generated {
            let needs = vec![find(&nodes, &Job::Behaviour { env })];
            push(&mut nodes, Job::Dataset { env, kind }, needs);
        }
        // A given file's preferences need nothing before them.
        for &Cell { env, kind } in &cells {
            let needs = vec![find(&nodes, &Job::Dataset { env, kind })];
            push(&mut nodes, Job::Prefs { env, kind }, needs);
        }
        for &seed in &self.seeds {
            for &Cell { env, kind } in &cells {
                let needs = vec![find(&nodes, &Job::Prefs { env, kind })];
                push(&mut nodes, Job::StepOne { env, kind, seed }, needs);
            }
        }
        let mut methods = self.methods.clone();
        methods.sort_by_key(|m| !m.is_rl());
        methods.dedup();
        for &seed in &self.seeds {
            for &Cell { env, kind } in &cells {
                for &method in methods.iter().filter(|m| **m != Method::Bc) {
                    for variant in self.variants_of(method) {
                        let needs = vec![find(&nodes, &Job::StepOne { env, kind, seed })];
                        let job = Job::Method {
                            env,
                            kind,
                            seed,
                            method,
                            variant,
                        };
                        push(&mut nodes, job, needs);
                    }
                }
            }
        }
        for &seed in &self.seeds {
            for &Cell { env, kind } in &cells {
                let mut needs = vec![find(&nodes, &Job::StepOne { env, kind, seed })];
                needs.extend(nodes.iter().enumerate().map(|(i, n)| match n.job {
                    Job::Method {
                        env: e,
                        kind: k,
                        seed: s,
                        ..
                    } if e == env && k == kind && s == seed => Some(i),
                    _ => None,
                }));
                push(&mut nodes, Job::Results { env, kind, seed }, needs);
            }
        }
        Ok(nodes)
    }

    /// The runs of `method`: one per ablation value of it, else the one at the budgets' value.
    fn variants_of(&self, method: Method) -> Vec<Option<Variant>> {
        let of: Vec<Option<Variant>> = self
            .variants
            .iter()
            .filter(|v| v.method() == method)
            .map(|&v| Some(v))
            .collect();
        if of.is_empty() { vec![None] } else { of }
    }

    /// Writes `OUT/sweep.json`, or checks that the one there is this plan: one directory holds one
    /// sweep's budgets (runs of other budgets would be mixed in one table).
    pub fn save_or_check(&self) -> Result<()> {
        let file = self.out_dir.join("sweep.json");
        if let Ok(text) = prc_common::input::read_to_string(&file) {
            let there: SweepPlan = serde_json::from_str(&text)
                .with_context(|| format!("{}: not a sweep plan", file.display()))?;
            if there.budgets != self.budgets
                || there.data_seed != self.data_seed
                || there.variants != self.variants
            {
                bail!(
                    "{}: this directory holds a sweep with other budgets (preset {}); use another --out-dir",
                    self.out_dir.display(),
                    there.preset
                );
            }
        }
        std::fs::create_dir_all(&self.out_dir)
            .with_context(|| format!("--out-dir {}: cannot create", self.out_dir.display()))?;
        crate::run::report::write_json_atomic(&file, self, Existing::Replace)
    }

    /// Reads the plan a `sweep` saved in `dir`.
    pub fn load(dir: &Path) -> Result<SweepPlan> {
        let file = dir.join("sweep.json");
        let text = prc_common::input::read_to_string(&file).context("run `sweep` first")?;
        serde_json::from_str(&text).with_context(|| format!("{}: not a sweep plan", file.display()))
    }

    /// Where the job's seed comes in `seeds` (0 for the jobs every seed shares): a local sweep runs
    /// the ready job of the earliest seed first, so that one stopped early has whole seeds.
    fn seed_rank(&self, job: &Job) -> usize {
        match *job {
            Job::StepOne { seed, .. } | Job::Method { seed, .. } | Job::Results { seed, .. } => {
                self.seeds.iter().position(|s| *s == seed).unwrap_or(0)
            }
            _ => 0,
        }
    }

    /// Whether the job's outputs are all there (it is then skipped).
    pub fn is_done(&self, job: &Job) -> bool {
        match *job {
            Job::Behaviour { env } => {
                let cfg = self.pipeline(env, self.kinds[0], self.seeds[0]);
                let a = crate::pipeline::generate_args(&cfg);
                let work = a.work_dir.clone().expect("the pipeline names the work dir");
                let run = work.join("behaviour");
                let behaviour = crate::datasets::generate::behaviour_config(&a);
                work.join("snapshots.json").is_file()
                    && crate::online::stage_of(
                        &run,
                        crate::datasets::generate::BEHAVIOUR,
                        &behaviour,
                    )
                    .is_ok_and(|s| s.is_finished(crate::online::finished_summary(&run).is_some()))
            }
            Job::Dataset { env, kind } => {
                let cfg = self.pipeline(env, kind, self.seeds[0]);
                crate::pipeline::dataset_stage(&cfg)
                    .is_finished(crate::pipeline::dataset_file(&cfg).is_file())
            }
            // Done only when they are this sweep's: another dataset of the same name, or another data
            // seed, makes the job run, and the job refuses to write over them.
            Job::Prefs { env, kind } => {
                let cfg = self.pipeline(env, kind, self.seeds[0]);
                let prefs = self.set_dir(env, kind).join("prefs.json");
                let data = crate::pipeline::dataset_file(&cfg);
                prefs.is_file()
                    && crate::pipeline::prefs_are_this_runs(&cfg, &data, &prefs).is_ok()
                    && crate::pipeline::prefs_stage(&cfg, &data, &prefs)
                        .is_ok_and(|s| s.is_finished(true))
            }
            Job::StepOne { env, kind, seed } => self
                .with_inputs(env, kind, seed, |ctx| {
                    let step_one =
                        crate::pipeline::step_one_stage(ctx.cfg, ctx.data, ctx.prefs, ctx.models)?;
                    let bc = crate::pipeline::bc_stage(ctx.cfg, ctx.models, ctx.seed_dir)?;
                    let fit = || -> Result<bool> {
                        let s = self.true_fit_stage(ctx.cfg, ctx.data)?;
                        Ok(s.is_finished(s.location().join("true-fit.json").is_file()))
                    };
                    Ok(
                        step_one.is_finished(ctx.models.join("pretrain.json").is_file())
                            && bc.is_finished(ctx.seed_dir.join("bc/summary.json").is_file())
                            && (!self.methods.contains(&Method::PpoTrue) || fit()?),
                    )
                })
                .unwrap_or(false),
            Job::Method {
                env,
                kind,
                seed,
                method,
                variant,
            } => self
                .with_inputs(env, kind, seed, |ctx| {
                    Ok(ctx.method_is_finished(method, variant))
                })
                .unwrap_or(false),
            Job::Results { env, kind, seed } => self
                .pipeline(env, kind, seed)
                .seed_dir()
                .join("results.json")
                .is_file(),
        }
    }

    fn set_dir(&self, env: EnvId, kind: Kind) -> PathBuf {
        self.pipeline(env, kind, self.seeds[0])
            .seed_dir()
            .parent()
            .expect("a seed dir has a parent")
            .to_path_buf()
    }

    /// Runs one job (its needs finished), under its lock.
    pub fn run_job(&self, job: &Job) -> Result<()> {
        let lock_dir = self.out_dir.join(".jobs");
        std::fs::create_dir_all(&lock_dir)
            .with_context(|| format!("{}: cannot create", lock_dir.display()))?;
        // A second sweep on this directory waits for the first one's job, then finds it done.
        let _lock =
            crate::run::lock::wait_beside(&lock_dir.join(job.id().replace('/', "+")), "sweep job")?;
        if !matches!(job, Job::Results { .. }) && self.is_done(job) {
            tracing::info!("{}: finished by another sweep meanwhile", job.id());
            return Ok(());
        }
        match *job {
            Job::Behaviour { env } => {
                let cfg = self.pipeline(env, self.kinds[0], self.seeds[0]);
                crate::datasets::generate::behaviour(&crate::pipeline::generate_args(&cfg))?;
            }
            Job::Dataset { env, kind } => {
                crate::pipeline::generate(&self.pipeline(env, kind, self.seeds[0]))?;
            }
            Job::Prefs { env, kind } => {
                let cfg = self.pipeline(env, kind, self.seeds[0]);
                let data = crate::pipeline::dataset_file(&cfg);
                crate::pipeline::preferences(
                    &cfg,
                    &data,
                    &self.set_dir(env, kind).join("prefs.json"),
                )?;
            }
            Job::StepOne { env, kind, seed } => self.with_inputs(env, kind, seed, |ctx| {
                crate::pipeline::step_one(ctx.cfg, env, ctx.data, ctx.prefs, ctx.models)?;
                crate::pipeline::bc(ctx.cfg, env, ctx.models, ctx.seed_dir)?;
                if self.methods.contains(&Method::PpoTrue) {
                    self.true_reward_fit(ctx.cfg, ctx.data)?;
                }
                Ok(())
            })?,
            Job::Method {
                env,
                kind,
                seed,
                method,
                variant,
            } => {
                self.with_inputs(env, kind, seed, |ctx| {
                    ctx.run_method_as(method, variant).map(|_| ())
                })?;
            }
            Job::Results { env, kind, seed } => self.results(env, kind, seed)?,
        }
        match crate::run::interrupt::requested() {
            Some(signal) => Err(Stopped::new(
                signal,
                format!(
                    "the sweep during {}; its progress is saved, and the same sweep command continues it",
                    job.id()
                ),
            )
            .into()),
            None => Ok(()),
        }
    }

    /// Figure 3's reward model regressed on the true rewards, in `SEED/models-true/` (reused when
    /// finished as recorded).
    fn true_reward_fit(&self, cfg: &PipelineConfig, data: &Path) -> Result<()> {
        let stage = self.true_fit_stage(cfg, data)?;
        if stage.reuse(stage.location().join("true-fit.json").is_file())? {
            return Ok(());
        }
        stage.remove()?;
        crate::datasets::pretrain::fit_true_reward_dir(
            data,
            stage.location(),
            Some(cfg.env),
            &crate::algo::reward_model::RewardModelConfig {
                max_steps: cfg.budgets.reward_steps,
                ..Default::default()
            },
            cfg.seed,
            false,
        )?;
        stage.record()
    }

    fn true_fit_stage(&self, cfg: &PipelineConfig, data: &Path) -> Result<Stage> {
        let config = serde_json::json!({
            "env": cfg.env.to_string(),
            "seed": cfg.seed,
            "reward_steps": cfg.budgets.reward_steps,
        });
        let id = Identity::new("true-reward-fit", config).input("dataset", data)?;
        Ok(Stage::new(
            "Figure 3's reward model on the true rewards",
            Outputs::Dir(cfg.seed_dir().join("models-true")),
            id,
        ))
    }

    fn with_inputs<T>(
        &self,
        env: EnvId,
        kind: Kind,
        seed: u64,
        f: impl FnOnce(&StageInputs) -> Result<T>,
    ) -> Result<T> {
        let cfg = self.pipeline(env, kind, seed);
        let seed_dir = cfg.seed_dir();
        let data = crate::pipeline::dataset_file(&cfg);
        let prefs = self.set_dir(env, kind).join("prefs.json");
        let models = seed_dir.join("models");
        f(&StageInputs {
            cfg: &cfg,
            env,
            data: &data,
            prefs: &prefs,
            models: &models,
            seed_dir: &seed_dir,
        })
    }

    /// The seed's `results.json` and `comparison.svg`, as the pipeline writes them, from the finished
    /// runs.
    fn results(&self, env: EnvId, kind: Kind, seed: u64) -> Result<()> {
        let started = Instant::now();
        self.with_inputs(env, kind, seed, |ctx| {
            let dataset = prc_common::data::read_any(ctx.data)?;
            // Both reuse what step 1 wrote.
            let step1 = crate::pipeline::step_one(ctx.cfg, env, ctx.data, ctx.prefs, ctx.models)?;
            let bc_return = crate::pipeline::bc(ctx.cfg, env, ctx.models, ctx.seed_dir)?;
            let rows = self
                .methods
                .iter()
                .filter(|m| **m != Method::Bc)
                .flat_map(|&m| self.variants_of(m).into_iter().map(move |v| (m, v)))
                .map(|(m, v)| ctx.run_method_as(m, v))
                .collect::<Result<Vec<_>>>()?;
            let results = crate::pipeline::table_of(
                ctx.cfg, env, ctx.data, &dataset, &step1, bc_return, rows, started,
            );
            crate::pipeline::report::comparison_plot(
                &ctx.seed_dir.join("comparison.svg"),
                &results,
            )?;
            crate::run::report::write_json_atomic(
                &ctx.seed_dir.join("results.json"),
                &results,
                Existing::Replace,
            )
        })
    }
}

/// How a local sweep went.
pub struct SweepOutcome {
    pub ran: usize,
    pub skipped: usize,
    /// Jobs that failed, with their errors.
    pub failed: Vec<(String, String)>,
    /// Jobs not run because a job they need failed.
    pub blocked: Vec<String>,
    pub wall_seconds: f64,
}

#[derive(Clone, Copy, PartialEq)]
enum State {
    Waiting,
    Running,
    Done,
    Failed,
    Blocked,
}

/// The local scheduler's book: every job's state and the counts, behind one lock.
struct Book {
    state: Vec<State>,
    ran: usize,
    skipped: usize,
    failed: Vec<(String, String)>,
}

impl Book {
    /// The ready job (every need done) of the earliest seed, marked running.
    fn take_ready(&mut self, plan: &SweepPlan, nodes: &[Node]) -> Option<usize> {
        let ready = (0..nodes.len())
            .filter(|&i| {
                self.state[i] == State::Waiting
                    && nodes[i].needs.iter().all(|&n| self.state[n] == State::Done)
            })
            .min_by_key(|&i| (plan.seed_rank(&nodes[i].job), i))?;
        self.state[ready] = State::Running;
        Some(ready)
    }

    fn finish(&mut self, nodes: &[Node], i: usize, result: Result<bool>) {
        match result {
            Ok(skipped) => {
                self.state[i] = State::Done;
                if skipped {
                    self.skipped += 1;
                } else {
                    self.ran += 1;
                }
            }
            Err(e) => {
                let id = nodes[i].job.id();
                if e.downcast_ref::<Stopped>().is_none() {
                    tracing::error!("sweep: {id} failed: {e:#}");
                }
                self.state[i] = State::Failed;
                self.failed.push((id, format!("{e:#}")));
                // The graph is in order (needs first): one pass marks every dependent.
                for (j, node) in nodes.iter().enumerate().skip(i + 1) {
                    if node
                        .needs
                        .iter()
                        .any(|&n| matches!(self.state[n], State::Failed | State::Blocked))
                    {
                        self.state[j] = State::Blocked;
                    }
                }
            }
        }
    }

    fn settled(&self) -> usize {
        self.state
            .iter()
            .filter(|x| !matches!(x, State::Waiting | State::Running))
            .count()
    }
}

/// Runs one job unless it is finished (the results are always rebuilt); Ok(true) when skipped.
fn run_or_skip(plan: &SweepPlan, job: &Job) -> Result<bool> {
    if plan.is_done(job) && !matches!(job, Job::Results { .. }) {
        return Ok(true);
    }
    tracing::info!("sweep: {} starts", job.id());
    let t = Instant::now();
    plan.run_job(job)?;
    tracing::info!(
        "sweep: {} finished in {:.0} s",
        job.id(),
        t.elapsed().as_secs_f64()
    );
    Ok(false)
}

/// Runs the graph here, `jobs` at a time: a job starts when every job it needs has finished; a failure
/// blocks the jobs that need it and nothing else; a stop signal lets running jobs checkpoint and ends the
/// sweep.
pub fn run_local(plan: &SweepPlan, jobs: usize) -> Result<SweepOutcome> {
    crate::pipeline::check_jobs(jobs)?;
    if jobs == 0 {
        bail!("--jobs 0: expected at least one job at a time");
    }
    let nodes = plan.graph()?;
    plan.save_or_check()?;
    let started = Instant::now();
    let book = Mutex::new(Book {
        state: vec![State::Waiting; nodes.len()],
        ran: 0,
        skipped: 0,
        failed: Vec::new(),
    });
    let wake = Condvar::new();
    let bar = Mutex::new(Bar::new("sweep", nodes.len() as u64, "jobs"));
    crate::online::learner::set_concurrent_jobs(jobs);
    let next_job = || {
        let mut b = book.lock().expect("sweep state");
        loop {
            if crate::run::interrupt::requested().is_some() {
                return None;
            }
            if let Some(i) = b.take_ready(plan, &nodes) {
                return Some(i);
            }
            // Nothing ready and nothing running: what waits is blocked for good.
            if !b.state.contains(&State::Running) {
                return None;
            }
            b = wake.wait(b).expect("sweep state");
        }
    };
    std::thread::scope(|scope| {
        for _ in 0..jobs {
            scope.spawn(|| {
                while let Some(i) = next_job() {
                    let result = run_or_skip(plan, &nodes[i].job);
                    let mut b = book.lock().expect("sweep state");
                    b.finish(&nodes, i, result);
                    bar.lock().expect("bar").set(b.settled() as u64);
                    drop(b);
                    wake.notify_all();
                }
                wake.notify_all();
            });
        }
    });
    let b = book.into_inner().expect("sweep state");
    if let Some(signal) = crate::run::interrupt::requested() {
        return Err(Stopped::new(
            signal,
            "the sweep; finished jobs are kept, running ones checkpointed, and the same sweep command continues it",
        )
        .into());
    }
    let blocked = (0..nodes.len())
        .filter(|&i| b.state[i] == State::Blocked)
        .map(|i| nodes[i].job.id())
        .collect();
    Ok(SweepOutcome {
        ran: b.ran,
        skipped: b.skipped,
        failed: b.failed,
        blocked,
        wall_seconds: started.elapsed().as_secs_f64(),
    })
}

/// A queue of the graph's job ids by stage (what `--dry-run` prints and Slurm's arrays hold).
pub fn by_stage(nodes: &[Node]) -> Vec<VecDeque<&Job>> {
    let mut stages: Vec<VecDeque<&Job>> = vec![VecDeque::new(); STAGES.len()];
    for n in nodes {
        stages[n.job.stage()].push_back(&n.job);
    }
    stages
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_paper_grid_has_every_job_once_after_what_it_needs() {
        let plan = SweepPlan {
            preset: "quick".into(),
            out_dir: "/nonexistent/sweep".into(),
            envs: vec!["hopper-v5".into(), "walker2d-v5".into()],
            kinds: vec![Kind::Medium, Kind::MediumReplay, Kind::MediumExpert],
            methods: Method::TABLE.to_vec(),
            seeds: vec![0, 1, 2],
            data_seed: 0,
            budgets: presets::preset("quick").unwrap().budgets,
            datasets: vec![],
            variants: vec![],
        };
        let nodes = plan.graph().unwrap();
        let counts: Vec<usize> = by_stage(&nodes).iter().map(|s| s.len()).collect();
        // 2 envs; 6 datasets; 18 dataset-seeds, each with 6 method jobs (BC comes with step 1).
        assert_eq!(counts, vec![2, 6, 6, 18, 108, 18]);
        // A radius ablation of 3 values: PRC's one job per dataset-seed becomes three, in their own
        // directories.
        let ablation = SweepPlan {
            variants: [0.2, 0.3, 0.5].map(Variant::Radius).to_vec(),
            ..plan.clone()
        };
        let with = ablation.graph().unwrap();
        let counts: Vec<usize> = by_stage(&with).iter().map(|s| s.len()).collect();
        assert_eq!(counts, vec![2, 6, 6, 18, 144, 18]);
        let prc: Vec<String> = with
            .iter()
            .map(|n| n.job.id())
            .filter(|id| id.starts_with("method/hopper-v5/medium/seed0/prc"))
            .collect();
        assert_eq!(
            prc,
            [
                "method/hopper-v5/medium/seed0/prc-r0.2",
                "method/hopper-v5/medium/seed0/prc-r0.3",
                "method/hopper-v5/medium/seed0/prc-r0.5"
            ]
        );
        let ids: std::collections::HashSet<String> = nodes.iter().map(|n| n.job.id()).collect();
        assert_eq!(ids.len(), nodes.len(), "job ids are unique");
        for (i, n) in nodes.iter().enumerate() {
            assert!(!n.needs.is_empty() || n.job.stage() == 0, "{}", n.job.id());
            for &need in &n.needs {
                assert!(need < i, "{} needs a later job", n.job.id());
                assert!(nodes[need].job.stage() < n.job.stage());
            }
        }
        // A seed's results need its step 1 and its six methods.
        let results = nodes
            .iter()
            .find(|n| n.job.id() == "results/walker2d-v5/medium-expert/seed2")
            .unwrap();
        assert_eq!(results.needs.len(), 7);
        // Within the method stage, all of seed 0 comes first.
        let methods = &by_stage(&nodes)[4];
        assert!(
            methods
                .iter()
                .take(36)
                .all(|j| matches!(j, Job::Method { seed: 0, .. }))
        );
    }

    #[test]
    fn given_datasets_are_the_sweeps_datasets_with_their_kinds_from_their_names() {
        let dir = tempfile::tempdir().unwrap();
        let file = |name: &str| {
            let f = dir.path().join(name);
            std::fs::write(&f, b"").unwrap();
            f
        };
        let given = |env: &str, f: PathBuf| GivenDataset {
            env: env.into(),
            file: f,
        };
        let mut plan = SweepPlan {
            preset: "quick".into(),
            out_dir: dir.path().join("sweep"),
            envs: vec!["walker2d-v5".into()],
            kinds: vec![Kind::Medium],
            methods: Method::TABLE.to_vec(),
            seeds: vec![0, 1],
            data_seed: 0,
            budgets: presets::preset("quick").unwrap().budgets,
            datasets: vec![
                given("hopper-d4rl", file("hopper-medium-v2.hdf5")),
                given("hopper-d4rl", file("hopper_medium_replay-v2.hdf5")),
            ],
            variants: vec![],
        };
        let nodes = plan.graph().unwrap();
        let counts: Vec<usize> = by_stage(&nodes).iter().map(|s| s.len()).collect();
        // No behaviour run, no generation: 2 preference jobs (needing nothing), then per seed.
        assert_eq!(counts, vec![0, 0, 2, 4, 24, 4]);
        assert!(
            nodes
                .iter()
                .any(|n| n.job.id() == "prefs/hopper-d4rl/medium-replay" && n.needs.is_empty())
        );
        let env: EnvId = "hopper-d4rl".parse().unwrap();
        let cfg = plan.pipeline(env, Kind::Medium, 0);
        assert_eq!(cfg.dataset, Some(dir.path().join("hopper-medium-v2.hdf5")));
        assert_eq!(cfg.kind_label(), "medium");
        // A name that says no kind, a missing file and a second file of one cell are refused.
        for (bad, says) in [
            (
                given("hopper-d4rl", file("hopper.hdf5")),
                "its name says no kind",
            ),
            (
                given("hopper-d4rl", dir.path().join("hopper-expert-v2.hdf5")),
                "no such file",
            ),
            (
                given("hopper-d4rl", file("other-hopper-medium-v2.hdf5")),
                "a second hopper-d4rl medium dataset",
            ),
        ] {
            plan.datasets.push(bad);
            let Err(e) = plan.graph() else {
                panic!("{says}: accepted")
            };
            let e = format!("{e:#}");
            assert!(e.contains(says), "{e}");
            plan.datasets.pop();
        }
    }
}
