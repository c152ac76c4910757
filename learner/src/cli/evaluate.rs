//! `prc-learner evaluate`: a saved policy or clone on the true reward, from the same initial states every
//! run of that `--seed` evaluates from. A run's policy file defaults to the run's own seed and episode
//! count, so its score is the one `eval.csv` gives for that policy (deterministic actions).

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use prc_common::env::EnvId;
use prc_common::nets::policy_file::Player;
use prc_common::output::{self, Existing};
use prc_common::score::normalized_score;
use rand::SeedableRng;

use super::Verdict;
use crate::run::eval::{Watch, eval_env_seed, play_watched};
use crate::run::video::{VideoFormat, VideoWriter};
use prc_common::env::render::Frames;

#[derive(Debug, Args)]
pub struct EvaluateArgs {
    /// A policy file (a run's `policy.safetensors` or `policy-best.safetensors`: sac-policy, ppo-policy,
    /// prc-policy; a snapshot), a deterministic clone, a (tanh-)Gaussian clone (its mean action) or an
    /// offline baseline's policy.
    pub model: PathBuf,
    /// The env to play in (default: the file's). A D4RL variant plays a v5 policy of its task.
    #[arg(long)]
    pub env: Option<EnvId>,
    /// Episodes (default: the run's evaluation episodes for a policy file, else 10).
    #[arg(long, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..))]
    pub episodes: Option<usize>,
    /// The run seed whose evaluation states to use (default: the run's for a policy file, else 0).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Sample the agent's actions instead of taking its mean (seeded by --seed).
    #[arg(long)]
    pub sampled: bool,
    #[arg(long)]
    pub json: bool,
    /// Also write every episode as one JSON line: its initial `qpos` and `qvel`, then per step the
    /// observation the policy saw, the executed action and the reward.
    #[arg(long, value_name = "FILE.jsonl")]
    pub trace: Option<PathBuf>,
    /// Also render the episodes offscreen into a video: .mp4 (H.264, needs ffmpeg) or .gif.
    #[arg(long, value_name = "FILE.mp4|FILE.gif")]
    pub video: Option<PathBuf>,
    /// Video frame width in pixels.
    #[arg(long, default_value_t = 480, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(16..=4096))]
    pub width: usize,
    /// Video frame height in pixels.
    #[arg(long, default_value_t = 360, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(16..=4096))]
    pub height: usize,
    /// Video frames per second of simulated time (every k-th env step is drawn, k = 1 / (fps · dt)).
    #[arg(long, default_value_t = 25, value_parser = clap::value_parser!(u32).range(1..=100))]
    pub fps: u32,
    /// Replace an existing --trace or --video file.
    #[arg(long)]
    pub force: bool,
}

/// Draws every k-th state of the episodes into a video.
struct Recorder {
    frames: Frames,
    video: Option<VideoWriter>,
    every: usize,
    step: usize,
    error: Option<anyhow::Error>,
}

impl Recorder {
    fn open(
        path: &std::path::Path,
        existing: Existing,
        env: EnvId,
        a: &EvaluateArgs,
    ) -> Result<Recorder> {
        VideoFormat::of(path)?;
        let frames = Frames::new(env, a.width, a.height)?;
        let every = ((1.0 / (a.fps as f64 * frames.dt())).round() as usize).max(1);
        Ok(Recorder {
            frames,
            video: Some(VideoWriter::create(
                path, existing, a.width, a.height, a.fps,
            )?),
            every,
            step: 0,
            error: None,
        })
    }

    fn capture(&mut self, env: &prc_common::env::Env) {
        if self.error.is_some() {
            return;
        }
        let result = self
            .frames
            .frame(env.qpos(), env.qvel())
            .map_err(anyhow::Error::from)
            .and_then(|rgb| self.video.as_mut().expect("open").push(rgb));
        if let Err(e) = result {
            self.error = Some(e);
        }
    }

    fn finish(mut self) -> Result<usize> {
        match self.error.take() {
            Some(e) => Err(e),
            None => self.video.take().expect("open").finish(),
        }
    }
}

impl Watch for Recorder {
    fn episode(&mut self, env: &prc_common::env::Env) {
        self.step = 0;
        self.capture(env);
    }

    fn step(&mut self, env: &prc_common::env::Env, _: &[f32], _: &[f64], _: f64) {
        self.step += 1;
        if self.step.is_multiple_of(self.every) {
            self.capture(env);
        }
    }
}

/// The episodes `--trace` writes.
#[derive(Default)]
struct Trace {
    lines: Vec<u8>,
    episode: Option<serde_json::Value>,
}

impl Trace {
    fn close_episode(&mut self) {
        if let Some(e) = self.episode.take() {
            serde_json::to_writer(&mut self.lines, &e).expect("JSON to memory");
            self.lines.push(b'\n');
        }
    }
}

impl Watch for Trace {
    fn episode(&mut self, env: &prc_common::env::Env) {
        self.close_episode();
        self.episode = Some(serde_json::json!({
            "qpos": env.qpos(), "qvel": env.qvel(), "obs": [], "actions": [], "rewards": [],
        }));
    }

    fn step(&mut self, _: &prc_common::env::Env, obs: &[f32], executed: &[f64], reward: f64) {
        let e = self.episode.as_mut().expect("a step inside an episode");
        for (key, value) in [
            ("obs", serde_json::json!(obs)),
            ("actions", serde_json::json!(executed)),
            ("rewards", serde_json::json!(reward)),
        ] {
            e[key].as_array_mut().expect("a list").push(value);
        }
    }
}

pub fn run(a: &EvaluateArgs) -> Result<Verdict> {
    let existing = Existing::from_force(a.force);
    for out in [&a.trace, &a.video].into_iter().flatten() {
        output::check_file(out, existing, &[&a.model])?;
    }
    if a.trace.is_some() && a.trace == a.video {
        anyhow::bail!("--trace and --video name the same file");
    }
    let loaded = Player::load(&a.model, a.env)?;
    let (seed, episodes) = seed_and_episodes(a, &loaded.info)?;
    let env = loaded.env;
    let mut player = loaded.player;
    // The evaluation thread's generator: deterministic actions never draw from it.
    let mut rng = prc_common::rng::ChaCha12Rng::seed_from_u64(if a.sampled { seed } else { 0 });
    let recorder = match &a.video {
        Some(path) => Some(Recorder::open(path, existing, env, a)?),
        None => None,
    };
    let mut watch = (Trace::default(), recorder);
    let played = play_watched(
        env,
        eval_env_seed(seed),
        episodes,
        |obs, exec| player.act(obs, !a.sampled, &mut rng, exec),
        None,
        &mut watch,
    )?;
    let (mut trace, recorder) = watch;
    if let Some(path) = &a.trace {
        trace.close_episode();
        output::write_file(path, existing, &trace.lines)?;
    }
    let video_frames = match (recorder, &a.video) {
        (Some(r), Some(path)) => {
            let n = r.finish()?;
            tracing::info!("{}: {n} frames at {} fps", path.display(), a.fps);
            Some(n)
        }
        _ => None,
    };
    let mean = played.return_mean();
    let score = normalized_score(env.task, mean);
    let actions = if a.sampled {
        "sampled"
    } else {
        "deterministic"
    };
    if a.json {
        let out = serde_json::json!({
            "model": a.model.display().to_string(),
            "kind": loaded.kind,
            "env": env.to_string(),
            "seed": seed,
            "episodes": episodes,
            "actions": actions,
            "return_mean": mean,
            "return_std": played.return_std(),
            "length_mean": played.length_mean(),
            "score": score,
            "returns": played.returns,
            "video_frames": video_frames,
            "info": loaded.info,
        });
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else {
        println!(
            "{} ({}) on {env}: return {mean:.1} ± {:.1} over {episodes} episodes (seed {seed}, {actions} actions), length {:.0}, D4RL score {score:.1}",
            a.model.display(),
            loaded.kind,
            played.return_std(),
            played.length_mean(),
        );
    }
    Ok(Verdict::Pass)
}

/// The seed and episode count: the flags', else a policy file's run's own (`prc.info`), else 0 and 10.
fn seed_and_episodes(
    a: &EvaluateArgs,
    info: &std::collections::BTreeMap<String, String>,
) -> Result<(u64, usize)> {
    let from_info = |key: &str| -> Result<Option<u64>> {
        info.get(key)
            .map(|v| v.parse::<u64>())
            .transpose()
            .with_context(|| format!("{}: prc.info.{key}", a.model.display()))
    };
    let seed = match a.seed {
        Some(s) => s,
        None => from_info("eval_seed")?.unwrap_or(0),
    };
    let episodes = match a.episodes {
        Some(n) => n,
        None => from_info("eval_episodes")?.map_or(10, |n| n.max(1) as usize),
    };
    Ok((seed, episodes))
}
