//! The sweep as Slurm job arrays: one array per stage, each submitted `--dependency=afterok` on the one
//! before, every task one job of the graph (`prc-learner sweep-task`). Results gather in the sweep's
//! `--out-dir`, which must be on a filesystem every node sees.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use prc_common::output::Existing;

use super::{Job, Node, STAGES, SweepPlan, by_stage};

/// Writes `DIR/stageK-NAME.sbatch` for every non-empty stage and `DIR/submit.sh`, which submits them in
/// order; returns the submit script. `binary` is the `prc-learner` every task runs.
pub fn write(plan: &SweepPlan, nodes: &[Node], dir: &Path, binary: &Path) -> Result<PathBuf> {
    std::fs::create_dir_all(dir.join("logs"))
        .with_context(|| format!("--slurm {}: cannot create", dir.display()))?;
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
    let mut scripts = 0;
    for (stage, jobs) in by_stage(nodes).into_iter().enumerate() {
        if jobs.is_empty() {
            continue;
        }
        let name = STAGES[stage];
        let cpus = jobs.iter().map(|j| j.cpus()).max().unwrap_or(1);
        let file = format!("stage{stage}-{name}.sbatch");
        let mut script = format!(
            "#!/usr/bin/env bash\n\
             #SBATCH --job-name=prc-{name}\n\
             #SBATCH --array=0-{last}\n\
             #SBATCH --cpus-per-task={cpus}\n\
             #SBATCH --output={logs}/{name}-%a.out\n\
             # Tasks, by array index:\n",
            last = jobs.len() - 1,
            logs = dir.join("logs").display(),
        );
        for (i, job) in jobs.iter().enumerate() {
            writeln!(script, "#   {i}: {}", job.id()).expect("a string");
        }
        writeln!(
            script,
            "exec '{}' sweep-task --out-dir '{}' --stage {name} --task \"$SLURM_ARRAY_TASK_ID\"",
            binary.display(),
            out.display()
        )
        .expect("a string");
        prc_common::output::write_file(&dir.join(&file), Existing::Replace, script.as_bytes())?;
        writeln!(
            submit,
            "prev=$(sbatch --parsable ${{prev:+--dependency=afterok:$prev}} {file}); prev=${{prev%%;*}}\n\
             echo \"{name}: job $prev ({n} tasks)\"",
            n = jobs.len()
        )
        .expect("a string");
        scripts += 1;
    }
    if scripts == 0 {
        bail!("the sweep has no jobs");
    }
    submit += "echo \"the last array is $prev; watch with squeue, then: prc-learner report OUT\"\n";
    let path = dir.join("submit.sh");
    prc_common::output::write_file(&path, Existing::Replace, submit.as_bytes())?;
    Ok(path)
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
