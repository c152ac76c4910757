//! The constrained action map of PRC (docs/methods.md): the agent acts in the box A' = [-r, r]^N and the env
//! executes f(s, a') = clip(π_b⁰(s) + a', -1, 1), where π_b⁰ is the frozen deterministic behaviour clone.
//! Without a clone the map is the identity onto the action box [-1, 1]^N (plain RL).

use crate::error::NetError;
use crate::nets::MlpSpec;
use crate::nets::inference::MlpForward;

pub enum ActionMap {
    /// a = clip(a', -1, 1).
    Identity,
    /// a = clip(π_b⁰(s) + a', -1, 1).
    Constrained { clone: MlpForward, radius: f32 },
}

impl ActionMap {
    /// The PRC map around a behaviour clone given as its shape and flat parameters.
    pub fn constrained(
        spec: &MlpSpec,
        params: &[f32],
        radius: f32,
        max_batch: usize,
    ) -> Result<Self, NetError> {
        let mut clone = MlpForward::new(spec, max_batch);
        clone.load_flat(params)?;
        Ok(ActionMap::Constrained { clone, radius })
    }

    /// Radius of the agent's box (1 for the identity map: the whole action box).
    pub fn radius(&self) -> f32 {
        match self {
            ActionMap::Identity => 1.0,
            ActionMap::Constrained { radius, .. } => *radius,
        }
    }

    /// Maps `batch` agent actions (already inside [-r, r]^N) at observations `obs` to executed actions.
    pub fn apply(&mut self, obs: &[f32], batch: usize, agent: &[f32], executed: &mut [f64]) {
        match self {
            ActionMap::Identity => {
                for (e, &a) in executed.iter_mut().zip(agent) {
                    *e = a.clamp(-1.0, 1.0) as f64;
                }
            }
            ActionMap::Constrained { clone, .. } => {
                let base = clone.forward(obs, batch);
                for ((e, &a), &b) in executed.iter_mut().zip(agent).zip(base) {
                    *e = (b + a).clamp(-1.0, 1.0) as f64;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nets::{Hidden, Output};

    fn clone_spec() -> (MlpSpec, Vec<f32>) {
        let spec = MlpSpec::new(3, &[8, 8], 2, Hidden::Relu, Output::Tanh);
        let params = (0..spec.num_params())
            .map(|i| ((i * 37 % 17) as f32 - 8.0) / 10.0)
            .collect();
        (spec, params)
    }

    #[test]
    fn radius_zero_executes_the_clone_exactly() {
        let (spec, params) = clone_spec();
        let mut map = ActionMap::constrained(&spec, &params, 0.0, 4).unwrap();
        let mut net = MlpForward::new(&spec, 4);
        net.load_flat(&params).unwrap();
        let obs: Vec<f32> = (0..12).map(|i| (i as f32 * 0.3).sin()).collect();
        let mut executed = vec![0.0; 8];
        map.apply(&obs, 4, &[0.0; 8], &mut executed);
        let expected: Vec<f64> = net.forward(&obs, 4).iter().map(|&x| x as f64).collect();
        assert_eq!(
            executed, expected,
            "with r = 0 the policy is π_b⁰ bit for bit"
        );
    }

    #[test]
    fn a_large_radius_reaches_the_whole_action_box() {
        // For r ≥ 2, every executed action in [-1, 1]^N is reachable: a' = a − π_b(s) lies in [-2, 2].
        let (spec, params) = clone_spec();
        let mut map = ActionMap::constrained(&spec, &params, 2.0, 1).unwrap();
        let mut net = MlpForward::new(&spec, 1);
        net.load_flat(&params).unwrap();
        let obs = [0.5f32, -0.2, 0.9];
        let base: Vec<f32> = net.forward(&obs, 1).to_vec();
        for target in [[-1.0f32, 1.0], [0.3, -0.7], [1.0, 1.0]] {
            let agent: Vec<f32> = target.iter().zip(&base).map(|(t, b)| t - b).collect();
            assert!(agent.iter().all(|a| a.abs() <= 2.0));
            let mut executed = vec![0.0; 2];
            map.apply(&obs, 1, &agent, &mut executed);
            for (e, t) in executed.iter().zip(target) {
                assert!((*e - t as f64).abs() < 1e-6);
            }
        }
        // And the executed action never leaves the box.
        let mut executed = vec![0.0; 2];
        map.apply(&obs, 1, &[2.0, -2.0], &mut executed);
        assert!(executed.iter().all(|e| e.abs() <= 1.0));
    }

    #[test]
    fn identity_clips_to_the_action_box() {
        let mut executed = vec![0.0; 3];
        ActionMap::Identity.apply(&[0.0; 3], 1, &[1.5, -0.25, -3.0], &mut executed);
        assert_eq!(executed, vec![1.0, -0.25, -1.0]);
    }
}
