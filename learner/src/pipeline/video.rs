//! `comparison.mp4` (or `.gif` without ffmpeg): BC, PRC and the best other baseline side by side, each
//! playing its policy file deterministically from the same initial state (the seed's first evaluation
//! episode), labelled with its name and the table's best score. Rendering needs an EGL context: where
//! there is none the pipeline says so and goes on.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use plotters::prelude::*;
use prc_common::env::render::Frames;
use prc_common::env::{Env, EnvId};
use prc_common::nets::policy_file::Player;
use prc_common::output::Existing;
use prc_common::rng::ChaCha12Rng;
use rand::SeedableRng;

use super::{Method, Results};
use crate::run::eval::eval_env_seed;
use crate::run::video::{VideoFormat, VideoWriter};

const PANEL: (usize, usize) = (320, 240);
const FPS: u32 = 25;
/// Seconds of video: the first 10 s of simulated time (or the episode, when shorter).
const SECONDS: f64 = 10.0;

/// One panel: a method's policy in its own env.
struct Panel {
    label: String,
    player: Player,
    env: Env,
    obs: Vec<f64>,
    done: bool,
}

/// Where each panel's policy lives: BC's clone, PRC's best policy, and the best of the other
/// baselines by the table's best score (the oracle, which sees the true reward, is not a baseline).
fn panels(seed_dir: &Path, r: &Results) -> Vec<(String, PathBuf)> {
    let row = |m: Method| r.rows.iter().find(|row| row.method == m);
    let file = |m: Method| -> Option<PathBuf> {
        let dir = row(m)?
            .run_dir
            .clone()
            .unwrap_or_else(|| seed_dir.join(m.name()));
        match m {
            Method::Bc => Some(seed_dir.join("models/clone.safetensors")),
            Method::Naive | Method::Kl | Method::Prc => Some(dir.join("policy-best.safetensors")),
            _ => Some(dir.join("policy.safetensors")),
        }
    };
    let label = |m: Method| {
        let score = row(m).map_or(f64::NAN, |r| r.best_score);
        format!("{} {score:.1}", m.name().to_uppercase())
    };
    let baseline = [Method::Naive, Method::Kl, Method::Ipl, Method::RmIql]
        .into_iter()
        .filter(|&m| row(m).is_some())
        .max_by(|&a, &b| {
            row(a)
                .unwrap()
                .best_score
                .total_cmp(&row(b).unwrap().best_score)
        });
    [Some(Method::Bc), Some(Method::Prc), baseline]
        .into_iter()
        .flatten()
        .filter_map(|m| Some((label(m), file(m)?)))
        .filter(|(_, f)| f.is_file())
        .collect()
}

/// Writes the seed's comparison video; returns its path.
pub fn comparison_video(seed_dir: &Path, env: EnvId, r: &Results) -> Result<PathBuf> {
    let mut panels: Vec<Panel> = panels(seed_dir, r)
        .into_iter()
        .map(|(label, path)| {
            let player = Player::load(&path, Some(env))?.player;
            let mut env = Env::new(env, eval_env_seed(r.seed))?;
            env.reset();
            let mut obs = vec![0.0; env.obs_dim()];
            env.observe(&mut obs);
            Ok(Panel {
                label,
                player,
                env,
                obs,
                done: false,
            })
        })
        .collect::<Result<_>>()?;
    anyhow::ensure!(!panels.is_empty(), "no policy files to play");
    let (w, h) = PANEL;
    let mut frames = Frames::new(env, w, h)?;
    let every = ((1.0 / (FPS as f64 * frames.dt())).round() as usize).max(1);
    let format = VideoFormat::best_available();
    let path = seed_dir.join(format!("comparison.{}", format.extension()));
    let width = w * panels.len();
    let mut video = VideoWriter::create(&path, Existing::Replace, width, h, FPS)?;
    let mut composite = vec![0u8; width * h * 3];
    let mut panel_rgb = vec![0u8; w * h * 3];
    let (mut rng, mut obs32, mut action) = (
        ChaCha12Rng::seed_from_u64(0),
        vec![0f32; env.obs_dim()],
        vec![0f64; env.act_dim()],
    );
    crate::run::report::register_font();
    for frame in 0..(SECONDS * FPS as f64) as usize {
        for (i, p) in panels.iter_mut().enumerate() {
            // The first frame is the initial state; each later one `every` steps on (an ended
            // episode holds its last frame).
            for _ in 0..if frame == 0 { 0 } else { every } {
                if p.done {
                    break;
                }
                for (d, s) in obs32.iter_mut().zip(&p.obs) {
                    *d = *s as f32;
                }
                p.player.act(&obs32, true, &mut rng, &mut action);
                p.done = p.env.step(&action, &mut p.obs).map_or(true, |s| s.done());
            }
            panel_rgb.copy_from_slice(frames.frame(p.env.qpos(), p.env.qvel())?);
            label(&mut panel_rgb, (w, h), &p.label, p.done)?;
            for row in 0..h {
                let at = (row * width + i * w) * 3;
                composite[at..at + w * 3]
                    .copy_from_slice(&panel_rgb[row * w * 3..(row + 1) * w * 3]);
            }
        }
        video.push(&composite)?;
        if panels.iter().all(|p| p.done) {
            break;
        }
    }
    video
        .finish()
        .with_context(|| format!("{}", path.display()))?;
    Ok(path)
}

/// Writes `text` (and "episode ended" once it has) in the panel's top-left corner.
fn label(rgb: &mut [u8], (w, h): (usize, usize), text: &str, ended: bool) -> Result<()> {
    let root = BitMapBackend::with_buffer(rgb, (w as u32, h as u32)).into_drawing_area();
    let style = TextStyle::from(("sans-serif", 18).into_font()).color(&WHITE);
    let draw = |e: DrawingAreaErrorKind<_>| anyhow::anyhow!("draw a label: {e}");
    root.draw_text(text, &style, (8, 6)).map_err(draw)?;
    if ended {
        root.draw_text("episode ended", &style, (8, 28))
            .map_err(draw)?;
    }
    root.present().map_err(draw)?;
    Ok(())
}
