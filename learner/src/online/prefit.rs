//! PRC's critic pre-fit ([`CriticPrefit`]): the dataset's transitions as replay rows in the agent's own
//! terms, and the critic-only SAC updates on them that run before a fresh PRC run's first online one.

use anyhow::{Context, Result, bail};
use prc_common::action_map::ActionMap;
use prc_common::env::EnvId;
use prc_common::nets::file::{MlpFile, ModelKind};
use prc_common::rng::ChaCha12Rng;
use prc_common::wire::RowLayout;
use rand::SeedableRng;

use crate::algo::iql::Transitions;
use crate::algo::sac::Sac;
use crate::online::config::{CriticPrefit, PrcSettings, PrefitValue};
use crate::online::replay::ReplayBuffer;
use crate::run::checkpoint::update_seed;

/// The dataset's transitions whose action lies in the box around π_b⁰: rows of `layout` with the
/// agent's action a' = a − π_b⁰(s) and the reward û(s, a) + offset, terminations as recorded
/// (timeouts bootstrap). Returns the rows and the number of transitions considered.
pub fn rows(p: &PrcSettings, prefit: &CriticPrefit, env: EnvId) -> Result<(ReplayBuffer, usize)> {
    let path = &prefit.dataset;
    let data = prc_common::data::read_any(path)
        .with_context(|| format!("--critic-prefit-dataset {}", path.display()))?;
    if (data.obs_dim, data.act_dim) != (env.obs_dim(), env.act_dim()) {
        bail!(
            "--critic-prefit-dataset {}: observations of {} and actions of {} numbers, {env} has {} and {}",
            path.display(),
            data.obs_dim,
            data.act_dim,
            env.obs_dim(),
            env.act_dim()
        );
    }
    let reward_model = MlpFile::load(&p.reward_model, ModelKind::RewardModel, env)?;
    let rewards: Vec<f64> = crate::datasets::io::learned_rewards(&data, &reward_model)?
        .into_iter()
        .map(|u| u + p.reward_offset as f64)
        .collect();
    let t = Transitions::from_dataset(&data, &rewards)
        .with_context(|| format!("--critic-prefit-dataset {}", path.display()))?;
    let clone = MlpFile::load_clone_centre(&p.clone, env)?;
    let (o, a) = (t.obs_dim, t.act_dim);
    // π_b⁰(s) for every row (the map of a' = 0), in chunks: the clone's buffers stay small whatever
    // the dataset's size.
    const CHUNK: usize = 4096;
    let mut map = ActionMap::constrained(&clone.spec, &clone.params, p.radius, CHUNK)?;
    let mut centre = vec![0f64; t.len * a];
    let zeros = vec![0f32; CHUNK * a];
    for start in (0..t.len).step_by(CHUNK) {
        let n = CHUNK.min(t.len - start);
        map.apply(
            &t.obs[start * o..(start + n) * o],
            n,
            &zeros[..n * a],
            &mut centre[start * a..(start + n) * a],
        );
    }
    let layout = RowLayout::new(o, a);
    let (stride, r) = (layout.stride(), p.radius);
    let mut kept = Vec::with_capacity(t.len * stride);
    let mut row = vec![0f32; stride];
    for i in 0..t.len {
        let offset = |d: usize| t.actions[i * a + d] - centre[i * a + d] as f32;
        if (0..a).any(|d| offset(d).abs() > r) {
            continue;
        }
        row.fill(0.0);
        row[layout.obs()..layout.obs() + o].copy_from_slice(&t.obs[i * o..(i + 1) * o]);
        for d in 0..a {
            row[layout.action() + d] = offset(d);
        }
        row[layout.reward()] = t.rewards[i];
        row[layout.next_obs()..layout.next_obs() + o]
            .copy_from_slice(&t.next_obs[i * o..(i + 1) * o]);
        row[layout.terminated()] = 1.0 - t.masks[i];
        kept.extend_from_slice(&row);
    }
    let n = kept.len() / stride;
    if n == 0 {
        bail!(
            "--critic-prefit-dataset {}: none of its {} transitions has its action within r = {r} of the clone's",
            path.display(),
            t.len
        );
    }
    let mut replay = ReplayBuffer::new(layout, n);
    replay.insert(&kept, n);
    Ok((replay, t.len))
}

/// `updates` critic-only updates of `sac` on minibatches of `rows`, bootstrapped as `value` says, each
/// from its own generator stream (a function of `seed` and the update's number, apart from the online
/// updates' streams).
pub fn fit(sac: &mut Sac, rows: &ReplayBuffer, updates: u64, value: PrefitValue, seed: u64) -> f64 {
    // Another stream family than the online updates' update_seed(seed, n).
    const SALT: u64 = 0x7072_6566_6974; // "prefit"
    let mut loss = f64::NAN;
    for u in 0..updates {
        let mut rng = ChaCha12Rng::seed_from_u64(update_seed(seed ^ SALT, u));
        rows.sample_into(&mut rng, sac.batch_mut());
        loss = match value {
            PrefitValue::Policy => sac.critic_update_drawn(&mut rng),
            PrefitValue::Clone => sac.critic_update_at_zero_drawn(&mut rng),
        }
        .q_loss;
        if (u + 1) % 5000 == 0 || u + 1 == updates {
            tracing::info!(
                "critic pre-fit: {}/{updates} updates, critic loss {loss:.4}",
                u + 1
            );
        }
    }
    loss
}

#[cfg(test)]
mod tests {
    use super::*;
    use prc_common::nets::{Hidden, MlpSpec, Output};
    use prc_common::output::Existing;

    /// A uniform-random Hopper rollout, a zero clone (π_b⁰ ≡ 0, so a' = a) and a zero reward model
    /// (û ≡ tanh 0 = 0, so the reward is the offset), written as the files a run names.
    fn inputs(dir: &std::path::Path) -> (PrcSettings, CriticPrefit, prc_common::data::D4rlDataset) {
        let env: EnvId = "hopper-v5".parse().unwrap();
        let data = crate::datasets::io::rollout_uniform(env, 400, 3).unwrap();
        let dataset = dir.join("d.prcd");
        crate::datasets::io::write(
            &data,
            &dataset,
            crate::datasets::io::Format::Native,
            Existing::Refuse,
        )
        .unwrap();
        let save = |kind, spec: MlpSpec, name: &str| {
            let path = dir.join(name);
            MlpFile {
                kind,
                env: env.to_string(),
                obs_dim: 11,
                act_dim: 3,
                params: vec![0.0; spec.num_params()],
                spec,
            }
            .save(&path, Existing::Refuse)
            .unwrap();
            path
        };
        let settings = PrcSettings {
            clone: save(
                ModelKind::DeterministicClone,
                MlpSpec::new(11, &[8], 3, Hidden::Relu, Output::Tanh),
                "clone.safetensors",
            ),
            reward_model: save(
                ModelKind::RewardModel,
                MlpSpec::new(14, &[8], 1, Hidden::Relu, Output::Tanh),
                "rm.safetensors",
            ),
            radius: 0.5,
            reward_offset: 1.0,
            start_at_clone: true,
            critic_prefit: None,
        };
        let prefit = CriticPrefit {
            dataset,
            updates: 50,
            value: PrefitValue::Clone,
        };
        (settings, prefit, data)
    }

    /// Exactly the non-timeout transitions whose every action component is within r = 0.5 of the
    /// clone's 0, with a' = a, reward 0 + 1, and the dataset's terminations.
    #[test]
    fn rows_are_the_in_box_transitions_in_the_agents_terms() {
        let dir = tempfile::tempdir().unwrap();
        let (p, prefit, data) = inputs(dir.path());
        let env: EnvId = "hopper-v5".parse().unwrap();
        let (replay, considered) = rows(&p, &prefit, env).unwrap();
        let t = Transitions::from_dataset(&data, &vec![0.0; data.len]).unwrap();
        assert_eq!(considered, t.len);
        let inside: Vec<usize> = (0..t.len)
            .filter(|&i| t.actions[i * 3..(i + 1) * 3].iter().all(|a| a.abs() <= 0.5))
            .collect();
        assert!(
            !inside.is_empty() && inside.len() < t.len,
            "{} of {}",
            inside.len(),
            t.len
        );
        assert_eq!(replay.len(), inside.len());
        let l = replay.layout();
        for (k, &i) in inside.iter().enumerate() {
            let row = &replay.stored()[k * l.stride()..(k + 1) * l.stride()];
            assert_eq!(
                &row[l.action()..l.action() + 3],
                &t.actions[i * 3..(i + 1) * 3]
            );
            assert_eq!(&row[l.obs()..l.obs() + 11], &t.obs[i * 11..(i + 1) * 11]);
            assert_eq!(row[l.reward()], 1.0);
            assert_eq!(row[l.terminated()], 1.0 - t.masks[i]);
        }
        // A radius no action fits is an error naming the dataset.
        let tiny = PrcSettings {
            radius: 1e-9,
            ..p.clone()
        };
        let e = rows(&tiny, &prefit, env).err().unwrap().to_string();
        assert!(e.contains("d.prcd") && e.contains("within r"), "{e}");
    }

    /// The pre-fit moves the critics and leaves the actor as it was; the same seed gives the same bits;
    /// the clone's value and the initial policy's are other fits.
    #[test]
    fn the_prefit_trains_the_critics_alone() {
        let dir = tempfile::tempdir().unwrap();
        let (p, prefit, _) = inputs(dir.path());
        let env: EnvId = "hopper-v5".parse().unwrap();
        let (replay, _) = rows(&p, &prefit, env).unwrap();
        let cfg = crate::algo::sac::SacConfig {
            batch_size: 16,
            ..Default::default()
        };
        let fresh = || Sac::new(cfg.clone(), 11, 3, 0.5, &mut crate::nn::InitRng::new(1));
        let critics = |s: &mut Sac| -> Vec<Vec<f32>> {
            s.state_slots()
                .into_iter()
                .filter(|(name, _, _)| name.starts_with("q"))
                .map(|(_, _, data)| data.to_vec())
                .collect()
        };
        let (mut a, mut b, mut untouched) = (fresh(), fresh(), fresh());
        fit(&mut a, &replay, 50, PrefitValue::Clone, 7);
        fit(&mut b, &replay, 50, PrefitValue::Clone, 7);
        assert_eq!(a.policy(), untouched.policy(), "the actor waits");
        let temperature = |s: &mut Sac| -> Vec<f32> {
            s.state_slots()
                .into_iter()
                .filter(|(name, _, _)| name.contains("alpha"))
                .flat_map(|(_, _, data)| data.to_vec())
                .collect()
        };
        assert_eq!(
            temperature(&mut a),
            temperature(&mut untouched),
            "so does α"
        );
        assert_eq!(critics(&mut a), critics(&mut b));
        assert_ne!(critics(&mut a), critics(&mut untouched));
        let mut soft = fresh();
        fit(&mut soft, &replay, 50, PrefitValue::Policy, 7);
        assert_eq!(soft.policy(), untouched.policy());
        assert_ne!(critics(&mut soft), critics(&mut a));
    }
}
