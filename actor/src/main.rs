//! prc-actor: steps vectorised MuJoCo environments. `run` serves a learner over iceoryx2 shared memory;
//! `rollout` steps an env on its own with a uniform-random policy and reports throughput and returns.

mod bench;
mod run;

use std::io::IsTerminal;
use std::process::ExitCode;
use std::time::Instant;

use anyhow::Result;
use clap::{Parser, Subcommand};
use prc_common::env::{EnvId, VecEnv};
use prc_common::rng::ChaCha12Rng;
use rand::{Rng, SeedableRng};

#[derive(Debug, Parser)]
#[command(
    name = "prc-actor",
    version = concat!(env!("CARGO_PKG_VERSION"), " (", env!("PRC_REVISION"), ")"),
    about = "prc actor: steps MuJoCo environments"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Serve a learner: fetch the run's config over shared memory, step the env with the newest
    /// weights, publish transitions. Started by `prc-learner train`, or by hand / a service manager.
    Run {
        /// Run directory (or its name under runs/).
        #[arg(long)]
        run: std::path::PathBuf,
        /// This actor's id, 0 ≤ id < the learner's actor count.
        #[arg(long, default_value_t = 0)]
        actor_id: u32,
    },
    /// Benchmark: the actor pipeline (inference, env step, publish) vs the bare vectorised env loop.
    Bench {
        #[arg(long, default_value = "hopper-v5")]
        env: EnvId,
        #[arg(long, default_value_t = 8, value_parser = clap::value_parser!(u64).range(1..=1024))]
        num_envs: u64,
        #[arg(long, default_value_t = 100_000, value_parser = clap::value_parser!(u64).range(1..))]
        steps: u64,
        #[arg(long, default_value_t = 8, value_parser = clap::value_parser!(u64).range(1..=4096))]
        vector_steps_per_message: u64,
        #[arg(long, default_value = "64,64,64")]
        hidden: prc_common::nets::LayerSizes,
    },
    /// Step a vectorised env with a uniform-random policy; print env steps/s and episode returns.
    Rollout {
        #[arg(long, default_value = "hopper-v5")]
        env: EnvId,
        /// Copies stepped in lockstep.
        #[arg(long, default_value_t = 8, value_parser = clap::value_parser!(u64).range(1..=1024))]
        num_envs: u64,
        /// Env steps in all (summed over copies).
        #[arg(long, default_value_t = 100_000, value_parser = clap::value_parser!(u64).range(1..))]
        steps: u64,
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
}

fn rollout(env: EnvId, num_envs: usize, steps: usize, seed: u64) -> Result<()> {
    let mut venv = VecEnv::new(env, num_envs, seed)?;
    let mut rng = ChaCha12Rng::seed_from_u64(seed);
    let mut actions = vec![0.0f32; num_envs * env.act_dim()];
    let (mut episodes, mut return_sum) = (0usize, 0.0);
    let vector_steps = steps.div_ceil(num_envs);
    let start = Instant::now();
    for _ in 0..vector_steps {
        actions
            .iter_mut()
            .for_each(|a| *a = rng.random_range(-1.0..1.0));
        venv.step(&actions)?;
        for i in 0..num_envs {
            if let Some((ret, _)) = venv.finished_episode(i) {
                episodes += 1;
                return_sum += ret;
            }
        }
    }
    let secs = start.elapsed().as_secs_f64();
    let mean = if episodes > 0 {
        return_sum / episodes as f64
    } else {
        f64::NAN
    };
    println!(
        "{env}: {} env steps in {secs:.2} s = {:.0} steps/s; {episodes} episodes, mean return {mean:.1}",
        vector_steps * num_envs,
        (vector_steps * num_envs) as f64 / secs
    );
    Ok(())
}

fn main() -> ExitCode {
    prc_common::fsutil::restrict_umask();
    let cli = Cli::parse();
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .init();
    let result = match cli.command {
        Command::Run { run, actor_id } => run::run(&run, actor_id),
        Command::Bench {
            env,
            num_envs,
            steps,
            vector_steps_per_message,
            hidden,
        } => bench::run(
            env,
            num_envs as usize,
            steps as usize,
            vector_steps_per_message as usize,
            &hidden.0,
        ),
        Command::Rollout {
            env,
            num_envs,
            steps,
            seed,
        } => rollout(env, num_envs as usize, steps as usize, seed),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(2)
        }
    }
}
