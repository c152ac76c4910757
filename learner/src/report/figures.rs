//! The paper's Figures 1 and 2 from the RL runs' evaluation logs, one panel per dataset, each curve the
//! mean over seeds at every evaluation:
//! 1. `figure1.svg`: true return and learned-reward return of PRC, naive and KL during training, each
//!    scaled to [0, 1] over its own run (solid: true, dashed: û), so that the two trends of one method
//!    can be compared: where they move together the learned reward was a safe guide (effective
//!    pessimism), where û climbs while the true return falls the policy exploits û's errors;
//! 2. `figure2.svg`: the learned-reward return itself, PRC against naive and KL (how hard RL is on the
//!    constrained action space, measured on the reward it optimises).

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
        _ => RGBColor(44, 160, 44),
    }
}

fn label(m: Method) -> &'static str {
    match m {
        Method::Prc => "PRC",
        Method::Naive => "naive",
        _ => "KL",
    }
}

/// Per dataset and RL method: (env steps, mean true score, mean learned return) over seeds.
type Curves = BTreeMap<DatasetKey, BTreeMap<usize, Vec<(f64, f64, Option<f64>)>>>;

/// Per dataset, RL method and env step: every seed's (true score, learned return).
type BySeed = BTreeMap<DatasetKey, BTreeMap<usize, BTreeMap<u64, Vec<(f64, Option<f64>)>>>>;

fn curves(runs: &[SeedRun]) -> Result<Curves> {
    let mut acc: BySeed = BTreeMap::new();
    for r in runs {
        let key = dataset_of(&r.results)?;
        for (i, m) in RL.iter().enumerate() {
            let log = r.dir.join(m.name()).join("eval.csv");
            if !log.is_file() {
                continue;
            }
            for e in crate::run::eval_log::read(&log)? {
                acc.entry(key.clone())
                    .or_default()
                    .entry(i)
                    .or_default()
                    .entry(e.steps)
                    .or_default()
                    .push((e.score, e.learned_return_mean));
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
                        .into_iter()
                        .map(|(s, v)| {
                            let n = v.len() as f64;
                            let score = v.iter().map(|x| x.0).sum::<f64>() / n;
                            let learned: Option<Vec<f64>> = v.iter().map(|x| x.1).collect();
                            let learned = learned.map(|l| l.iter().sum::<f64>() / n);
                            (s as f64, score, learned)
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
    let curves = curves(runs)?;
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
