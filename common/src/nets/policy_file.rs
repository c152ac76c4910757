//! A trained agent as one self-contained safetensors file, playable without the run that made it:
//! by `prc-learner evaluate`, by the Python loader (`python/prc_policy.py`) and by [`Player`], the one
//! routine every evaluation acts through. The layout is documented in `docs/policy-files.md`.
//!
//! Kinds (`prc.kind`):
//! - `sac-policy`: a tanh-Gaussian actor, tensors `l{i}.weight`/`l{i}.bias`, output mean then log-std;
//!   a = scale · tanh(mean + std · ε).
//! - `ppo-policy`: a Gaussian actor on normalised observations, the same layer tensors and `log_std`,
//!   `obs_mean`, `obs_scale` (x = clip((s − obs_mean) · obs_scale, ±`prc.obs_clip`)); a = mean + std · ε,
//!   executed clipped to [−scale, scale].
//! - `prc-policy`: PRC's executed policy, an agent of either kind under `agent.` (`prc.agent_kind`) and the
//!   frozen deterministic clone π_b⁰ under `clone.`; a = clip(π_b⁰(s) + a′, −1, 1), a′ the agent's action in
//!   the box of radius r = `prc.radius`.

use std::collections::BTreeMap;
use std::path::Path;

use rand::Rng;

use super::MlpSpec;
use super::file::{MlpFile, ModelKind, TensorFile};
use crate::action_map::ActionMap;
use crate::env::EnvId;
use crate::error::NetError;
use crate::output::Existing;
use crate::policy::{Policy, PolicyKind};

/// The layout version written to `prc.format_version`.
pub const POLICY_FORMAT_VERSION: u32 = 1;

/// A SAC or PPO agent as the actors run it: the network's shape, the action box's half-width and the
/// flat vector [`Policy::load_flat`] takes (network, then PPO's log-std and observation normalisation).
#[derive(Clone, Debug, PartialEq)]
pub struct Agent {
    pub kind: PolicyKind,
    pub spec: MlpSpec,
    pub scale: f32,
    pub params: Vec<f32>,
}

impl Agent {
    fn kind_name(&self) -> &'static str {
        match self.kind {
            PolicyKind::TanhGaussian => "sac-policy",
            PolicyKind::Gaussian => "ppo-policy",
        }
    }

    fn policy(&self, act_dim: usize) -> Result<Policy, NetError> {
        let mut policy = Policy::new(self.kind, &self.spec, act_dim, self.scale, 1);
        policy.load_flat(&self.params)?;
        Ok(policy)
    }
}

/// A trained online agent: SAC or PPO on the whole box, or PRC's agent with the clone it acts around.
#[derive(Clone, Debug, PartialEq)]
pub struct PolicyFile {
    pub env: EnvId,
    pub agent: Agent,
    /// PRC: the deterministic clone π_b⁰ (the agent's box radius is `agent.scale`).
    pub clone: Option<MlpFile>,
    /// Where it came from (method, env steps, evaluation score and seed...), as `prc.info.KEY`.
    pub info: BTreeMap<String, String>,
}

impl PolicyFile {
    pub fn kind_name(&self) -> &'static str {
        if self.clone.is_some() {
            "prc-policy"
        } else {
            self.agent.kind_name()
        }
    }

    pub fn save(&self, path: &Path, existing: Existing) -> Result<(), NetError> {
        let (o, a) = (self.env.obs_dim(), self.env.act_dim());
        let n = self.agent.spec.num_params();
        let want = n + match self.agent.kind {
            PolicyKind::TanhGaussian => 0,
            PolicyKind::Gaussian => a + 2 * o + 1,
        };
        if self.agent.params.len() != want {
            return Err(NetError::Write {
                path: path.to_path_buf(),
                reason: format!(
                    "the agent has {} parameters, expected {want}",
                    self.agent.params.len()
                ),
            });
        }
        let mut file = TensorFile::default();
        let prefix = if self.clone.is_some() { "agent." } else { "" };
        file.push_mlp(prefix, &self.agent.spec, &self.agent.params[..n]);
        let meta = &mut file.metadata;
        if self.agent.kind == PolicyKind::Gaussian {
            let extra = &self.agent.params[n..];
            file.tensors
                .push((format!("{prefix}log_std"), vec![a], extra[..a].to_vec()));
            file.tensors.push((
                format!("{prefix}obs_mean"),
                vec![o],
                extra[a..a + o].to_vec(),
            ));
            file.tensors.push((
                format!("{prefix}obs_scale"),
                vec![o],
                extra[a + o..a + 2 * o].to_vec(),
            ));
            // Metadata, not a tensor: "inf" when the normalisation is off.
            meta.insert("prc.obs_clip".into(), extra[a + 2 * o].to_string());
        }
        meta.insert("prc.kind".into(), self.kind_name().into());
        meta.insert(
            "prc.format_version".into(),
            POLICY_FORMAT_VERSION.to_string(),
        );
        meta.insert("prc.env".into(), self.env.to_string());
        meta.insert("prc.obs_dim".into(), o.to_string());
        meta.insert("prc.act_dim".into(), a.to_string());
        meta.insert("prc.scale".into(), self.agent.scale.to_string());
        meta.insert("prc.spec".into(), spec_json(&self.agent.spec));
        if let Some(clone) = &self.clone {
            meta.insert("prc.agent_kind".into(), self.agent.kind_name().into());
            meta.insert("prc.radius".into(), self.agent.scale.to_string());
            meta.insert("prc.clone_spec".into(), spec_json(&clone.spec));
            file.push_mlp("clone.", &clone.spec, &clone.params);
        }
        for (k, v) in &self.info {
            file.metadata.insert(format!("prc.info.{k}"), v.clone());
        }
        file.save(path, existing)
    }

    /// Loads a `sac-policy`, `ppo-policy` or `prc-policy` file and checks it against its env (and
    /// against `env`, when given: the same task and dimensions).
    pub fn load(path: &Path, env: Option<EnvId>) -> Result<PolicyFile, NetError> {
        let file = TensorFile::load(path)?;
        Self::from_tensors(path, &file, env)
    }

    fn from_tensors(
        path: &Path,
        file: &TensorFile,
        want_env: Option<EnvId>,
    ) -> Result<PolicyFile, NetError> {
        let bad = |reason: String| NetError::Metadata {
            path: path.to_path_buf(),
            reason,
        };
        let kind = file.require(path, "prc.kind")?;
        if let Some(v) = file.metadata.get("prc.format_version")
            && v.parse::<u32>().ok() != Some(POLICY_FORMAT_VERSION)
        {
            return Err(bad(format!(
                "policy format version {v}; this prc reads version {POLICY_FORMAT_VERSION}"
            )));
        }
        let env = file_env(path, file, want_env)?;
        let (agent_kind, prefix) = match kind {
            "sac-policy" | "ppo-policy" => (kind, ""),
            "prc-policy" => (file.require(path, "prc.agent_kind")?, "agent."),
            other => {
                return Err(bad(format!(
                    "holds a {other}, expected a sac-policy, ppo-policy or prc-policy"
                )));
            }
        };
        let clone = match kind {
            "prc-policy" => Some(read_clone(path, file, env)?),
            _ => None,
        };
        let info = file
            .metadata
            .iter()
            .filter_map(|(k, v)| Some((k.strip_prefix("prc.info.")?.to_string(), v.clone())))
            .collect();
        Ok(PolicyFile {
            env,
            agent: read_agent(path, file, env, agent_kind, prefix)?,
            clone,
            info,
        })
    }

    /// The routine that plays this policy.
    pub fn player(&self) -> Result<Player, NetError> {
        let map = match &self.clone {
            Some(c) => ActionMap::constrained(&c.spec, &c.params, self.agent.scale, 1)?,
            None => ActionMap::Identity,
        };
        Player::new(Some(self.agent.policy(self.env.act_dim())?), map)
    }
}

/// A file [`Player::load`] read: how to play it, its kind (`prc.kind`), its env and, for a policy
/// file, where it came from.
pub struct Loaded {
    pub player: Player,
    pub kind: String,
    pub env: EnvId,
    pub info: BTreeMap<String, String>,
}

/// Acts for one observation at a time as every evaluation does: the agent's action (its mean, or a
/// sample), put in its box, then through the action map (PRC's clone, or the identity).
pub struct Player {
    agent: Option<Policy>,
    map: ActionMap,
    action: Vec<f32>,
    boxed: Vec<f32>,
    log_prob: [f32; 1],
}

impl Player {
    /// `agent` None plays the map alone (a deterministic clone: the map around it with a zero action).
    pub fn new(agent: Option<Policy>, map: ActionMap) -> Result<Player, NetError> {
        let act_dim = match (&agent, &map) {
            (Some(p), _) => p.act_dim(),
            (None, ActionMap::Constrained { clone, .. }) => clone.spec().output,
            (None, ActionMap::Identity) => {
                return Err(NetError::ParamCount {
                    expected: 1,
                    got: 0,
                });
            }
        };
        Ok(Player {
            agent,
            map,
            action: vec![0.0; act_dim],
            boxed: vec![0.0; act_dim],
            log_prob: [0.0],
        })
    }

    /// Any file `evaluate` plays: a policy file, or a deterministic clone, an offline baseline's policy
    /// (both executed clipped) or a (tanh-)Gaussian clone (its tanh mean, or a tanh-Gaussian sample).
    /// `env`, when given, must be of the file's task (a D4RL variant plays a v5 policy).
    pub fn load(path: &Path, env: Option<EnvId>) -> Result<Loaded, NetError> {
        let file = TensorFile::load(path)?;
        let kind = file.require(path, "prc.kind")?.to_string();
        let env = file_env(path, &file, env)?;
        let mut info = BTreeMap::new();
        let player = match kind.as_str() {
            "sac-policy" | "ppo-policy" | "prc-policy" => {
                let p = PolicyFile::from_tensors(path, &file, Some(env))?;
                info.clone_from(&p.info);
                p.player()?
            }
            _ => {
                let kinds = [
                    ModelKind::DeterministicClone,
                    ModelKind::OfflinePolicy,
                    ModelKind::TanhGaussianClone,
                    ModelKind::GaussianClone,
                ];
                let m = MlpFile::load_one_of(path, &kinds, env).map_err(|e| match e {
                    NetError::Metadata { path, reason } if reason.starts_with("holds a") => {
                        NetError::Metadata {
                            path,
                            reason: format!(
                                "{reason}, sac-policy, ppo-policy or prc-policy (a policy file)"
                            ),
                        }
                    }
                    e => e,
                })?;
                match m.kind {
                    ModelKind::DeterministicClone | ModelKind::OfflinePolicy => {
                        Player::new(None, ActionMap::constrained(&m.spec, &m.params, 0.0, 1)?)?
                    }
                    _ => {
                        let mut p =
                            Policy::new(PolicyKind::TanhGaussian, &m.spec, env.act_dim(), 1.0, 1);
                        p.load_flat(&m.params)?;
                        Player::new(Some(p), ActionMap::Identity)?
                    }
                }
            }
        };
        Ok(Loaded {
            player,
            kind,
            env,
            info,
        })
    }

    /// Loads new agent parameters (the evaluation thread's snapshot of the training policy).
    pub fn load_agent(&mut self, flat: &[f32]) -> Result<(), NetError> {
        match &mut self.agent {
            Some(p) => p.load_flat(flat),
            None => Err(NetError::ParamCount {
                expected: 0,
                got: flat.len(),
            }),
        }
    }

    /// The action the env executes at `obs`: the agent's mean action when `deterministic`, else a
    /// sample drawn from `rng`.
    pub fn act<R: Rng>(
        &mut self,
        obs: &[f32],
        deterministic: bool,
        rng: &mut R,
        executed: &mut [f64],
    ) {
        match &mut self.agent {
            Some(p) => {
                p.act(
                    obs,
                    1,
                    deterministic,
                    rng,
                    &mut self.action,
                    &mut self.log_prob,
                );
                for (b, &a) in self.boxed.iter_mut().zip(&self.action) {
                    *b = p.to_box(a);
                }
            }
            None => self.boxed.fill(0.0),
        }
        self.map.apply(obs, 1, &self.boxed, executed);
    }
}

/// The agent of kind `agent_kind` (sac-policy, ppo-policy) under `prefix`.
fn read_agent(
    path: &Path,
    file: &TensorFile,
    env: EnvId,
    agent_kind: &str,
    prefix: &str,
) -> Result<Agent, NetError> {
    let bad = |reason: String| NetError::Metadata {
        path: path.to_path_buf(),
        reason,
    };
    let (o, a) = (env.obs_dim(), env.act_dim());
    let (kind, out) = match agent_kind {
        "sac-policy" => (PolicyKind::TanhGaussian, 2 * a),
        "ppo-policy" => (PolicyKind::Gaussian, a),
        other => return Err(bad(format!("prc.agent_kind is {other}"))),
    };
    // Snapshots of earlier prc (sac-policy on the whole box) carry no scale.
    let scale = match file.metadata.get("prc.scale") {
        Some(s) => parse_number::<f32>(path, "prc.scale", s)?,
        None => 1.0,
    };
    if !(scale.is_finite() && scale > 0.0) {
        return Err(bad(format!("prc.scale is {scale}, expected > 0")));
    }
    let spec = read_spec(path, file, "prc.spec")?;
    if (spec.input, spec.output) != (o, out) || spec.hidden.contains(&0) {
        return Err(bad(format!(
            "its agent maps {} inputs to {} outputs; a {agent_kind} of {env} maps {o} to {out}",
            spec.input, spec.output
        )));
    }
    let mut params = file.mlp_params(path, prefix, &spec)?;
    if kind == PolicyKind::Gaussian {
        params.extend_from_slice(tensor(path, file, &format!("{prefix}log_std"), a)?);
        params.extend_from_slice(tensor(path, file, &format!("{prefix}obs_mean"), o)?);
        params.extend_from_slice(tensor(path, file, &format!("{prefix}obs_scale"), o)?);
        let clip = parse_number::<f32>(path, "prc.obs_clip", file.require(path, "prc.obs_clip")?)?;
        if clip.is_nan() || clip <= 0.0 {
            return Err(bad(format!("prc.obs_clip is {clip}, expected > 0")));
        }
        params.push(clip);
    }
    Ok(Agent {
        kind,
        spec,
        scale,
        params,
    })
}

/// A prc-policy's deterministic clone, under `clone.`.
fn read_clone(path: &Path, file: &TensorFile, env: EnvId) -> Result<MlpFile, NetError> {
    let (o, a) = (env.obs_dim(), env.act_dim());
    let spec = read_spec(path, file, "prc.clone_spec")?;
    if (spec.input, spec.output) != (o, a) || spec.hidden.contains(&0) {
        return Err(NetError::Metadata {
            path: path.to_path_buf(),
            reason: format!(
                "its clone maps {} inputs to {} outputs; a clone of {env} maps {o} to {a}",
                spec.input, spec.output
            ),
        });
    }
    let params = file.mlp_params(path, "clone.", &spec)?;
    Ok(MlpFile {
        kind: ModelKind::DeterministicClone,
        env: env.to_string(),
        obs_dim: o,
        act_dim: a,
        spec,
        params,
    })
}

fn spec_json(spec: &MlpSpec) -> String {
    serde_json::to_string(spec).expect("a spec serialises")
}

fn tensor<'a>(
    path: &Path,
    file: &'a TensorFile,
    name: &str,
    len: usize,
) -> Result<&'a [f32], NetError> {
    match file.tensor(name) {
        Some((s, v)) if s == [len] => Ok(v),
        Some((s, _)) => Err(NetError::Metadata {
            path: path.to_path_buf(),
            reason: format!("tensor '{name}' has shape {s:?}, expected [{len}]"),
        }),
        None => Err(NetError::Metadata {
            path: path.to_path_buf(),
            reason: format!("tensor '{name}' is missing"),
        }),
    }
}

fn read_spec(path: &Path, file: &TensorFile, key: &str) -> Result<MlpSpec, NetError> {
    serde_json::from_str(file.require(path, key)?).map_err(|e| NetError::Metadata {
        path: path.to_path_buf(),
        reason: format!("{key}: {e}"),
    })
}

fn parse_number<T: std::str::FromStr>(path: &Path, key: &str, s: &str) -> Result<T, NetError>
where
    T::Err: std::fmt::Display,
{
    s.parse().map_err(|e| NetError::Metadata {
        path: path.to_path_buf(),
        reason: format!("{key} is '{s}': {e}"),
    })
}

/// The env a file names, checked against its dimensions and against `want` (the same task).
fn file_env(path: &Path, file: &TensorFile, want: Option<EnvId>) -> Result<EnvId, NetError> {
    let bad = |reason: String| NetError::Metadata {
        path: path.to_path_buf(),
        reason,
    };
    let named = file.require(path, "prc.env")?;
    let env: EnvId = named.parse().map_err(|e| bad(format!("prc.env: {e}")))?;
    let dims = |key: &str| -> Result<usize, NetError> {
        parse_number(path, key, file.require(path, key)?)
    };
    let (o, a) = (dims("prc.obs_dim")?, dims("prc.act_dim")?);
    if (o, a) != (env.obs_dim(), env.act_dim()) {
        return Err(bad(format!(
            "says {env} but has obs {o}, act {a} (expected obs {}, act {})",
            env.obs_dim(),
            env.act_dim()
        )));
    }
    match want {
        Some(w) if w.task != env.task => Err(bad(format!(
            "a policy of {env} (obs {o}, act {a}), expected one of {w} (obs {}, act {})",
            w.obs_dim(),
            w.act_dim()
        ))),
        Some(w) => Ok(w),
        None => Ok(env),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nets::{Hidden, Output};
    use crate::rng::ChaCha12Rng;
    use rand::SeedableRng;

    fn hopper() -> EnvId {
        "hopper-v5".parse().unwrap()
    }

    fn values(n: usize, salt: usize) -> Vec<f32> {
        (0..n)
            .map(|i| (((i + salt) * 37 % 101) as f32 - 50.0) / 150.0)
            .collect()
    }

    fn sac_agent(scale: f32) -> Agent {
        let spec = MlpSpec::new(11, &[8, 8], 6, Hidden::Relu, Output::Linear);
        Agent {
            kind: PolicyKind::TanhGaussian,
            params: values(spec.num_params(), 1),
            spec,
            scale,
        }
    }

    fn ppo_agent(clip: f32) -> Agent {
        let spec = MlpSpec::new(11, &[8], 3, Hidden::Tanh, Output::Linear);
        let mut params = values(spec.num_params(), 2);
        params.extend([-0.5, -0.4, -0.3]);
        params.extend(values(11, 3));
        params.extend((0..11).map(|i| 1.0 + i as f32 / 10.0));
        params.push(clip);
        Agent {
            kind: PolicyKind::Gaussian,
            spec,
            scale: 1.0,
            params,
        }
    }

    fn clone() -> MlpFile {
        let spec = MlpSpec::new(11, &[8, 8], 3, Hidden::Relu, Output::Tanh);
        MlpFile {
            kind: ModelKind::DeterministicClone,
            env: "hopper-v5".into(),
            obs_dim: 11,
            act_dim: 3,
            params: values(spec.num_params(), 4),
            spec,
        }
    }

    fn observations() -> Vec<Vec<f32>> {
        (0..5)
            .map(|k| {
                (0..11)
                    .map(|i| ((i * 7 + k * 3) as f32 * 0.37).sin())
                    .collect()
            })
            .collect()
    }

    #[test]
    fn every_kind_round_trips_and_plays_the_agent_through_its_map() {
        let dir = tempfile::tempdir().unwrap();
        let files = [
            (sac_agent(1.0), None, "sac-policy"),
            (ppo_agent(10.0), None, "ppo-policy"),
            (ppo_agent(f32::INFINITY), None, "ppo-policy"),
            (sac_agent(0.3), Some(clone()), "prc-policy"),
            (ppo_agent(10.0), Some(clone()), "prc-policy"),
        ];
        for (i, (agent, clone, kind)) in files.into_iter().enumerate() {
            let f = PolicyFile {
                env: hopper(),
                agent,
                clone,
                info: [("method".to_string(), "prc".to_string())].into(),
            };
            assert_eq!(f.kind_name(), kind);
            let path = dir.path().join(format!("{i}.safetensors"));
            f.save(&path, Existing::Refuse).unwrap();
            let back = PolicyFile::load(&path, None).unwrap();
            assert_eq!(back, f, "{kind} {i}");
            // The player is the actors' policy, then the box, then the map, by hand.
            let loaded = Player::load(&path, None).unwrap();
            assert_eq!((loaded.kind.as_str(), loaded.env), (kind, hopper()));
            assert_eq!(loaded.info, f.info);
            let mut player = loaded.player;
            let mut policy = Policy::new(f.agent.kind, &f.agent.spec, 3, f.agent.scale, 1);
            policy.load_flat(&f.agent.params).unwrap();
            let mut map = match &f.clone {
                Some(c) => ActionMap::constrained(&c.spec, &c.params, f.agent.scale, 1).unwrap(),
                None => ActionMap::Identity,
            };
            let mut rng = ChaCha12Rng::seed_from_u64(0);
            for obs in observations() {
                let (mut a, mut lp) = ([0f32; 3], [0f32]);
                policy.act(&obs, 1, true, &mut rng, &mut a, &mut lp);
                let boxed = a.map(|x| policy.to_box(x));
                let mut want = [0f64; 3];
                map.apply(&obs, 1, &boxed, &mut want);
                let mut got = [0f64; 3];
                player.act(&obs, true, &mut rng, &mut got);
                assert_eq!(got, want, "{kind} {i}");
                assert!(got.iter().all(|x| x.abs() <= 1.0));
            }
        }
    }

    #[test]
    fn a_prc_policy_stays_in_its_box_around_the_clone_and_samples_differ_from_the_mean() {
        let f = PolicyFile {
            env: hopper(),
            agent: sac_agent(0.1),
            clone: Some(clone()),
            info: BTreeMap::new(),
        };
        let mut player = f.player().unwrap();
        let mut centre = ActionMap::constrained(
            &f.clone.as_ref().unwrap().spec,
            &f.clone.as_ref().unwrap().params,
            0.0,
            1,
        )
        .unwrap();
        let mut rng = ChaCha12Rng::seed_from_u64(3);
        let mut moved = 0;
        for obs in observations() {
            let mut base = [0f64; 3];
            centre.apply(&obs, 1, &[0.0; 3], &mut base);
            let (mut mean, mut sample) = ([0f64; 3], [0f64; 3]);
            player.act(&obs, true, &mut rng, &mut mean);
            player.act(&obs, false, &mut rng, &mut sample);
            for k in 0..3 {
                assert!((mean[k] - base[k]).abs() <= 0.1 + 1e-6);
                assert!((sample[k] - base[k]).abs() <= 0.1 + 1e-6);
            }
            moved += (mean != sample) as usize;
        }
        assert_eq!(moved, 5);
    }

    #[test]
    fn clones_and_old_snapshots_play_and_wrong_files_are_refused_by_name() {
        let dir = tempfile::tempdir().unwrap();
        // A snapshot of an earlier prc: an MlpFile of kind sac-policy, no scale.
        let agent = sac_agent(1.0);
        let old = MlpFile {
            kind: ModelKind::SacPolicy,
            env: "hopper-v5".into(),
            obs_dim: 11,
            act_dim: 3,
            spec: agent.spec.clone(),
            params: agent.params.clone(),
        };
        let old_path = dir.path().join("old.safetensors");
        old.save(&old_path, Existing::Refuse).unwrap();
        let loaded = PolicyFile::load(&old_path, Some(hopper())).unwrap();
        assert_eq!(loaded.agent, agent);
        // A deterministic clone plays itself, clipped.
        let c = clone();
        let cpath = dir.path().join("clone.safetensors");
        c.save(&cpath, Existing::Refuse).unwrap();
        let loaded = Player::load(&cpath, Some(hopper())).unwrap();
        assert_eq!(loaded.kind, "bc-deterministic");
        let mut player = loaded.player;
        let mut net = crate::nets::inference::MlpForward::new(&c.spec, 1);
        net.load_flat(&c.params).unwrap();
        let mut rng = ChaCha12Rng::seed_from_u64(0);
        for obs in observations() {
            let mut got = [0f64; 3];
            player.act(&obs, false, &mut rng, &mut got);
            let want: Vec<f64> = net
                .forward(&obs, 1)
                .iter()
                .map(|&x| x.clamp(-1.0, 1.0) as f64)
                .collect();
            assert_eq!(got.to_vec(), want);
        }
        // Another env's policy, a reward model, a bad version.
        let f = PolicyFile {
            env: hopper(),
            agent: sac_agent(1.0),
            clone: None,
            info: BTreeMap::new(),
        };
        let path = dir.path().join("p.safetensors");
        f.save(&path, Existing::Refuse).unwrap();
        let e = PolicyFile::load(&path, Some("walker2d-v5".parse().unwrap()))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("p.safetensors") && e.contains("expected one of walker2d-v5"),
            "{e}"
        );
        let reward = MlpFile {
            kind: ModelKind::RewardModel,
            spec: MlpSpec::new(14, &[4], 1, Hidden::Relu, Output::Tanh),
            params: values(65, 0),
            ..clone()
        };
        let rpath = dir.path().join("u.safetensors");
        reward.save(&rpath, Existing::Refuse).unwrap();
        let e = Player::load(&rpath, None).err().unwrap().to_string();
        assert!(
            e.contains("u.safetensors")
                && e.contains("holds a reward-model")
                && e.contains("prc-policy"),
            "{e}"
        );
        let mut t = TensorFile::load(&path).unwrap();
        t.metadata.insert("prc.format_version".into(), "9".into());
        let vpath = dir.path().join("v.safetensors");
        t.save(&vpath, Existing::Refuse).unwrap();
        let e = PolicyFile::load(&vpath, None).unwrap_err().to_string();
        assert!(e.contains("version 9"), "{e}");
    }
}
