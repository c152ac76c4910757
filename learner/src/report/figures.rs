//! The paper's Figures 1 and 2 from the RL runs' evaluation logs, one panel per dataset, each curve the
//! mean over seeds at every evaluation:
//! 1. `figure1.svg`: true return and learned-reward return of PRC, naive and KL during training, each
//!    scaled to [0, 1] over its own run (solid: true, dashed: û), so that the two trends of one method
//!    can be compared: where they move together the learned reward was a safe guide (effective
//!    pessimism), where û climbs while the true return falls the policy exploits û's errors;
//! 2. `figure2.svg`: the learned-reward return itself, PRC against naive and KL (how hard RL is on the
//!    constrained action space, measured on the reward it optimises);
//! 3. `figure3.svg`: the true score of PPO on û against PPO on a reward model of the same network
//!    regressed on the true rewards (the sweep's `ppo-pref` and `ppo-true`).
//!
//! Each is also written as PNG.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::Result;
use plotters::style::RGBColor;

use super::{DatasetKey, SeedRun, dataset_of};
use crate::pipeline::Method;
use crate::run::report::{Panel, Series};

const RL: [Method; 3] = [Method::Prc, Method::Naive, Method::Kl];

fn color(m: Method) -> RGBColor {
    match m {
        Method::Prc => RGBColor(214, 39, 40),
        Method::Naive => RGBColor(255, 127, 14),
        Method::PpoPref => RGBColor(31, 119, 180),
        Method::PpoTrue => RGBColor(148, 103, 189),
        _ => RGBColor(44, 160, 44),
    }
}

fn label(m: Method) -> &'static str {
    match m {
        Method::Prc => "PRC",
        Method::Naive => "naive",
        Method::PpoPref => "PPO on û (preferences)",
        Method::PpoTrue => "PPO on the true-reward fit",
        _ => "KL",
    }
}

/// Per dataset and RL method: (env steps, mean true score, mean learned return) over seeds.
type Curves = BTreeMap<DatasetKey, BTreeMap<usize, Vec<(f64, f64, Option<f64>)>>>;

/// Per dataset, RL method and evaluation (its index in the log): every seed's (env steps, true score,
/// learned return). Evaluations are matched by index, not by step: one actor runs asynchronously, so
/// seeds evaluate at slightly different steps (10000 in one, 10008 in another).
type BySeed = BTreeMap<DatasetKey, BTreeMap<usize, BTreeMap<usize, Vec<(u64, f64, Option<f64>)>>>>;

fn curves(runs: &[SeedRun], methods: &[Method]) -> Result<Curves> {
    let mut acc: BySeed = BTreeMap::new();
    for r in runs {
        let key = dataset_of(&r.results)?;
        for (i, m) in methods.iter().enumerate() {
            let log = r.dir.join(m.name()).join("eval.csv");
            if !log.is_file() {
                continue;
            }
            for (k, e) in crate::run::eval_log::read(&log)?.into_iter().enumerate() {
                acc.entry(key.clone())
                    .or_default()
                    .entry(i)
                    .or_default()
                    .entry(k)
                    .or_default()
                    .push((e.steps, e.score, e.learned_return_mean));
            }
        }
    }
    Ok(acc
        .into_iter()
        .map(|(k, methods)| {
            let methods = methods
                .into_iter()
                .map(|(i, steps)| {
                    let points = steps
                        .into_values()
                        .map(|v| {
                            let n = v.len() as f64;
                            let steps = v.iter().map(|x| x.0 as f64).sum::<f64>() / n;
                            let score = v.iter().map(|x| x.1).sum::<f64>() / n;
                            let learned: Option<Vec<f64>> = v.iter().map(|x| x.2).collect();
                            let learned = learned.map(|l| l.iter().sum::<f64>() / n);
                            (steps, score, learned)
                        })
                        .collect();
                    (i, points)
                })
                .collect();
            (k, methods)
        })
        .collect())
}

fn unit(points: Vec<(f64, f64)>) -> Vec<(f64, f64)> {
    let lo = points.iter().map(|p| p.1).fold(f64::INFINITY, f64::min);
    let hi = points.iter().map(|p| p.1).fold(f64::NEG_INFINITY, f64::max);
    let span = if hi > lo { hi - lo } else { 1.0 };
    points
        .into_iter()
        .map(|(x, y)| (x, (y - lo) / span))
        .collect()
}

/// Writes the figures (those with any RL evaluations) into `out`; returns their paths.
pub fn write(runs: &[SeedRun], out: &Path) -> Result<Vec<PathBuf>> {
    let mut files = figures_1_2(runs, out)?;
    files.extend(figure_3(runs, out)?);
    Ok(files)
}

/// `figure3.svg/png`: per dataset, the true score of PPO on û against PPO on the reward model regressed
/// on the true rewards (the held-out R² of that fit in the panel's title): how much of RL's difficulty
/// comes from learning on a preference model rather than from the reward's information.
fn figure_3(runs: &[SeedRun], out: &Path) -> Result<Vec<PathBuf>> {
    let curves = curves(runs, &Method::FIGURE3)?;
    if curves.is_empty() {
        return Ok(Vec::new());
    }
    let mut titles = Vec::new();
    for key in curves.keys() {
        let r2: Vec<f64> = runs
            .iter()
            .filter(|r| dataset_of(&r.results).is_ok_and(|k| &k == key))
            .filter_map(|r| r.results.true_reward_fit_r2)
            .collect();
        titles.push(match r2.len() {
            0 => key.label(),
            n => format!(
                "{} (true-reward fit: held-out R² {:.2})",
                key.label(),
                r2.iter().sum::<f64>() / n as f64
            ),
        });
    }
    let panels: Vec<Panel> = curves
        .values()
        .zip(&titles)
        .map(|(methods, title)| Panel {
            title,
            x_label: "env steps",
            y_label: "D4RL score",
            series: methods
                .iter()
                .map(|(&i, points)| Series {
                    name: label(Method::FIGURE3[i]),
                    points: points.iter().map(|p| (p.0, p.1)).collect(),
                    color: color(Method::FIGURE3[i]),
                    dashed: false,
                })
                .collect(),
        })
        .collect();
    crate::run::report::figure(
        &out.join("figure3"),
        "Figure 3: PPO on the preference reward model against PPO on a reward model regressed on the true rewards",
        panels.len().min(3),
        &panels,
    )
}

fn figures_1_2(runs: &[SeedRun], out: &Path) -> Result<Vec<PathBuf>> {
    let curves = curves(runs, &RL)?;
    if curves.is_empty() {
        return Ok(Vec::new());
    }
    let titles: Vec<String> = curves.keys().map(|k| k.label()).collect();
    let mut fig1 = Vec::new();
    let mut fig2 = Vec::new();
    for ((_, methods), title) in curves.iter().zip(&titles) {
        let mut both = Vec::new();
        let mut learned = Vec::new();
        for (&i, points) in methods {
            let m = RL[i];
            let true_pts: Vec<(f64, f64)> = points.iter().map(|p| (p.0, p.1)).collect();
            let learned_pts: Vec<(f64, f64)> =
                points.iter().filter_map(|p| Some((p.0, p.2?))).collect();
            both.push(Series {
                name: label(m),
                points: unit(true_pts),
                color: color(m),
                dashed: false,
            });
            both.push(Series {
                name: "",
                points: unit(learned_pts.clone()),
                color: color(m),
                dashed: true,
            });
            learned.push(Series {
                name: label(m),
                points: learned_pts,
                color: color(m),
                dashed: false,
            });
        }
        fig1.push(Panel {
            title,
            x_label: "env steps",
            y_label: "scaled return (solid true, dashed û)",
            series: both,
        });
        fig2.push(Panel {
            title,
            x_label: "env steps",
            y_label: "return under û",
            series: learned,
        });
    }
    let cols = fig1.len().min(3);
    let mut files = crate::run::report::figure(
        &out.join("figure1"),
        "Figure 1: true (solid) and learned-reward (dashed) return, each scaled to [0, 1]",
        cols,
        &fig1,
    )?;
    files.extend(crate::run::report::figure(
        &out.join("figure2"),
        "Figure 2: learned-reward return during training",
        cols,
        &fig2,
    )?);
    Ok(files)
}
