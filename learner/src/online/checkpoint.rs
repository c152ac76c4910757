//! An online run's checkpoint, `checkpoints/learner.safetensors`: the learner's tensors and metadata
//! (each learner writes and parses its own keys) with the run's counters in the metadata, written
//! atomically; read back by `train --resume`.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use prc_common::nets::file::TensorFile;
use prc_common::output::Existing;

/// The run's counters as a checkpoint records them.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Counters {
    pub env_steps: u64,
    pub updates: u64,
    pub version: u64,
    pub episodes: u64,
    pub lost: u64,
    pub actor_restarts: u64,
}

/// Where the checkpoint of the run in `run_dir` lives.
pub fn path(run_dir: &Path) -> PathBuf {
    run_dir.join("checkpoints").join("learner.safetensors")
}

/// Writes the learner's state `file` with the counters atomically (the previous checkpoint stays valid
/// until the new one is complete).
pub fn save(run_dir: &Path, mut file: TensorFile, c: Counters) -> Result<()> {
    let dir = run_dir.join("checkpoints");
    std::fs::create_dir_all(&dir).with_context(|| format!("{}: cannot create", dir.display()))?;
    let m = &mut file.metadata;
    m.insert("prc.kind".into(), "learner-checkpoint".into());
    m.insert("prc.env_steps".into(), c.env_steps.to_string());
    m.insert("prc.updates".into(), c.updates.to_string());
    m.insert("prc.policy_version".into(), c.version.to_string());
    m.insert("prc.train_episodes".into(), c.episodes.to_string());
    m.insert("prc.transitions_lost".into(), c.lost.to_string());
    m.insert("prc.actor_restarts".into(), c.actor_restarts.to_string());
    file.save(&path(run_dir), Existing::Replace)?;
    Ok(())
}

/// A checkpoint read back: the learner's tensors and the run's counters.
pub struct ResumePoint {
    pub path: PathBuf,
    pub counters: Counters,
    /// The learner's tensors and metadata.
    pub tensors: TensorFile,
}

/// Reads the checkpoint of the run in `run_dir`; a missing, corrupt or foreign file is an error naming it.
pub fn load(run_dir: &Path) -> Result<ResumePoint> {
    let path = path(run_dir);
    if !path.is_file() {
        bail!(
            "{}: no checkpoint to resume from (the run stopped before its first checkpoint?)",
            path.display()
        );
    }
    let tensors = TensorFile::load(&path)?;
    if tensors.metadata.get("prc.kind").map(String::as_str) != Some("learner-checkpoint") {
        bail!("{}: not a learner checkpoint", path.display());
    }
    let num = |key: &str| -> Result<u64> {
        tensors
            .require(&path, key)?
            .parse()
            .with_context(|| format!("{}: metadata {key} is not a number", path.display()))
    };
    let counters = Counters {
        env_steps: num("prc.env_steps")?,
        updates: num("prc.updates")?,
        version: num("prc.policy_version")?,
        episodes: num("prc.train_episodes")?,
        lost: num("prc.transitions_lost")?,
        // Absent from checkpoints of an earlier prc.
        actor_restarts: tensors
            .metadata
            .get("prc.actor_restarts")
            .map_or(Ok(0), |v| v.parse())
            .with_context(|| format!("{}: metadata prc.actor_restarts", path.display()))?,
    };
    Ok(ResumePoint {
        counters,
        tensors,
        path,
    })
}
