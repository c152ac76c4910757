//! The subcommands of `prc-learner`.

pub mod dataset;
pub mod demo;
pub mod generate;
pub mod pipeline;
pub mod prefs;
pub mod pretrain;
pub mod train;

/// Outcome of a command that checks something: maps to the process exit status.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Verdict {
    /// Exit 0.
    Pass,
    /// Exit 1: the check ran and found a mismatch.
    Mismatch,
}
