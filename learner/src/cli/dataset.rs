//! `prc-learner dataset …`: look at, verify, convert and produce trajectory datasets (the native `.prcd`
//! file and D4RL-layout HDF5; every command reads both, telling them apart by their first bytes).

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use clap::{Args, Subcommand};
use prc_common::data::{
    D4rlDataset, NativeDataset, Tolerances, VerifyReport, complete_episode_returns, native,
    read_any, verify,
};
use prc_common::env::EnvId;
use prc_common::output::{self, Existing};
use prc_common::score::normalized_score;

use super::Verdict;
use crate::datasets::io::{Format, rollout_uniform, write};
use crate::run::table::{self, stats};

#[derive(Debug, Subcommand)]
pub enum DatasetCommand {
    /// Replay a dataset's recorded states (infos/qpos, infos/qvel) in an env and compare every step's next
    /// observation, reward and termination. Exit 0: the dataset matches the env; 1: it does not;
    /// 2: the file is unreadable, not the D4RL layout, or of other dimensions.
    Verify(VerifyArgs),
    /// Sizes, episodes, return statistics and the env a dataset was made in (native or HDF5).
    Info(InfoArgs),
    /// Record uniform-random rollouts of an env (with qpos/qvel); `.prcd` output is native, else HDF5.
    Rollout(RolloutArgs),
    /// Convert a D4RL-layout HDF5 file or a Minari dataset directory into the native memory-mapped format.
    Import(ConvertArgs),
    /// Convert a native dataset into a D4RL-layout HDF5 file (float32, gzip, as D4RL ships them) or,
    /// with --format minari, a Minari dataset directory.
    Export(ExportArgs),
    /// Make a D4RL-style dataset: train SAC on the true reward, keep snapshots, roll one out.
    Generate(crate::datasets::generate::GenerateArgs),
}

#[derive(Debug, Args)]
pub struct ConvertArgs {
    /// Input file.
    pub file: PathBuf,
    /// Output file; written atomically, never over an existing file (unless --force).
    #[arg(long)]
    pub out: PathBuf,
    /// Replace --out if it exists (a regular file only).
    #[arg(long)]
    pub force: bool,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum ExportFormat {
    /// D4RL-layout HDF5 (one file).
    Hdf5,
    /// A Minari dataset directory (data/main_data.hdf5 and data/metadata.json).
    Minari,
}

#[derive(Debug, Args)]
pub struct ExportArgs {
    #[command(flatten)]
    pub convert: ConvertArgs,
    #[arg(long, value_enum, default_value = "hdf5")]
    pub format: ExportFormat,
    /// The env a Minari export records (a v5 env); default: the env the dataset records.
    #[arg(long)]
    pub env: Option<EnvId>,
}

#[derive(Debug, Args)]
pub struct VerifyArgs {
    /// Environment to check against, e.g. hopper-v5 or hopper-d4rl.
    #[arg(long)]
    pub env: EnvId,
    /// Dataset with recorded states: D4RL-layout HDF5, native, or a Minari directory.
    pub file: PathBuf,
    /// Print the report as JSON on stdout instead of a table.
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Args)]
pub struct InfoArgs {
    pub file: PathBuf,
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Args)]
pub struct RolloutArgs {
    #[arg(long)]
    pub env: EnvId,
    /// Transitions to record (whole episodes, the last one cut at this count as D4RL does).
    #[arg(long, default_value_t = 10_000, value_parser = clap::value_parser!(u64).range(1..))]
    pub steps: u64,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output file; written atomically, never over an existing file (unless --force).
    #[arg(long)]
    pub out: PathBuf,
    /// Replace --out if it exists (a regular file only).
    #[arg(long)]
    pub force: bool,
}

/// Runs a dataset subcommand; `Err` is an input error (exit 2).
pub fn run(cmd: DatasetCommand) -> Result<Verdict> {
    match cmd {
        DatasetCommand::Verify(args) => run_verify(&args),
        DatasetCommand::Info(args) => run_info(&args),
        DatasetCommand::Rollout(args) => run_rollout(&args),
        DatasetCommand::Import(args) => run_convert(&args, Format::Native),
        DatasetCommand::Export(args) => match args.format {
            ExportFormat::Hdf5 => run_convert(&args.convert, Format::Hdf5),
            ExportFormat::Minari => run_export_minari(&args),
        },
        DatasetCommand::Generate(args) => {
            crate::datasets::generate::run(&args).map(|_| Verdict::Pass)
        }
    }
}

fn read(path: &Path) -> Result<D4rlDataset> {
    tracing::info!(file = %path.display(), "reading");
    Ok(read_any(path)?)
}

fn run_convert(args: &ConvertArgs, to: Format) -> Result<Verdict> {
    let existing = Existing::from_force(args.force);
    output::check_file(&args.out, existing, &[&args.file])?;
    let is_native = native::is_native(&args.file);
    match (to, is_native) {
        (Format::Native, true) => bail!("{}: is already a native dataset", args.file.display()),
        (Format::Hdf5, false) if args.file.exists() => bail!(
            "{}: not a native dataset (expected a .prcd file written by `dataset import` or `rollout`)",
            args.file.display()
        ),
        _ => {}
    }
    let data = read(&args.file)?;
    data.check_action_range(&args.file)?;
    write(&data, &args.out, to, existing)?;
    println!(
        "wrote {} transitions ({} episodes, content hash {}) to {}",
        data.len,
        data.episode_count(),
        data.content_hash(),
        args.out.display()
    );
    Ok(Verdict::Pass)
}

fn run_export_minari(args: &ExportArgs) -> Result<Verdict> {
    let a = &args.convert;
    let existing = Existing::from_force(a.force);
    output::check_dir(&a.out, existing, prc_common::data::minari::KIND, &[&a.file])?;
    let data = read(&a.file)?;
    data.check_action_range(&a.file)?;
    let env = crate::datasets::io::dataset_env(args.env, &data, &a.file)?;
    prc_common::data::minari::write(&data, env, &a.out, existing)?;
    println!(
        "wrote {} transitions ({} episodes, content hash {}) to the Minari dataset {}",
        data.len,
        data.episode_count(),
        data.content_hash(),
        a.out.display()
    );
    Ok(Verdict::Pass)
}

fn run_verify(args: &VerifyArgs) -> Result<Verdict> {
    let data = read(&args.file)?;
    let tol = Tolerances::for_float_bits(data.value_bits());
    let report = verify(&data, args.env, tol)
        .with_context(|| format!("{}: cannot verify", args.file.display()))?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{}", verify_table(&args.file, &report));
    }
    Ok(if report.matches {
        Verdict::Pass
    } else {
        Verdict::Mismatch
    })
}

fn verify_table(file: &Path, r: &VerifyReport) -> String {
    let t = &r.tolerances;
    let rows = vec![
        vec![
            "next observation".into(),
            format!("{:.3e}", r.max_obs_error.error),
            format!("row {} [{}]", r.max_obs_error.row, r.max_obs_error.index),
            format!("{:.0e} + {:.0e}·|x|", t.obs_abs, t.obs_rel),
            format!("{} of {}", r.obs_mismatches, r.obs_compared),
        ],
        vec![
            "reward".into(),
            format!("{:.3e}", r.max_reward_error.error),
            format!("row {}", r.max_reward_error.row),
            format!("{:.0e} + {:.0e}·|r|", t.reward_abs, t.reward_rel),
            format!("{} of {}", r.reward_mismatches, r.steps),
        ],
        vec![
            "termination".into(),
            "-".into(),
            r.termination_mismatch_rows
                .first()
                .map(|i| format!("row {i}"))
                .unwrap_or_else(|| "-".into()),
            "exact".into(),
            format!("{} of {}", r.termination_mismatches, r.steps),
        ],
    ];
    let mut out = format!(
        "{} against {} ({} steps; made in {})\n",
        file.display(),
        r.env,
        r.steps,
        r.dataset_env.as_deref().unwrap_or("unrecorded env")
    );
    out.push_str(&table::render(
        &["check", "max error", "where", "tolerance", "mismatches"],
        &rows,
    ));
    if r.precision_rows > 0 {
        let rows: Vec<String> = r.precision_row_list.iter().map(|i| i.to_string()).collect();
        out.push_str(&format!(
            "{} rows beyond the tolerances are consistent within the stored precision (rows {}{}): replayed from states moved within the float32 rounding of each stored value, the recorded result lies within the replays' spread\n",
            r.precision_rows,
            rows.join(", "),
            if r.precision_rows > rows.len() { ", ..." } else { "" }
        ));
    }
    out.push_str(if r.matches {
        "MATCH: the dataset was made in this env\n"
    } else {
        "MISMATCH: the dataset was not made in this env\n"
    });
    out
}

#[derive(Debug, serde::Serialize)]
struct Info {
    file: String,
    format: String,
    env: Option<String>,
    transitions: usize,
    obs_dim: usize,
    act_dim: usize,
    float_bits: usize,
    episodes: usize,
    complete_episodes: usize,
    terminals: usize,
    timeouts: usize,
    has_next_observations: bool,
    has_states: bool,
    /// Over complete episodes; null when there is none.
    return_mean: Option<f64>,
    return_std: Option<f64>,
    return_min: Option<f64>,
    return_max: Option<f64>,
    score_mean: Option<f64>,
    metadata: Vec<(String, String)>,
}

/// The columns `info` looks at, borrowed: from the mapping of a native file (read in place) or from an
/// HDF5 file read into memory.
struct Columns<'a> {
    len: usize,
    obs_dim: usize,
    act_dim: usize,
    float_bits: usize,
    rewards: &'a [f64],
    terminals: &'a [bool],
    timeouts: &'a [bool],
    has_next_observations: bool,
    has_states: bool,
    metadata: Vec<(String, String)>,
}

fn run_info(args: &InfoArgs) -> Result<Verdict> {
    let native_file;
    let hdf5_file;
    let (format, c) = if native::is_native(&args.file) {
        native_file = NativeDataset::open(&args.file)?;
        let owned_meta = native_file.to_metadata();
        (
            "native (memory-mapped)",
            Columns {
                len: native_file.len(),
                obs_dim: native_file.obs_dim(),
                act_dim: native_file.act_dim(),
                float_bits: native_file.float_bits(),
                rewards: native_file.rewards(),
                terminals: native_file.terminals(),
                timeouts: native_file.timeouts(),
                has_next_observations: native_file.has_next_observations(),
                has_states: native_file.has_states(),
                metadata: owned_meta,
            },
        )
    } else {
        hdf5_file = read(&args.file)?;
        let d = &hdf5_file;
        (
            if args.file.is_dir() {
                "Minari dataset directory"
            } else {
                "D4RL-layout HDF5"
            },
            Columns {
                len: d.len,
                obs_dim: d.obs_dim,
                act_dim: d.act_dim,
                float_bits: d.float_bits,
                rewards: &d.rewards,
                terminals: &d.terminals,
                timeouts: &d.timeouts,
                has_next_observations: d.next_observations.is_some(),
                has_states: d.state_dims().is_some(),
                metadata: d.metadata.clone(),
            },
        )
    };
    let info = Info::of(&args.file, format, &c);
    if args.json {
        println!("{}", serde_json::to_string_pretty(&info)?);
    } else {
        print!("{}", table::render(&["field", "value"], &info.rows()));
    }
    Ok(Verdict::Pass)
}

impl Info {
    /// What `info` reports about the columns `c` of `file`.
    fn of(file: &Path, format: &str, c: &Columns) -> Info {
        let returns = complete_episode_returns(c.rewards, c.terminals, c.timeouts);
        let complete = returns.len();
        // A cut last episode counts as an episode, not as a complete one.
        let cut_last = c.len > 0 && !(c.terminals[c.len - 1] || c.timeouts[c.len - 1]);
        let (mean, std, min, max) = stats(&returns);
        let env: Option<EnvId> = c
            .metadata
            .iter()
            .find(|(k, _)| k == "env")
            .and_then(|(_, v)| v.parse().ok());
        let some = |v: f64| (complete > 0).then_some(v);
        Info {
            file: file.display().to_string(),
            format: format.into(),
            env: env.map(|e| e.to_string()),
            transitions: c.len,
            obs_dim: c.obs_dim,
            act_dim: c.act_dim,
            float_bits: c.float_bits,
            episodes: complete + cut_last as usize,
            complete_episodes: complete,
            terminals: c.terminals.iter().filter(|&&x| x).count(),
            timeouts: c.timeouts.iter().filter(|&&x| x).count(),
            has_next_observations: c.has_next_observations,
            has_states: c.has_states,
            return_mean: some(mean),
            return_std: some(std),
            return_min: some(min),
            return_max: some(max),
            score_mean: env
                .filter(|_| complete > 0)
                .map(|e| normalized_score(e.task, mean)),
            metadata: c.metadata.clone(),
        }
    }

    /// The table `info` prints.
    fn rows(&self) -> Vec<Vec<String>> {
        let returns = |f: &dyn Fn(f64, f64) -> String, a: Option<f64>, b: Option<f64>| match (a, b)
        {
            (Some(a), Some(b)) => f(a, b),
            _ => "no complete episode".into(),
        };
        let mut rows: Vec<Vec<String>> = vec![
            vec![
                "env".into(),
                self.env.clone().unwrap_or_else(|| "unrecorded".into()),
            ],
            vec!["format".into(), self.format.clone()],
            vec!["transitions".into(), self.transitions.to_string()],
            vec![
                "obs / act dim".into(),
                format!("{} / {}", self.obs_dim, self.act_dim),
            ],
            vec!["stored floats".into(), format!("float{}", self.float_bits)],
            vec![
                "episodes (complete)".into(),
                format!("{} ({})", self.episodes, self.complete_episodes),
            ],
            vec![
                "terminals / timeouts".into(),
                format!("{} / {}", self.terminals, self.timeouts),
            ],
            vec![
                "return mean ± std".into(),
                returns(
                    &|m, s| format!("{m:.1} ± {s:.1}"),
                    self.return_mean,
                    self.return_std,
                ),
            ],
            vec![
                "return min / max".into(),
                returns(
                    &|a, b| format!("{a:.1} / {b:.1}"),
                    self.return_min,
                    self.return_max,
                ),
            ],
            vec![
                "next_observations / qpos+qvel".into(),
                format!("{} / {}", self.has_next_observations, self.has_states),
            ],
        ];
        if let Some(s) = self.score_mean {
            rows.push(vec!["mean D4RL score".into(), format!("{s:.1}")]);
        }
        rows
    }
}

fn run_rollout(args: &RolloutArgs) -> Result<Verdict> {
    let existing = Existing::from_force(args.force);
    output::check_file(&args.out, existing, &[])?;
    crate::datasets::io::check_dataset_fits("--steps", args.steps, args.env)?;
    let mut data = rollout_uniform(args.env, args.steps as usize, args.seed)?;
    data.metadata = vec![
        ("env".to_string(), args.env.to_string()),
        ("policy".to_string(), "uniform-random".to_string()),
        ("seed".to_string(), args.seed.to_string()),
        ("mujoco_version".to_string(), "3.17.0".to_string()),
        (
            "writer".to_string(),
            format!("prc-learner {}", env!("CARGO_PKG_VERSION")),
        ),
    ];
    write(&data, &args.out, Format::for_output(&args.out), existing)?;
    println!(
        "wrote {} transitions ({} episodes) of {} to {}",
        data.len,
        data.episode_count(),
        args.env,
        args.out.display()
    );
    Ok(Verdict::Pass)
}
