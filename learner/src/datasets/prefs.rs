//! Preference files as the commands read them: parsed, checked on their own, and checked against the
//! dataset they are used with.

use anyhow::{Context, Result};
use prc_common::data::prefs::PreferenceSet;

/// Reads a preference file.
pub fn read(path: &std::path::Path) -> Result<PreferenceSet> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("{}: cannot read", path.display()))?;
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
