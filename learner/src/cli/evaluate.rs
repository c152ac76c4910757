//! `prc-learner evaluate`: a saved policy or clone on the true reward, deterministically, from the same
//! initial states every run of that `--seed` evaluates from (so its return compares with a run's
//! `eval.csv`: BC against PRC's or the naive baseline's evaluation at step 0, say).

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;
use prc_common::env::EnvId;
use prc_common::nets::file::{MlpFile, ModelKind};
use prc_common::nets::inference::MlpForward;
use prc_common::policy::{Policy, PolicyKind};
use prc_common::score::normalized_score;
use rand::SeedableRng;

use super::Verdict;
use crate::run::eval::{eval_env_seed, play};

#[derive(Debug, Args)]
pub struct EvaluateArgs {
    /// A model file: the deterministic clone, a (tanh-)Gaussian clone (its mean action), a SAC policy
    /// snapshot or an offline baseline's policy.
    pub model: PathBuf,
    #[arg(long)]
    pub env: EnvId,
    #[arg(long, default_value_t = 10, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..))]
    pub episodes: usize,
    /// The run seed whose evaluation states to use.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[arg(long)]
    pub json: bool,
}

pub fn run(a: &EvaluateArgs) -> Result<Verdict> {
    let m = MlpFile::load_one_of(
        &a.model,
        &[
            ModelKind::DeterministicClone,
            ModelKind::OfflinePolicy,
            ModelKind::TanhGaussianClone,
            ModelKind::GaussianClone,
            ModelKind::SacPolicy,
        ],
        a.env,
    )?;
    let act_dim = a.env.act_dim();
    let mut rng = prc_common::rng::ChaCha12Rng::seed_from_u64(0);
    let (mut action, mut lp) = (vec![0f32; act_dim], [0f32]);
    let played = match m.kind {
        // Networks whose output is the action (tanh-bounded): executed clipped, as BC and IQL play.
        ModelKind::DeterministicClone | ModelKind::OfflinePolicy => {
            let mut net = MlpForward::new(&m.spec, 1);
            net.load_flat(&m.params)?;
            play(
                a.env,
                eval_env_seed(a.seed),
                a.episodes,
                |obs, exec| {
                    for (e, &x) in exec.iter_mut().zip(net.forward(obs, 1)) {
                        *e = x.clamp(-1.0, 1.0) as f64;
                    }
                },
                None,
            )?
        }
        // (mean, log-std) networks: the deterministic action tanh(mean), as a SAC actor plays (a
        // linear-mean Gaussian clone thus plays what a naive agent started from it plays).
        _ => {
            let mut policy = Policy::new(PolicyKind::TanhGaussian, &m.spec, act_dim, 1.0, 1);
            policy.load_flat(&m.params)?;
            play(
                a.env,
                eval_env_seed(a.seed),
                a.episodes,
                |obs, exec| {
                    policy.act(obs, 1, true, &mut rng, &mut action, &mut lp);
                    for (e, &x) in exec.iter_mut().zip(&action) {
                        *e = policy.to_box(x) as f64;
                    }
                },
                None,
            )?
        }
    };
    let mean = played.return_mean();
    let out = serde_json::json!({
        "model": a.model.display().to_string(),
        "kind": m.kind.name(),
        "env": a.env.to_string(),
        "seed": a.seed,
        "episodes": a.episodes,
        "return_mean": mean,
        "return_std": played.return_std(),
        "length_mean": played.length_mean(),
        "score": normalized_score(a.env.task, mean),
    });
    if a.json {
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else {
        println!(
            "{} ({}) on {}: return {:.1} ± {:.1} over {} episodes, length {:.0}, D4RL score {:.1}",
            a.model.display(),
            m.kind.name(),
            a.env,
            mean,
            played.return_std(),
            a.episodes,
            played.length_mean(),
            normalized_score(a.env.task, mean)
        );
    }
    Ok(Verdict::Pass)
}
