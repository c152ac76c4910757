//! The offline run (`prc-learner offline`): IQL (oracle, RM+IQL) and IPL on a dataset, resumable.

pub mod run;
