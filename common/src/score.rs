//! D4RL reference scores (docs/envs.md): `REF_MIN/MAX_SCORE` of the v0 random and expert policies, which D4RL
//! also uses for v1 and v2 datasets. Papers report 100 × the normalised score.

use crate::env::Task;

/// (REF_MIN_SCORE, REF_MAX_SCORE) of a task.
pub fn reference_returns(task: Task) -> (f64, f64) {
    match task {
        Task::Hopper => (-20.272305, 3234.3),
        Task::HalfCheetah => (-280.178953, 12135.0),
        Task::Walker2d => (1.629008, 4592.3),
    }
}

/// D4RL normalised score × 100 of an undiscounted episode return.
pub fn normalized_score(task: Task, episode_return: f64) -> f64 {
    let (min, max) = reference_returns(task);
    100.0 * (episode_return - min) / (max - min)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn conversions_match_spec_table() {
        // docs/envs.md: score 40 ↔ hopper 1282, halfcheetah 4686, walker2d 1838 (rounded returns).
        assert!((normalized_score(Task::Hopper, 1282.0) - 40.0).abs() < 0.02);
        assert!((normalized_score(Task::HalfCheetah, 4686.0) - 40.0).abs() < 0.01);
        assert!((normalized_score(Task::Walker2d, 1838.0) - 40.0).abs() < 0.02);
        assert_eq!(normalized_score(Task::Hopper, -20.272305), 0.0);
        assert!((normalized_score(Task::Walker2d, 4592.3) - 100.0).abs() < 1e-12);
    }
}
