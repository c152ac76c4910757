//! Recording env rollouts in the D4RL layout, with D4RL's collection rules (docs/methods.md): `timeouts` is set
//! on the step where the episode reaches 1000 steps (checked first), otherwise `terminals` on termination;
//! `infos/qpos` and `infos/qvel` hold the state *before* each step.

use crate::data::D4rlDataset;
use crate::env::Env;
use crate::error::EnvError;

/// Collects transitions from one env into growing arrays.
pub struct Recorder {
    data: D4rlDataset,
}

impl Recorder {
    pub fn new(env: &Env) -> Self {
        let spec = env.spec();
        Recorder {
            data: D4rlDataset {
                obs_dim: spec.obs_dim,
                act_dim: spec.nu,
                qpos: Some(vec![]),
                qvel: Some(vec![]),
                next_observations: Some(vec![]),
                action_log_probs: Some(vec![]),
                has_timeouts: true,
                // Values in memory are the env's f64s (an HDF5 write stores them as float32, as D4RL does).
                float_bits: 64,
                ..Default::default()
            },
        }
    }

    pub fn len(&self) -> usize {
        self.data.len
    }

    pub fn is_empty(&self) -> bool {
        self.data.len == 0
    }

    /// Steps `env` with `action` from observation `obs` (updated in place) and records the transition.
    pub fn step(
        &mut self,
        env: &mut Env,
        obs: &mut [f64],
        action: &[f64],
        log_prob: f64,
    ) -> Result<bool, EnvError> {
        let d = &mut self.data;
        d.observations.extend_from_slice(obs);
        d.qpos
            .as_mut()
            .expect("recorder keeps qpos")
            .extend_from_slice(env.qpos());
        d.qvel
            .as_mut()
            .expect("recorder keeps qvel")
            .extend_from_slice(env.qvel());
        let out = env.step(action, obs)?;
        d.actions.extend_from_slice(action);
        d.rewards.push(out.reward);
        d.timeouts.push(out.truncated);
        d.terminals.push(out.terminated && !out.truncated);
        d.next_observations
            .as_mut()
            .expect("recorder keeps next obs")
            .extend_from_slice(obs);
        d.action_log_probs
            .as_mut()
            .expect("recorder keeps log-probs")
            .push(log_prob);
        d.len += 1;
        Ok(out.done())
    }

    pub fn finish(self, metadata: Vec<(String, String)>) -> D4rlDataset {
        D4rlDataset {
            metadata,
            ..self.data
        }
    }
}

/// Records whole episodes until at least `min_steps` transitions exist, then truncates to exactly
/// `min_steps` (as D4RL's collect_data.py does). `policy(obs, action) -> log_prob` fills the action.
pub fn record_episodes(
    env: &mut Env,
    min_steps: usize,
    mut policy: impl FnMut(&[f64], &mut [f64]) -> f64,
) -> Result<Recorder, EnvError> {
    let mut rec = Recorder::new(env);
    let mut obs = vec![0.0; env.obs_dim()];
    let mut action = vec![0.0; env.act_dim()];
    while rec.len() < min_steps {
        env.reset();
        env.observe(&mut obs);
        loop {
            let log_prob = policy(&obs, &mut action);
            if rec.step(env, &mut obs, &action, log_prob)? {
                break;
            }
        }
    }
    rec.truncate(min_steps);
    Ok(rec)
}

impl Recorder {
    fn truncate(&mut self, n: usize) {
        self.data.truncate(n);
    }
}
