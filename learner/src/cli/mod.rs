//! The subcommands of `prc-learner`: one file each, parsing flags and calling the library.

pub mod dataset;
pub mod demo;
pub mod evaluate;
pub mod label;
pub mod offline;
pub mod pipeline;
pub mod prefs;
pub mod pretrain;
pub mod report;
pub mod repro;
pub mod sweep;
pub mod train;

/// Outcome of a command that checks something: maps to the process exit status.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Verdict {
    /// Exit 0.
    Pass,
    /// Exit 1: the check ran and found a mismatch.
    Mismatch,
}

/// The two result rows every run prints: best and final evaluation return with its D4RL score.
pub fn eval_rows(s: &crate::run::eval_log::Scores) -> Vec<Vec<String>> {
    vec![
        vec![
            "best eval return (score)".into(),
            format!("{:.1} ({:.1})", s.best_eval_return, s.best_score),
        ],
        vec![
            "final eval return (score)".into(),
            format!("{:.1} ({:.1})", s.final_eval_return, s.final_score),
        ],
    ]
}

/// The ids of the flags given on the command line (not defaulted): with a file as the base
/// (`train --config`, `pipeline --budgets`), only these go on top of it.
pub fn given_flags(m: &clap::ArgMatches) -> Vec<String> {
    m.ids()
        .filter(|id| m.value_source(id.as_str()) == Some(clap::parser::ValueSource::CommandLine))
        .map(|id| id.to_string())
        .collect()
}
