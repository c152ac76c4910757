//! `prc-learner train`: RL with N actor processes on one host (SAC or PPO), on the env's true reward.

use std::path::{Path, PathBuf};

use anyhow::Result;
use clap::{Args, ValueEnum};
use prc_common::nets::LayerSizes;

use super::Verdict;
use crate::algo::ppo::PpoConfig;
use crate::algo::sac::SacConfig;
use crate::online::config::{
    CriticPrefit, OnlineMethod, PrcSettings, TrainConfig, TwoStepSettings,
};
use crate::run::table;
use prc_common::wire::Algo;

#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum AlgoArg {
    Sac,
    Ppo,
}

#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum MethodArg {
    /// Plain RL on the env's true reward.
    Rl,
    /// PRC: act in a box of --radius around the frozen clone, rewarded by the frozen reward model.
    Prc,
    /// Naive two-step baseline: SAC on the whole action box on the frozen reward model, the actor
    /// initialised from the Gaussian clone (--init-policy).
    Naive,
    /// KL two-step baseline: as naive, with SAC's entropy bonus replaced by −α KL(π ‖ π_b) (--kl-alpha).
    Kl,
}

#[derive(Debug, Args)]
pub struct TrainArgs {
    #[arg(long, value_enum, default_value = "rl")]
    pub method: MethodArg,
    /// PRC: the deterministic behaviour clone π_b⁰ the box is centred on (`clone.safetensors` of
    /// `pretrain`), or a Gaussian clone, whose tanh mean is then the centre.
    #[arg(long)]
    pub clone: Option<PathBuf>,
    /// PRC and naive: the reward model û (from `pretrain`).
    #[arg(long)]
    pub reward_model: Option<PathBuf>,
    /// Naive and KL: the Gaussian clone π_b the actor starts from (`gaussian_clone.safetensors` of
    /// `pretrain`); KL's behaviour prior too.
    #[arg(long)]
    pub init_policy: Option<PathBuf>,
    /// KL: weight α of the KL(π ‖ π_b) penalty (the paper leaves it open; docs/methods.md).
    #[arg(long, default_value_t = 0.1, allow_negative_numbers = true)]
    pub kl_alpha: f64,
    /// PRC: radius r of the agent's box [-r, r]^N around the clone.
    #[arg(long, allow_negative_numbers = true, default_value_t = 0.2)]
    pub radius: f32,
    /// PRC, naive, KL: the RL reward is û + OFFSET (the same setting and default as `offline --method
    /// rm-iql`). The preference loss fixes û only up to a constant, and with termination (Hopper,
    /// Walker2d) the constant decides whether living longer pays.
    #[arg(long, allow_negative_numbers = true, default_value_t = crate::algo::reward_model::DEFAULT_REWARD_OFFSET)]
    pub reward_offset: f32,
    /// PRC: start the agent at the clone (a zero mean head: its deterministic action is a' = 0); off,
    /// the mean head is initialised like any SAC actor's.
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
    pub start_at_clone: bool,
    /// PRC with SAC: before the run, this many critic-only updates on --critic-prefit-dataset's
    /// transitions whose action lies in the box around the clone, rewarded by û + offset (the critics
    /// start at the value of the agent's first policy); 0: no pre-fit
    #[arg(long, default_value_t = 0, requires = "critic_prefit_dataset")]
    pub critic_prefit_updates: u64,
    /// The dataset of --critic-prefit-updates (the one step 1 was fitted on)
    #[arg(long, requires = "critic_prefit_updates")]
    pub critic_prefit_dataset: Option<PathBuf>,
    /// SAC: measure log π in the unit box whatever the box the agent acts in (Stable-Baselines3's
    /// convention); off, on the scaled box (a constant −α·N·ln(1/r) in every critic target).
    #[arg(long, action = clap::ArgAction::Set)]
    pub unit_box_entropy: Option<bool>,
    /// SAC: give the critics the agent's action in the unit box (a / r), as Stable-Baselines3 does.
    #[arg(long, action = clap::ArgAction::Set)]
    pub critic_unit_box: Option<bool>,
    /// SAC: target entropy = −this × action dim (1: the usual −N).
    #[arg(long, allow_negative_numbers = true)]
    pub target_entropy_scale: Option<f64>,
    /// SAC: draw the warm-up's actions from the initial policy instead of uniformly from the box.
    #[arg(long, action = clap::ArgAction::Set)]
    pub warmup_from_policy: Option<bool>,
    /// SAC: initial temperature α.
    #[arg(long)]
    pub initial_alpha: Option<f64>,
    /// SAC: updates at the start in which only the critics learn.
    #[arg(long)]
    pub actor_delay: Option<u64>,
    /// SAC: the actor's learning rate (default: the critics' --lr).
    #[arg(long)]
    pub actor_lr: Option<f64>,
    /// SAC: the actor's starting log-std (its head's bias; weights zero); default: as initialised.
    #[arg(long, allow_negative_numbers = true)]
    pub initial_log_std: Option<f64>,
    /// PPO: running observation normalisation (on by default).
    #[arg(long, action = clap::ArgAction::Set)]
    pub normalize_observations: Option<bool>,
    #[arg(long, required_unless_present = "resume")]
    pub env: Option<prc_common::env::EnvId>,
    #[arg(long, value_enum, default_value = "sac")]
    pub algo: AlgoArg,
    /// Actor processes to spawn and supervise.
    #[arg(long, default_value_t = 1)]
    pub actors: usize,
    /// Env copies each actor steps together (one vector step).
    #[arg(long, default_value_t = 1)]
    pub envs_per_actor: usize,
    /// Run directory (created; must be new or empty).
    #[arg(long, required_unless_present = "resume")]
    pub run_dir: Option<PathBuf>,
    /// Continue the run in DIR from its newest checkpoint to the budget in its config.toml (every other
    /// flag is ignored: the run's resolved config is what it continues with).
    #[arg(long, value_name = "DIR")]
    pub resume: Option<PathBuf>,
    /// Env steps in all; default 200k for SAC, 1M for PPO.
    #[arg(long)]
    pub env_steps: Option<u64>,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Evaluate every this many env steps.
    #[arg(long, default_value_t = 5_000)]
    pub eval_every: u64,
    #[arg(long, default_value_t = 10)]
    pub eval_episodes: usize,
    /// Checkpoint every this many env steps...
    #[arg(long, default_value_t = 50_000)]
    pub checkpoint_every: u64,
    /// ...and whenever this many seconds passed since the last checkpoint.
    #[arg(long, default_value_t = crate::run::checkpoint::DEFAULT_CHECKPOINT_SECONDS)]
    pub checkpoint_seconds: u64,
    /// SAC: broadcast weights every this many updates.
    #[arg(long, default_value_t = 10)]
    pub weights_every: u64,
    /// Vector steps per transitions message.
    #[arg(long, default_value_t = 8)]
    pub vector_steps_per_message: usize,
    /// Hidden layers, e.g. 64,64,64 (default: SAC 64,64,64; PPO 64,64).
    #[arg(long)]
    pub hidden: Option<LayerSizes>,
    /// SAC: updates per env step, enforced across actors.
    #[arg(long)]
    pub replay_ratio: Option<f64>,
    /// SAC: uniform-random env steps before learning starts.
    #[arg(long)]
    pub warmup: Option<u64>,
    #[arg(long)]
    pub batch_size: Option<usize>,
    /// Adam learning rate (SAC: actor, critics, temperature; PPO: both networks).
    #[arg(long)]
    pub lr: Option<f64>,
    /// PPO: vector steps per actor per round.
    #[arg(long)]
    pub ppo_steps: Option<usize>,
    /// Save the SAC policy at every evaluation under RUN_DIR/snapshots/ (as `dataset generate` does).
    #[arg(long)]
    pub snapshots: bool,
    /// SAC: threads of one learner update, 1 or 2 (the second critic on the second); default 2 where
    /// the machine has two cores or more per training job.
    #[arg(long)]
    pub learner_threads: Option<usize>,
    /// Let the actors step as fast as the rate limit allows instead of in lockstep with the updates:
    /// more env steps/s, but the run is no longer a function of its seed (recorded in config.toml
    /// as `lockstep = false`).
    #[arg(long = "async")]
    pub asynchronous: bool,
    /// Do not spawn actors: wait for `prc-actor run --run DIR --actor-id i` started elsewhere.
    #[arg(long)]
    pub no_spawn: bool,
}

/// The method the flags ask for, with its settings.
fn method(args: &TrainArgs) -> OnlineMethod {
    // A missing path stays empty here and is named by `TrainConfig::validate`.
    let path = |p: &Option<PathBuf>| p.clone().unwrap_or_default();
    let two_step = || TwoStepSettings {
        reward_model: path(&args.reward_model),
        init_policy: args.init_policy.clone(),
        reward_offset: args.reward_offset,
    };
    match args.method {
        MethodArg::Rl => OnlineMethod::Rl {},
        MethodArg::Prc => OnlineMethod::Prc(PrcSettings {
            clone: path(&args.clone),
            reward_model: path(&args.reward_model),
            radius: args.radius,
            reward_offset: args.reward_offset,
            start_at_clone: args.start_at_clone,
            critic_prefit: args
                .critic_prefit_dataset
                .as_ref()
                .map(|dataset| CriticPrefit {
                    dataset: dataset.clone(),
                    updates: args.critic_prefit_updates,
                }),
        }),
        MethodArg::Naive => OnlineMethod::Naive(two_step()),
        MethodArg::Kl => OnlineMethod::Kl {
            alpha: args.kl_alpha,
            two_step: two_step(),
        },
    }
}

/// SAC's and PPO's settings: their defaults with the flags given.
fn learner_settings(args: &TrainArgs) -> (SacConfig, PpoConfig) {
    let mut sac = SacConfig::default();
    let mut ppo = PpoConfig::default();
    if let Some(LayerSizes(h)) = &args.hidden {
        sac.hidden = h.clone();
        ppo.hidden = h.clone();
    }
    if let Some(r) = args.replay_ratio {
        sac.replay_ratio = r;
    }
    if let Some(w) = args.warmup {
        sac.warmup_steps = w;
    }
    if let Some(bs) = args.batch_size {
        sac.batch_size = bs;
        ppo.minibatch_size = bs;
    }
    if let Some(lr) = args.lr {
        sac.lr = lr;
        ppo.lr = lr;
    }
    if let Some(n) = args.ppo_steps {
        ppo.steps_per_env = n;
    }
    if let Some(u) = args.unit_box_entropy {
        sac.unit_box_entropy = u;
    }
    if let Some(a) = args.initial_alpha {
        sac.initial_alpha = a;
    }
    if let Some(t) = args.target_entropy_scale {
        sac.target_entropy_scale = t;
    }
    if let Some(w) = args.warmup_from_policy {
        sac.warmup_from_policy = w;
    }
    if let Some(c) = args.critic_unit_box {
        sac.critic_unit_box = c;
    }
    if let Some(lr) = args.actor_lr {
        sac.actor_lr = Some(lr);
    }
    if let Some(d) = args.actor_delay {
        sac.actor_delay = d;
    }
    if let Some(v) = args.initial_log_std {
        sac.initial_log_std = Some(v);
    }
    if let Some(n) = args.normalize_observations {
        ppo.normalize_observations = n;
    }
    (sac, ppo)
}

pub fn resolve(args: &TrainArgs) -> TrainConfig {
    let (sac, ppo) = learner_settings(args);
    let algo = match args.algo {
        AlgoArg::Sac => Algo::Sac,
        AlgoArg::Ppo => Algo::Ppo,
    };
    let default_steps = match algo {
        Algo::Sac => 200_000,
        Algo::Ppo => 1_000_000,
    };
    let method = method(args);
    TrainConfig {
        env: args
            .env
            .expect("clap requires --env unless --resume")
            .to_string(),
        algo,
        method,
        seed: args.seed,
        actors: args.actors,
        envs_per_actor: args.envs_per_actor,
        env_steps: args.env_steps.unwrap_or(default_steps),
        eval_every: args.eval_every,
        eval_episodes: args.eval_episodes,
        checkpoint_every: args.checkpoint_every,
        checkpoint_seconds: args.checkpoint_seconds,
        weights_every: args.weights_every,
        snapshots: args.snapshots,
        learner_threads: args.learner_threads,
        lockstep: !args.asynchronous,
        vector_steps_per_message: args.vector_steps_per_message,
        spawn_actors: !args.no_spawn,
        sac,
        ppo,
    }
}

pub fn run(args: &TrainArgs) -> Result<Verdict> {
    let (run_dir, summary) = match &args.resume {
        Some(dir) => (dir.clone(), crate::online::resume(dir)?),
        None => {
            let run_dir = args
                .run_dir
                .clone()
                .expect("clap requires --run-dir unless --resume");
            let summary = crate::online::start(resolve(args), &run_dir)?;
            (run_dir, summary)
        }
    };
    print_summary(&run_dir, &summary);
    // Stopped by a signal: the outputs so far are written and the run is checkpointed; like every
    // command, it says how to continue and exits 128 + the signal.
    if summary.stopped_early
        && let Some(signal) = crate::run::interrupt::requested()
    {
        let what = format!(
            "the run in {} is checkpointed: `prc-learner train --resume {}` continues it",
            run_dir.display(),
            run_dir.display()
        );
        let at = format!("at {} of {} env steps", summary.env_steps, budget(&run_dir));
        return Err(crate::run::interrupt::Stopped::new(signal, what)
            .at(at)
            .into());
    }
    Ok(Verdict::Pass)
}

/// The run's env-step budget, from its `config.toml` ("?" where it cannot be read).
fn budget(run_dir: &Path) -> String {
    std::fs::read_to_string(run_dir.join("config.toml"))
        .ok()
        .and_then(|t| toml::from_str::<TrainConfig>(&t).ok())
        .map_or_else(|| "?".into(), |c| c.env_steps.to_string())
}

fn print_summary(run_dir: &Path, summary: &crate::online::summary::Summary) {
    let mut rows = vec![
        vec![
            "env / algo".into(),
            format!("{} / {}", summary.env, summary.algo),
        ],
        vec![
            "env steps / updates".into(),
            format!("{} / {}", summary.env_steps, summary.updates),
        ],
        vec![
            "wall time".into(),
            format!(
                "{:.1} s ({:.0} env steps/s)",
                summary.wall_seconds, summary.env_steps_per_second
            ),
        ],
    ];
    rows.extend(super::eval_rows(&summary.scores));
    rows.extend([
        vec![
            "transitions lost".into(),
            summary.transitions_lost.to_string(),
        ],
        vec!["actor restarts".into(), summary.actor_restarts.to_string()],
    ]);
    print!(
        "{}",
        table::render(&["run", &run_dir.display().to_string()], &rows)
    );
    println!("plots: {}", run_dir.join("plots").display());
}
