//! Preference files as the commands read them: parsed, checked on their own, and checked against the
//! dataset they are used with.

use anyhow::{Context, Result};
use prc_common::data::prefs::PreferenceSet;

/// Reads a preference file.
pub fn read(path: &std::path::Path) -> Result<PreferenceSet> {
    let text = prc_common::input::read_to_string(path)?;
    let set: PreferenceSet = serde_json::from_str(&text)
        .with_context(|| format!("{}: not a prc preference file", path.display()))?;
    set.validate()
        .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    Ok(set)
}

/// Reads a preference file and checks it against the dataset it is used with: built from it (content
/// hash), every clip inside one of its episodes.
pub fn read_for(
    path: &std::path::Path,
    data: &prc_common::data::D4rlDataset,
) -> Result<PreferenceSet> {
    let set = read(path)?;
    if set.dataset_len != data.len || set.dataset_hash != data.content_hash() {
        anyhow::bail!(
            "{}: built from another dataset (hash {}, {} transitions; this one {}, {})",
            path.display(),
            set.dataset_hash,
            set.dataset_len,
            data.content_hash(),
            data.len
        );
    }
    set.validate_episodes(&data.terminals, &data.timeouts)
        .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    Ok(set)
}

/// What [`build_file`] wrote.
pub struct Built {
    pub pairs: usize,
    /// Share of pairs whose first clip is preferred.
    pub first_preferred: f64,
    pub transitions: usize,
}

/// Builds the preference set of `dataset` (`pairs` random pairs, or non-overlapping clips when None,
/// of `clip_len` steps) and writes it to `out` atomically. With `env` (the pipeline's and the sweep's stage), a dataset
/// recorded in another env is refused before anything is written.
#[allow(clippy::too_many_arguments)]
pub fn build_file(
    dataset: &std::path::Path,
    out: &std::path::Path,
    pairs: Option<usize>,
    scale: prc_common::data::prefs::RewardScale,
    clip_len: usize,
    seed: u64,
    existing: prc_common::output::Existing,
    env: Option<prc_common::env::EnvId>,
) -> Result<Built> {
    use prc_common::data::prefs::{Label, PairMode, build, max_pairs};
    if clip_len < 2 {
        anyhow::bail!("--clip-len {clip_len}: expected clips of 2 steps or more");
    }
    prc_common::output::check_file(out, existing, &[dataset])?;
    let data = prc_common::data::read_any(dataset)?;
    // Step 1 refuses such a dataset; refusing it here keeps a useless preference file from being made.
    data.check_action_range(dataset)?;
    if env.is_some() {
        crate::datasets::io::dataset_env(env, &data, dataset)?;
    }
    let mode = match pairs {
        Some(0) => anyhow::bail!("--pairs 0: expected a positive number of pairs"),
        Some(n) => {
            let max = max_pairs(&data.terminals, &data.timeouts, clip_len);
            if n > max {
                anyhow::bail!(
                    "--pairs {n}: {} ({} transitions) holds at most {max} (100 per transition, and no more than its distinct pairs of {clip_len}-step clips)",
                    dataset.display(),
                    data.len
                );
            }
            PairMode::Count(n)
        }
        None => PairMode::NonOverlapping,
    };
    let set = build(
        &data.rewards,
        &data.terminals,
        &data.timeouts,
        &data.content_hash(),
        mode,
        scale,
        clip_len,
        seed,
    );
    if set.pairs.is_empty() {
        anyhow::bail!(
            "{}: no episode of {clip_len} or more steps, so no clip pairs",
            dataset.display()
        );
    }
    let ones = set.labels.iter().filter(|&&y| y == Label::First).count();
    crate::run::report::write_json_atomic(out, &set, existing)?;
    Ok(Built {
        pairs: set.pairs.len(),
        first_preferred: ones as f64 / set.pairs.len() as f64,
        transitions: data.len,
    })
}
