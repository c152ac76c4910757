//! `prc-learner demo`: the built-in default job for now — the three MuJoCo tasks stepped with a
//! uniform-random policy in a vectorised env, with return statistics, D4RL scores and throughput.

use std::time::Instant;

use anyhow::Result;
use clap::Args;
use prc_common::env::{EnvId, Task, Variant, VecEnv};
use prc_common::rng::ChaCha12Rng;
use prc_common::score::normalized_score;
use rand::{Rng, SeedableRng};

use super::Verdict;
use crate::run::table;
use crate::run::table::stats;

#[derive(Debug, Args)]
pub struct DemoArgs {
    /// Env steps per task (summed over the vectorised copies).
    #[arg(long, default_value_t = 50_000, value_parser = clap::value_parser!(u64).range(1..))]
    pub steps: u64,
    /// Copies per vectorised env.
    #[arg(long, default_value_t = 8, value_parser = clap::value_parser!(u64).range(1..=1024))]
    pub num_envs: u64,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

pub fn run(args: &DemoArgs) -> Result<Verdict> {
    let mut rows = vec![];
    for task in [Task::Hopper, Task::Walker2d, Task::HalfCheetah] {
        let id = EnvId::new(task, Variant::V5);
        let n = args.num_envs as usize;
        let mut venv = VecEnv::new(id, n, args.seed)?;
        let mut rng = ChaCha12Rng::seed_from_u64(args.seed);
        let mut actions = vec![0.0f64; n * id.act_dim()];
        let (mut returns, mut lengths) = (vec![], vec![]);
        let vector_steps = (args.steps as usize).div_ceil(n);
        let start = Instant::now();
        for _ in 0..vector_steps {
            actions
                .iter_mut()
                .for_each(|a| *a = rng.random_range(-1.0..1.0));
            venv.step(&actions)?;
            for i in 0..n {
                if let Some((ret, len)) = venv.finished_episode(i) {
                    returns.push(ret);
                    lengths.push(len as f64);
                }
            }
        }
        let seconds = start.elapsed().as_secs_f64();
        let (mean, std, _, _) = stats(&returns);
        let (len_mean, _, _, _) = stats(&lengths);
        tracing::info!(env = %id, episodes = returns.len(), "random-policy rollout done");
        rows.push(vec![
            id.to_string(),
            returns.len().to_string(),
            format!("{mean:.1} ± {std:.1}"),
            format!("{len_mean:.1}"),
            format!("{:.1}", normalized_score(task, mean)),
            format!("{:.0}", (vector_steps * n) as f64 / seconds),
        ]);
    }
    println!(
        "Uniform-random policy, {} env steps per task, {} copies per vectorised env:",
        args.steps, args.num_envs
    );
    print!(
        "{}",
        table::render(
            &[
                "env",
                "episodes",
                "return mean ± std",
                "length",
                "D4RL score",
                "env steps/s"
            ],
            &rows
        )
    );
    Ok(Verdict::Pass)
}
