//! A stage's record: what a finished stage of the pipeline or a sweep was made from and what it made,
//! so that it is reused by content, not by name.
//!
//! A stage's identity is its configuration (every setting that changes its outputs, without paths) and
//! the content hashes of its inputs, by role. When it finishes, its record is written beside its
//! outputs: the identity and the SHA-256 of every output file. A stage is then
//! - **finished** when its record has this identity and every output is there with its recorded hash;
//! - **to be made again** (saying why) when an output is missing or other than recorded (damaged by
//!   hand, a disk fault), or when an input changed (an earlier stage was made again with other bytes);
//! - **refused** when it was made with another configuration: those are another run's results, and
//!   they are not written over.
//!
//! A stage with outputs but no record was made by a prc from before records, or stopped before its
//! record was written; each caller says which (by the file that used to mean "finished").
//!
//! Every online and offline run writes its record when it finishes (a `train` or `offline` command
//! too), so a run directory says what made it: the full configuration, its inputs' and outputs'
//! hashes, and the revision, CPU, instruction set and command line.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use anyhow::{Context, Result, bail};
use prc_common::output::Existing;
use serde::{Deserialize, Serialize};

/// The record's name inside a directory stage; a file stage's is `.NAME.prc-stage.json` beside it.
pub const RECORD: &str = ".prc-stage.json";

const FORMAT_VERSION: u32 = 1;

/// What a stage was made from.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Identity {
    pub stage: String,
    /// Every setting that changes the outputs; a difference here means another run's results.
    pub config: serde_json::Value,
    /// The inputs made by earlier stages, by role, as SHA-256 of their bytes.
    pub inputs: BTreeMap<String, String>,
}

impl Identity {
    pub fn new(stage: &str, config: serde_json::Value) -> Identity {
        Identity {
            stage: stage.to_string(),
            config,
            inputs: BTreeMap::new(),
        }
    }

    /// Adds an input by the hash of its bytes.
    pub fn input(mut self, role: &str, file: &Path) -> Result<Identity> {
        self.inputs.insert(role.to_string(), hash_of(file)?);
        Ok(self)
    }
}

/// The SHA-256 of a file, computed once per file and process while its size and modification time
/// stay (a sweep asks for its datasets' hashes for every job).
pub fn hash_of(file: &Path) -> Result<String> {
    type Key = (PathBuf, u64, Option<std::time::SystemTime>);
    static SEEN: Mutex<Option<BTreeMap<Key, String>>> = Mutex::new(None);
    let meta = std::fs::metadata(file)
        .with_context(|| format!("{}: an input of the stage, not readable", file.display()))?;
    let key = (
        std::fs::canonicalize(file).unwrap_or_else(|_| file.to_path_buf()),
        meta.len(),
        meta.modified().ok(),
    );
    if let Some(h) = SEEN.lock().unwrap().get_or_insert_default().get(&key) {
        return Ok(h.clone());
    }
    let h = prc_common::repro::file_hash(file)?;
    SEEN.lock()
        .unwrap()
        .get_or_insert_default()
        .insert(key, h.clone());
    Ok(h)
}

/// Where a stage's outputs are.
#[derive(Clone, Debug)]
pub enum Outputs {
    /// Every file under the directory but the clocked ones (`prc_common::repro::is_clocked`:
    /// checkpoints, logs, locks, metrics, videos) and the record.
    Dir(PathBuf),
    /// One file.
    File(PathBuf),
}

/// The record file.
#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Record {
    format_version: u32,
    identity: Identity,
    /// Output files by path relative to the stage's directory (a file stage: its name).
    outputs: BTreeMap<String, String>,
    /// Where it was made (provenance): the program's revision, the CPU, the kernels' instruction set
    /// and the command line.
    revision: String,
    #[serde(default)]
    cpu: String,
    #[serde(default)]
    isa: String,
    #[serde(default)]
    command: Vec<String>,
}

/// Where a stage stands.
#[derive(Debug, PartialEq)]
pub enum State {
    Finished,
    /// No record.
    Unrecorded,
    /// Recorded, but to be made again, for the reason given.
    Redo(String),
}

/// One stage of the layout: its outputs, its record and its identity.
#[derive(Clone, Debug)]
pub struct Stage {
    /// What the log calls it ("step 1", "the prc run").
    pub what: String,
    pub outputs: Outputs,
    pub identity: Identity,
}

impl Stage {
    pub fn new(what: impl Into<String>, outputs: Outputs, identity: Identity) -> Stage {
        Stage {
            what: what.into(),
            outputs,
            identity,
        }
    }

    pub fn record_path(&self) -> PathBuf {
        match &self.outputs {
            Outputs::Dir(d) => d.join(RECORD),
            Outputs::File(f) => f.with_file_name(format!(
                ".{}{RECORD}",
                f.file_name()
                    .map_or_else(String::new, |n| n.to_string_lossy().into_owned())
            )),
        }
    }

    /// The outputs' hashes as they are now.
    fn current(&self) -> Result<BTreeMap<String, String>> {
        let mut out = BTreeMap::new();
        match &self.outputs {
            Outputs::Dir(d) => {
                for rel in prc_common::repro::output_files(d)? {
                    out.insert(rel.clone(), prc_common::repro::file_hash(&d.join(&rel))?);
                }
            }
            Outputs::File(f) => {
                let name = f
                    .file_name()
                    .map_or_else(String::new, |n| n.to_string_lossy().into_owned());
                out.insert(name, prc_common::repro::file_hash(f)?);
            }
        }
        Ok(out)
    }

    /// Where the stage stands; an error when it was made with another configuration (or its record
    /// is not one), naming each setting that differs.
    pub fn state(&self) -> Result<State> {
        let path = self.record_path();
        let Ok(text) = std::fs::read_to_string(&path) else {
            return Ok(State::Unrecorded);
        };
        let record: Record = match serde_json::from_str(&text) {
            Ok(r) => r,
            Err(e) => {
                return Ok(State::Redo(format!(
                    "its record {} is damaged ({e})",
                    path.display()
                )));
            }
        };
        if record.format_version != FORMAT_VERSION {
            bail!(
                "{}: a stage record of format {}, expected {FORMAT_VERSION} (made by another prc)",
                path.display(),
                record.format_version
            );
        }
        if let Some(why) = self.compare(&record.identity, &path)? {
            return Ok(State::Redo(why));
        }
        let now = match &self.outputs {
            Outputs::File(f) if !f.is_file() => BTreeMap::new(),
            Outputs::Dir(d) if !d.is_dir() => BTreeMap::new(),
            _ => self.current()?,
        };
        let mut damaged = vec![];
        for (rel, hash) in &record.outputs {
            match now.get(rel) {
                None => damaged.push(format!("{rel} is missing")),
                Some(h) if h != hash => damaged.push(format!("{rel} is not as written")),
                Some(_) => {}
            }
        }
        if damaged.is_empty() {
            Ok(State::Finished)
        } else {
            Ok(State::Redo(format!("damaged: {}", damaged.join(", "))))
        }
    }

    /// How `was` (recorded in `source`) stands to this stage's identity: the same (None), made from other
    /// inputs (the reason), or an error when it is another stage or was made with other settings.
    pub fn compare(&self, was: &Identity, source: &Path) -> Result<Option<String>> {
        if was.stage != self.identity.stage {
            bail!(
                "{}: the record of {}, expected {}",
                source.display(),
                was.stage,
                self.identity.stage
            );
        }
        let differs = differences("", &was.config, &self.identity.config);
        if !differs.is_empty() {
            bail!(
                "{}: {} was made with other settings ({}); its results are another run's: use another --out-dir, or remove {} to make it again",
                source.display(),
                self.what,
                differs.join("; "),
                self.location().display()
            );
        }
        if was.inputs == self.identity.inputs {
            return Ok(None);
        }
        let changed: Vec<&str> = was
            .inputs
            .keys()
            .chain(self.identity.inputs.keys())
            .filter(|k| was.inputs.get(*k) != self.identity.inputs.get(*k))
            .map(String::as_str)
            .collect();
        Ok(Some(format!(
            "its inputs changed ({})",
            dedup(changed).join(", ")
        )))
    }

    /// The directory or file the stage's outputs are.
    pub fn location(&self) -> &Path {
        match &self.outputs {
            Outputs::Dir(d) | Outputs::File(d) => d,
        }
    }

    /// Whether the stage can be reused as it is, side-effect free (for a sweep's plan): finished, or
    /// unrecorded and `legacy_done` (what meant finished before records).
    pub fn is_finished(&self, legacy_done: bool) -> bool {
        match self.state() {
            Ok(State::Finished) => true,
            Ok(State::Unrecorded) => legacy_done,
            _ => false,
        }
    }

    /// Whether to reuse the stage (true) or make it (false; the caller removes what is there, makes it
    /// and calls [`Stage::record`]). An unrecorded one that is `legacy_done` (finished by an earlier prc,
    /// by the file that meant so then) is recorded as it is and reused; a damaged one is logged with
    /// what is wrong.
    pub fn reuse(&self, legacy_done: bool) -> Result<bool> {
        match self.state()? {
            State::Finished => {
                tracing::info!(
                    "reusing {} ({}: as recorded)",
                    self.what,
                    self.location().display()
                );
                Ok(true)
            }
            State::Unrecorded if legacy_done => {
                tracing::info!(
                    "reusing {} ({}: made before stage records; recording it now)",
                    self.what,
                    self.location().display()
                );
                self.record()?;
                Ok(true)
            }
            State::Unrecorded => Ok(false),
            State::Redo(why) => {
                tracing::warn!(
                    "{} ({}): {why}; making it again",
                    self.what,
                    self.location().display()
                );
                Ok(false)
            }
        }
    }

    /// Writes the record of the finished stage: its identity and its outputs' hashes now.
    pub fn record(&self) -> Result<()> {
        let record = Record {
            format_version: FORMAT_VERSION,
            identity: self.identity.clone(),
            outputs: self.current()?,
            revision: crate::REVISION.to_string(),
            cpu: prc_common::machine::cpu_model(),
            isa: format!("{:?}", crate::nn::gemm::Isa::detect()),
            command: std::env::args().collect(),
        };
        crate::run::report::write_json_atomic(&self.record_path(), &record, Existing::Replace)
    }

    /// Removes the stage's outputs (a directory of the layout, or the file) and its record, before it
    /// is made again.
    pub fn remove(&self) -> Result<()> {
        let _ = std::fs::remove_file(self.record_path());
        let path = self.location();
        let removed = match &self.outputs {
            Outputs::Dir(d) if d.exists() => std::fs::remove_dir_all(d),
            Outputs::File(f) if f.exists() => std::fs::remove_file(f),
            _ => Ok(()),
        };
        removed.with_context(|| format!("{}: cannot remove", path.display()))
    }
}

fn dedup(mut v: Vec<&str>) -> Vec<&str> {
    v.sort_unstable();
    v.dedup();
    v
}

/// Each key where two configurations differ, as `key: A recorded, B now`.
fn differences(at: &str, was: &serde_json::Value, now: &serde_json::Value) -> Vec<String> {
    use serde_json::Value;
    match (was, now) {
        (Value::Object(a), Value::Object(b)) => {
            let keys: std::collections::BTreeSet<&String> = a.keys().chain(b.keys()).collect();
            keys.into_iter()
                .flat_map(|k| {
                    let path = if at.is_empty() {
                        k.clone()
                    } else {
                        format!("{at}.{k}")
                    };
                    differences(
                        &path,
                        a.get(k).unwrap_or(&Value::Null),
                        b.get(k).unwrap_or(&Value::Null),
                    )
                })
                .collect()
        }
        _ if was == now => vec![],
        _ => vec![format!("{at}: {was} recorded, {now} now")],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn stage(dir: &Path, steps: u64, input: &Path) -> Stage {
        let id = Identity::new(
            "test",
            serde_json::json!({"steps": steps, "net": {"hidden": [64, 64]}}),
        )
        .input("data", input)
        .unwrap();
        Stage::new("the test stage", Outputs::Dir(dir.join("out")), id)
    }

    #[test]
    fn a_recorded_stage_is_reused_redone_when_damaged_or_its_inputs_change_and_refused_with_other_settings()
     {
        let tmp = tempfile::tempdir().unwrap();
        let input = tmp.path().join("data.bin");
        std::fs::write(&input, b"abc").unwrap();
        let out = tmp.path().join("out");
        std::fs::create_dir_all(out.join("logs")).unwrap();
        std::fs::write(out.join("model.bin"), b"weights").unwrap();
        std::fs::write(out.join("logs/run.log"), b"clocked").unwrap();
        let s = stage(tmp.path(), 10, &input);
        assert_eq!(s.state().unwrap(), State::Unrecorded);
        assert!(!s.is_finished(false));
        assert!(s.is_finished(true));
        s.record().unwrap();
        assert_eq!(s.state().unwrap(), State::Finished);
        // A clocked file (a log) is no output: it may change.
        std::fs::write(out.join("logs/run.log"), b"more").unwrap();
        assert_eq!(s.state().unwrap(), State::Finished);

        // Damaged outputs: named, and the stage is made again.
        std::fs::write(out.join("model.bin"), b"weightz").unwrap();
        assert_eq!(
            s.state().unwrap(),
            State::Redo("damaged: model.bin is not as written".into())
        );
        assert!(!s.reuse(true).unwrap());
        std::fs::remove_file(out.join("model.bin")).unwrap();
        assert_eq!(
            s.state().unwrap(),
            State::Redo("damaged: model.bin is missing".into())
        );
        std::fs::write(out.join("model.bin"), b"weights").unwrap();
        assert_eq!(s.state().unwrap(), State::Finished);

        // Another input: made again; other settings: refused, naming the setting.
        std::fs::write(&input, b"abd").unwrap();
        let changed = stage(tmp.path(), 10, &input);
        assert_eq!(
            changed.state().unwrap(),
            State::Redo("its inputs changed (data)".into())
        );
        let other = stage(tmp.path(), 20, &input);
        let e = other.state().unwrap_err().to_string();
        assert!(
            e.contains("the test stage was made with other settings (steps: 10 recorded, 20 now)")
                && e.contains("use another --out-dir"),
            "{e}"
        );

        // A damaged record: made again. Removal takes the outputs and the record.
        std::fs::write(s.record_path(), b"{").unwrap();
        assert!(matches!(s.state().unwrap(), State::Redo(why) if why.contains("record")));
        s.remove().unwrap();
        assert!(!out.exists() && !s.record_path().exists());
        assert_eq!(s.state().unwrap(), State::Unrecorded);
    }

    #[test]
    fn a_file_stage_keeps_its_record_beside_it() {
        let tmp = tempfile::tempdir().unwrap();
        let file = tmp.path().join("prefs.json");
        std::fs::write(&file, b"[]").unwrap();
        let s = Stage::new(
            "prefs",
            Outputs::File(file.clone()),
            Identity::new("prefs", serde_json::json!({"seed": 0})),
        );
        s.record().unwrap();
        assert_eq!(
            s.record_path(),
            tmp.path().join(".prefs.json.prc-stage.json")
        );
        assert_eq!(s.state().unwrap(), State::Finished);
        std::fs::remove_file(&file).unwrap();
        assert_eq!(
            s.state().unwrap(),
            State::Redo("damaged: prefs.json is missing".into())
        );
        // The record is provenance: the repro manifest leaves it out.
        assert!(prc_common::repro::is_clocked(Path::new(
            ".prefs.json.prc-stage.json"
        )));
    }

    #[test]
    fn differences_name_each_nested_key() {
        let a = serde_json::json!({"a": 1, "b": {"c": [1, 2], "d": "x"}});
        let b = serde_json::json!({"a": 1, "b": {"c": [1, 3]}, "e": true});
        assert_eq!(
            differences("", &a, &b),
            [
                "b.c: [1,2] recorded, [1,3] now",
                "b.d: \"x\" recorded, null now",
                "e: null recorded, true now"
            ]
        );
    }
}
