//! What the online and offline runs' checkpoints share: learner state copied to and from a safetensors
//! file by name and shape, comma-separated numbers in its metadata, and the per-update RNG seed that makes
//! a resumed run draw exactly what the uninterrupted one would have.

use std::path::Path;

use anyhow::{Context, Result};
use prc_common::nets::file::TensorFile;

use crate::algo::sac::StateSlot;

/// How often a run checkpoints by the clock, online and offline: at most a minute of work at risk.
pub const DEFAULT_CHECKPOINT_SECONDS: u64 = 60;

/// The generator seed of update `updates`: every update reseeds, so the generator's state is a function
/// of (seed, update count) and a resumed run draws exactly what the uninterrupted one would have.
pub fn update_seed(seed: u64, updates: u64) -> u64 {
    // splitmix64 of the pair: neighbouring updates get unrelated streams.
    let mut z = seed ^ updates.wrapping_mul(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// A learner's state slots copied into a [`TensorFile`].
pub fn slots_file(slots: Vec<StateSlot<'_>>) -> TensorFile {
    let mut file = TensorFile::default();
    for (name, shape, values) in slots {
        file.tensors.push((name, shape, values.to_vec()));
    }
    file
}

/// Copies `file`'s tensors (read from `path`) into `targets`: every name and shape must match. Tensors
/// named `prc.*` are the run's own (its best policy so far), not the learner's.
pub fn fill_slots(targets: Vec<StateSlot<'_>>, file: &TensorFile, path: &Path) -> Result<()> {
    let bad = |why: String| anyhow::anyhow!("{}: {why}", path.display());
    let learners = file
        .tensors
        .iter()
        .filter(|(name, _, _)| !name.starts_with("prc."))
        .count();
    if targets.len() != learners {
        return Err(bad(format!(
            "holds {learners} tensors, this run's learner has {} (another algorithm or network size?)",
            targets.len()
        )));
    }
    for (name, want, slot) in targets {
        let (shape, values) = file
            .tensor(&name)
            .ok_or_else(|| bad(format!("tensor '{name}' is missing")))?;
        if shape != want.as_slice() {
            return Err(bad(format!(
                "tensor '{name}' has shape {shape:?}, this run's learner expects {want:?}"
            )));
        }
        slot.copy_from_slice(values);
    }
    Ok(())
}

/// The metadata `key` of `file` (read from `path`) as comma-separated numbers.
pub fn numbers<T: std::str::FromStr>(file: &TensorFile, path: &Path, key: &str) -> Result<Vec<T>> {
    let text = file.require(path, key)?;
    text.split(',')
        .map(|x| x.parse::<T>().ok())
        .collect::<Option<Vec<T>>>()
        .with_context(|| {
            format!(
                "{}: metadata {key} is not a list of numbers: {text}",
                path.display()
            )
        })
}
