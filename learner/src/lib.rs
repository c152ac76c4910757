//! prc-learner: the library behind the `prc-learner` command. Its folders are its architecture:
//!
//! - [`algo`]: the learning algorithms, one file each (SAC, PPO, IQL, IPL, the reward model, the clones),
//!   and in `algo::reference` (the `reference` feature) the libtorch implementations the native ones
//!   are tested against;
//! - [`nn`]: the native network engine they train on (matrix kernels, MLP forward/backward, Adam);
//! - [`online`]: the actor-learner run (`train`): its loop, config, supervisor, replay buffer and log;
//! - [`offline`]: the offline run (IQL, IPL on a dataset);
//! - [`datasets`]: making step-1 inputs: dataset generation (behaviour runs) and step 1 itself;
//! - [`pipeline`]: the main job (one dataset, every method, the table);
//! - [`sweep`]: datasets × methods × seeds as a graph of jobs, here or on Slurm;
//! - [`report`]: Table 1 and the figures from finished runs;
//! - [`run`]: what every run shares: evaluation, reports and plots, locks, signals;
//! - [`cli`]: one file per subcommand, parsing flags and calling the library.

pub mod algo;
pub mod cli;
pub mod datasets;
pub mod label;
pub mod nn;
pub mod offline;
pub mod online;
pub mod pipeline;
pub mod report;
pub mod run;
pub mod sweep;

/// The revision of the program that is running: its git commit at build time, `-dirty` when tracked
/// files differed from it, `unknown` when it was not built from a git checkout (`deploy/rpath.rs`).
pub const REVISION: &str = env!("PRC_REVISION");

/// Tests that draw from torch's global generator hold this, so that no other test thread draws between
/// their `manual_seed` and their draws (the test harness runs tests in parallel).
#[cfg(all(test, feature = "reference"))]
pub(crate) fn torch_rng_lock() -> std::sync::MutexGuard<'static, ()> {
    static LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());
    LOCK.lock().unwrap_or_else(|e| e.into_inner())
}
