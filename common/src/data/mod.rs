//! Trajectory datasets: the native memory-mapped file, the D4RL HDF5 layout, Minari directories, rollouts recorded in it, and verification against an env.

pub mod d4rl;
pub mod minari;
pub mod native;
pub mod pickle;
pub mod prefs;
pub mod rollout;
pub mod verify;

pub use d4rl::{D4rlDataset, complete_episode_returns};
pub use native::{NativeDataset, read_any};
pub use rollout::{Recorder, record_episodes};
pub use verify::{Tolerances, VerifyReport, verify};
