//! The subcommands of `prc-learner`.

pub mod dataset;
pub mod demo;
pub mod evaluate;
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

/// The two result rows every run prints: best and final evaluation return with its D4RL score.
pub fn eval_rows(best: (f64, f64), last: (f64, f64)) -> Vec<Vec<String>> {
    vec![
        vec![
            "best eval return (score)".into(),
            format!("{:.1} ({:.1})", best.0, best.1),
        ],
        vec![
            "final eval return (score)".into(),
            format!("{:.1} ({:.1})", last.0, last.1),
        ],
    ]
}

/// The env a dataset's models are for: `--env` if given, else the env the dataset records.
pub fn dataset_env(
    explicit: Option<prc_common::env::EnvId>,
    data: &prc_common::data::D4rlDataset,
    path: &std::path::Path,
) -> anyhow::Result<prc_common::env::EnvId> {
    use anyhow::Context;
    match (explicit, data.metadata_value("env")) {
        (Some(e), _) => Ok(e),
        (None, Some(name)) => name
            .parse()
            .with_context(|| format!("{}: metadata env", path.display())),
        (None, None) => anyhow::bail!(
            "{}: the dataset does not record its env; pass --env",
            path.display()
        ),
    }
}
