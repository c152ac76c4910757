//! A clip of the dataset as a looping GIF: its recorded states (`infos/qpos`, `infos/qvel`) replayed
//! in the env's model and rendered offscreen (the renderer of `evaluate --video`). A dataset that
//! records no states is replayed from its observations, which for these tasks are qpos without the
//! root's x followed by qvel (Hopper's and Walker2d's velocities clipped at ±10): the body then moves
//! on the spot. Rendered clips are kept, the most recent [`KEEP`] of them.

use std::collections::VecDeque;
use std::sync::Arc;

use anyhow::{Context, Result};
use prc_common::data::D4rlDataset;
use prc_common::env::EnvId;
use prc_common::env::render::Frames;

/// Rendered clips kept in memory.
const KEEP: usize = 64;
/// GIF frame delay: 4 centiseconds, 25 frames per second.
const DELAY_CS: u16 = 4;
/// A clip shows at least this many frames (short clips play slowed down).
const MIN_FRAMES: usize = 16;

/// Where a row's state comes from.
enum States {
    Recorded { nq: usize, nv: usize },
    FromObservations { nq: usize },
}

/// A rendered clip: (start, len) and its GIF.
type Kept = ((usize, usize), Arc<Vec<u8>>);

pub struct ClipRenderer {
    frames: Frames,
    states: States,
    /// Rendered clips, oldest first.
    kept: VecDeque<Kept>,
    qpos: Vec<f64>,
    qvel: Vec<f64>,
}

impl ClipRenderer {
    /// A renderer of `data`'s clips in `env`'s model; an error names what is missing (no EGL, no
    /// states).
    pub fn new(env: EnvId, data: &D4rlDataset, width: usize, height: usize) -> Result<Self> {
        let probe = prc_common::env::Env::new(env, 0)?;
        let (nq, nv) = (probe.qpos().len(), probe.qvel().len());
        let states = match data.state_dims() {
            Some((q, v)) if (q, v) == (nq, nv) => States::Recorded { nq, nv },
            Some((q, v)) => anyhow::bail!(
                "the dataset's infos/qpos and infos/qvel have {q} and {v} values per row; {env} has {nq} and {nv}"
            ),
            None if data.obs_dim == nq - 1 + nv => States::FromObservations { nq },
            None => anyhow::bail!(
                "the dataset records no infos/qpos and infos/qvel, and its {}-value observations are not {env}'s qpos[1:] and qvel ({} values): its clips cannot be shown",
                data.obs_dim,
                nq - 1 + nv
            ),
        };
        let frames = Frames::new(env, width, height).context("the labelling page's clips")?;
        Ok(ClipRenderer {
            frames,
            states,
            kept: VecDeque::new(),
            qpos: vec![0.0; nq],
            qvel: vec![0.0; nv],
        })
    }

    /// Whether the clips are replayed from observations (the root's x position is not known).
    pub fn replays_observations(&self) -> bool {
        matches!(self.states, States::FromObservations { .. })
    }

    /// Env steps per frame and the playback speed against real time for a clip of `len` steps.
    pub fn pacing(&self, len: usize) -> (usize, f64) {
        let real_time = ((DELAY_CS as f64 / 100.0) / self.frames.dt())
            .round()
            .max(1.0) as usize;
        let every = real_time.min((len / MIN_FRAMES).max(1));
        (
            every,
            every as f64 * self.frames.dt() / (DELAY_CS as f64 / 100.0),
        )
    }

    fn load_state(&mut self, data: &D4rlDataset, row: usize) {
        match self.states {
            States::Recorded { nq, nv } => {
                let (q, v) = (data.qpos.as_ref().unwrap(), data.qvel.as_ref().unwrap());
                self.qpos.copy_from_slice(&q[row * nq..(row + 1) * nq]);
                self.qvel.copy_from_slice(&v[row * nv..(row + 1) * nv]);
            }
            States::FromObservations { nq } => {
                let obs = data.observation(row);
                self.qpos[0] = 0.0;
                self.qpos[1..].copy_from_slice(&obs[..nq - 1]);
                self.qvel.copy_from_slice(&obs[nq - 1..]);
            }
        }
    }

    /// The GIF of the clip of `len` rows from `start`.
    pub fn gif(&mut self, data: &D4rlDataset, start: usize, len: usize) -> Result<Arc<Vec<u8>>> {
        if let Some((_, g)) = self.kept.iter().find(|(k, _)| *k == (start, len)) {
            return Ok(g.clone());
        }
        let (w, h) = self.frames.size();
        let (every, _) = self.pacing(len);
        let mut bytes = vec![];
        {
            let mut enc = gif::Encoder::new(&mut bytes, w as u16, h as u16, &[])?;
            enc.set_repeat(gif::Repeat::Infinite)?;
            for row in (start..start + len).step_by(every) {
                self.load_state(data, row);
                let rgb = self.frames.frame(&self.qpos, &self.qvel)?;
                let mut frame = gif::Frame::from_rgb_speed(w as u16, h as u16, rgb, 10);
                frame.delay = DELAY_CS;
                enc.write_frame(&frame)?;
            }
        }
        let g = Arc::new(bytes);
        if self.kept.len() == KEEP {
            self.kept.pop_front();
        }
        self.kept.push_back(((start, len), g.clone()));
        Ok(g)
    }
}
