//! prc-learner: datasets, step-1 training, RL learners, offline baselines and reports.
//! The binary's subcommands live in [`commands`]; each is a thin layer over the library.

pub mod commands;
pub mod table;
