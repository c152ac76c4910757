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

    /// Puts copy `i` where it stood after `resets` finished episodes and `steps` actions of the next
    /// one, as a run that stepped it so would have left it (a resumed actor replays its rows): the
    /// resets draw their noise as the episodes' ends did, and action `s` is what `action(s, obs,
    /// out)` writes for the observation the copy is at. MuJoCo steps the same from the same state, so
    /// the copy's state is the same to the bit. An episode ending inside the replay is an error.
    pub fn replay_copy(
        &mut self,
        i: usize,
        resets: u64,
        steps: usize,
        mut action: impl FnMut(usize, &[f64], &mut [f64]),
    ) -> Result<(), EnvError> {
        let (o, a) = (self.obs_dim, self.act_dim);
        let env = &mut self.envs[i];
        for _ in 0..resets {
            env.reset();
        }
        let obs = &mut self.observations[i * o..(i + 1) * o];
        env.observe(obs);
        let mut executed = vec![0.0; a];
        let (mut ret, mut len) = (0.0, 0);
        for s in 0..steps {
            action(s, obs, &mut executed);
            let outcome = env.step(&executed, obs)?;
            if outcome.done() {
                return Err(EnvError::ReplayEnded {
                    env: self.id.to_string(),
                    copy: i,
                    step: s,
                    steps,
                });
            }
            ret += outcome.reward;
            len += 1;
            self.outcomes[i] = outcome;
        }
        self.episode_returns[i] = ret;
        self.episode_lengths[i] = len;
        Ok(())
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::ChaCha12Rng;
    use rand::{Rng, SeedableRng};

    #[test]
    fn a_replayed_copy_stands_where_the_stepped_one_stood_to_the_bit() {
        let id: EnvId = "hopper-v5".parse().unwrap();
        let (b, a) = (2, id.act_dim());
        let mut live = VecEnv::new(id, b, 7).unwrap();
        let mut rng = ChaCha12Rng::seed_from_u64(1);
        // Per copy: finished episodes and the current episode's actions.
        let mut resets = [0u64; 2];
        let mut episode: [Vec<Vec<f64>>; 2] = [vec![], vec![]];
        let mut actions = vec![0.0; b * a];
        for _ in 0..300 {
            actions
                .iter_mut()
                .for_each(|x| *x = rng.random_range(-1.0..1.0));
            live.step(&actions).unwrap();
            for i in 0..b {
                if live.outcomes()[i].done() {
                    resets[i] += 1;
                    episode[i].clear();
                } else {
                    episode[i].push(actions[i * a..(i + 1) * a].to_vec());
                }
            }
        }
        assert!(
            resets.iter().all(|&r| r > 0),
            "uniform actions end hopper's episodes: {resets:?}"
        );
        let mut replayed = VecEnv::new(id, b, 7).unwrap();
        for i in 0..b {
            replayed
                .replay_copy(i, resets[i], episode[i].len(), |s, _, out| {
                    out.copy_from_slice(&episode[i][s])
                })
                .unwrap();
        }
        let bits =
            |v: &VecEnv| -> Vec<u64> { v.observations().iter().map(|x| x.to_bits()).collect() };
        assert_eq!(bits(&replayed), bits(&live));
        for i in 0..b {
            assert_eq!(replayed.env(i).qpos(), live.env(i).qpos());
            assert_eq!(replayed.env(i).elapsed_steps(), live.env(i).elapsed_steps());
        }
        // And they go on the same.
        for _ in 0..200 {
            actions
                .iter_mut()
                .for_each(|x| *x = rng.random_range(-1.0..1.0));
            live.step(&actions).unwrap();
            replayed.step(&actions).unwrap();
            assert_eq!(bits(&replayed), bits(&live));
            for i in 0..b {
                assert_eq!(replayed.finished_episode(i), live.finished_episode(i));
            }
        }
        // An episode that ends inside the replay is refused.
        let mut short = VecEnv::new(id, 1, 7).unwrap();
        let e = short
            .replay_copy(0, 0, 2000, |_, _, out| {
                out.iter_mut().for_each(|x| *x = 1.0)
            })
            .unwrap_err();
        assert!(matches!(e, EnvError::ReplayEnded { copy: 0, .. }), "{e}");
    }
}
