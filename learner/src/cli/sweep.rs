//! `prc-learner sweep` (datasets × methods × seeds, here or as Slurm arrays) and `sweep-task` (one job of
//! a saved sweep: what each Slurm array task runs). See [`crate::sweep`].

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::Args;

use super::Verdict;
use crate::datasets::generate::Kind;
use crate::pipeline::{Method, Variant};
use crate::sweep::{SweepPlan, presets};

#[derive(Debug, Args)]
pub struct SweepArgs {
    /// Budgets: `quick` (the whole grid in < 2 h on 2 cores) or `paper` (1M steps); `--list-presets`
    /// prints them. The budget flags below override single values.
    #[arg(long, default_value = "quick")]
    pub preset: String,
    /// Budgets from a file instead of a preset (the keys of `deploy/presets/main-job.toml`); the budget
    /// flags below override single values.
    #[arg(long, value_name = "FILE.toml", conflicts_with = "preset")]
    pub budgets: Option<PathBuf>,
    #[arg(long)]
    pub list_presets: bool,
    /// Where every job writes; default `runs/sweep-<preset>`. One directory holds one sweep's budgets.
    #[arg(long)]
    pub out_dir: Option<PathBuf>,
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "halfcheetah-v5,hopper-v5,walker2d-v5"
    )]
    pub envs: Vec<String>,
    #[arg(
        long,
        value_enum,
        value_delimiter = ',',
        default_value = "medium,medium-replay,medium-expert"
    )]
    pub kinds: Vec<Kind>,
    /// Methods of the table (BC comes with step 1 either way), and Figure 3's `ppo-pref` and `ppo-true`
    /// (PPO on û and on a reward model regressed on the true rewards, fitted in step 1).
    #[arg(long, value_delimiter = ',', value_parser = parse_method, default_value = "bc,naive,kl,ipl,rm-iql,prc,oracle-iql")]
    pub methods: Vec<Method>,
    #[arg(long, value_delimiter = ',', default_value = "0,1,2")]
    pub seeds: Vec<u64>,
    /// A given dataset instead of generated ones, as ENV=FILE (a D4RL HDF5 file such as
    /// `hopper-d4rl=hopper-medium-v2.hdf5`, a Minari dataset directory, a native file); repeatable. Its
    /// kind (the table's row) is read from its name. With any, the sweep's datasets are these alone and
    /// --envs and --kinds are unused.
    #[arg(long = "dataset", value_parser = parse_given)]
    pub datasets: Vec<crate::sweep::GivenDataset>,
    /// Seed of the datasets and their preference pairs.
    #[arg(long, default_value_t = 0)]
    pub data_seed: u64,
    /// Jobs at once; default: the number of cores.
    #[arg(long)]
    pub jobs: Option<usize>,
    /// Write Slurm job arrays (one per stage, afterok between them) and a submit script to this
    /// directory instead of running here.
    #[arg(long)]
    pub slurm: Option<PathBuf>,
    /// Print the graph's jobs by stage, marking those already finished, and run nothing.
    #[arg(long)]
    pub dry_run: bool,
    #[arg(long)]
    pub behaviour_steps: Option<u64>,
    #[arg(long)]
    pub snapshot_every: Option<u64>,
    #[arg(long)]
    pub transitions: Option<u64>,
    #[arg(long)]
    pub pairs: Option<usize>,
    #[arg(long)]
    pub reward_steps: Option<usize>,
    #[arg(long)]
    pub bc_steps: Option<usize>,
    #[arg(long)]
    pub rl_steps: Option<u64>,
    /// PRC's box radius; several (`0.2,0.3,0.5`): an ablation, PRC once per value, each its own
    /// column in the report.
    #[arg(long, allow_negative_numbers = true, value_delimiter = ',')]
    pub radius: Vec<f32>,
    /// KL two-step's α; several: an ablation, as --radius.
    #[arg(long, value_delimiter = ',')]
    pub kl_alpha: Vec<f64>,
    #[arg(long)]
    pub offline_steps: Option<usize>,
    #[arg(long)]
    pub offline_eval_every: Option<usize>,
    #[arg(long)]
    pub eval_episodes: Option<usize>,
}

fn parse_given(s: &str) -> Result<crate::sweep::GivenDataset, String> {
    match s.split_once('=') {
        Some((env, file)) if !env.is_empty() && !file.is_empty() => {
            Ok(crate::sweep::GivenDataset {
                env: env.to_string(),
                file: PathBuf::from(file),
            })
        }
        _ => Err(format!(
            "'{s}': expected ENV=FILE, such as hopper-d4rl=hopper-medium-v2.hdf5"
        )),
    }
}

fn parse_method(s: &str) -> Result<Method, String> {
    let all = Method::TABLE.iter().chain(&Method::FIGURE3);
    all.clone().copied().find(|m| m.name() == s).ok_or_else(|| {
        format!(
            "unknown method '{s}'; one of: {}",
            all.map(|m| m.name()).collect::<Vec<_>>().join(", ")
        )
    })
}

impl SweepArgs {
    pub fn plan(&self) -> Result<SweepPlan> {
        let (mut b, base) = match &self.budgets {
            Some(path) => (
                super::pipeline::read_budgets(path)?,
                format!("budgets of {}", path.display()),
            ),
            None => (presets::preset(&self.preset)?.budgets, self.preset.clone()),
        };
        let mut changed = false;
        macro_rules! set {
            ($($field:ident),*) => {$(
                if let Some(v) = self.$field { b.$field = v; changed = true; }
            )*};
        }
        set!(
            behaviour_steps,
            snapshot_every,
            transitions,
            reward_steps,
            bc_steps,
            rl_steps,
            offline_steps,
            offline_eval_every,
            eval_episodes
        );
        if let Some(p) = self.pairs {
            b.pairs = (p > 0).then_some(p);
            changed = true;
        }
        let variants = self.ablation(&mut b, &mut changed)?;
        b.validate()?;
        let name = if changed {
            format!("{base} (with overrides)")
        } else {
            base
        };
        // Absolute, so that a Slurm task, which starts in another directory, finds the same files.
        let out_dir = self.out_dir.clone().unwrap_or_else(|| {
            let name = match &self.budgets {
                Some(f) => f
                    .file_stem()
                    .map_or("budgets".into(), |s| s.to_string_lossy()),
                None => self.preset.as_str().into(),
            };
            PathBuf::from(format!("runs/sweep-{name}"))
        });
        let out_dir = std::path::absolute(&out_dir)
            .with_context(|| format!("--out-dir {}", out_dir.display()))?;
        let mut datasets = self.datasets.clone();
        for d in &mut datasets {
            d.file = std::path::absolute(&d.file)
                .with_context(|| format!("--dataset {}", d.file.display()))?;
        }
        Ok(SweepPlan {
            out_dir,
            preset: name,
            envs: self.envs.clone(),
            kinds: self.kinds.clone(),
            methods: self.methods.clone(),
            seeds: self.seeds.clone(),
            data_seed: self.data_seed,
            budgets: b,
            datasets,
            variants,
        })
    }

    /// `--radius` and `--kl-alpha`: one value overrides the budgets' (setting `changed`); several are
    /// an ablation, returned as the method's variants. Each value is checked as a budget.
    fn ablation(
        &self,
        b: &mut crate::pipeline::Budgets,
        changed: &mut bool,
    ) -> Result<Vec<Variant>> {
        let mut variants = vec![];
        for (values, variant) in [
            (
                self.radius
                    .iter()
                    .map(|&r| Variant::Radius(r))
                    .collect::<Vec<_>>(),
                "--radius",
            ),
            (
                self.kl_alpha.iter().map(|&a| Variant::KlAlpha(a)).collect(),
                "--kl-alpha",
            ),
        ] {
            for v in &values {
                let mut check = b.clone();
                v.apply(&mut check);
                check.validate()?;
            }
            match values.as_slice() {
                [] => {}
                [one] => {
                    one.apply(b);
                    *changed = true;
                }
                many => {
                    if many.iter().enumerate().any(|(i, v)| many[..i].contains(v)) {
                        bail!("{variant}: a value is repeated");
                    }
                    if !self.methods.contains(&many[0].method()) {
                        bail!(
                            "{variant} lists values for {}, which --methods does not run",
                            many[0].method().name()
                        );
                    }
                    variants.extend(many);
                    *changed = true;
                }
            }
        }
        Ok(variants)
    }
}

pub fn run(a: &SweepArgs) -> Result<Verdict> {
    if a.list_presets {
        print!("{}", presets::describe());
        return Ok(Verdict::Pass);
    }
    let plan = a.plan()?;
    let nodes = plan.graph()?;
    if a.dry_run {
        for (stage, jobs) in crate::sweep::by_stage(&nodes).iter().enumerate() {
            println!("{} ({} jobs)", crate::sweep::STAGES[stage], jobs.len());
            for j in jobs {
                let done = if plan.is_done(j) { "  [done]" } else { "" };
                println!("  {}{done}", j.id());
            }
        }
        return Ok(Verdict::Pass);
    }
    if let Some(dir) = &a.slurm {
        let binary = std::env::current_exe()?;
        let scripts = crate::sweep::slurm::Scripts::build(&plan, &nodes, dir, &binary)?;
        let inputs: Vec<&std::path::Path> =
            plan.datasets.iter().map(|d| d.file.as_path()).collect();
        scripts.check(&inputs)?;
        plan.save_or_check()?;
        let submit = scripts.write()?;
        println!(
            "{} jobs in {} stages; submit with: bash {}",
            nodes.len(),
            crate::sweep::STAGES.len(),
            submit.display()
        );
        return Ok(Verdict::Pass);
    }
    let jobs = a
        .jobs
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    crate::run::interrupt::on_stop_say(
        "the finished jobs are kept: the same command continues the sweep from them",
    );
    let outcome = crate::sweep::run_local(&plan, jobs)?;
    println!(
        "sweep {}: {} jobs ran, {} were already finished, {} failed, {} blocked; {:.0} s on {} ({jobs} at a time)",
        plan.out_dir.display(),
        outcome.ran,
        outcome.skipped,
        outcome.failed.len(),
        outcome.blocked.len(),
        outcome.wall_seconds,
        crate::pipeline::cpu_model()
    );
    if !outcome.failed.is_empty() {
        for (id, e) in &outcome.failed {
            eprintln!("failed: {id}: {e}");
        }
        bail!(
            "{} of the sweep's jobs failed ({} others need them); fix the cause and run the same command again",
            outcome.failed.len(),
            outcome.blocked.len()
        );
    }
    println!("table: prc-learner report {}", plan.out_dir.display());
    Ok(Verdict::Pass)
}

#[derive(Debug, Args)]
pub struct SweepTaskArgs {
    /// The sweep's directory (its `sweep.json`).
    #[arg(long)]
    pub out_dir: PathBuf,
    /// The stage: behaviour, dataset, prefs, step1, method or results.
    #[arg(long)]
    pub stage: String,
    /// The job's index in the stage (`$SLURM_ARRAY_TASK_ID`).
    #[arg(long)]
    pub task: usize,
}

pub fn run_task(a: &SweepTaskArgs) -> Result<Verdict> {
    let mut plan = SweepPlan::load(&a.out_dir)?;
    // The directory is the one this task was given (a plan of an earlier prc may name it relative to
    // wherever `sweep` ran); every dataset must be there, named absolutely, at every task's start.
    plan.out_dir = std::path::absolute(&a.out_dir)
        .with_context(|| format!("--out-dir {}", a.out_dir.display()))?;
    let file = a.out_dir.join("sweep.json");
    for d in &plan.datasets {
        if !d.file.is_absolute() {
            bail!(
                "{}: dataset {} is a relative path (written by an earlier prc); run `sweep` again to write the plan with absolute paths",
                file.display(),
                d.file.display()
            );
        }
        if !d.file.exists() {
            bail!(
                "{}: dataset {}: no such file or directory",
                file.display(),
                d.file.display()
            );
        }
    }
    // The plan's lists were given to `sweep`, not to this command: its errors are the file's.
    let nodes = plan.graph().with_context(|| {
        format!(
            "{}: not a valid sweep plan",
            a.out_dir.join("sweep.json").display()
        )
    })?;
    let job = crate::sweep::slurm::task(&nodes, &a.stage, a.task)?;
    let node = nodes
        .iter()
        .find(|n| &n.job == job)
        .expect("from the graph");
    for &n in &node.needs {
        if !plan.is_done(&nodes[n].job) {
            bail!(
                "{}: it needs {}, which has not finished",
                job.id(),
                nodes[n].job.id()
            );
        }
    }
    if plan.is_done(job) && !matches!(job, crate::sweep::Job::Results { .. }) {
        println!("{}: already finished", job.id());
        return Ok(Verdict::Pass);
    }
    plan.run_job(job)?;
    println!("{}: finished", job.id());
    Ok(Verdict::Pass)
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Sweep {
        #[command(flatten)]
        args: SweepArgs,
    }

    #[test]
    fn a_budgets_file_replaces_the_preset_and_flags_override_it() {
        let file = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../deploy/presets/main-job.toml");
        let f = file.to_str().unwrap();
        let plan = |argv: &[&str]| {
            Sweep::try_parse_from(std::iter::once("sweep").chain(argv.iter().copied()))
                .unwrap()
                .args
                .plan()
                .unwrap()
        };
        let main_job = super::super::pipeline::read_budgets(&file).unwrap();
        let p = plan(&["--budgets", f]);
        assert_eq!(p.budgets, main_job);
        assert!(
            p.out_dir.ends_with("runs/sweep-main-job"),
            "{}",
            p.out_dir.display()
        );
        assert!(p.preset.contains("main-job.toml"), "{}", p.preset);
        let p = plan(&["--budgets", f, "--rl-steps", "20000"]);
        assert_eq!(p.budgets.rl_steps, 20_000);
        assert_eq!(p.budgets.radius, main_job.radius);
        assert!(p.preset.ends_with("(with overrides)"));
        assert!(Sweep::try_parse_from(["sweep", "--budgets", f, "--preset", "paper"]).is_err());
    }
}
