//! What a directory of outputs holds, with what two runs of one command may write differently left out:
//! the content hash (SHA-256) of every output file under it, so that two runs, on one machine or on two,
//! can be compared by a short file (`prc-learner repro record|check`, `results/repro/`).
//!
//! Left out: files written on the clock or named by process ids (checkpoints, metrics lines and
//! TensorBoard's event files, logs, locks, the actors' progress files), videos (drawn by the machine's
//! OpenGL) and, inside JSON, wall times and rates (keys naming seconds or a rate), the command line,
//! the jobs run at once, actor incarnations (numbered by pid; a killed and resumed run has others) and where the result was made (CPU,
//! instruction set, revision: provenance, not results). The directory's own path reads as `<OUT>`
//! wherever a text file names it.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

/// The content hashes of a directory's outputs, by path relative to it ('/'-separated).
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    pub files: BTreeMap<String, String>,
}

#[derive(Debug, thiserror::Error)]
pub enum ReproError {
    #[error("{path}: {reason}")]
    Read { path: PathBuf, reason: String },
}

/// One way two manifests disagree.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Difference {
    Missing(String),
    Extra(String),
    Differs(String),
}

impl std::fmt::Display for Difference {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Difference::Missing(p) => write!(f, "{p}: expected, not written"),
            Difference::Extra(p) => write!(f, "{p}: written, not expected"),
            Difference::Differs(p) => write!(f, "{p}: other content"),
        }
    }
}

/// Whether a path (relative to the directory) is written on the clock or named by a process id.
pub fn is_clocked(rel: &Path) -> bool {
    rel.components().any(|c| {
        let c = c.as_os_str().to_string_lossy();
        [
            "logs",
            "actors",
            "checkpoints",
            "checkpoint.safetensors",
            "metrics.jsonl",
        ]
        .contains(&c.as_ref())
            || c.ends_with(".lock")
            // A stage's record (run::stage in prc-learner): provenance and the hashes of the bytes
            // as written, wall times included.
            || c.ends_with(".prc-stage.json")
            || c.starts_with(".lock")
            // TensorBoard's event files: wall times in every record, and in the name.
            || c.starts_with("events.out.tfevents.")
            // Videos: drawn by the machine's OpenGL (Mesa's rasteriser differs by instruction set).
            || c.ends_with(".mp4")
            || c.ends_with(".gif")
    })
}

/// Whether a JSON key holds what two runs of one command may write differently.
fn is_clocked_key(key: &str) -> bool {
    key.contains("seconds")
        || key.contains("per_second")
        || [
            "command",
            "jobs",
            "incarnation",
            // Which actor processes made the rows, and how many each: a kill and resume makes others.
            "actor_incarnations",
            "cpu",
            "isa",
            "revision",
            "revisions",
        ]
        .contains(&key)
}

fn strip(v: &mut serde_json::Value) {
    match v {
        serde_json::Value::Object(m) => {
            m.retain(|k, _| !is_clocked_key(k));
            m.values_mut().for_each(strip);
        }
        serde_json::Value::Array(a) => a.iter_mut().for_each(strip),
        _ => {}
    }
}

/// A file's bytes as they are compared: `root` read as `<OUT>` in text, and a JSON document without
/// its clocked keys, written again with sorted keys.
pub fn canonical(bytes: Vec<u8>, root: &Path) -> Vec<u8> {
    let text = match String::from_utf8(bytes) {
        Ok(text) => text,
        Err(e) => return e.into_bytes(),
    };
    let text = match root.to_str() {
        Some(r) if !r.is_empty() => text.replace(r, "<OUT>"),
        _ => text,
    };
    match serde_json::from_str::<serde_json::Value>(&text) {
        Ok(mut v) if v.is_object() || v.is_array() => {
            strip(&mut v);
            serde_json::to_vec(&v).expect("a JSON value serialises")
        }
        _ => text.into_bytes(),
    }
}

/// The output files under `root` (regular files, hidden ones included, clocked ones left out), by
/// relative path, sorted.
pub fn output_files(root: &Path) -> Result<Vec<String>, ReproError> {
    let err = |path: &Path, e: std::io::Error| ReproError::Read {
        path: path.to_path_buf(),
        reason: e.to_string(),
    };
    let mut out = vec![];
    let mut stack = vec![root.to_path_buf()];
    while let Some(dir) = stack.pop() {
        for entry in std::fs::read_dir(&dir).map_err(|e| err(&dir, e))? {
            let entry = entry.map_err(|e| err(&dir, e))?;
            let path = entry.path();
            let kind = entry.file_type().map_err(|e| err(&path, e))?;
            let rel = path
                .strip_prefix(root)
                .expect("under the root")
                .to_path_buf();
            if is_clocked(&rel) {
                continue;
            }
            if kind.is_dir() {
                stack.push(path);
            } else if kind.is_file() {
                let parts: Vec<String> = rel
                    .components()
                    .map(|c| c.as_os_str().to_string_lossy().into_owned())
                    .collect();
                out.push(parts.join("/"));
            }
        }
    }
    out.sort();
    Ok(out)
}

/// The SHA-256 of a file's bytes as they are (hex), read in blocks (a dataset may be large).
pub fn file_hash(path: &Path) -> Result<String, ReproError> {
    use std::io::Read;
    let err = |e: std::io::Error| ReproError::Read {
        path: path.to_path_buf(),
        reason: e.to_string(),
    };
    let mut file = std::fs::File::open(path).map_err(err)?;
    let mut hasher = Sha256::new();
    let mut block = vec![0u8; 1 << 20];
    loop {
        let n = file.read(&mut block).map_err(err)?;
        if n == 0 {
            break;
        }
        hasher.update(&block[..n]);
    }
    Ok(hasher
        .finalize()
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect())
}

/// The manifest of `root`'s outputs.
pub fn manifest(root: &Path) -> Result<Manifest, ReproError> {
    if !root.is_dir() {
        return Err(ReproError::Read {
            path: root.to_path_buf(),
            reason: "not a directory".into(),
        });
    }
    let mut files = BTreeMap::new();
    for rel in output_files(root)? {
        let path = root.join(&rel);
        let bytes = crate::input::read(&path).map_err(|e| ReproError::Read {
            path: path.clone(),
            reason: e.reason(),
        })?;
        let hash = Sha256::digest(canonical(bytes, root));
        let hex: String = hash.iter().map(|b| format!("{b:02x}")).collect();
        files.insert(rel, hex);
    }
    Ok(Manifest { files })
}

/// Where `got` disagrees with `want`, in path order.
pub fn compare(want: &Manifest, got: &Manifest) -> Vec<Difference> {
    let mut out = vec![];
    for (path, hash) in &want.files {
        match got.files.get(path) {
            None => out.push(Difference::Missing(path.clone())),
            Some(h) if h != hash => out.push(Difference::Differs(path.clone())),
            Some(_) => {}
        }
    }
    for path in got.files.keys() {
        if !want.files.contains_key(path) {
            out.push(Difference::Extra(path.clone()));
        }
    }
    out.sort_by(|a, b| key(a).cmp(key(b)));
    out
}

fn key(d: &Difference) -> &str {
    match d {
        Difference::Missing(p) | Difference::Extra(p) | Difference::Differs(p) => p,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clocked_content_and_the_directory_path_do_not_count_and_everything_else_does() {
        let root = Path::new("/tmp/run-a");
        let a = br#"{"best":1.5,"wall_seconds":3.0,"dir":"/tmp/run-a/x","rows":[{"incarnation":7,"v":1}]}"#;
        let b = br#"{"rows":[{"v":1,"incarnation":9}],"dir":"/tmp/run-b/x","best":1.5,"wall_seconds":4.0}"#;
        assert_eq!(
            canonical(a.to_vec(), root),
            canonical(b.to_vec(), Path::new("/tmp/run-b"))
        );
        let c = br#"{"best":1.25,"wall_seconds":3.0,"dir":"/tmp/run-a/x","rows":[]}"#;
        assert_ne!(canonical(a.to_vec(), root), canonical(c.to_vec(), root));
        // Not JSON: bytes as they are, the path replaced in text.
        assert_eq!(
            canonical(b"steps,0\n/tmp/run-a/y\n".to_vec(), root),
            b"steps,0\n<OUT>/y\n"
        );
        assert_eq!(canonical(vec![0xff, 0x00], root), vec![0xff, 0x00]);
        assert!(is_clocked(Path::new("prc/checkpoints/learner.safetensors")));
        assert!(is_clocked(Path::new("prc/actors/actor-0-17.progress")));
        assert!(!is_clocked(Path::new("prc/eval.csv")));
    }

    #[test]
    fn a_manifest_names_every_output_and_a_comparison_every_difference() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path();
        std::fs::create_dir_all(root.join("a/logs")).unwrap();
        std::fs::write(root.join("a/eval.csv"), "1,2\n").unwrap();
        std::fs::write(root.join("a/logs/actor-0.log"), "noise").unwrap();
        std::fs::write(root.join("b.json"), r#"{"x":1,"cpu":"Intel"}"#).unwrap();
        let m = manifest(root).unwrap();
        assert_eq!(m.files.keys().collect::<Vec<_>>(), ["a/eval.csv", "b.json"]);
        // The CPU is provenance: another machine's name changes nothing.
        std::fs::write(root.join("b.json"), r#"{"cpu":"AMD","x":1}"#).unwrap();
        assert_eq!(manifest(root).unwrap(), m);
        std::fs::write(root.join("b.json"), r#"{"x":2}"#).unwrap();
        std::fs::write(root.join("c.txt"), "new").unwrap();
        std::fs::remove_file(root.join("a/eval.csv")).unwrap();
        let got = manifest(root).unwrap();
        assert_eq!(
            compare(&m, &got),
            [
                Difference::Missing("a/eval.csv".into()),
                Difference::Differs("b.json".into()),
                Difference::Extra("c.txt".into()),
            ]
        );
        assert!(compare(&got, &got).is_empty());
        let err = manifest(&root.join("nope")).unwrap_err().to_string();
        assert!(
            err.contains("nope") && err.contains("not a directory"),
            "{err}"
        );
    }
}
