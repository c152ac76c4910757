//! `prc-learner report DIR…`: Table 1 and the figures from the finished runs under the directories (see
//! [`crate::report`]).

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;

use super::Verdict;

#[derive(Debug, Args)]
pub struct ReportArgs {
    /// Directories holding pipeline or sweep runs (searched recursively for `results.json`).
    #[arg(required = true)]
    pub dirs: Vec<PathBuf>,
    /// Where the tables and figures go; default: the first directory's `report/`.
    #[arg(long)]
    pub out: Option<PathBuf>,
}

pub fn run(a: &ReportArgs) -> Result<Verdict> {
    let out = a.out.clone().unwrap_or_else(|| a.dirs[0].join("report"));
    let written = crate::report::write(&a.dirs, &out)?;
    let best = &written.tables[0];
    print!("{}", crate::report::markdown(best));
    println!(
        "{} dataset-seed runs, made by {}; wrote {}",
        written.runs,
        crate::report::revision_list(&best.revisions),
        written
            .files
            .iter()
            .map(|f| f.display().to_string())
            .collect::<Vec<_>>()
            .join(", ")
    );
    Ok(Verdict::Pass)
}
