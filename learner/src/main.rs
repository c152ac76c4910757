//! prc-learner: the one command a user runs. Exit status: 0 success, 1 a check found a mismatch,
//! 2 bad input (flags, files) or a failure, with a message naming what was wrong.

use std::io::IsTerminal;
use std::process::ExitCode;

use clap::{CommandFactory, FromArgMatches, Parser, Subcommand};
use prc_learner::cli::{self, Verdict};

#[derive(Debug, Parser)]
#[command(
    name = "prc-learner",
    version = concat!(env!("CARGO_PKG_VERSION"), " (", env!("PRC_REVISION"), ")"),
    about = "Offline preference-based RL with constrained actions (PRC)"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// The main job: PRC end to end on a built-in default (dataset, preferences, step 1, constrained
    /// RL, BC and PRC scores).
    Pipeline(cli::pipeline::PipelineArgs),
    /// The paper's grid: datasets × methods × seeds as a graph of jobs, here (--jobs) or as Slurm
    /// job arrays (--slurm); every job resumable and skipped when finished.
    Sweep(Box<cli::sweep::SweepArgs>),
    /// One job of a saved sweep (what each Slurm array task runs).
    SweepTask(cli::sweep::SweepTaskArgs),
    /// Table 1 (best, final, selected scores; Markdown, CSV, JSON) and the figures from finished runs.
    Report(cli::report::ReportArgs),
    /// Step the three MuJoCo tasks with a random policy and report returns and throughput.
    Demo(cli::demo::DemoArgs),
    /// Trajectory datasets (native and D4RL HDF5): generate, verify against an env, inspect, convert.
    #[command(subcommand)]
    Dataset(cli::dataset::DatasetCommand),
    /// Train SAC or PPO with N supervised actor processes (transitions over iceoryx2 shared memory).
    Train(Box<cli::train::TrainArgs>),
    /// Preference sets: pairs of clips with Bradley–Terry labels.
    #[command(subcommand)]
    Prefs(cli::prefs::PrefsCommand),
    /// People's labels: a local page that shows pairs of clips and saves each answer.
    #[command(subcommand)]
    Label(cli::label::LabelCommand),
    /// Step 1: fit the reward model and the behaviour clones.
    Pretrain(cli::pretrain::PretrainArgs),
    /// Offline baselines on the same data: Oracle IQL (true rewards), RM+IQL (û), IPL (preferences).
    Offline(prc_learner::offline::run::OfflineArgs),
    /// Play a saved policy or clone on the true reward (deterministic, a run's evaluation states).
    Evaluate(cli::evaluate::EvaluateArgs),
    /// Content hashes of a directory of outputs (wall times aside): record them, or check a
    /// directory against recorded ones (exit 1 naming the first difference).
    #[command(subcommand)]
    Repro(cli::repro::ReproCommand),
    /// List the environments with their dimensions.
    Envs,
    /// Print a shell's completion script (e.g. `prc-learner completions bash > ~/.local/share/bash-completion/completions/prc-learner`).
    Completions {
        #[arg(value_enum)]
        shell: clap_complete::Shell,
    },
    /// Write the manual pages (roff): prc-learner.1 and one per subcommand, into DIR.
    Man {
        #[arg(long, value_name = "DIR")]
        out_dir: std::path::PathBuf,
    },
}

/// The manual pages of the program and each subcommand, into `dir`.
fn man_pages(dir: &std::path::Path) -> anyhow::Result<Verdict> {
    let mut pages = vec![("prc-learner".to_string(), Cli::command())];
    let mut i = 0;
    while i < pages.len() {
        let (name, cmd) = pages[i].clone();
        for sub in cmd.get_subcommands().filter(|s| s.get_name() != "help") {
            let full = format!("{name}-{}", sub.get_name());
            // clap names commands with &'static str; these few strings live as long as the program.
            let static_name: &'static str = Box::leak(full.clone().into_boxed_str());
            pages.push((full, sub.clone().name(static_name)));
        }
        i += 1;
    }
    for (name, cmd) in &pages {
        let mut roff = vec![];
        clap_mangen::Man::new(cmd.clone()).render(&mut roff)?;
        let path = dir.join(format!("{name}.1"));
        prc_common::output::write_file(&path, prc_common::output::Existing::Replace, &roff)?;
    }
    println!("{} manual pages in {}", pages.len(), dir.display());
    Ok(Verdict::Pass)
}

fn main() -> ExitCode {
    prc_common::fsutil::restrict_umask();
    let matches = Cli::command().get_matches();
    let mut cli = Cli::from_arg_matches(&matches).unwrap_or_else(|e| e.exit());
    // `train --config`, `pipeline --budgets`: only the flags given on the command line go on top of
    // the file.
    match (&mut cli.command, matches.subcommand()) {
        (Command::Train(args), Some(("train", m))) => args.given = cli::given_flags(m),
        (Command::Pipeline(args), Some(("pipeline", m))) => args.given = cli::given_flags(m),
        _ => {}
    }
    if let Err(e) = prc_learner::run::interrupt::install() {
        eprintln!("error: cannot install the SIGINT/SIGTERM handler: {e}");
        return ExitCode::from(2);
    }
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(prc_learner::run::progress::LogWriter)
        .with_ansi(std::io::stderr().is_terminal())
        .init();
    if let Err(e) =
        prc_learner::nn::gemm::Isa::from_env().and_then(|_| prc_learner::run::progress::check_env())
    {
        eprintln!("error: {e}");
        return ExitCode::from(2);
    }
    let result = match cli.command {
        Command::Pipeline(args) => cli::pipeline::run(&args),
        Command::Sweep(args) => cli::sweep::run(&args),
        Command::SweepTask(args) => cli::sweep::run_task(&args),
        Command::Report(args) => cli::report::run(&args),
        Command::Demo(args) => cli::demo::run(&args),
        Command::Dataset(cmd) => cli::dataset::run(cmd),
        Command::Train(args) => cli::train::run(&args),
        Command::Prefs(cmd) => cli::prefs::run(cmd),
        Command::Pretrain(args) => cli::pretrain::run(&args),
        Command::Label(cmd) => cli::label::run(cmd),
        Command::Offline(args) => cli::offline::run(&args),
        Command::Evaluate(args) => cli::evaluate::run(&args),
        Command::Repro(cmd) => cli::repro::run(&cmd),
        Command::Completions { shell } => {
            clap_complete::generate(
                shell,
                &mut Cli::command(),
                "prc-learner",
                &mut std::io::stdout(),
            );
            Ok(Verdict::Pass)
        }
        Command::Man { out_dir } => man_pages(&out_dir),
        Command::Envs => {
            for name in prc_common::env::ENV_NAMES {
                let id: prc_common::env::EnvId = name.parse().expect("listed names parse");
                println!("{name:18} obs {:2}  act {}", id.obs_dim(), id.act_dim());
            }
            Ok(Verdict::Pass)
        }
    };
    match result {
        Ok(Verdict::Pass) => ExitCode::SUCCESS,
        Ok(Verdict::Mismatch) => ExitCode::from(1),
        Err(e) => match e.downcast_ref::<prc_learner::run::interrupt::Stopped>() {
            Some(stopped) => {
                eprintln!("{stopped}");
                ExitCode::from(stopped.exit_code())
            }
            None => {
                eprintln!("error: {e:#}");
                ExitCode::from(2)
            }
        },
    }
}
