//! The learning algorithms, one file each, trained natively on [`crate::nn`].

pub mod bc;
pub mod ipl;
pub mod iql;
pub mod ppo;
pub mod reference;
pub mod reward_model;
pub mod sac;
