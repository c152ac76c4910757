//! The policy files an online run leaves (docs/policy-files.md): `policy.safetensors`, the final policy,
//! written when the budget is done; `policy-best.safetensors`, the policy of the best evaluation so far
//! (the table's "best"), rewritten whenever one beats it; and with `--snapshots` one per evaluation. Each
//! is self-contained: PRC's embeds the clone and the box radius. The best is kept in the checkpoint too,
//! so a resumed run goes on from the best it had at its checkpoint, not from a file a lost part of the run
//! may have written.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use prc_common::env::EnvId;
use prc_common::nets::file::{MlpFile, TensorFile};
use prc_common::nets::policy_file::{Agent, PolicyFile};
use prc_common::output::Existing;

use super::config::TrainConfig;
use super::learner::Learner;
use crate::run::checkpoint::numbers;
use crate::run::eval::EvalResult;
use crate::run::eval_log::EvalRecord;

pub const FINAL: &str = "policy.safetensors";
pub const BEST: &str = "policy-best.safetensors";
const BEST_PARAMS: &str = "prc.best_policy";
const BEST_AT: &str = "prc.best_policy_at";

/// The evaluation a policy file holds the policy of.
#[derive(Clone, Debug, PartialEq)]
struct Evaluated {
    env_steps: u64,
    updates: u64,
    score: f64,
    return_mean: f64,
    params: Vec<f32>,
}

impl Evaluated {
    fn of(r: &EvalResult) -> Evaluated {
        Evaluated {
            env_steps: r.env_steps,
            updates: r.updates,
            score: r.score,
            return_mean: r.return_mean,
            params: r.params.clone(),
        }
    }
}

/// Writes a run's policy files: everything but the parameters is fixed at start.
pub struct PolicyFiles {
    run_dir: PathBuf,
    template: PolicyFile,
    best: Option<Evaluated>,
}

impl PolicyFiles {
    /// `clone`: PRC's deterministic clone (the agent's box radius is the run's action scale).
    pub fn new(
        cfg: &TrainConfig,
        env: EnvId,
        learner: &dyn Learner,
        clone: Option<MlpFile>,
        run_dir: &Path,
    ) -> PolicyFiles {
        let info: BTreeMap<String, String> = [
            ("method", cfg.method.name().to_string()),
            ("algo", cfg.algo.name().to_string()),
            ("seed", cfg.seed.to_string()),
            // `evaluate` plays from these evaluation states by default: the run's own.
            ("eval_seed", cfg.seed.to_string()),
            ("eval_episodes", cfg.eval_episodes.to_string()),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect();
        PolicyFiles {
            run_dir: run_dir.to_path_buf(),
            template: PolicyFile {
                env,
                agent: Agent {
                    kind: learner.policy_kind(),
                    spec: learner.policy_spec().clone(),
                    scale: cfg.method.action_scale(),
                    params: vec![],
                },
                clone,
                info,
            },
            best: None,
        }
    }

    fn write(&self, path: &Path, selection: &str, e: &Evaluated) -> Result<()> {
        let mut file = self.template.clone();
        file.agent.params.clone_from(&e.params);
        let mut set = |k: &str, v: String| file.info.insert(k.to_string(), v);
        set("selection", selection.into());
        set("env_steps", e.env_steps.to_string());
        set("updates", e.updates.to_string());
        set("score", e.score.to_string());
        set("return_mean", e.return_mean.to_string());
        file.save(path, Existing::Replace)
            .with_context(|| format!("write the policy file {}", path.display()))
    }

    /// Keeps `r`'s policy as the best when it beats the best so far (the first of equal scores stays).
    pub fn evaluated(&mut self, r: &EvalResult) -> Result<()> {
        if self.best.as_ref().is_some_and(|b| r.score <= b.score) || !r.score.is_finite() {
            return Ok(());
        }
        let best = Evaluated::of(r);
        self.write(&self.run_dir.join(BEST), "best", &best)?;
        self.best = Some(best);
        Ok(())
    }

    /// The final policy `params`, with its evaluation `r`.
    pub fn write_final(&self, params: &[f32], r: &EvalRecord) -> Result<()> {
        let e = Evaluated {
            env_steps: r.steps,
            updates: r.updates.unwrap_or_default(),
            score: r.score,
            return_mean: r.return_mean,
            params: params.to_vec(),
        };
        self.write(&self.run_dir.join(FINAL), "final", &e)
    }

    /// `snapshots/policy-STEPS.safetensors`, before its evaluation (score unknown, so none written).
    pub fn write_snapshot(&self, params: &[f32], env_steps: u64, updates: u64) -> Result<()> {
        let dir = self.run_dir.join("snapshots");
        std::fs::create_dir_all(&dir)
            .with_context(|| format!("{}: cannot create", dir.display()))?;
        let mut file = self.template.clone();
        file.agent.params = params.to_vec();
        file.info.insert("selection".into(), "snapshot".into());
        file.info.insert("env_steps".into(), env_steps.to_string());
        file.info.insert("updates".into(), updates.to_string());
        let path = dir.join(format!("policy-{env_steps:010}.safetensors"));
        file.save(&path, Existing::Replace)
            .with_context(|| format!("write the snapshot {}", path.display()))
    }

    /// The best so far, into a checkpoint.
    pub fn save_state(&self, file: &mut TensorFile) {
        if let Some(b) = &self.best {
            file.tensors
                .push((BEST_PARAMS.into(), vec![b.params.len()], b.params.clone()));
            file.metadata.insert(
                BEST_AT.into(),
                format!(
                    "{},{},{},{}",
                    b.env_steps, b.updates, b.score, b.return_mean
                ),
            );
        }
    }

    /// The best as of the checkpoint `file` (none in one of an earlier prc, or before any evaluation),
    /// written again as `policy-best.safetensors`: a file left by the part of the run after the
    /// checkpoint is replaced, or removed where the checkpoint had none.
    pub fn restore(&mut self, file: &TensorFile, path: &Path) -> Result<()> {
        let best_path = self.run_dir.join(BEST);
        self.best = match file.tensor(BEST_PARAMS) {
            Some((_, params)) => {
                let at: Vec<f64> = numbers(file, path, BEST_AT)?;
                let [steps, updates, score, return_mean] = at[..] else {
                    anyhow::bail!(
                        "{}: {BEST_AT} has {} numbers, expected 4",
                        path.display(),
                        at.len()
                    );
                };
                Some(Evaluated {
                    env_steps: steps as u64,
                    updates: updates as u64,
                    score,
                    return_mean,
                    params: params.to_vec(),
                })
            }
            None => None,
        };
        match &self.best {
            Some(b) => self.write(&best_path, "best", b)?,
            None => match std::fs::remove_file(&best_path) {
                Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
                    return Err(e)
                        .with_context(|| format!("{}: cannot remove", best_path.display()));
                }
                _ => {}
            },
        }
        Ok(())
    }
}
