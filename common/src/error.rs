//! Error types of the shared library. Each message names the input and what was expected.

use std::path::PathBuf;

use crate::env::ENV_NAMES;

#[derive(Debug, thiserror::Error)]
pub enum EnvError {
    #[error("unknown environment '{name}': expected one of {}", ENV_NAMES.join(", "))]
    UnknownEnv { name: String },
    #[error("MuJoCo could not compile the embedded model of {env}: {reason}")]
    Model { env: String, reason: String },
    #[error("{env}: action has {got} elements, expected {expected}")]
    ActionDim {
        env: String,
        expected: usize,
        got: usize,
    },
    #[error("{env}: action element {index} is {value}, expected a finite number")]
    NonFiniteAction {
        env: String,
        index: usize,
        value: f64,
    },
    #[error("{env}: {what} has {got} elements, expected {expected}")]
    StateDim {
        env: String,
        what: &'static str,
        expected: usize,
        got: usize,
    },
    #[error("{env}: {what} element {index} is {value}, expected a finite number")]
    NonFiniteState {
        env: String,
        what: &'static str,
        index: usize,
        value: f64,
    },
    #[error("{env}: step called after the episode ended; call reset first")]
    NeedsReset { env: String },
    #[error("vectorised env needs at least one copy, got {0}")]
    NoCopies(usize),
}

#[derive(Debug, thiserror::Error)]
pub enum DataError {
    #[error("{path}: cannot read: {reason}")]
    Unreadable { path: PathBuf, reason: String },
    #[error("{path}: not a D4RL-layout dataset: {reason}")]
    Layout { path: PathBuf, reason: String },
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
