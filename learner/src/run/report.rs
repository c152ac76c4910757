//! What a run leaves behind: `metrics.jsonl` (one line per log interval) with TensorBoard event files
//! beside it, `eval.csv`, plots (SVG) and `summary.json` (written atomically).

use prc_common::output::Existing;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use plotters::prelude::*;
use serde::Serialize;

use super::tensorboard::EventFile;

/// `metrics.jsonl` and, beside it, the same numbers as TensorBoard scalars (`GROUP/KEY` at the line's
/// step), both flushed with every line.
pub struct MetricsLog {
    out: BufWriter<File>,
    path: PathBuf,
    events: EventFile,
    group: &'static str,
    step_key: &'static str,
}

impl MetricsLog {
    /// `resumed_at`: the step a resumed run appends from (None starts both logs afresh). Each line's
    /// step is its number `step_key`; its other numbers are the scalars `group/KEY`.
    pub fn create(
        path: &Path,
        resumed_at: Option<u64>,
        group: &'static str,
        step_key: &'static str,
    ) -> Result<Self> {
        let append = resumed_at.is_some();
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(append)
            .write(true)
            .truncate(!append)
            .open(path)
            .with_context(|| format!("{}: cannot open for writing", path.display()))?;
        let dir = path.parent().unwrap_or(Path::new("."));
        Ok(MetricsLog {
            out: BufWriter::new(file),
            path: path.to_path_buf(),
            events: EventFile::create(dir, resumed_at)?,
            group,
            step_key,
        })
    }

    pub fn write<T: Serialize>(&mut self, line: &T) -> Result<()> {
        serde_json::to_writer(&mut self.out, line)?;
        self.out.write_all(b"\n")?;
        self.out
            .flush()
            .with_context(|| format!("{}: write failed", self.path.display()))?;
        let (group, step_key) = (self.group, self.step_key);
        self.scalars(group, step_key, line)
    }

    /// The numbers of `line` (nested ones as `a/b`) as TensorBoard scalars `group/KEY` at its number
    /// `step_key`, without a line in `metrics.jsonl` (an online run's evaluations are in `eval.csv`).
    pub fn scalars<T: Serialize>(&mut self, group: &str, step_key: &str, line: &T) -> Result<()> {
        let value = serde_json::to_value(line)?;
        let Some(step) = value.get(step_key).and_then(serde_json::Value::as_u64) else {
            anyhow::bail!("a metrics line without its step '{step_key}'");
        };
        let mut numbers = vec![];
        flatten_numbers("", &value, &mut numbers);
        for (key, v) in numbers {
            if key != step_key {
                self.events.scalar(&format!("{group}/{key}"), step, v)?;
            }
        }
        self.events.flush()
    }
}

fn flatten_numbers(prefix: &str, v: &serde_json::Value, out: &mut Vec<(String, f64)>) {
    match v {
        serde_json::Value::Number(n) => out.extend(n.as_f64().map(|x| (prefix.to_string(), x))),
        serde_json::Value::Object(m) => {
            for (k, v) in m {
                let key = if prefix.is_empty() {
                    k.clone()
                } else {
                    format!("{prefix}/{k}")
                };
                flatten_numbers(&key, v, out);
            }
        }
        _ => {}
    }
}

/// A named series of (x, y) points.
pub struct Series<'a> {
    pub name: &'a str,
    pub points: Vec<(f64, f64)>,
    pub color: RGBColor,
    /// Drawn dashed (a second quantity of the same method in one panel).
    pub dashed: bool,
}

/// One chart of a figure: a title, axis names and its series.
pub struct Panel<'a> {
    pub title: &'a str,
    pub x_label: &'a str,
    pub y_label: &'a str,
    pub series: Vec<Series<'a>>,
}

/// Line plot of several series to an SVG file.
pub fn line_plot(
    path: &Path,
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[Series],
) -> Result<()> {
    if series.iter().all(|s| s.points.is_empty()) {
        return Ok(());
    }
    register_font();
    written_whole(path, |tmp| {
        let root = SVGBackend::new(tmp, (900, 540)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| anyhow::anyhow!("{e:?}"))?;
        draw_panel(&root, title, x_label, y_label, series)?;
        root.present()
            .map_err(|e| anyhow::anyhow!("{}: {e:?}", path.display()))
    })
}

/// Panels side by side in one SVG file under a common title.
pub fn panel_plot(path: &Path, title: &str, panels: &[Panel]) -> Result<()> {
    grid_plot(path, title, panels.len().max(1), panels)
}

/// Panels in rows of `cols`, in one SVG file under a common title.
pub fn grid_plot(path: &Path, title: &str, cols: usize, panels: &[Panel]) -> Result<()> {
    let size = grid_size(cols, panels.len());
    written_whole(path, |tmp| {
        draw_grid(
            SVGBackend::new(tmp, size).into_drawing_area(),
            title,
            cols,
            panels,
        )
    })
}

/// The figure as `STEM.svg` and `STEM.png`; returns the two files.
pub fn figure(stem: &Path, title: &str, cols: usize, panels: &[Panel]) -> Result<Vec<PathBuf>> {
    let svg = stem.with_extension("svg");
    grid_plot(&svg, title, cols, panels)?;
    let png = stem.with_extension("png");
    let size = grid_size(cols, panels.len());
    written_whole(&png, |tmp| {
        draw_grid(
            BitMapBackend::new(tmp, size).into_drawing_area(),
            title,
            cols,
            panels,
        )
    })?;
    Ok(vec![svg, png])
}

fn grid_size(cols: usize, n: usize) -> (u32, u32) {
    let cols = cols.max(1);
    let rows = n.div_ceil(cols).max(1);
    (620 * cols as u32, 40 + 520 * rows as u32)
}

/// Draws into a hidden file beside `path` (same extension: the bitmap backend picks its encoder from
/// it) and renames it over `path` only once it is complete; as every output (`prc_common::output`),
/// it replaces a regular file only, never a directory, fifo or device.
fn written_whole(path: &Path, draw: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
    let pending = prc_common::output::PendingFile::create(path, Existing::Replace)?;
    draw(pending.path())?;
    Ok(pending.commit()?)
}

/// Registers the font every figure's text is measured and drawn with, once. It is compiled in (DejaVu
/// Sans, `learner/assets/`, under its own free licence): the bitmap backend draws text only with a
/// registered font, and a machine need not have any.
pub(crate) fn register_font() {
    static FONT: std::sync::Once = std::sync::Once::new();
    FONT.call_once(|| {
        static DEJAVU_SANS: &[u8] = include_bytes!("../../assets/DejaVuSans.ttf");
        if plotters::style::register_font("sans-serif", FontStyle::Normal, DEJAVU_SANS).is_err() {
            tracing::error!("the compiled-in font does not parse; figures will fail");
        }
    });
}

fn draw_grid<DB: DrawingBackend>(
    root: DrawingArea<DB, plotters::coord::Shift>,
    title: &str,
    cols: usize,
    panels: &[Panel],
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    register_font();
    let cols = cols.max(1);
    let rows = panels.len().div_ceil(cols).max(1);
    root.fill(&WHITE).map_err(|e| anyhow::anyhow!("{e:?}"))?;
    let root = root
        .titled(title, ("sans-serif", 24))
        .map_err(|e| anyhow::anyhow!("{e:?}"))?;
    for (area, p) in root.split_evenly((rows, cols)).iter().zip(panels) {
        if p.series.iter().any(|s| !s.points.is_empty()) {
            draw_panel(area, p.title, p.x_label, p.y_label, &p.series)?;
        }
    }
    root.present().map_err(|e| anyhow::anyhow!("{e:?}"))?;
    Ok(())
}

/// The x and y ranges of the series' finite points (an x range at least 1 wide); None without any.
fn finite_extent(series: &[Series]) -> Option<(f64, f64, f64, f64)> {
    let all = series.iter().flat_map(|s| s.points.iter().copied());
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for (x, y) in all.filter(|(x, y)| x.is_finite() && y.is_finite()) {
        x0 = x0.min(x);
        x1 = x1.max(x);
        y0 = y0.min(y);
        y1 = y1.max(y);
    }
    if x0 > x1 {
        return None;
    }
    if x1 <= x0 {
        x1 = x0 + 1.0;
    }
    Some((x0, x1, y0, y1))
}

fn draw_panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, plotters::coord::Shift>,
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[Series],
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let err = |e| anyhow::anyhow!("{e:?}");
    let Some((x0, x1, y0, y1)) = finite_extent(series) else {
        return Ok(());
    };
    let pad = ((y1 - y0) * 0.05).max(1e-3);
    // Enough decimals that a narrow axis (a [0, 1] scale) keeps distinct labels.
    let y_decimals = match y1 - y0 {
        s if s < 2.0 => 2,
        s if s < 20.0 => 1,
        _ => 0,
    };
    let mut chart = ChartBuilder::on(area)
        .caption(title, ("sans-serif", 20))
        .margin(16)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(x0..x1, (y0 - pad)..(y1 + pad))
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_desc(x_label)
        .y_desc(y_label)
        .x_label_formatter(&|x| format!("{x:.0}"))
        .y_label_formatter(&|y| format!("{y:.*}", y_decimals))
        .draw()
        .map_err(err)?;
    for s in series {
        let color = s.color;
        let points = s
            .points
            .iter()
            .copied()
            .filter(|(x, y)| x.is_finite() && y.is_finite());
        let legend = if s.dashed {
            chart
                .draw_series(DashedLineSeries::new(points, 8, 5, color.stroke_width(2)))
                .map_err(err)?
        } else {
            chart
                .draw_series(LineSeries::new(points, color.stroke_width(2)))
                .map_err(err)?
        };
        if !s.name.is_empty() {
            let dashed = s.dashed;
            legend.label(s.name).legend(move |(x, y)| {
                let style = color.stroke_width(2);
                if dashed {
                    PathElement::new(vec![(x, y), (x + 8, y)], style)
                } else {
                    PathElement::new(vec![(x, y), (x + 20, y)], style)
                }
            });
        }
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(err)?;
    Ok(())
}

/// Writes `value` as pretty JSON, as one atomic output (see `prc_common::output`).
pub fn write_json_atomic<T: Serialize>(path: &Path, value: &T, existing: Existing) -> Result<()> {
    let bytes = serde_json::to_vec_pretty(value)?;
    Ok(prc_common::output::write_file(path, existing, &bytes)?)
}

/// Deserialises an f64 that a NaN was written as (serde_json writes NaN as null).
pub fn f64_or_nan<'de, D: serde::Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    use serde::Deserialize;
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}
