//! Errors of the envs: each names the env and what was expected.

use super::ENV_NAMES;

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
    #[error("cannot render {env}: {reason}")]
    Render { env: String, reason: String },
    #[error("{env}: step called after the episode ended; call reset first")]
    NeedsReset { env: String },
    #[error(
        "{env}: copy {copy}'s episode ended at step {step} of the {steps} replayed (a resumed actor's rows are of a current episode)"
    )]
    ReplayEnded {
        env: String,
        copy: usize,
        step: usize,
        steps: usize,
    },
    #[error("vectorised env needs at least one copy, got {0}")]
    NoCopies(usize),
}
