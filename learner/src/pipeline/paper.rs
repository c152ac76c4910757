//! Table 1 of the PRC paper (Xu et al., "Two-Step Offline Preference-Based Reinforcement Learning with
//! Constrained Actions", ICLR 2025 submission): D4RL normalised scores, the best evaluation during
//! training, mean ± std over runs, on the D4RL v2 datasets. Printed beside a pipeline's own row for the
//! same task and kind (ours are on datasets this project generates, so they are a reference, not a target).

use prc_common::env::Task;

/// One dataset's row: (mean, std) for each method, in [`METHODS`] order.
pub struct PaperRow {
    pub task: Task,
    pub kind: &'static str,
    pub scores: [(f64, f64); 7],
}

/// The table's columns, as the pipeline names its methods.
pub const METHODS: [&str; 7] = ["oracle-iql", "prc", "bc", "naive", "kl", "ipl", "rm-iql"];

const fn row(task: Task, kind: &'static str, scores: [(f64, f64); 7]) -> PaperRow {
    PaperRow { task, kind, scores }
}

pub const TABLE_1: [PaperRow; 9] = [
    row(
        Task::HalfCheetah,
        "medium",
        [
            (47.3, 0.2),
            (47.0, 0.5),
            (41.7, 1.0),
            (40.1, 0.5),
            (41.9, 0.1),
            (42.7, 0.1),
            (43.2, 0.1),
        ],
    ),
    row(
        Task::HalfCheetah,
        "medium-replay",
        [
            (46.1, 0.1),
            (43.3, 0.2),
            (32.9, 9.2),
            (31.9, 0.8),
            (32.9, 0.9),
            (34.9, 3.1),
            (40.1, 0.7),
        ],
    ),
    row(
        Task::HalfCheetah,
        "medium-expert",
        [
            (92.1, 0.7),
            (78.4, 2.9),
            (44.5, 3.6),
            (40.9, 0.2),
            (40.4, 0.5),
            (41.7, 1.0),
            (48.2, 0.8),
        ],
    ),
    row(
        Task::Hopper,
        "medium",
        [
            (76.1, 1.2),
            (71.0, 7.5),
            (51.4, 3.9),
            (67.5, 2.4),
            (73.5, 4.0),
            (72.4, 7.4),
            (67.2, 0.3),
        ],
    ),
    row(
        Task::Hopper,
        "medium-replay",
        [
            (76.7, 5.3),
            (47.0, 19.5),
            (40.8, 8.5),
            (49.4, 7.4),
            (53.1, 2.2),
            (39.5, 17.5),
            (32.2, 0.4),
        ],
    ),
    row(
        Task::Hopper,
        "medium-expert",
        [
            (113.1, 0.4),
            (100.2, 9.5),
            (46.7, 10.9),
            (67.3, 7.1),
            (71.4, 10.9),
            (76.9, 8.1),
            (97.1, 5.2),
        ],
    ),
    row(
        Task::Walker2d,
        "medium",
        [
            (84.5, 0.3),
            (84.4, 0.8),
            (73.5, 1.7),
            (81.0, 0.8),
            (79.5, 2.1),
            (80.8, 1.6),
            (81.9, 2.5),
        ],
    ),
    row(
        Task::Walker2d,
        "medium-replay",
        [
            (83.1, 2.3),
            (87.9, 6.1),
            (11.6, 0.6),
            (49.8, 7.3),
            (45.4, 0.1),
            (49.3, 3.5),
            (71.8, 6.4),
        ],
    ),
    row(
        Task::Walker2d,
        "medium-expert",
        [
            (111.5, 0.4),
            (110.4, 0.6),
            (95.9, 3.1),
            (93.4, 4.9),
            (92.1, 2.3),
            (107.5, 3.0),
            (105.7, 6.9),
        ],
    ),
];

/// The paper's score of `method` on `task`'s `kind` dataset, when the table has one.
pub fn score(task: Task, kind: &str, method: &str) -> Option<(f64, f64)> {
    let col = METHODS.iter().position(|m| *m == method)?;
    TABLE_1
        .iter()
        .find(|r| r.task == task && r.kind == kind)
        .map(|r| r.scores[col])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_table_sums_to_the_papers_totals() {
        // The paper's "Sum Totals" row: a typo in any cell shows here.
        let totals = [730.5, 669.6, 439.0, 521.3, 530.2, 545.7, 587.4];
        for (col, total) in totals.iter().enumerate() {
            let sum: f64 = TABLE_1.iter().map(|r| r.scores[col].0).sum();
            assert!(
                (sum - total).abs() < 0.05,
                "{}: {sum} vs {total}",
                METHODS[col]
            );
        }
        assert_eq!(score(Task::Hopper, "medium", "prc"), Some((71.0, 7.5)));
        assert_eq!(score(Task::Hopper, "random", "prc"), None);
    }
}
