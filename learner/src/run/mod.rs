//! What every run shares: evaluation, reports, plots and tables, the run-directory lock, signals.

pub mod eval;
pub mod eval_log;
pub mod interrupt;
pub mod lock;
pub mod report;
pub mod table;
