//! `prefs import`: preference labels made elsewhere, turned into a preference file of the dataset they
//! label (docs/preference-files.md).
//!
//! - **Uni-RLHF** (its crowd-sourced label sets for D4RL, and their scripted twins): a directory with
//!   three pickled numpy arrays, `human_label_…pkl` (or `fake_label_…pkl`), `indices_1_…pkl` and
//!   `indices_2_…pkl`, the suffix `…_num_<N>_len_<L>_<id>` shared. Labels are 0 (segment 1 preferred),
//!   1 (segment 2) or −1 (equal), or the scripted rows [1, 0] / [0, 1] / [½, ½]. The indices are segment
//!   starts in the rows of `d4rl.qlearning_dataset(env)`, which drops every timeout row and the last
//!   row; they are mapped back to the dataset's own rows here.
//! - **Mini-Uni-RLHF**'s CSV export: a row per query, `video_info` a Python dict with
//!   `start_indices_1`, `end_indices_1`, `start_indices_2`, `end_indices_2` (the same numbering), `label`
//!   the chosen option ("Left", "Right", "Equal"), `annotated` 1 for answered queries.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use prc_common::data::D4rlDataset;
use prc_common::data::pickle;
use prc_common::data::prefs::{EpisodeEnds, FORMAT_VERSION, Label, PreferenceSet};

/// Where labels come from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Format {
    /// A Uni-RLHF label directory (three pickles).
    UniRlhf,
    /// A Mini-Uni-RLHF CSV export.
    MiniUniRlhf,
}

/// An imported set and what did not fit.
pub struct Imported {
    pub set: PreferenceSet,
    /// Pairs left out: a segment that crosses an episode end of the dataset.
    pub dropped: usize,
}

/// The dataset's rows in `d4rl.qlearning_dataset`'s numbering: every row but the timeouts and the last.
fn qlearning_rows(data: &D4rlDataset) -> Vec<u32> {
    (0..data.len.saturating_sub(1))
        .filter(|&i| !data.timeouts[i])
        .map(|i| i as u32)
        .collect()
}

/// Labelled pairs of qlearning-numbered segments (start, start, length, label) as a preference set of
/// `data`: each segment mapped to the dataset's own rows; a pair whose segment crosses an episode end
/// there is dropped; an index past the dataset's rows refuses the whole file (other data's labels).
fn to_set(
    data: &D4rlDataset,
    queries: &[(i64, i64, usize, Label)],
    source: String,
    what: &dyn Fn(usize) -> String,
) -> Result<Imported> {
    let rows = qlearning_rows(data);
    let ends = EpisodeEnds::new(&data.terminals, &data.timeouts);
    let (mut pairs, mut labels, mut lens, mut dropped) = (vec![], vec![], vec![], 0);
    for (k, &(q1, q2, len, label)) in queries.iter().enumerate() {
        if len < 2 {
            bail!("{}: segments of {len} steps; expected 2 or more", what(k));
        }
        let mut raw = [0u32; 2];
        for (j, q) in [q1, q2].into_iter().enumerate() {
            if q < 0 || q as usize + len > rows.len() {
                bail!(
                    "{}: segment {} starts at {q} and runs {len} steps, past the {} rows that d4rl.qlearning_dataset makes of {} transitions: these labels are of another dataset",
                    what(k),
                    j + 1,
                    rows.len(),
                    data.len
                );
            }
            let (first, last) = (rows[q as usize], rows[q as usize + len - 1]);
            // Contiguous in the dataset, and inside one of its episodes.
            raw[j] = if last - first == len as u32 - 1 && ends.holds(first as usize, len) {
                first
            } else {
                u32::MAX
            };
        }
        if raw.contains(&u32::MAX) {
            dropped += 1;
            continue;
        }
        pairs.push((raw[0], raw[1]));
        labels.push(label);
        lens.push(len as u32);
    }
    if pairs.is_empty() {
        bail!(
            "{source}: none of its {} pairs lies inside episodes of the dataset",
            queries.len()
        );
    }
    let clip_len = lens[0] as usize;
    let clip_lens = lens.iter().any(|&l| l as usize != clip_len).then_some(lens);
    let set = PreferenceSet {
        format_version: FORMAT_VERSION,
        dataset_hash: data.content_hash(),
        dataset_len: data.len,
        clip_len,
        clip_lens,
        pairs,
        labels,
        probabilities: None,
        annotators: None,
        labelled_at: None,
        source: Some(source),
        mode: None,
        scale: None,
        seed: None,
    };
    set.validate()
        .map_err(|e| anyhow::anyhow!("the imported set: {e}"))?;
    set.validate_episodes(&data.terminals, &data.timeouts)
        .map_err(|e| anyhow::anyhow!("the imported set: {e}"))?;
    Ok(Imported { set, dropped })
}

/// The three files of a Uni-RLHF label set in `dir` (or the directory of one of them).
fn uni_rlhf_files(path: &Path) -> Result<[PathBuf; 3]> {
    let dir = if path.is_dir() {
        path
    } else {
        path.parent().unwrap_or(Path::new("."))
    };
    let mut found: [Vec<PathBuf>; 3] = Default::default();
    let entries = std::fs::read_dir(dir).with_context(|| format!("--from {}", dir.display()))?;
    for e in entries {
        let p = e?.path();
        let name = p
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        if !name.ends_with(".pkl") {
            continue;
        }
        if let Some(slot) = role(&name) {
            found[slot].push(p);
        }
    }
    let names = [
        "human_label_… (or fake_label_…)",
        "indices_1_…",
        "indices_2_…",
    ];
    for (slot, files) in found.iter_mut().enumerate() {
        files.sort();
        match files.len() {
            1 => {}
            0 => bail!(
                "--from {}: no {}.pkl: expected a Uni-RLHF label directory (human_label_, indices_1_ and indices_2_ pickles)",
                dir.display(),
                names[slot]
            ),
            _ => bail!(
                "--from {}: {} files {}.pkl ({}); give a directory with one label set",
                dir.display(),
                files.len(),
                names[slot],
                files
                    .iter()
                    .map(|f| f.display().to_string())
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        }
    }
    let [l, i1, i2] = found.map(|mut v| v.remove(0));
    // The three share their suffix (…_num_N_len_L_<id>.pkl).
    let suffix = |p: &Path, prefix_end: usize| {
        p.file_name().unwrap().to_string_lossy()[prefix_end..].to_string()
    };
    let label_prefix = if l
        .file_name()
        .unwrap()
        .to_string_lossy()
        .starts_with("human_label_")
    {
        "human_label_".len()
    } else {
        "fake_label_".len()
    };
    let s = suffix(&l, label_prefix);
    if suffix(&i1, "indices_1_".len()) != s || suffix(&i2, "indices_2_".len()) != s {
        bail!(
            "--from {}: {}, {} and {} are not one label set (their names' suffixes differ)",
            dir.display(),
            l.display(),
            i1.display(),
            i2.display()
        );
    }
    Ok([l, i1, i2])
}

/// A Uni-RLHF file's role by its name: 0 the labels, 1 and 2 the segment starts.
fn role(name: &str) -> Option<usize> {
    let prefixes = [
        ["human_label_", "fake_label_"],
        ["indices_1_", "indices_1_"],
        ["indices_2_", "indices_2_"],
    ];
    prefixes
        .iter()
        .position(|p| p.iter().any(|p| name.starts_with(p)))
}

/// `len_<L>` of a Uni-RLHF file name.
fn len_in_name(p: &Path) -> Option<usize> {
    let name = p.file_name()?.to_string_lossy().into_owned();
    let at = name.find("_len_")? + 5;
    name[at..].split('_').next()?.parse().ok()
}

fn read_pickle(p: &Path) -> Result<pickle::Pickled> {
    let bytes = prc_common::input::read(p)?;
    pickle::read(&bytes).with_context(|| format!("{}: not a pickled numpy array", p.display()))
}

/// Reads a Uni-RLHF label set at `path` as a preference set of `data`; `len_query` when the file names
/// do not say the segments' length (or to check it).
pub fn uni_rlhf(path: &Path, data: &D4rlDataset, len_query: Option<usize>) -> Result<Imported> {
    let [label_file, i1_file, i2_file] = uni_rlhf_files(path)?;
    let len = match (len_in_name(&label_file), len_query) {
        (Some(a), Some(b)) if a != b => bail!(
            "--len-query {b}: {} says its segments are {a} steps",
            label_file.display()
        ),
        (Some(l), _) | (None, Some(l)) => l,
        (None, None) => 200, // Uni-RLHF's default len_query for MuJoCo
    };
    let labels = read_pickle(&label_file)?;
    let (i1, i2) = (read_pickle(&i1_file)?, read_pickle(&i2_file)?);
    let index = |p: &pickle::Pickled, f: &Path| -> Result<Vec<i64>> {
        let v = p.to_f64().with_context(|| f.display().to_string())?;
        if p.shape().len() != 1 || v.iter().any(|x| x.fract() != 0.0) {
            bail!(
                "{}: expected a 1-D array of segment starts, got shape {:?}",
                f.display(),
                p.shape()
            );
        }
        Ok(v.into_iter().map(|x| x as i64).collect())
    };
    let (s1, s2) = (index(&i1, &i1_file)?, index(&i2, &i2_file)?);
    let values = labels
        .to_f64()
        .with_context(|| label_file.display().to_string())?;
    let shape = labels.shape();
    let label_of = |k: usize| -> Result<Label> {
        let bad = |v: String| {
            anyhow::anyhow!(
                "{}: label {v} of query {k}: expected 0 (segment 1 preferred), 1 (segment 2) or -1 (equal)",
                label_file.display()
            )
        };
        match shape.as_slice() {
            [_] => match values[k] {
                0.0 => Ok(Label::First),
                1.0 => Ok(Label::Second),
                -1.0 => Ok(Label::Equal),
                v => Err(bad(v.to_string())),
            },
            // The scripted teacher's rows: [1, 0], [0, 1] or [½, ½].
            [_, 2] => match (values[2 * k], values[2 * k + 1]) {
                (1.0, 0.0) => Ok(Label::First),
                (0.0, 1.0) => Ok(Label::Second),
                (0.5, 0.5) => Ok(Label::Equal),
                (a, b) => Err(bad(format!("[{a}, {b}]"))),
            },
            s => bail!(
                "{}: labels of shape {s:?}: expected (N,) or (N, 2)",
                label_file.display()
            ),
        }
    };
    let n = shape[0];
    if s1.len() != n || s2.len() != n {
        bail!(
            "{} labels, {} and {} segment starts: expected one of each per query",
            n,
            s1.len(),
            s2.len()
        );
    }
    let queries: Vec<(i64, i64, usize, Label)> = (0..n)
        .map(|k| Ok((s1[k], s2[k], len, label_of(k)?)))
        .collect::<Result<_>>()?;
    let source = format!(
        "uni-rlhf {}",
        label_file.file_name().unwrap().to_string_lossy()
    );
    to_set(data, &queries, source, &|k| {
        format!("query {k} of {}", i1_file.display())
    })
}

/// The integer after `'key':` in a Python dict's text.
fn dict_int(text: &str, key: &str) -> Option<i64> {
    let at = text
        .find(&format!("'{key}'"))
        .or_else(|| text.find(&format!("\"{key}\"")))?;
    let rest = &text[at + key.len() + 2..];
    let rest = rest.trim_start().strip_prefix(':')?.trim_start();
    let end = rest
        .find(|c: char| !(c.is_ascii_digit() || c == '-'))
        .unwrap_or(rest.len());
    rest[..end].parse().ok()
}

/// Reads a Mini-Uni-RLHF CSV export at `path` as a preference set of `data`: its answered queries.
pub fn mini_uni_rlhf(path: &Path, data: &D4rlDataset) -> Result<Imported> {
    let mut reader =
        csv::Reader::from_path(path).with_context(|| format!("--from {}", path.display()))?;
    let header = reader.headers()?.clone();
    let column = |name: &str| {
        header.iter().position(|h| h == name).ok_or_else(|| {
            anyhow::anyhow!(
                "--from {}: no column {name:?}: expected Mini-Uni-RLHF's export (video_info, label, annotated)",
                path.display()
            )
        })
    };
    let (info, label, annotated) = (
        column("video_info")?,
        column("label")?,
        column("annotated")?,
    );
    let mut queries = vec![];
    for (line, record) in reader.records().enumerate() {
        let record = record.with_context(|| format!("{}: row {}", path.display(), line + 2))?;
        let row = line + 2;
        if record.get(annotated).map(str::trim) != Some("1") {
            continue;
        }
        let text = record.get(info).unwrap_or_default();
        let field = |key: &str| {
            dict_int(text, key).ok_or_else(|| {
                anyhow::anyhow!("{}: row {row}: video_info has no {key}", path.display())
            })
        };
        let (a, a_end, b, b_end) = (
            field("start_indices_1")?,
            field("end_indices_1")?,
            field("start_indices_2")?,
            field("end_indices_2")?,
        );
        if a_end - a != b_end - b || a_end <= a {
            bail!(
                "{}: row {row}: segments of {} and {} steps; expected two of one positive length",
                path.display(),
                a_end - a,
                b_end - b
            );
        }
        // Several questions are joined by commas; the first is the preference.
        let choice = record
            .get(label)
            .unwrap_or_default()
            .split(',')
            .next()
            .unwrap_or("")
            .trim();
        let l = match choice {
            "Left" => Label::First,
            "Right" => Label::Second,
            "Equal" => Label::Equal,
            other => bail!(
                "{}: row {row}: label {other:?}: expected Left, Right or Equal",
                path.display()
            ),
        };
        queries.push((a, b, (a_end - a) as usize, l));
    }
    if queries.is_empty() {
        bail!(
            "--from {}: no answered query (annotated = 1)",
            path.display()
        );
    }
    let source = format!(
        "mini-uni-rlhf {}",
        path.file_name().unwrap_or_default().to_string_lossy()
    );
    to_set(data, &queries, source, &|k| {
        format!("answered query {k} of {}", path.display())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Episodes of 5 rows ending in a timeout, then 4 ending in a terminal, then 6 ending in a timeout:
    /// qlearning drops rows 4 and 14 (timeouts; 14 is also the last).
    fn data() -> D4rlDataset {
        let n = 15;
        let mut d = D4rlDataset {
            len: n,
            obs_dim: 1,
            act_dim: 1,
            observations: (0..n).map(|i| i as f64).collect(),
            actions: vec![0.0; n],
            rewards: (0..n).map(|i| i as f64).collect(),
            terminals: vec![false; n],
            timeouts: vec![false; n],
            ..Default::default()
        };
        d.timeouts[4] = true;
        d.terminals[8] = true;
        d.timeouts[14] = true;
        d
    }

    #[test]
    fn qlearning_indices_map_back_to_the_datasets_rows() {
        let d = data();
        assert_eq!(
            qlearning_rows(&d),
            vec![0, 1, 2, 3, 5, 6, 7, 8, 9, 10, 11, 12, 13]
        );
        // q 4 is raw row 5 (episode 2), q 8 raw row 9 (episode 3); 3 steps each.
        let q = [(4, 8, 3, Label::Second), (0, 9, 3, Label::Equal)];
        let got = to_set(&d, &q, "t".into(), &|k| format!("q{k}")).unwrap();
        assert_eq!(got.set.pairs, vec![(5, 9), (0, 10)]);
        assert_eq!(got.set.labels, vec![Label::Second, Label::Equal]);
        assert_eq!(
            (got.dropped, got.set.clip_len, got.set.clip_lens.clone()),
            (0, 3, None)
        );
        // q 2..5 is raw 2, 3, 5: it jumps the dropped timeout row, so the pair is left out; q 6..9
        // (raw 7, 8, 9) crosses the terminal at 8.
        let q = [
            (2, 0, 3, Label::First),
            (6, 0, 3, Label::First),
            (0, 4, 2, Label::First),
        ];
        let got = to_set(&d, &q, "t".into(), &|k| format!("q{k}")).unwrap();
        assert_eq!((got.dropped, got.set.pairs.clone()), (2, vec![(0, 5)]));
        // Past the 13 qlearning rows: another dataset's labels.
        let e = to_set(&d, &[(11, 0, 3, Label::First)], "t".into(), &|k| {
            format!("q{k}")
        })
        .err()
        .unwrap()
        .to_string();
        assert!(
            e.contains("q0") && e.contains("past the 13 rows") && e.contains("another dataset"),
            "{e}"
        );
    }

    #[test]
    fn a_python_dict_yields_its_integers() {
        let t = "{'start_indices_1': 79122, 'end_indices_1': 79132, 'start_indices_2': 71118, 'query_id': 'ab'}";
        assert_eq!(dict_int(t, "start_indices_1"), Some(79122));
        assert_eq!(dict_int(t, "start_indices_2"), Some(71118));
        assert_eq!(dict_int(t, "end_indices_2"), None);
    }
}
