//! `prc-learner report` on damaged runs: a committed run of the quick grid (`results/quick/`) is copied
//! and one value of its `results.json`, an `eval.csv` or a `summary.json` is replaced by something no run
//! writes (non-finite and huge numbers, odd strings, a missing key, a cut file). The report must end
//! within seconds with exit 0 (a whole report) or 2 (a message, and no report file at all), never a
//! panic, never a partial report.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use prc_tests::bin;
use proptest::prelude::*;

const RUN: &str = "results/quick/runs/halfcheetah-v5/medium-replay-data0/seed0";

/// The committed run's files that a report may read, relative to the run.
fn run_files() -> Vec<PathBuf> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join(RUN);
    let mut files = vec![PathBuf::from("results.json")];
    let mut methods: Vec<_> = std::fs::read_dir(&root)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    methods.sort();
    for m in methods {
        for f in ["eval.csv", "summary.json"] {
            if root.join(&m).join(f).is_file() {
                files.push(Path::new(&m).join(f));
            }
        }
    }
    files
}

fn copy_run(to: &Path) {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join(RUN);
    for f in run_files() {
        let dest = to.join(&f);
        std::fs::create_dir_all(dest.parent().unwrap()).unwrap();
        std::fs::copy(root.join(&f), dest).unwrap();
    }
}

/// What a damaged value is replaced by (JSON text for JSON files, a field for CSV ones).
const VALUES: [&str; 12] = [
    "1e308",
    "-1e308",
    "1.7976931348623157e308",
    "18446744073709551616",
    "-1",
    "null",
    "\"a\\n| b |\"",
    "\"\"",
    "true",
    "{}",
    "[]",
    "\"hopper-v5\"",
];
const FIELDS: [&str; 9] = [
    "1e308",
    "-1e308",
    "inf",
    "NaN",
    "",
    "x\n|y",
    "18446744073709551616",
    "-0",
    "1e-320",
];

/// Replaces the `pick`-th leaf (in document order) of `v` by `with`, or removes its key when `with` is
/// None.
fn replace_leaf(
    v: &mut serde_json::Value,
    pick: &mut usize,
    with: Option<&serde_json::Value>,
) -> bool {
    use serde_json::Value;
    match v {
        Value::Object(map) => {
            let keys: Vec<String> = map.keys().cloned().collect();
            for k in keys {
                let child = map.get_mut(&k).unwrap();
                let leaf = !matches!(child, Value::Object(_) | Value::Array(_));
                if leaf {
                    if *pick == 0 {
                        match with {
                            Some(w) => *child = w.clone(),
                            None => {
                                map.remove(&k);
                            }
                        }
                        return true;
                    }
                    *pick -= 1;
                } else if replace_leaf(child, pick, with) {
                    return true;
                }
            }
            false
        }
        Value::Array(items) => items.iter_mut().any(|c| {
            if matches!(c, Value::Object(_) | Value::Array(_)) {
                replace_leaf(c, pick, with)
            } else if *pick == 0 {
                *c = with.cloned().unwrap_or(Value::Null);
                true
            } else {
                *pick -= 1;
                false
            }
        }),
        _ => false,
    }
}

/// One damage to the run in `dir`.
#[derive(Clone, Debug)]
struct Damage {
    file: usize,
    at: usize,
    column: usize,
    value: usize,
    /// 0: replace a value; 1: remove a key (JSON) or cut the row (CSV); 2: cut the file short.
    how: usize,
}

fn damage(dir: &Path, d: &Damage) {
    let files = run_files();
    let file = dir.join(&files[d.file % files.len()]);
    let text = std::fs::read_to_string(&file).unwrap();
    let damaged = if d.how == 2 {
        text[..(d.at % (text.len() + 1))].to_string()
    } else if file.extension().is_some_and(|e| e == "json") {
        let mut v: serde_json::Value = serde_json::from_str(&text).unwrap();
        let with: serde_json::Value =
            serde_json::from_str(VALUES[d.value % VALUES.len()]).unwrap_or(serde_json::Value::Null);
        let mut pick = d.at % 64;
        replace_leaf(&mut v, &mut pick, (d.how == 0).then_some(&with));
        serde_json::to_string(&v).unwrap()
    } else {
        let mut lines: Vec<String> = text.lines().map(String::from).collect();
        let row = 1 + d.at % (lines.len() - 1).max(1);
        if d.how == 1 {
            let half = lines[row].len() / 2;
            lines[row].truncate(half);
        } else {
            let mut cells: Vec<String> = lines[row].split(',').map(String::from).collect();
            let c = d.column % cells.len();
            let field = FIELDS[d.value % FIELDS.len()];
            cells[c] = if field.contains(['\n', '|']) {
                format!("\"{field}\"")
            } else {
                field.to_string()
            };
            lines[row] = cells.join(",");
        }
        lines.join("\n") + "\n"
    };
    std::fs::write(&file, damaged).unwrap();
}

/// Commas outside double quotes on each line of a CSV text.
fn fields_per_record(csv: &str) -> Vec<usize> {
    let mut out = vec![];
    let (mut quoted, mut n) = (false, 1);
    for c in csv.chars() {
        match c {
            '"' => quoted = !quoted,
            ',' if !quoted => n += 1,
            '\n' if !quoted => {
                out.push(n);
                n = 1;
            }
            _ => {}
        }
    }
    out
}

fn report(runs: &Path, out: &Path) -> (Option<i32>, String) {
    let out = prc_tests::output_within(
        Command::new(bin("prc-learner"))
            .args([
                "report",
                runs.to_str().unwrap(),
                "--out",
                out.to_str().unwrap(),
            ])
            .env("RUST_LOG", "warn"),
        Duration::from_secs(60),
    );
    (
        out.status.code(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn the_undamaged_run_reports_whole() {
    let dir = tempfile::tempdir().unwrap();
    let runs = dir.path().join("runs");
    copy_run(&runs);
    let out = dir.path().join("report");
    let (code, err) = report(&runs, &out);
    assert_eq!(code, Some(0), "{err}");
    for f in [
        "table1.md",
        "table1.csv",
        "table1.json",
        "figure1.svg",
        "figure1.png",
    ] {
        assert!(out.join(f).is_file(), "{f}");
    }
    let csv = std::fs::read_to_string(out.join("table1.csv")).unwrap();
    assert!(fields_per_record(&csv).iter().all(|&n| n == 12), "{csv}");
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 40, failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn a_damaged_run_gives_a_whole_report_or_a_clear_refusal(
        file in 0usize..64, at in 0usize..100_000, column in 0usize..9, value in 0usize..12, how in 0usize..3,
    ) {
        let d = Damage { file, at, column, value, how };
        let dir = tempfile::tempdir().unwrap();
        let runs = dir.path().join("runs");
        copy_run(&runs);
        damage(&runs, &d);
        let out = dir.path().join("report");
        let (code, err) = report(&runs, &out);
        prop_assert!(!err.contains("panicked"), "{d:?}: {err}");
        prop_assert!(matches!(code, Some(0) | Some(2)), "{d:?}: exit {code:?}: {err}");
        let written: Vec<String> = std::fs::read_dir(&out)
            .map(|r| r.map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect())
            .unwrap_or_default();
        if code == Some(2) {
            prop_assert!(written.is_empty(), "{d:?}: a refused report left {written:?}: {err}");
            prop_assert!(err.contains("error:"), "{d:?}: {err}");
        } else {
            for f in ["table1.md", "table1.csv", "table1.json"] {
                prop_assert!(written.iter().any(|w| w == f), "{d:?}: {f} missing from {written:?}");
            }
            prop_assert!(!written.iter().any(|w| w.starts_with('.')), "{d:?}: {written:?}");
            let csv = std::fs::read_to_string(out.join("table1.csv")).unwrap();
            prop_assert!(fields_per_record(&csv).iter().all(|&n| n == 12), "{d:?}: {csv}");
            let json = std::fs::read_to_string(out.join("table1.json")).unwrap();
            prop_assert!(serde_json::from_str::<serde_json::Value>(&json).is_ok(), "{d:?}");
        }
    }
}
