//! prc-common: the vocabulary prc-learner and prc-actor share.
//!
//! - [`env`]: the MuJoCo tasks (Hopper, Walker2d, HalfCheetah) with Gymnasium v5 semantics, a D4RL-compatible
//!   variant, and a vectorised env.
//! - [`data`]: D4RL-layout HDF5 datasets (read and write) and their verification against an env.
//! - [`score`]: D4RL reference scores and normalisation.
//! - [`density`]: the Gaussian and tanh-Gaussian log-densities every policy shares.

pub mod action_map;
pub mod data;
pub mod density;
pub mod env;
pub mod error;
pub mod fsutil;
pub mod input;
pub mod machine;
pub mod math;
pub mod nets;
pub mod output;
pub mod policy;
pub mod progress;
pub mod repro;
pub mod resume;
pub mod rng;
pub mod score;
pub mod wire;

pub use error::{DataError, EnvError, NetError, WireError};
