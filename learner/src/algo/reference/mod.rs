//! The libtorch (tch autograd) implementations the native learners replaced: kept as the references the
//! equivalence tests and the learner benches compare against, operation for operation.

pub mod adam;
pub mod ipl;
pub mod iql;
pub mod ppo;
pub mod sac;
