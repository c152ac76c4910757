//! The learning algorithms, one file each, trained natively on [`crate::nn`].

pub mod bc;
pub mod ipl;
pub mod iql;
pub mod ppo;
/// The libtorch implementations the native ones are tested against (the equivalence tests and the
/// benches); the programs do not link libtorch.
#[cfg(feature = "reference")]
pub mod reference;
pub mod reward_model;
pub mod sac;
