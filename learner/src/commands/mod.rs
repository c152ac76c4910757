//! The subcommands of `prc-learner`.

pub mod dataset;
pub mod demo;
pub mod generate;
pub mod offline;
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

/// Parses a subcommand's flags in-process, through the same parser a user goes through (the stages of
/// `pipeline` and `dataset generate` run other commands this way).
pub fn parse_flags<T: clap::Args>(flags: Vec<String>) -> anyhow::Result<T> {
    #[derive(clap::Parser)]
    struct Wrap<T: clap::Args> {
        #[command(flatten)]
        inner: T,
    }
    let mut argv = vec!["prc-learner".to_string()];
    argv.extend(flags);
    Ok(<Wrap<T> as clap::Parser>::try_parse_from(argv)?.inner)
}
