//! The policy files an online run leaves (docs/policy-files.md): `policy.safetensors`, the final policy,
//! written when the budget is done; `policy-best.safetensors`, the policy of the best evaluation so far
//! (the table's "best"), and, for a run with a learned reward, `policy-selected.safetensors`, the one
//! that reward ranks highest (the table's "selected": what a user without the true reward would
//! deploy), each rewritten whenever an evaluation beats it (the last of equals, as the table picks);
//! and with `--snapshots` one per evaluation. Each is self-contained: PRC's embeds the clone and the box
//! radius. The kept ones are in the checkpoint too, so a resumed run goes on from those it had at its
//! checkpoint, not from files a lost part of the run may have written.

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
pub const SELECTED: &str = "policy-selected.safetensors";

/// The evaluation a policy file holds the policy of.
#[derive(Clone, Debug, PartialEq)]
struct Evaluated {
    env_steps: u64,
    updates: u64,
    score: f64,
    return_mean: f64,
    /// Under the run's learned reward (NaN without one).
    learned: f64,
    params: Vec<f32>,
}

impl Evaluated {
    fn of(r: &EvalResult) -> Evaluated {
        Evaluated {
            env_steps: r.env_steps,
            updates: r.updates,
            score: r.score,
            return_mean: r.return_mean,
            learned: r.learned_return_mean.unwrap_or(f64::NAN),
            params: r.params.clone(),
        }
    }
}

/// One policy kept by a ranking of the evaluations: its file, its checkpoint keys, its rank.
struct Kept {
    file: &'static str,
    selection: &'static str,
    /// The checkpoint's tensor (`prc.NAME_policy`) and metadata (`prc.NAME_policy_at`).
    state: &'static str,
    rank: fn(&Evaluated) -> f64,
    kept: Option<Evaluated>,
}

impl Kept {
    fn params_key(&self) -> String {
        format!("prc.{}_policy", self.state)
    }

    fn at_key(&self) -> String {
        format!("prc.{}_policy_at", self.state)
    }

    /// Whether `e` takes the place of the kept one (a finite rank at least as high).
    fn beaten_by(&self, e: &Evaluated) -> bool {
        let r = (self.rank)(e);
        r.is_finite() && self.kept.as_ref().is_none_or(|k| r >= (self.rank)(k))
    }
}

/// Writes a run's policy files: everything but the parameters is fixed at start.
pub struct PolicyFiles {
    run_dir: PathBuf,
    template: PolicyFile,
    kept: [Kept; 2],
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
            kept: [
                Kept {
                    file: BEST,
                    selection: "best",
                    state: "best",
                    rank: |e| e.return_mean,
                    kept: None,
                },
                Kept {
                    file: SELECTED,
                    selection: "selected",
                    state: "selected",
                    rank: |e| e.learned,
                    kept: None,
                },
            ],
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
        if e.learned.is_finite() {
            set("learned_return_mean", e.learned.to_string());
        }
        file.save(path, Existing::Replace)
            .with_context(|| format!("write the policy file {}", path.display()))
    }

    /// Keeps `r`'s policy wherever it ranks at least as high as the kept one.
    pub fn evaluated(&mut self, r: &EvalResult) -> Result<()> {
        let e = Evaluated::of(r);
        for i in 0..self.kept.len() {
            if self.kept[i].beaten_by(&e) {
                let (file, selection) = (self.kept[i].file, self.kept[i].selection);
                self.write(&self.run_dir.join(file), selection, &e)?;
                self.kept[i].kept = Some(e.clone());
            }
        }
        Ok(())
    }

    /// The final policy `params`, with its evaluation `r`.
    pub fn write_final(&self, params: &[f32], r: &EvalRecord) -> Result<()> {
        let e = Evaluated {
            env_steps: r.steps,
            updates: r.updates.unwrap_or_default(),
            score: r.score,
            return_mean: r.return_mean,
            learned: r.learned_return_mean.unwrap_or(f64::NAN),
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

    /// The kept policies, into a checkpoint.
    pub fn save_state(&self, file: &mut TensorFile) {
        for k in &self.kept {
            if let Some(e) = &k.kept {
                file.tensors
                    .push((k.params_key(), vec![e.params.len()], e.params.clone()));
                file.metadata.insert(
                    k.at_key(),
                    format!(
                        "{},{},{},{},{}",
                        e.env_steps, e.updates, e.score, e.return_mean, e.learned
                    ),
                );
            }
        }
    }

    /// The kept policies as of the checkpoint `file` (none in one of an earlier prc, or before any
    /// evaluation), written again: a file left by the part of the run after the checkpoint is
    /// replaced, or removed where the checkpoint had none.
    pub fn restore(&mut self, file: &TensorFile, path: &Path) -> Result<()> {
        for i in 0..self.kept.len() {
            let k = &self.kept[i];
            let kept = match file.tensor(&k.params_key()) {
                Some((_, params)) => {
                    let at: Vec<f64> = numbers(file, path, &k.at_key())?;
                    let [steps, updates, score, return_mean, learned] = at[..] else {
                        anyhow::bail!(
                            "{}: {} has {} numbers, expected 5",
                            path.display(),
                            k.at_key(),
                            at.len()
                        );
                    };
                    Some(Evaluated {
                        env_steps: steps as u64,
                        updates: updates as u64,
                        score,
                        return_mean,
                        learned,
                        params: params.to_vec(),
                    })
                }
                None => None,
            };
            let target = self.run_dir.join(k.file);
            match &kept {
                Some(e) => self.write(&target, k.selection, e)?,
                None => match std::fs::remove_file(&target) {
                    Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
                        return Err(e)
                            .with_context(|| format!("{}: cannot remove", target.display()));
                    }
                    _ => {}
                },
            }
            self.kept[i].kept = kept;
        }
        Ok(())
    }
}
