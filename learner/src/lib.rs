//! prc-learner: datasets, step-1 training, RL learners, offline baselines and reports.
//! One algorithm per file (`sac.rs`, `ppo.rs`); shared plumbing beside them (replay buffer, optimiser,
//! evaluation, metrics, plots, the training loop and actor supervision). The binary's subcommands live in
//! [`commands`].

pub mod adam;
pub mod bc;
pub mod commands;
pub mod eval;
pub mod interrupt;
pub mod ipl;
pub mod ipl_tch;
pub mod iql;
pub mod iql_tch;
pub mod ledger;
pub mod nn;
pub mod ppo;
pub mod ppo_tch;
pub mod pretrain;
pub mod replay;
pub mod replay_log;
pub mod report;
pub mod reward_model;
pub mod run_lock;
pub mod sac;
pub mod sac_tch;
pub mod supervisor;
pub mod table;
pub mod train;

/// Tests that draw from torch's global generator hold this, so that no other test thread draws between
/// their `manual_seed` and their draws (the test harness runs tests in parallel).
#[cfg(test)]
pub(crate) fn torch_rng_lock() -> std::sync::MutexGuard<'static, ()> {
    static LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());
    LOCK.lock().unwrap_or_else(|e| e.into_inner())
}
