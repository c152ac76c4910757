//! What every run shares: evaluation, reports, plots and tables, progress bars, the run-directory lock,
//! signals.

pub mod checkpoint;
pub mod eval;
pub mod eval_log;
pub mod interrupt;
pub mod lock;
pub mod progress;
pub mod report;
pub mod schedule;
pub mod stage;
pub mod table;
pub mod tensorboard;
pub mod video;
