//! `prc-learner train`: RL with N actor processes on one host (SAC or PPO), on the env's true reward.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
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

#[derive(Clone, Copy, Debug, ValueEnum, PartialEq, Eq)]
pub enum AlgoArg {
    Sac,
    Ppo,
}

#[derive(Clone, Copy, Debug, ValueEnum, PartialEq, Eq)]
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

#[derive(Clone, Debug, Args)]
pub struct TrainArgs {
    /// Start from this run configuration (the schema of a run's own `config.toml`; a stray key is
    /// refused): the flags given on the command line are set on top of it.
    #[arg(long, value_name = "FILE.toml", conflicts_with = "resume")]
    pub config: Option<PathBuf>,
    /// The flags given on the command line (their ids), filled in by `main` from clap's matches: with
    /// --config, only these override the file.
    #[arg(skip)]
    pub given: Vec<String>,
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
    /// Whose value the pre-fit critics learn: the clone's (a' = 0 at s′, no entropy term) or the
    /// initial policy's soft value (SAC's own target).
    #[arg(long, value_enum, default_value = "clone")]
    pub critic_prefit_value: crate::online::config::PrefitValue,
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
    /// SAC: pull of the actor's deterministic action towards the centre of its box (PRC: the clone),
    /// a unitless weight of the mean squared unit-box action against mean|Q| (0: none).
    #[arg(long)]
    pub anchor: Option<f64>,
    /// SAC: actor updates over which --anchor falls linearly to 0 (0: it stays).
    #[arg(long, requires = "anchor")]
    pub anchor_decay: Option<u64>,
    /// SAC: --anchor pulls towards the best policy so far by its evaluations' learned-reward return
    /// (at first the initial one), its weight halving at each evaluation that matches or beats it
    /// and doubling (up to --anchor) at each that falls below.
    #[arg(long, requires = "anchor", action = clap::ArgAction::Set)]
    pub anchor_follow: Option<bool>,
    /// SAC: the actor's starting log-std (its head's bias; weights zero); default: as initialised.
    #[arg(long, allow_negative_numbers = true)]
    pub initial_log_std: Option<f64>,
    /// PPO: running observation normalisation (on by default).
    #[arg(long, action = clap::ArgAction::Set)]
    pub normalize_observations: Option<bool>,
    #[arg(long, required_unless_present_any = ["resume", "config"])]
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
                    value: args.critic_prefit_value,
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
    if let Some(w) = args.anchor {
        sac.anchor = w;
    }
    if let Some(n) = args.anchor_decay {
        sac.anchor_decay = n;
    }
    if let Some(f) = args.anchor_follow {
        sac.anchor_follow = f;
    }
    if let Some(n) = args.normalize_observations {
        ppo.normalize_observations = n;
    }
    (sac, ppo)
}

/// The run configuration: the flags', or with --config the file's with the given flags on top.
pub fn resolve(args: &TrainArgs) -> Result<TrainConfig> {
    let Some(path) = &args.config else {
        return Ok(from_flags(args));
    };
    let text = prc_common::input::read_to_string(path)
        .with_context(|| format!("--config {}", path.display()))?;
    let file: TrainConfig = toml::from_str(&text)
        .with_context(|| format!("--config {}: not a run config", path.display()))?;
    let given = |id: &str| args.given.iter().any(|g| g == id);
    // The method's own flags (--radius, ...) set keys of the file's method unless --method is given.
    let mut flags = args.clone();
    if !given("method") {
        flags.method = match file.method {
            OnlineMethod::Rl {} => MethodArg::Rl,
            OnlineMethod::Prc(_) => MethodArg::Prc,
            OnlineMethod::Naive(_) => MethodArg::Naive,
            OnlineMethod::Kl { .. } => MethodArg::Kl,
        };
    }
    if flags.env.is_none() {
        flags.env = Some(file.env_id()?);
    }
    let flags = toml::Value::try_from(from_flags(&flags)).context("serialise the flags")?;
    let mut merged = toml::Value::try_from(&file).context("serialise the config")?;
    if given("method") {
        merged["method"] = flags["method"].clone();
    }
    for (flag, keys) in FLAG_KEYS {
        if given(flag) {
            for key in *keys {
                if !set_key(&mut merged, &flags, key) {
                    bail!(
                        "--{} does not apply to the method of --config {} ({})",
                        flag.replace('_', "-"),
                        path.display(),
                        file.method.name()
                    );
                }
            }
        }
    }
    merged.try_into().with_context(|| {
        format!(
            "--config {} with the flags {}: not a run config",
            path.display(),
            args.given.join(", ")
        )
    })
}

/// Which keys of a run config each flag sets (`a.b`: key b of table a).
const FLAG_KEYS: &[(&str, &[&str])] = &[
    ("clone", &["method.clone"]),
    ("reward_model", &["method.reward_model"]),
    ("init_policy", &["method.init_policy"]),
    ("kl_alpha", &["method.alpha"]),
    ("radius", &["method.radius"]),
    ("reward_offset", &["method.reward_offset"]),
    ("start_at_clone", &["method.start_at_clone"]),
    ("critic_prefit_updates", &["method.critic_prefit"]),
    ("critic_prefit_dataset", &["method.critic_prefit"]),
    ("critic_prefit_value", &["method.critic_prefit"]),
    ("unit_box_entropy", &["sac.unit_box_entropy"]),
    ("critic_unit_box", &["sac.critic_unit_box"]),
    ("target_entropy_scale", &["sac.target_entropy_scale"]),
    ("warmup_from_policy", &["sac.warmup_from_policy"]),
    ("initial_alpha", &["sac.initial_alpha"]),
    ("actor_delay", &["sac.actor_delay"]),
    ("actor_lr", &["sac.actor_lr"]),
    ("initial_log_std", &["sac.initial_log_std"]),
    ("anchor", &["sac.anchor"]),
    ("anchor_decay", &["sac.anchor_decay"]),
    ("anchor_follow", &["sac.anchor_follow"]),
    ("normalize_observations", &["ppo.normalize_observations"]),
    ("env", &["env"]),
    ("algo", &["algo"]),
    ("actors", &["actors"]),
    ("envs_per_actor", &["envs_per_actor"]),
    ("env_steps", &["env_steps"]),
    ("seed", &["seed"]),
    ("eval_every", &["eval_every"]),
    ("eval_episodes", &["eval_episodes"]),
    ("checkpoint_every", &["checkpoint_every"]),
    ("checkpoint_seconds", &["checkpoint_seconds"]),
    ("weights_every", &["weights_every"]),
    ("vector_steps_per_message", &["vector_steps_per_message"]),
    ("hidden", &["sac.hidden", "ppo.hidden"]),
    ("replay_ratio", &["sac.replay_ratio"]),
    ("warmup", &["sac.warmup_steps"]),
    ("batch_size", &["sac.batch_size", "ppo.minibatch_size"]),
    ("lr", &["sac.lr", "ppo.lr"]),
    ("ppo_steps", &["ppo.steps_per_env"]),
    ("snapshots", &["snapshots"]),
    ("learner_threads", &["learner_threads"]),
    ("asynchronous", &["lockstep"]),
    ("no_spawn", &["spawn_actors"]),
];

/// Sets `key` of `to` to its value in `from`; false where `from` has none (a flag given for a method
/// without that setting).
fn set_key(to: &mut toml::Value, from: &toml::Value, key: &str) -> bool {
    let (table, name) = match key.split_once('.') {
        Some((t, n)) => (Some(t), n),
        None => (None, key),
    };
    let (to, from) = match table {
        Some(t) => (to.get_mut(t), from.get(t)),
        None => (Some(to), Some(from)),
    };
    match (to, from.and_then(|f| f.get(name))) {
        (Some(toml::Value::Table(to)), Some(v)) => {
            to.insert(name.to_string(), v.clone());
            true
        }
        _ => false,
    }
}

/// The run configuration the flags alone give.
fn from_flags(args: &TrainArgs) -> TrainConfig {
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
            .expect("clap requires --env unless --resume or --config")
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
            let summary = crate::online::start(resolve(args)?, &run_dir)?;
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

#[cfg(test)]
mod tests {
    use super::*;
    use clap::{CommandFactory, FromArgMatches, Parser};

    #[derive(Parser)]
    struct Train {
        #[command(flatten)]
        args: TrainArgs,
    }

    fn parse(argv: &[&str]) -> TrainArgs {
        let m =
            Train::command().get_matches_from(std::iter::once("train").chain(argv.iter().copied()));
        let mut args = Train::from_arg_matches(&m).unwrap().args;
        args.given = crate::cli::given_flags(&m);
        args
    }

    #[test]
    fn every_flag_says_which_keys_of_the_config_it_sets() {
        let not_config = ["config", "run_dir", "resume", "method"];
        for arg in Train::command().get_arguments() {
            let id = arg.get_id().as_str();
            assert!(
                not_config.contains(&id) || FLAG_KEYS.iter().any(|(f, _)| *f == id),
                "--{id} sets no key of the run config"
            );
        }
        // And every key named exists in a config of that kind.
        let prc = from_flags(&parse(&[
            "--env",
            "hopper-v5",
            "--run-dir",
            "r",
            "--method",
            "prc",
        ]));
        let value = toml::Value::try_from(&prc).unwrap();
        for (flag, keys) in FLAG_KEYS {
            for key in *keys {
                let (table, name) = key.split_once('.').unwrap_or(("", key));
                let t = if table.is_empty() {
                    &value
                } else {
                    &value[table]
                };
                let optional = [
                    "learner_threads",
                    "actor_lr",
                    "initial_log_std",
                    "critic_prefit",
                    "init_policy",
                    "alpha",
                    "anchor",
                    "anchor_decay",
                    "anchor_follow",
                ];
                assert!(
                    t.get(name).is_some() || optional.contains(&name),
                    "--{flag}: {key}"
                );
            }
        }
    }

    #[test]
    fn a_config_file_is_the_base_and_the_given_flags_go_on_top() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("c.toml");
        let mut base = from_flags(&parse(&[
            "--env",
            "walker2d-v5",
            "--run-dir",
            "r",
            "--method",
            "prc",
            "--clone",
            "c.safetensors",
            "--reward-model",
            "u.safetensors",
            "--radius",
            "0.3",
            "--seed",
            "7",
            "--warmup",
            "1234",
            "--hidden",
            "32,32",
        ]));
        base.eval_episodes = 3;
        std::fs::write(&path, toml::to_string(&base).unwrap()).unwrap();
        let p = path.to_str().unwrap();
        // The file alone: every value of it, none of the flags' defaults (seed 0, radius 0.2).
        let same = resolve(&parse(&["--config", p, "--run-dir", "r"])).unwrap();
        assert_eq!(
            toml::to_string(&same).unwrap(),
            toml::to_string(&base).unwrap()
        );
        // Given flags on top: a top-level key, a method key, a learner key in both tables.
        let cfg = resolve(&parse(&[
            "--config",
            p,
            "--run-dir",
            "r",
            "--seed",
            "0",
            "--radius",
            "0.5",
            "--batch-size",
            "64",
        ]))
        .unwrap();
        assert_eq!(
            (cfg.seed, cfg.eval_episodes, cfg.sac.warmup_steps),
            (0, 3, 1234)
        );
        assert_eq!((cfg.sac.batch_size, cfg.ppo.minibatch_size), (64, 64));
        assert_eq!(cfg.sac.hidden, vec![32, 32]);
        match &cfg.method {
            OnlineMethod::Prc(p) => {
                assert_eq!(p.radius, 0.5);
                assert_eq!(p.clone, PathBuf::from("c.safetensors"));
            }
            m => panic!("{m:?}"),
        }
        assert_eq!(cfg.env, "walker2d-v5");
        // --method replaces the file's method; a method flag the file's method has not is refused.
        let rl = resolve(&parse(&["--config", p, "--run-dir", "r", "--method", "rl"])).unwrap();
        assert!(matches!(rl.method, OnlineMethod::Rl {}));
        let mut naive = base.clone();
        naive.method = OnlineMethod::Naive(TwoStepSettings {
            reward_model: "u.safetensors".into(),
            init_policy: Some("g.safetensors".into()),
            reward_offset: 1.0,
        });
        std::fs::write(&path, toml::to_string(&naive).unwrap()).unwrap();
        let e = resolve(&parse(&[
            "--config",
            p,
            "--run-dir",
            "r",
            "--radius",
            "0.5",
        ]))
        .unwrap_err();
        let e = format!("{e:#}");
        assert!(
            e.contains("c.toml") && e.contains("--radius") && e.contains("naive"),
            "{e}"
        );
        // A stray key in the file is refused, naming the file and the key.
        std::fs::write(
            &path,
            format!("bogus = 1\n{}", toml::to_string(&base).unwrap()),
        )
        .unwrap();
        let e = format!(
            "{:#}",
            resolve(&parse(&["--config", p, "--run-dir", "r"])).unwrap_err()
        );
        assert!(e.contains("c.toml") && e.contains("bogus"), "{e}");
    }
}
