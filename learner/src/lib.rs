//! prc-learner: datasets, step-1 training, RL learners, offline baselines and reports.
//! One algorithm per file (`sac.rs`, `ppo.rs`); shared plumbing beside them (replay buffer, optimiser,
//! evaluation, metrics, plots, the training loop and actor supervision). The binary's subcommands live in
//! [`commands`].

pub mod adam;
pub mod bc;
pub mod commands;
pub mod eval;
pub mod ppo;
pub mod pretrain;
pub mod replay;
pub mod report;
pub mod reward_model;
pub mod sac;
pub mod supervisor;
pub mod table;
pub mod train;
