//! B copies of one env stepped in lockstep with automatic reset ("same-step" autoreset: a finished copy is
//! reset inside the step that finished it; its last observation is kept in `final_observations`).
//! All buffers are allocated once in `new`; `step` allocates nothing.

use std::sync::Arc;

use super::error::EnvError;
use super::{Env, EnvId, StepOutcome, load_model};

pub struct VecEnv {
    id: EnvId,
    envs: Vec<Env>,
    obs_dim: usize,
    act_dim: usize,
    /// B × obs_dim: the observation each copy acts on next (a fresh episode's first one after a reset).
    observations: Vec<f64>,
    /// B × obs_dim: for copies that finished in the last step, the observation their episode ended in.
    final_observations: Vec<f64>,
    outcomes: Vec<StepOutcome>,
    episode_returns: Vec<f64>,
    episode_lengths: Vec<u32>,
    /// Return and length of the episode a copy finished in the last step (valid where `outcomes[i].done()`).
    finished_returns: Vec<f64>,
    finished_lengths: Vec<u32>,
}

impl VecEnv {
    /// Copy `i` is seeded with `seed + i`, as Gymnasium's vector envs do.
    pub fn new(id: EnvId, num_envs: usize, seed: u64) -> Result<Self, EnvError> {
        if num_envs == 0 {
            return Err(EnvError::NoCopies(num_envs));
        }
        let model = Arc::new(load_model(id)?);
        let envs = (0..num_envs)
            .map(|i| Env::with_model(id, model.clone(), seed.wrapping_add(i as u64)))
            .collect::<Result<Vec<_>, _>>()?;
        let obs_dim = id.obs_dim();
        let mut observations = vec![0.0; num_envs * obs_dim];
        for (env, obs) in envs.iter().zip(observations.chunks_exact_mut(obs_dim)) {
            env.observe(obs);
        }
        Ok(VecEnv {
            id,
            obs_dim,
            act_dim: id.act_dim(),
            final_observations: observations.clone(),
            observations,
            outcomes: vec![StepOutcome::default(); num_envs],
            episode_returns: vec![0.0; num_envs],
            episode_lengths: vec![0; num_envs],
            finished_returns: vec![0.0; num_envs],
            finished_lengths: vec![0; num_envs],
            envs,
        })
    }

    pub fn id(&self) -> EnvId {
        self.id
    }

    pub fn num_envs(&self) -> usize {
        self.envs.len()
    }

    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    pub fn act_dim(&self) -> usize {
        self.act_dim
    }

    /// B × obs_dim, row-major.
    pub fn observations(&self) -> &[f64] {
        &self.observations
    }

    /// The observation that followed copy `i`'s last action: its final observation if the episode ended.
    pub fn next_observation(&self, i: usize) -> &[f64] {
        let rows = if self.outcomes[i].done() {
            &self.final_observations
        } else {
            &self.observations
        };
        &rows[i * self.obs_dim..(i + 1) * self.obs_dim]
    }

    /// Outcomes of the last step, one per copy.
    pub fn outcomes(&self) -> &[StepOutcome] {
        &self.outcomes
    }

    /// (return, length) of the episode copy `i` finished in the last step, if it finished one.
    pub fn finished_episode(&self, i: usize) -> Option<(f64, u32)> {
        self.outcomes[i]
            .done()
            .then(|| (self.finished_returns[i], self.finished_lengths[i]))
    }

    pub fn env(&self, i: usize) -> &Env {
        &self.envs[i]
    }

    /// Steps every copy with its row of `actions` (B × act_dim, row-major); finished copies are reset.
    pub fn step<A: Copy + Into<f64>>(&mut self, actions: &[A]) -> Result<(), EnvError> {
        let expected = self.envs.len() * self.act_dim;
        if actions.len() != expected {
            return Err(EnvError::ActionDim {
                env: format!("{} ×{}", self.id, self.envs.len()),
                expected,
                got: actions.len(),
            });
        }
        let rows = self.observations.chunks_exact_mut(self.obs_dim);
        let finals = self.final_observations.chunks_exact_mut(self.obs_dim);
        for (i, ((env, obs), final_obs)) in self.envs.iter_mut().zip(rows).zip(finals).enumerate() {
            let action = &actions[i * self.act_dim..(i + 1) * self.act_dim];
            let outcome = env.step(action, obs)?;
            self.outcomes[i] = outcome;
            self.episode_returns[i] += outcome.reward;
            self.episode_lengths[i] += 1;
            if outcome.done() {
                final_obs.copy_from_slice(obs);
                self.finished_returns[i] = self.episode_returns[i];
                self.finished_lengths[i] = self.episode_lengths[i];
                self.episode_returns[i] = 0.0;
                self.episode_lengths[i] = 0;
                env.reset();
                env.observe(obs);
            }
        }
        Ok(())
    }
}
