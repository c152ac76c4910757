//! `prc-learner report DIR…`: Table 1 of the paper from finished runs. It reads every `results.json` a
//! pipeline or a sweep wrote under the directories (one per dataset and seed), groups them by dataset,
//! and writes the table three times (best evaluation, the paper's protocol; final evaluation; the
//! evaluation each method's own reward selected) as Markdown, CSV and JSON, with an aggregate over all
//! datasets (mean and interquartile mean with stratified-bootstrap 95 % intervals, as `rliable` does),
//! and the figures ([`figures`]).
//!
//! Cells are mean ± sample std over seeds with the seed count; a missing cell is shown as missing,
//! never as 0, and a column's sum total only when all nine datasets are there.

pub mod figures;
pub mod stats;

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use prc_common::env::{EnvId, Task};
use prc_common::output::Existing;
use serde::Serialize;

use crate::pipeline::paper::{self, TABLE_1};
use crate::pipeline::{Method, Results};

/// The table's columns in the paper's order.
pub const COLUMNS: [Method; 7] = [
    Method::OracleIql,
    Method::Prc,
    Method::Bc,
    Method::Naive,
    Method::Kl,
    Method::Ipl,
    Method::RmIql,
];

/// The paper's column headers.
pub fn header(m: Method) -> &'static str {
    match m {
        Method::OracleIql => "Oracle",
        Method::Prc => "PRC",
        Method::Bc => "BC",
        Method::Naive => "naive",
        Method::Kl => "KL",
        Method::Ipl => "IPL",
        Method::RmIql => "RM",
        Method::PpoPref => "PPO (û)",
        Method::PpoTrue => "PPO (true-reward fit)",
    }
}

/// One column of the table: a method, or a method at one value of a sweep's ablation.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Column {
    pub method: Method,
    /// The ablation value (`r = 0.3`), as the runs' rows name it.
    pub variant: Option<String>,
}

impl Column {
    pub fn header(&self) -> String {
        match &self.variant {
            Some(v) => format!("{} {v}", header(self.method)),
            None => header(self.method).to_string(),
        }
    }

    /// The CSV's method field: `prc`, or `prc (r = 0.3)`.
    pub fn name(&self) -> String {
        match &self.variant {
            Some(v) => format!("{} ({v})", self.method.name()),
            None => self.method.name().to_string(),
        }
    }
}

/// The columns the runs have: [`COLUMNS`], each method with an ablation replaced by one column per
/// value (in the order the runs list them; the method's plain column too where some run has it).
pub fn columns(runs: &[SeedRun]) -> Vec<Column> {
    let mut out = vec![];
    for m in COLUMNS {
        let mut variants: Vec<Option<String>> = vec![];
        for row in runs
            .iter()
            .flat_map(|r| &r.results.rows)
            .filter(|x| x.method == m)
        {
            if !variants.contains(&row.variant) {
                variants.push(row.variant.clone());
            }
        }
        if variants.is_empty() {
            variants.push(None);
        }
        // The plain column first.
        variants.sort_by_key(|v| v.is_some());
        out.extend(
            variants
                .into_iter()
                .map(|variant| Column { method: m, variant }),
        );
    }
    out
}

fn no_ablation(columns: &[Column]) -> bool {
    columns.iter().all(|c| c.variant.is_none())
}

/// Two-step methods (a learned reward, then RL on it): the ones a row's mark compares.
fn two_step(m: Method) -> bool {
    matches!(m, Method::Prc | Method::Naive | Method::Kl | Method::RmIql)
}

/// The three scores of a row of a run's table.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Metric {
    Best,
    Final,
    Selected,
}

impl Metric {
    pub const ALL: [Metric; 3] = [Metric::Best, Metric::Final, Metric::Selected];
    pub fn name(self) -> &'static str {
        match self {
            Metric::Best => "best",
            Metric::Final => "final",
            Metric::Selected => "selected",
        }
    }
    fn about(self) -> &'static str {
        match self {
            Metric::Best => "the best evaluation during training (the paper's protocol)",
            Metric::Final => "the final evaluation",
            Metric::Selected => {
                "the evaluation each method's own reward ranked highest (what a user without the true reward would pick)"
            }
        }
    }
}

/// One dataset and seed's results, found under a report directory.
pub struct SeedRun {
    pub results: Results,
    /// The directory of `results.json`: its method runs are `DIR/<method>/`.
    pub dir: PathBuf,
}

/// A dataset of the table: its task and kind.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct DatasetKey {
    /// Position among the paper's nine (others after, by name).
    pub order: usize,
    pub task: Task,
    pub kind: String,
}

impl Ord for DatasetKey {
    fn cmp(&self, o: &Self) -> std::cmp::Ordering {
        (self.order, self.task as u8, &self.kind).cmp(&(o.order, o.task as u8, &o.kind))
    }
}

impl PartialOrd for DatasetKey {
    fn partial_cmp(&self, o: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(o))
    }
}

impl DatasetKey {
    pub fn label(&self) -> String {
        format!("{} {}", task_name(self.task), self.kind)
    }
}

pub fn task_name(t: Task) -> &'static str {
    match t {
        Task::HalfCheetah => "HalfCheetah",
        Task::Hopper => "Hopper",
        Task::Walker2d => "Walker2d",
    }
}

/// Every `results.json` under `dirs` (recursively), one per (env, kind, data seed, seed): a run found
/// twice counts once.
pub fn collect(dirs: &[PathBuf]) -> Result<Vec<SeedRun>> {
    let mut files = Vec::new();
    for d in dirs {
        if !d.is_dir() {
            bail!("{}: not a directory", d.display());
        }
        find_results(d, &mut files)?;
    }
    let mut seen = std::collections::HashSet::new();
    let mut runs = Vec::new();
    for f in files {
        let text = prc_common::input::read_to_string(&f)?;
        let results: Results = serde_json::from_str(&text)
            .with_context(|| format!("{}: not a pipeline results file", f.display()))?;
        check_results(&results, &f)?;
        let key = (
            results.env.clone(),
            results.kind.clone(),
            results.data_seed,
            results.seed,
        );
        if seen.insert(key) {
            runs.push(SeedRun {
                results,
                dir: f.parent().expect("a file has a parent").to_path_buf(),
            });
        }
    }
    Ok(runs)
}

/// The largest magnitude a D4RL score (100 = expert) or a return can have in a table: far beyond any
/// real run, small enough that every sum, mean and plot range over them stays finite.
pub const MAX_SCORE: f64 = 1e4;
pub const MAX_RETURN: f64 = 1e7;

/// A name that goes into the table's rows, file names and Markdown: letters, digits and `._+-`.
fn is_name(s: &str) -> bool {
    !s.is_empty()
        && s.len() <= 64
        && s.chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '+' | '-'))
}

/// Refuses a results file whose names or values no run writes, naming the file and the field.
fn check_results(r: &Results, file: &Path) -> Result<()> {
    let at = |what: String| anyhow::anyhow!("{}: {what}", file.display());
    r.env
        .parse::<EnvId>()
        .map_err(|e| at(format!("env {:?}: {e}", r.env)))?;
    if !is_name(&r.kind) {
        return Err(at(format!(
            "kind {:?}: expected a name of letters, digits and ._+- (at most 64)",
            r.kind
        )));
    }
    let bounded = |what: &str, v: f64, max: f64| {
        if v.is_nan() || v.abs() <= max {
            Ok(())
        } else {
            Err(at(format!(
                "{what} {v:e}: outside ±{max:e}, what no run can score"
            )))
        }
    };
    bounded("dataset_score", r.dataset_score, MAX_SCORE)?;
    bounded("dataset_mean_return", r.dataset_mean_return, MAX_RETURN)?;
    for row in &r.rows {
        let m = row.method.name();
        if row.label.chars().any(|c| c.is_control() || c == '|') {
            return Err(at(format!(
                "{m}: label {:?} holds a control character or |",
                row.label
            )));
        }
        for (what, v) in [
            ("best_score", row.best_score),
            ("final_score", row.final_score),
            ("selected_score", row.selected_score),
        ] {
            bounded(&format!("{m} {what}"), v, MAX_SCORE)?;
        }
        for (what, v) in [
            ("best_return", row.best_return),
            ("final_return", row.final_return),
            ("selected_return", row.selected_return),
        ] {
            bounded(&format!("{m} {what}"), v, MAX_RETURN)?;
        }
    }
    Ok(())
}

fn find_results(dir: &Path, out: &mut Vec<PathBuf>) -> Result<()> {
    let mut entries: Vec<_> = std::fs::read_dir(dir)
        .with_context(|| format!("{}: cannot list", dir.display()))?
        .filter_map(|e| e.ok())
        .collect();
    entries.sort_by_key(|e| e.file_name());
    for e in entries {
        let path = e.path();
        let Ok(ty) = e.file_type() else { continue };
        if ty.is_dir() {
            // Checkpoints and models hold no results; skipping them keeps a big sweep's walk short.
            let name = e.file_name();
            if name != "checkpoints" && name != "models" && name != "snapshots" {
                find_results(&path, out)?;
            }
        } else if e.file_name() == "results.json" {
            out.push(path);
        }
    }
    Ok(())
}

/// The dataset a run belongs to.
pub fn dataset_of(r: &Results) -> Result<DatasetKey> {
    let env: EnvId = r
        .env
        .parse()
        .map_err(|e| anyhow::anyhow!("results of env {}: {e}", r.env))?;
    let order = TABLE_1
        .iter()
        .position(|row| row.task == env.task && row.kind == r.kind)
        .unwrap_or(TABLE_1.len());
    Ok(DatasetKey {
        order,
        task: env.task,
        kind: r.kind.clone(),
    })
}

/// One cell: the scores of every seed, and the paper's value.
#[derive(Clone, Debug, Serialize)]
pub struct Cell {
    pub seeds: Vec<u64>,
    pub scores: Vec<f64>,
    pub mean: Option<f64>,
    pub std: Option<f64>,
    pub paper_mean: Option<f64>,
    pub paper_std: Option<f64>,
    /// Ours minus the paper's.
    pub difference: Option<f64>,
}

/// One row: a dataset and its cells in the table's column order.
#[derive(Clone, Debug, Serialize)]
pub struct Row {
    pub dataset: String,
    pub env: String,
    pub kind: String,
    pub cells: Vec<Cell>,
    /// The best two-step method by mean (none when no two-step cell is there).
    pub best_two_step: Option<String>,
}

/// One metric's table.
#[derive(Clone, Debug, Serialize)]
pub struct Table {
    pub metric: Metric,
    /// The columns, written only when an ablation made them other than [`COLUMNS`].
    #[serde(skip_serializing_if = "no_ablation")]
    pub columns: Vec<Column>,
    pub rows: Vec<Row>,
    /// Per column: the sum of the means when every one of the paper's nine datasets has the cell.
    pub totals: Vec<Option<f64>>,
    /// Per column: how many of the nine datasets it has.
    pub datasets_present: Vec<usize>,
    pub paper_totals: Vec<f64>,
    /// Per column: IQM and mean over every (dataset, seed) score, with 95 % bootstrap intervals.
    pub aggregate: Vec<Option<stats::Aggregate>>,
    /// The program revisions behind the table's runs, with how many runs each made ("unrecorded" for
    /// results written before revisions were recorded).
    pub revisions: Vec<(String, usize)>,
}

/// `rev (n runs), ...`.
pub fn revision_list(revs: &[(String, usize)]) -> String {
    revs.iter()
        .map(|(r, n)| format!("{r} ({n} run{})", if *n == 1 { "" } else { "s" }))
        .collect::<Vec<_>>()
        .join(", ")
}

/// The revisions of `runs`' results, most runs first.
pub fn revisions(runs: &[SeedRun]) -> Vec<(String, usize)> {
    let mut counts: BTreeMap<String, usize> = BTreeMap::new();
    for r in runs {
        let rev = if r.results.revision.is_empty() {
            "unrecorded".to_string()
        } else {
            r.results.revision.clone()
        };
        *counts.entry(rev).or_default() += 1;
    }
    let mut out: Vec<(String, usize)> = counts.into_iter().collect();
    out.sort_by(|a, b| b.1.cmp(&a.1).then_with(|| a.0.cmp(&b.0)));
    out
}

fn score_of(m: &crate::pipeline::MethodResult, metric: Metric) -> f64 {
    match metric {
        Metric::Best => m.best_score,
        Metric::Final => m.final_score,
        Metric::Selected => m.selected_score,
    }
}

/// One cell: column `col`'s `metric` score on every seed run of the dataset `key`.
fn cell(seed_runs: &[&SeedRun], key: &DatasetKey, col: &Column, metric: Metric) -> Cell {
    let m = col.method;
    let mut seeds = Vec::new();
    let mut scores = Vec::new();
    for r in seed_runs {
        if let Some(row) = r
            .results
            .rows
            .iter()
            .find(|x| x.method == m && x.variant == col.variant)
        {
            let s = score_of(row, metric);
            if s.is_finite() {
                seeds.push(r.results.seed);
                scores.push(s);
            }
        }
    }
    let paper = paper::score(key.task, &key.kind, m.name());
    // A sample std needs two seeds; one seed's cell has none rather than a 0.
    let (mean, std) = match scores.len() {
        0 => (None, None),
        n => {
            let (mean, std, _, _) = crate::run::table::stats(&scores);
            (Some(mean), (n > 1).then_some(std))
        }
    };
    Cell {
        seeds,
        scores,
        mean,
        std,
        paper_mean: paper.map(|p| p.0),
        paper_std: paper.map(|p| p.1),
        difference: mean.zip(paper).map(|(m, p)| m - p.0),
    }
}

/// Builds the table of one metric from the runs.
/// The runs by dataset; the paper's nine always have an entry (missing ones show as missing).
fn by_dataset(runs: &[SeedRun]) -> Result<BTreeMap<DatasetKey, Vec<&SeedRun>>> {
    let mut by_set: BTreeMap<DatasetKey, Vec<&SeedRun>> = BTreeMap::new();
    for r in runs {
        by_set.entry(dataset_of(&r.results)?).or_default().push(r);
    }
    for row in TABLE_1.iter() {
        let key = DatasetKey {
            order: TABLE_1
                .iter()
                .position(|r| r.task == row.task && r.kind == row.kind)
                .expect("listed"),
            task: row.task,
            kind: row.kind.into(),
        };
        by_set.entry(key).or_default();
    }
    Ok(by_set)
}

/// Per column: the sum of the means when every one of the paper's nine datasets has the cell, and how
/// many of the nine have it.
fn column_totals(rows: &[Row], columns: usize) -> (Vec<Option<f64>>, Vec<usize>) {
    let nine = |row: &Row| {
        TABLE_1.iter().any(|p| {
            task_name(p.task) == row.dataset.split(' ').next().unwrap_or("") && p.kind == row.kind
        })
    };
    let mut totals = Vec::new();
    let mut present = Vec::new();
    for c in 0..columns {
        let cells: Vec<&Cell> = rows
            .iter()
            .filter(|r| nine(r))
            .map(|r| &r.cells[c])
            .collect();
        let n = cells.iter().filter(|x| x.mean.is_some()).count();
        present.push(n);
        totals.push((n == TABLE_1.len()).then(|| cells.iter().filter_map(|x| x.mean).sum()));
    }
    (totals, present)
}

pub fn table(runs: &[SeedRun], metric: Metric) -> Result<Table> {
    let by_set = by_dataset(runs)?;
    let columns = columns(runs);
    let mut rows = Vec::new();
    let mut per_column: Vec<Vec<Vec<f64>>> = vec![Vec::new(); columns.len()];
    for (key, seed_runs) in &by_set {
        let cells: Vec<Cell> = columns
            .iter()
            .map(|col| cell(seed_runs, key, col, metric))
            .collect();
        for (c, cell) in cells.iter().enumerate() {
            if !cell.scores.is_empty() {
                per_column[c].push(cell.scores.clone());
            }
        }
        let best_two_step = columns
            .iter()
            .zip(&cells)
            .filter(|(col, c)| two_step(col.method) && c.mean.is_some())
            .max_by(|a, b| a.1.mean.unwrap().total_cmp(&b.1.mean.unwrap()))
            .map(|(col, _)| col.header());
        let env = seed_runs
            .first()
            .map_or_else(String::new, |r| r.results.env.clone());
        rows.push(Row {
            dataset: key.label(),
            env,
            kind: key.kind.clone(),
            cells,
            best_two_step,
        });
    }
    let (totals, present) = column_totals(&rows, columns.len());
    let paper_totals = columns
        .iter()
        .map(|column| {
            let col = paper::METHODS
                .iter()
                .position(|m| *m == column.method.name())
                .expect("every column is in the paper");
            TABLE_1.iter().map(|r| r.scores[col].0).sum()
        })
        .collect();
    let aggregate = per_column
        .iter()
        .map(|strata| (!strata.is_empty()).then(|| stats::aggregate(strata, 2000, 0)))
        .collect();
    Ok(Table {
        metric,
        columns,
        rows,
        totals,
        datasets_present: present,
        paper_totals,
        aggregate,
        revisions: revisions(runs),
    })
}

fn signed(v: f64) -> String {
    if v >= 0.0 {
        format!("+{v:.1}")
    } else {
        format!("−{:.1}", -v)
    }
}

/// The table in the paper's layout, Markdown: each cell "mean ± std (n)", then the paper's mean and our
/// difference; the row's best two-step method in bold.
pub fn markdown(t: &Table) -> String {
    let mut out = format!(
        "### {} score\n\nD4RL normalised score of {}; mean ± std over seeds (n = seeds), then the paper's mean and ours minus it. \
         **Bold**: the row's best two-step method (PRC, naive, KL, RM). — : not run.\n\n",
        t.metric.name(),
        t.metric.about()
    );
    out += "| dataset |";
    for col in &t.columns {
        write!(out, " {} |", col.header()).expect("a string");
    }
    out += "\n|---|";
    out += &"---|".repeat(t.columns.len());
    out += "\n";
    for row in &t.rows {
        write!(out, "| {} |", row.dataset).expect("a string");
        for (col, c) in t.columns.iter().zip(&row.cells) {
            let ours = match c.mean {
                Some(mean) => {
                    let v = match c.std {
                        Some(std) => format!("{mean:.1} ± {std:.1}"),
                        None => format!("{mean:.1}"),
                    };
                    let v = if row.best_two_step.as_deref() == Some(col.header().as_str()) {
                        format!("**{v}**")
                    } else {
                        v
                    };
                    format!("{v} ({})", c.scores.len())
                }
                _ => "—".into(),
            };
            let paper = match (c.paper_mean, c.difference) {
                (Some(p), Some(d)) => format!("<br>paper {p:.1} ({})", signed(d)),
                (Some(p), None) => format!("<br>paper {p:.1}"),
                _ => String::new(),
            };
            write!(out, " {ours}{paper} |").expect("a string");
        }
        out += "\n";
    }
    out += "| **sum totals** |";
    for c in 0..t.columns.len() {
        let ours = match t.totals[c] {
            Some(s) => format!("**{s:.1}**"),
            None => format!("— ({}/9 datasets)", t.datasets_present[c]),
        };
        write!(out, " {ours}<br>paper {:.1} |", t.paper_totals[c]).expect("a string");
    }
    out += "\n\nAggregate over every (dataset, seed) run of a column: interquartile mean (IQM) and mean, each with a \
            stratified-bootstrap 95 % interval (2000 resamples of seeds within datasets).\n\n\
            | method | runs | IQM | IQM 95 % CI | mean | mean 95 % CI |\n|---|---|---|---|---|---|\n";
    for (col, a) in t.columns.iter().zip(&t.aggregate) {
        match a {
            Some(a) => writeln!(
                out,
                "| {} | {} | {:.1} | [{:.1}, {:.1}] | {:.1} | [{:.1}, {:.1}] |",
                col.header(),
                a.runs,
                a.iqm,
                a.iqm_ci.0,
                a.iqm_ci.1,
                a.mean,
                a.mean_ci.0,
                a.mean_ci.1
            ),
            None => writeln!(out, "| {} | 0 | — | — | — | — |", col.header()),
        }
        .expect("a string");
    }
    out
}

/// The table as CSV (RFC 4180, through the `csv` crate): one record per (dataset, method), missing
/// values empty.
pub fn csv(t: &Table) -> String {
    let mut out = csv::Writer::from_writer(Vec::new());
    let opt = |v: Option<f64>| v.map_or_else(String::new, |v| format!("{v:.4}"));
    let header = [
        "metric",
        "env",
        "kind",
        "method",
        "n",
        "mean",
        "std",
        "paper_mean",
        "paper_std",
        "difference",
        "seeds",
        "scores",
    ];
    out.write_record(header).expect("in memory");
    for row in &t.rows {
        for (col, c) in t.columns.iter().zip(&row.cells) {
            let seeds: Vec<String> = c.seeds.iter().map(|s| s.to_string()).collect();
            let scores: Vec<String> = c.scores.iter().map(|s| format!("{s:.4}")).collect();
            out.write_record([
                t.metric.name().to_string(),
                row.env.clone(),
                row.kind.clone(),
                col.name(),
                c.scores.len().to_string(),
                opt(c.mean),
                opt(c.std),
                opt(c.paper_mean),
                opt(c.paper_std),
                opt(c.difference),
                seeds.join(" "),
                scores.join(" "),
            ])
            .expect("in memory");
        }
    }
    String::from_utf8(out.into_inner().expect("in memory")).expect("UTF-8 fields")
}

/// What `report` wrote.
pub struct Written {
    pub files: Vec<PathBuf>,
    pub tables: Vec<Table>,
    pub runs: usize,
}

/// Every file a report writes (the figures only where there are runs to draw).
const OUTPUT_FILES: [&str; 9] = [
    "table1.md",
    "table1.csv",
    "table1.json",
    "figure1.svg",
    "figure1.png",
    "figure2.svg",
    "figure2.png",
    "figure3.svg",
    "figure3.png",
];

/// Reads the runs under `dirs` and writes `table1.md`, `table1.csv`, `table1.json` and the figures
/// into `out` (each file replaced atomically).
pub fn write(dirs: &[PathBuf], out: &Path) -> Result<Written> {
    let runs = collect(dirs)?;
    if runs.is_empty() {
        bail!(
            "no results.json under {}: run `prc-learner sweep` or `pipeline` into them first",
            dirs.iter()
                .map(|d| d.display().to_string())
                .collect::<Vec<_>>()
                .join(", ")
        );
    }
    // Every file the report may write is checked before any is: none may be an input, and each may
    // replace only a regular file (a fifo or a directory there is refused, naming it).
    let inputs: Vec<PathBuf> = runs.iter().map(|r| r.dir.join("results.json")).collect();
    let inputs: Vec<&Path> = inputs.iter().map(PathBuf::as_path).collect();
    for name in OUTPUT_FILES {
        prc_common::output::check_file(&out.join(name), Existing::Replace, &inputs)?;
    }
    let tables = Metric::ALL
        .iter()
        .map(|m| table(&runs, *m))
        .collect::<Result<Vec<_>>>()?;
    let (md, csv_text) = render(dirs, &runs, &tables);
    // The whole report is drawn into a hidden staging directory inside `out` first, and its files are
    // moved into place only once every one of them is whole: a failure leaves none of them behind.
    let made_out = !out.exists();
    std::fs::create_dir_all(out)
        .with_context(|| format!("--out {}: cannot create", out.display()))?;
    let (staging, names) = match stage(out, &md, &csv_text, &tables, &runs) {
        Ok(x) => x,
        Err(e) => {
            if made_out {
                let _ = std::fs::remove_dir(out);
            }
            return Err(e);
        }
    };
    let mut files = Vec::new();
    for name in names {
        let dest = out.join(&name);
        prc_common::output::check_file(&dest, Existing::Replace, &inputs)?;
        std::fs::rename(staging.path().join(&name), &dest)
            .with_context(|| format!("{}: cannot write", dest.display()))?;
        files.push(dest);
    }
    Ok(Written {
        files,
        tables,
        runs: runs.len(),
    })
}

/// `table1.md` and `table1.csv`: the three tables under a header naming the runs and the revisions
/// that made them (a table of several is marked, and a warning logged).
fn render(dirs: &[PathBuf], runs: &[SeedRun], tables: &[Table]) -> (String, String) {
    let revs = revisions(runs);
    if revs.len() > 1 {
        tracing::warn!(
            "the runs were made by {} revisions of the program: {}",
            revs.len(),
            revision_list(&revs)
        );
    }
    let mut md = format!(
        "# Table 1, reproduced\n\n{} dataset-seed runs read from {}, made by {}{}.\n\n",
        runs.len(),
        dirs.iter()
            .map(|d| format!("`{}`", d.display()))
            .collect::<Vec<_>>()
            .join(", "),
        if revs.len() > 1 {
            "**several revisions** of prc: "
        } else {
            "prc "
        },
        revision_list(&revs)
    );
    let mut csv_text = String::new();
    for (i, t) in tables.iter().enumerate() {
        md += &markdown(t);
        md += "\n";
        let c = csv(t);
        csv_text += if i == 0 {
            &c
        } else {
            c.split_once('\n').map_or("", |x| x.1)
        };
    }
    (md, csv_text)
}

/// Writes every file of the report into a new hidden directory inside `out`; returns it (removed when
/// dropped) and the names of the files in it, sorted.
fn stage(
    out: &Path,
    md: &str,
    csv_text: &str,
    tables: &[Table],
    runs: &[SeedRun],
) -> Result<(tempfile::TempDir, Vec<String>)> {
    let staging = tempfile::Builder::new()
        .prefix(".report-staging.")
        .tempdir_in(out)
        .with_context(|| format!("--out {}: cannot write", out.display()))?;
    let dir = staging.path();
    std::fs::write(dir.join("table1.md"), md)?;
    std::fs::write(dir.join("table1.csv"), csv_text)?;
    crate::run::report::write_json_atomic(&dir.join("table1.json"), &tables, Existing::Refuse)?;
    figures::write(runs, dir)?;
    let mut names: Vec<String> = std::fs::read_dir(dir)?
        .map(|e| Ok(e?.file_name().to_string_lossy().into_owned()))
        .collect::<std::io::Result<_>>()?;
    names.sort();
    Ok((staging, names))
}
