//! Progress a person can see: on a terminal, one live bar per running job (steps, steps/s, ETA, the last
//! evaluation) under one shared display, with log lines printed above the bars; elsewhere (CI, files,
//! cluster logs) no bars, and a plain log line every few seconds instead.
//!
//! A job asks for a [`Bar`] and moves it with [`Bar::set`]; whether a bar is drawn or a line is logged is
//! decided once per process: bars when stderr is a terminal and `PRC_PROGRESS` is not `plain`.

use std::io::Write;
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use indicatif::{MultiProgress, ProgressBar, ProgressDrawTarget, ProgressStyle};

/// Seconds between log lines when no bar is drawn.
const LOG_EVERY: Duration = Duration::from_secs(5);

/// The variable that turns the bars off (`plain`; `auto`, the default, draws them on a terminal).
pub const PROGRESS_VARIABLE: &str = "PRC_PROGRESS";

/// Checks `PRC_PROGRESS` once at start: a value it does not know is an error, not ignored.
pub fn check_env() -> Result<(), String> {
    match std::env::var(PROGRESS_VARIABLE) {
        Ok(v) if v == "plain" || v == "auto" => Ok(()),
        Err(std::env::VarError::NotPresent) => Ok(()),
        Ok(v) => Err(format!("{PROGRESS_VARIABLE}={v}: expected plain or auto")),
        Err(std::env::VarError::NotUnicode(v)) => Err(format!(
            "{PROGRESS_VARIABLE}={}: not UTF-8; expected plain or auto",
            v.to_string_lossy()
        )),
    }
}

/// The process's display: `Some` when bars are drawn.
fn display() -> Option<&'static MultiProgress> {
    static DISPLAY: OnceLock<Option<MultiProgress>> = OnceLock::new();
    DISPLAY
        .get_or_init(|| {
            use std::io::IsTerminal;
            let plain = std::env::var("PRC_PROGRESS").is_ok_and(|v| v == "plain");
            (std::io::stderr().is_terminal() && !plain)
                .then(|| MultiProgress::with_draw_target(ProgressDrawTarget::stderr_with_hz(4)))
        })
        .as_ref()
}

/// Whether this process draws bars.
pub fn live() -> bool {
    display().is_some()
}

/// The tracing writer: lines go above the bars when they are drawn, straight to stderr otherwise.
#[derive(Clone, Copy, Default)]
pub struct LogWriter;

impl Write for LogWriter {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        match display() {
            Some(d) => {
                let mut result = Ok(());
                d.suspend(|| result = std::io::stderr().write_all(buf));
                result.map(|()| buf.len())
            }
            None => std::io::stderr().write(buf),
        }
    }

    fn flush(&mut self) -> std::io::Result<()> {
        std::io::stderr().flush()
    }
}

impl<'a> tracing_subscriber::fmt::MakeWriter<'a> for LogWriter {
    type Writer = LogWriter;

    fn make_writer(&'a self) -> LogWriter {
        LogWriter
    }
}

/// One job's progress: `label`, position out of `total` `unit`s.
pub struct Bar {
    bar: Option<ProgressBar>,
    label: String,
    unit: &'static str,
    total: u64,
    note: String,
    started: Instant,
    first: Option<u64>,
    last_log: Instant,
    log_lines: bool,
}

impl Bar {
    /// A bar that, when none is drawn, logs a line every few seconds.
    pub fn new(label: impl Into<String>, total: u64, unit: &'static str) -> Bar {
        Bar::build(label.into(), total, unit, true)
    }

    /// A bar for a job that logs its own periodic lines: nothing is logged when none is drawn.
    pub fn drawn_only(label: impl Into<String>, total: u64, unit: &'static str) -> Bar {
        Bar::build(label.into(), total, unit, false)
    }

    fn build(label: String, total: u64, unit: &'static str, log_lines: bool) -> Bar {
        let bar = display().map(|d| {
            let bar = d.add(ProgressBar::new(total));
            bar.set_style(
                ProgressStyle::with_template(&format!(
                    "{{prefix:>14}} [{{bar:28}}] {{human_pos}}/{{human_len}} {unit} {{per_sec}} ETA {{eta}} {{msg}}"
                ))
                .expect("a valid template")
                .progress_chars("=> "),
            );
            bar.set_prefix(label.clone());
            bar
        });
        Bar {
            bar,
            label,
            unit,
            total,
            note: String::new(),
            started: Instant::now(),
            first: None,
            last_log: Instant::now(),
            log_lines,
        }
    }

    /// Moves to `pos`; without a bar, logs a line at most every few seconds.
    pub fn set(&mut self, pos: u64) {
        let first = *self.first.get_or_insert(pos);
        match &self.bar {
            Some(bar) => bar.set_position(pos),
            None if self.log_lines && self.last_log.elapsed() >= LOG_EVERY => {
                self.last_log = Instant::now();
                let rate = (pos - first.min(pos)) as f64 / self.started.elapsed().as_secs_f64();
                let eta = if rate > 0.0 {
                    format!("{:.0} s", self.total.saturating_sub(pos) as f64 / rate)
                } else {
                    "-".into()
                };
                tracing::info!(
                    "{}: {pos}/{} {} ({:.0}%), {rate:.0}/s, ETA {eta}{}",
                    self.label,
                    self.total,
                    self.unit,
                    100.0 * pos as f64 / self.total.max(1) as f64,
                    if self.note.is_empty() {
                        String::new()
                    } else {
                        format!(", {}", self.note)
                    }
                );
            }
            None => {}
        }
    }

    /// A short note shown beside the bar (and in the log lines), such as the last evaluation's score.
    pub fn note(&mut self, note: String) {
        if let Some(bar) = &self.bar {
            bar.set_message(note.clone());
        }
        self.note = note;
    }

    /// Whether a bar is drawn (callers then skip their own periodic log lines).
    pub fn is_live(&self) -> bool {
        self.bar.is_some()
    }
}

impl Drop for Bar {
    fn drop(&mut self) {
        if let Some(bar) = self.bar.take() {
            bar.finish_and_clear();
            if let Some(d) = display() {
                d.remove(&bar);
            }
        }
    }
}
