//! The pipeline's outputs a person reads: the printed table (ours beside the paper's) and one
//! comparison figure of every method's evaluations.

use std::path::Path;

use anyhow::Result;
use plotters::style::RGBColor;

use super::{Method, Results};
use crate::run::eval_log::EvalRecord;
use crate::run::report::{Panel, Series, panel_plot};

fn color(m: Method) -> RGBColor {
    match m {
        Method::Bc => RGBColor(127, 127, 127),
        Method::Naive => RGBColor(255, 127, 14),
        Method::Kl => RGBColor(44, 160, 44),
        Method::Ipl => RGBColor(148, 103, 189),
        Method::RmIql => RGBColor(140, 86, 75),
        Method::Prc => RGBColor(214, 39, 40),
        Method::OracleIql => RGBColor(31, 119, 180),
        Method::PpoPref => RGBColor(23, 190, 207),
        Method::PpoTrue => RGBColor(188, 189, 34),
    }
}

/// The true reward's held-out accuracy, as the table names it.
pub fn ceiling(accuracy: Option<f64>) -> String {
    match accuracy {
        Some(a) => format!("true-reward ceiling {:.1} %", 100.0 * a),
        None => "no true-reward ceiling: every held-out pair is \"equal\"".into(),
    }
}

/// Given labels' agreement with the dataset's true reward, as the table says it (nothing for the
/// dataset's own synthetic labels).
pub fn agreement(agreement: Option<f64>) -> String {
    agreement.map_or(String::new(), |a| {
        format!(
            "; the labels agree with the dataset's true reward on {:.1} % of the pairs with a preference",
            100.0 * a
        )
    })
}

fn f1(v: f64) -> String {
    if v.is_finite() {
        format!("{v:.1}")
    } else {
        "-".into()
    }
}

/// The results as a text table: the dataset and step 1 above, one row per method with best, final and
/// selected-by-own-reward scores, and the paper's score for the same dataset where it has one.
pub fn table(r: &Results) -> String {
    let mut out = format!(
        "{} {} dataset: {} transitions, mean episode return {:.1} (D4RL score {:.1})\n\
         reward model: held-out preference accuracy {:.1} % ({}){}\n",
        r.env,
        r.kind,
        r.dataset_transitions,
        r.dataset_mean_return,
        r.dataset_score,
        100.0 * r.reward_heldout_accuracy,
        ceiling(r.true_reward_heldout_accuracy),
        agreement(r.labels_true_reward_agreement)
    );
    let rows: Vec<Vec<String>> = r
        .rows
        .iter()
        .map(|m| {
            vec![
                m.label.clone(),
                f1(m.best_score),
                f1(m.final_score),
                f1(m.selected_score),
                f1(m.best_return),
                m.paper
                    .map_or_else(|| "-".into(), |(mean, std)| format!("{mean:.1} ± {std:.1}")),
            ]
        })
        .collect();
    out += &crate::run::table::render(
        &[
            "method",
            "best",
            "final",
            "selected",
            "best return",
            "paper (best)",
        ],
        &rows,
    );
    out += "scores: D4RL normalised; best and final evaluation on the true reward; selected: the \
            evaluation its own reward ranked highest (what a user without the true reward would pick)\n";
    out
}

/// `comparison.svg`: every method's true score against its steps (the RL methods in env steps, the
/// offline ones in gradient steps), BC as a flat line in both, and the RL methods' learned-reward return
/// beside (the paper's Figure 1 for this dataset).
pub fn comparison_plot(path: &Path, r: &Results) -> Result<()> {
    let mut rl = Vec::new();
    let mut offline = Vec::new();
    let mut learned = Vec::new();
    let bc = r.rows.iter().find(|m| m.method == Method::Bc);
    let mut rl_end = 0.0f64;
    let mut offline_end = 0.0f64;
    for m in &r.rows {
        let Some(dir) = &m.run_dir else { continue };
        let evals: Vec<EvalRecord> = crate::run::eval_log::read(&dir.join("eval.csv"))?;
        let points: Vec<(f64, f64)> = evals.iter().map(|e| (e.steps as f64, e.score)).collect();
        let end = points.last().map_or(0.0, |p| p.0);
        let series = Series {
            name: &m.label,
            points,
            color: color(m.method),
            dashed: false,
        };
        if m.method.is_rl() {
            rl_end = rl_end.max(end);
            rl.push(series);
            learned.push(Series {
                name: &m.label,
                points: evals
                    .iter()
                    .filter_map(|e| Some((e.steps as f64, e.learned_return_mean?)))
                    .collect(),
                color: color(m.method),
                dashed: false,
            });
        } else {
            offline_end = offline_end.max(end);
            offline.push(series);
        }
    }
    if let Some(bc) = bc {
        for (panel, end) in [(&mut rl, rl_end), (&mut offline, offline_end)] {
            panel.push(Series {
                name: "BC (π_b⁰)",
                points: vec![(0.0, bc.best_score), (end, bc.best_score)],
                color: color(Method::Bc),
                dashed: false,
            });
        }
    }
    panel_plot(
        path,
        &format!("{} {}: seed {}", r.env, r.kind, r.seed),
        &[
            Panel {
                title: "RL on û: true score",
                x_label: "env steps",
                y_label: "D4RL score",
                series: rl,
            },
            Panel {
                title: "RL on û: return under û + offset",
                x_label: "env steps",
                y_label: "learned return",
                series: learned,
            },
            Panel {
                title: "offline: true score",
                x_label: "gradient steps",
                y_label: "D4RL score",
                series: offline,
            },
        ],
    )
}
