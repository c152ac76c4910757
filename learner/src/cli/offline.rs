//! `prc-learner offline`: the offline baselines (Oracle IQL, RM+IQL, IPL) on a dataset.

use anyhow::Result;

use super::Verdict;
use crate::offline::run::{OfflineArgs, train};
use crate::run::table;

pub fn run(a: &OfflineArgs) -> Result<Verdict> {
    // A signal's stop comes back as `run::interrupt::Stopped`: main says where to continue and exits
    // 128 + the signal, as every command does.
    let summary = train(a)?;
    let mut rows = vec![
        vec!["method".into(), a.method.name().into()],
        vec![
            "gradient steps".into(),
            format!(
                "{} ({:.0}/s)",
                summary.gradient_steps, summary.steps_per_second
            ),
        ],
    ];
    rows.extend(super::eval_rows(&summary.scores));
    print!(
        "{}",
        table::render(&["run", &a.run_dir.display().to_string()], &rows)
    );
    Ok(Verdict::Pass)
}
