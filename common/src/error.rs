//! Error types of the shared library. Each message names the input and what was expected.

use std::path::PathBuf;

/// The envs' errors live beside the envs (`crate::env::error`); re-exported here with the others.
pub use crate::env::EnvError;

#[derive(Debug, thiserror::Error)]
pub enum DataError {
    #[error("{path}: cannot read: {reason}")]
    Unreadable { path: PathBuf, reason: String },
    #[error("{path}: not a D4RL-layout dataset: {reason}")]
    Layout { path: PathBuf, reason: String },
    #[error("{path}: not a Minari dataset: {reason}")]
    Minari { path: PathBuf, reason: String },
    #[error("{path}: dataset '{key}' has shape {got:?}, expected {expected}")]
    Shape {
        path: PathBuf,
        key: String,
        got: Vec<usize>,
        expected: String,
    },
    #[error("{path}: dataset '{key}' holds a non-finite value ({value}) at row {row}")]
    NonFinite {
        path: PathBuf,
        key: String,
        row: usize,
        value: f64,
    },
    #[error("{path}: cannot write: {reason}")]
    Write { path: PathBuf, reason: String },
    #[error(transparent)]
    Output(#[from] crate::output::OutputError),
    #[error("{path}: corrupt dataset file: {reason}")]
    Corrupt { path: PathBuf, reason: String },
}

#[derive(Debug, thiserror::Error)]
pub enum NetError {
    #[error("parameter vector has {got} values, expected {expected}")]
    ParamCount { expected: usize, got: usize },
    #[error("{path}: cannot read: {reason}")]
    Read { path: PathBuf, reason: String },
    #[error("{path}: corrupt network file: {reason}")]
    Corrupt { path: PathBuf, reason: String },
    #[error("{path}: {reason}")]
    Metadata { path: PathBuf, reason: String },
    #[error("{path}: cannot write: {reason}")]
    Write { path: PathBuf, reason: String },
    #[error(transparent)]
    Output(#[from] crate::output::OutputError),
    #[cfg(feature = "torch")]
    #[error("libtorch: {0}")]
    Torch(String),
}

#[derive(Debug, thiserror::Error)]
pub enum WireError {
    #[error("iceoryx2 {what} failed for service '{service}': {reason}")]
    Ipc {
        what: &'static str,
        service: String,
        reason: String,
    },
    #[error("config message is not a valid prc config archive: {0}")]
    BadConfig(String),
}
