//! The sweep as Slurm job arrays: one array per stage, each submitted `--dependency=afterok` on the one
//! before, every task one job of the graph (`prc-learner sweep-task`). Results gather in the sweep's
//! `--out-dir`, which must be on a filesystem every node sees.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use prc_common::output::Existing;

use super::{Job, Node, STAGES, SweepPlan, by_stage};

/// The marker kind of a `--slurm` directory (`prc_common::output::MARKER`): its scripts may be
/// rewritten by a later `sweep --slurm`; a user's own files elsewhere are never replaced.
const KIND: &str = "slurm-scripts";

/// The Slurm scripts of a sweep, built in memory: `DIR/stageK-NAME.sbatch` for every non-empty stage and
/// `DIR/submit.sh`, which submits them in order. Nothing is written until [`Scripts::write`], and
/// [`Scripts::check`] says beforehand whether it may be.
pub struct Scripts {
    dir: PathBuf,
    files: Vec<(PathBuf, String)>,
}

impl Scripts {
    /// `binary` is the `prc-learner` every task runs.
    pub fn build(plan: &SweepPlan, nodes: &[Node], dir: &Path, binary: &Path) -> Result<Scripts> {
        let out = std::path::absolute(&plan.out_dir)
            .with_context(|| format!("--out-dir {}", plan.out_dir.display()))?;
        let dir = std::path::absolute(dir).with_context(|| format!("--slurm {}", dir.display()))?;
        let mut submit = String::from(
            "#!/usr/bin/env bash\n\
             # Submits the sweep's stages as Slurm job arrays, each after the previous one succeeded.\n\
             set -euo pipefail\n\
             cd \"$(dirname \"${BASH_SOURCE[0]}\")\"\n\
             prev=\n",
        );
        let mut files = Vec::new();
        for (stage, jobs) in by_stage(nodes).into_iter().enumerate() {
            if jobs.is_empty() {
                continue;
            }
            let name = STAGES[stage];
            let cpus = jobs.iter().map(|j| j.cpus()).max().unwrap_or(1);
            let file = format!("stage{stage}-{name}.sbatch");
            let logs = dir.join("logs").join(format!("{name}-%a.out"));
            // #SBATCH lines are read by sbatch, not a shell: a path with a space needs double quotes
            // there, and one with a double quote or newline cannot be written at all.
            let logs = logs.to_str().filter(|l| !l.contains(['"', '\n'])).with_context(|| {
                format!(
                    "--slurm {}: the logs path cannot be written in an #SBATCH line (a double quote, a newline or non-UTF-8)",
                    dir.display()
                )
            })?;
            let mut script = format!(
                "#!/usr/bin/env bash\n\
                 #SBATCH --job-name=prc-{name}\n\
                 #SBATCH --array=0-{last}\n\
                 #SBATCH --cpus-per-task={cpus}\n\
                 #SBATCH --output=\"{logs}\"\n\
                 # Tasks, by array index:\n",
                last = jobs.len() - 1,
            );
            for (i, job) in jobs.iter().enumerate() {
                writeln!(script, "#   {i}: {}", job.id()).expect("a string");
            }
            writeln!(
                script,
                "exec {} sweep-task --out-dir {} --stage {name} --task \"$SLURM_ARRAY_TASK_ID\"",
                shell_quote(binary)?,
                shell_quote(&out)?,
            )
            .expect("a string");
            writeln!(
                submit,
                "prev=$(sbatch --parsable ${{prev:+--dependency=afterok:$prev}} {file}); prev=${{prev%%;*}}\n\
                 echo \"{name}: job $prev ({n} tasks)\"",
                n = jobs.len()
            )
            .expect("a string");
            files.push((dir.join(file), script));
        }
        if files.is_empty() {
            bail!("the sweep has no jobs");
        }
        submit +=
            "echo \"the last array is $prev; watch with squeue, then: prc-learner report OUT\"\n";
        files.push((dir.join("submit.sh"), submit));
        Ok(Scripts { dir, files })
    }

    /// Checks, before anything is written, that every script may be: the directory is new, empty or
    /// one an earlier `sweep --slurm` wrote (then its scripts are replaced), and a file of the same
    /// name in any other directory is refused; the sweep's `inputs` are never overwritten.
    pub fn check(&self, inputs: &[&Path]) -> Result<()> {
        if std::fs::symlink_metadata(&self.dir).is_ok() && !self.dir.is_dir() {
            bail!(
                "--slurm {}: is not a directory (or a symbolic link to none); expected a directory for the scripts",
                self.dir.display()
            );
        }
        let names: Vec<&Path> = self.files.iter().map(|(p, _)| p.as_path()).collect();
        let existing = prc_common::output::files_dir(&self.dir, KIND, &names)?;
        for path in names {
            prc_common::output::check_file(path, existing, inputs)?;
        }
        let logs = self.dir.join("logs");
        if std::fs::metadata(&logs).is_ok_and(|m| !m.is_dir()) {
            bail!(
                "{}: is not a directory; the Slurm tasks' logs go there",
                logs.display()
            );
        }
        Ok(())
    }

    /// Writes the scripts (each whole or not at all) and the logs directory; returns the submit script.
    pub fn write(&self) -> Result<PathBuf> {
        prc_common::output::mark_dir(&self.dir, KIND)?;
        std::fs::create_dir_all(self.dir.join("logs"))
            .with_context(|| format!("--slurm {}: cannot create logs/", self.dir.display()))?;
        for (path, text) in &self.files {
            prc_common::output::write_file(path, Existing::Replace, text.as_bytes())?;
        }
        Ok(self.files.last().expect("submit.sh").0.clone())
    }
}

/// `path` as one word for a POSIX shell: single-quoted, each `'` written as `'\''` (so `$`, spaces and
/// backquotes stay literal). A path that is not UTF-8 is refused rather than written altered.
pub fn shell_quote(path: &Path) -> Result<String> {
    let s = path.to_str().with_context(|| {
        format!(
            "{}: not UTF-8; cannot be written into a script",
            path.display()
        )
    })?;
    Ok(format!("'{}'", s.replace('\'', "'\\''")))
}

/// The job a Slurm task runs: task `task` of stage `stage`, in the order the sbatch file lists.
pub fn task<'a>(nodes: &'a [Node], stage: &str, task: usize) -> Result<&'a Job> {
    let Some(k) = STAGES.iter().position(|s| *s == stage) else {
        bail!("--stage {stage}: expected one of {}", STAGES.join(", "));
    };
    let jobs = &by_stage(nodes)[k];
    jobs.get(task).copied().with_context(|| {
        format!(
            "--task {task}: stage {stage} has {} tasks (0..{})",
            jobs.len(),
            jobs.len()
        )
    })
}
