//! `eval.csv`, the one evaluation log of every run (online and offline): one row per evaluation, written
//! as it happens and flushed, at full precision (a resumed run's best and final equal an uninterrupted
//! run's exactly), read back on resume and by reports. The first column counts what the run counts: env
//! steps (`env_steps`) or gradient steps (`gradient_steps`).

use std::fs::File;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};

/// One evaluation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EvalRecord {
    /// Env steps (online) or gradient steps (offline) when it was taken.
    pub steps: u64,
    /// Online runs: updates and policy version at that point.
    pub updates: Option<u64>,
    pub policy_version: Option<u64>,
    pub episodes: u64,
    pub return_mean: f64,
    pub return_std: f64,
    pub length_mean: f64,
    pub score: f64,
    /// Return under the learned reward of the same episodes, when the run has one.
    pub learned_return_mean: Option<f64>,
}

/// The columns after the first, in order.
const COLUMNS: [&str; 8] = [
    "updates",
    "policy_version",
    "episodes",
    "return_mean",
    "return_std",
    "length_mean",
    "score",
    "learned_return_mean",
];

pub struct EvalLog {
    out: csv::Writer<File>,
    path: PathBuf,
}

impl EvalLog {
    /// Opens `path` for appending (`resume`, keeping its rows) or truncates it; the header's first column
    /// is `step_column`.
    pub fn create(path: &Path, step_column: &str, resume: bool) -> Result<EvalLog> {
        let keep = resume && path.exists();
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(keep)
            .write(true)
            .truncate(!keep)
            .open(path)
            .with_context(|| format!("{}: cannot open for writing", path.display()))?;
        let mut out = csv::WriterBuilder::new()
            .has_headers(false)
            .from_writer(file);
        if !keep {
            let mut header = vec![step_column];
            header.extend(COLUMNS);
            out.write_record(&header)?;
            out.flush()?;
        }
        Ok(EvalLog {
            out,
            path: path.to_path_buf(),
        })
    }

    /// A resumed run's log: its rows up to `steps` (the checkpoint it resumes from), the rows past it
    /// (taken after the checkpoint by the run that was killed, and to be taken again) removed first,
    /// the file replaced atomically. Opened for appending; returns the rows kept.
    pub fn resume_at(
        path: &Path,
        step_column: &str,
        steps: u64,
    ) -> Result<(EvalLog, Vec<EvalRecord>)> {
        let mut rows = read(path)?;
        let all = rows.len();
        rows.retain(|r| r.steps <= steps);
        if rows.len() < all {
            tracing::info!(
                log = %path.display(),
                dropped = all - rows.len(),
                "evaluations past the checkpoint are taken again"
            );
            let tmp = path.with_extension("csv.resume");
            let mut log = EvalLog::create(&tmp, step_column, false)?;
            for r in &rows {
                log.append(r)?;
            }
            drop(log);
            std::fs::rename(&tmp, path)
                .with_context(|| format!("{}: cannot replace", path.display()))?;
        }
        Ok((EvalLog::create(path, step_column, true)?, rows))
    }

    pub fn append(&mut self, r: &EvalRecord) -> Result<()> {
        self.out
            .serialize(r)
            .and_then(|()| Ok(self.out.flush()?))
            .with_context(|| format!("{}: cannot write", self.path.display()))
    }
}

/// Every row of an eval log, whichever its step column.
pub fn read(path: &Path) -> Result<Vec<EvalRecord>> {
    let mut reader = csv::ReaderBuilder::new()
        .has_headers(true)
        .from_reader(prc_common::input::open(path)?);
    let header = reader
        .headers()
        .with_context(|| format!("{}: no header", path.display()))?
        .clone();
    let expected: Vec<&str> = COLUMNS.to_vec();
    let got: Vec<&str> = header.iter().skip(1).collect();
    let first = header.get(0).unwrap_or("");
    if got != expected || !matches!(first, "env_steps" | "gradient_steps") {
        bail!(
            "{}: not an eval log (header {:?})",
            path.display(),
            header.iter().collect::<Vec<_>>()
        );
    }
    let mut renamed = csv::StringRecord::from(vec!["steps"]);
    renamed.extend(COLUMNS);
    reader.set_headers(renamed);
    reader
        .deserialize()
        .enumerate()
        .map(|(i, r)| {
            let e: EvalRecord = r.with_context(|| {
                format!("{}: row {} is not an evaluation", path.display(), i + 2)
            })?;
            e.check()
                .with_context(|| format!("{}: row {}", path.display(), i + 2))?;
            Ok(e)
        })
        .collect()
}

impl EvalRecord {
    /// Values no evaluation produces (an infinite or huge return, a NaN score) are refused: reports
    /// sum, average and plot them.
    fn check(&self) -> Result<()> {
        let finite = |what: &str, v: f64, max: f64| {
            if v.is_finite() && v.abs() <= max {
                Ok(())
            } else {
                bail!("{what} {v:e}: expected a finite value within ±{max:e}")
            }
        };
        finite("return_mean", self.return_mean, crate::report::MAX_RETURN)?;
        finite("return_std", self.return_std, crate::report::MAX_RETURN)?;
        finite("length_mean", self.length_mean, 1e9)?;
        finite("score", self.score, crate::report::MAX_SCORE)?;
        if let Some(l) = self.learned_return_mean {
            finite("learned_return_mean", l, crate::report::MAX_RETURN)?;
        }
        Ok(())
    }
}

/// A run's best, final and selected evaluation (true return and D4RL score), as both summaries (online
/// and offline) record them. Selected: the evaluation with the highest learned-reward return, what a
/// user who cannot see the true reward would pick (NaN for a run without a learned reward).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Scores {
    #[serde(deserialize_with = "crate::run::report::f64_or_nan")]
    pub best_eval_return: f64,
    #[serde(deserialize_with = "crate::run::report::f64_or_nan")]
    pub final_eval_return: f64,
    #[serde(deserialize_with = "crate::run::report::f64_or_nan")]
    pub best_score: f64,
    #[serde(deserialize_with = "crate::run::report::f64_or_nan")]
    pub final_score: f64,
    #[serde(default = "nan", deserialize_with = "crate::run::report::f64_or_nan")]
    pub selected_eval_return: f64,
    #[serde(default = "nan", deserialize_with = "crate::run::report::f64_or_nan")]
    pub selected_score: f64,
}

fn nan() -> f64 {
    f64::NAN
}

impl Scores {
    /// The scores of `evals` (NaN where there is no such evaluation).
    pub fn of(evals: &[EvalRecord]) -> Scores {
        let (best, last, selected) = best_final_selected(evals);
        let pick = |e: Option<&EvalRecord>, f: fn(&EvalRecord) -> f64| e.map_or(f64::NAN, f);
        Scores {
            best_eval_return: pick(best, |e| e.return_mean),
            final_eval_return: pick(last, |e| e.return_mean),
            best_score: pick(best, |e| e.score),
            final_score: pick(last, |e| e.score),
            selected_eval_return: pick(selected, |e| e.return_mean),
            selected_score: pick(selected, |e| e.score),
        }
    }
}

/// The evaluation with the highest true return, the last one, and the one with the highest learned
/// return (when any has one).
fn best_final_selected(
    evals: &[EvalRecord],
) -> (
    Option<&EvalRecord>,
    Option<&EvalRecord>,
    Option<&EvalRecord>,
) {
    let best = evals
        .iter()
        .max_by(|a, b| a.return_mean.total_cmp(&b.return_mean));
    let selected = evals
        .iter()
        .filter_map(|e| e.learned_return_mean.map(|l| (l, e)))
        .max_by(|a, b| a.0.total_cmp(&b.0))
        .map(|(_, e)| e);
    (best, evals.last(), selected)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_round_trip_exactly_and_a_resumed_log_appends() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("eval.csv");
        let row = |steps, ret: f64, learned| EvalRecord {
            steps,
            updates: Some(steps / 2),
            policy_version: None,
            episodes: 10,
            return_mean: ret,
            return_std: 0.1 + ret / 3.0,
            length_mean: 123.456_789,
            score: ret / 7.0,
            learned_return_mean: learned,
        };
        let (a, b) = (
            row(0, 1.0 / 3.0, None),
            row(5000, 2_345.678_901_234_567, Some(-0.125)),
        );
        let mut log = EvalLog::create(&path, "env_steps", false).unwrap();
        log.append(&a).unwrap();
        drop(log);
        let mut log = EvalLog::create(&path, "env_steps", true).unwrap();
        log.append(&b).unwrap();
        drop(log);
        assert_eq!(
            read(&path).unwrap(),
            vec![a.clone(), b.clone()],
            "bit for bit, one header"
        );
        let both = [a.clone(), b.clone()];
        let (best, last, selected) = best_final_selected(&both);
        assert_eq!((best, last, selected), (Some(&b), Some(&b), Some(&b)));
        // Resumed at step 0: the row past it goes, the file keeps one header.
        let (mut log, kept) = EvalLog::resume_at(&path, "env_steps", 0).unwrap();
        assert_eq!(kept, vec![a.clone()]);
        log.append(&b).unwrap();
        drop(log);
        assert_eq!(read(&path).unwrap(), vec![a.clone(), b.clone()]);
        let (_, kept) = EvalLog::resume_at(&path, "env_steps", 5000).unwrap();
        assert_eq!(kept.len(), 2);
        std::fs::write(&path, "steps,x\n1,2\n").unwrap();
        assert!(
            read(&path)
                .unwrap_err()
                .to_string()
                .contains("not an eval log")
        );
    }

    #[test]
    fn scores_pick_best_final_and_selected_and_flatten_into_a_summary() {
        let e = |steps, ret: f64, learned: Option<f64>| EvalRecord {
            steps,
            updates: None,
            policy_version: None,
            episodes: 1,
            return_mean: ret,
            return_std: 0.0,
            length_mean: 1.0,
            score: ret / 10.0,
            learned_return_mean: learned,
        };
        let evals = [
            e(0, 10.0, Some(5.0)),
            e(1, 30.0, Some(1.0)),
            e(2, 20.0, Some(9.0)),
        ];
        let s = Scores::of(&evals);
        assert_eq!((s.best_eval_return, s.best_score), (30.0, 3.0));
        assert_eq!((s.final_eval_return, s.final_score), (20.0, 2.0));
        assert_eq!((s.selected_eval_return, s.selected_score), (20.0, 2.0));
        // Without a learned reward nothing is selected: NaN, written as null and read back as NaN, at
        // the top level of the summary that holds the scores.
        #[derive(Serialize, Deserialize)]
        struct Holder {
            run: u32,
            #[serde(flatten)]
            scores: Scores,
        }
        let plain = Scores::of(&[e(0, 10.0, None)]);
        assert!(plain.selected_score.is_nan());
        let json = serde_json::to_value(Holder {
            run: 7,
            scores: plain,
        })
        .unwrap();
        assert_eq!(json["best_score"], 1.0);
        assert!(json["selected_score"].is_null());
        let back: Holder = serde_json::from_value(json).unwrap();
        assert_eq!(back.scores.best_eval_return, 10.0);
        assert!(back.scores.selected_eval_return.is_nan());
        // A summary from before `selected` existed still reads.
        let old: Holder = serde_json::from_str(
            r#"{"run":1,"best_eval_return":1,"final_eval_return":2,"best_score":3,"final_score":4}"#,
        )
        .unwrap();
        assert_eq!(old.scores.final_score, 4.0);
        assert!(old.scores.selected_score.is_nan());
    }
}
