//! Helpers for the cross-process tests: they run the real `prc-learner` and `prc-actor` binaries.
//!
//! Cargo sets `CARGO_BIN_EXE_*` only for a package's own binaries, so this crate builds the two binaries
//! itself (once per test process, same profile and target dir as the test) and runs them from there.

use std::path::PathBuf;
use std::process::{Command, Output};
use std::sync::OnceLock;

/// The target profile directory this test binary was built into (`target/debug` or `target/release`).
fn profile_dir() -> PathBuf {
    let exe = std::env::current_exe().expect("test binary path");
    // target/<profile>/deps/<test-binary>
    exe.parent()
        .and_then(|deps| deps.parent())
        .expect("test binary lives in target/<profile>/deps")
        .to_path_buf()
}

/// Path to a workspace binary, built on first use.
pub fn bin(name: &str) -> PathBuf {
    static BUILT: OnceLock<()> = OnceLock::new();
    let dir = profile_dir();
    BUILT.get_or_init(|| {
        let profile = match dir.file_name().and_then(|n| n.to_str()) {
            Some("debug") => "dev".to_string(),
            Some(other) => other.to_string(),
            None => "dev".to_string(),
        };
        let target_dir = dir.parent().expect("target dir").to_path_buf();
        let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
        let status = Command::new(cargo)
            .args([
                "build",
                "--quiet",
                "--bins",
                "-p",
                "prc-learner",
                "-p",
                "prc-actor",
                "--profile",
                &profile,
            ])
            .arg("--target-dir")
            .arg(&target_dir)
            .current_dir(env!("CARGO_MANIFEST_DIR"))
            .status()
            .expect("run cargo build for the binaries");
        assert!(
            status.success(),
            "building prc-learner and prc-actor failed"
        );
    });
    let path = dir.join(name);
    assert!(path.is_file(), "{} was not built", path.display());
    path
}

/// The Python of the test venv (`.deps/py`, made by `deploy/setup.sh --python`): numpy, safetensors,
/// Gymnasium with MuJoCo, TensorBoard.
pub fn python() -> PathBuf {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("the workspace root");
    let python = root.join(".deps/py/bin/python");
    assert!(
        python.is_file(),
        "{} is missing: run `bash deploy/setup.sh --python` (deploy/test.sh does)",
        python.display()
    );
    python
}

/// The budgets of a pipeline that trains every method in seconds (debug build): for tests that
/// run the whole pipeline on given data.
pub const TINY_PIPELINE: &[&str] = &[
    "--reward-steps",
    "300",
    "--bc-steps",
    "300",
    "--rl-steps",
    "5200",
    "--offline-steps",
    "40",
    "--eval-episodes",
    "1",
    "--jobs",
    "2",
];

/// Runs a binary with arguments and returns its output.
pub fn run(name: &str, args: &[&str]) -> Output {
    run_logged(name, args, "warn")
}

/// Runs a binary with arguments and a log level (`RUST_LOG`, inherited by the actors it spawns).
pub fn run_logged(name: &str, args: &[&str], level: &str) -> Output {
    Command::new(bin(name))
        .args(args)
        .env("RUST_LOG", level)
        .output()
        .expect("spawn binary")
}

pub fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

pub fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// Reads a JSON file the binaries wrote (summary.json, results.json, pretrain.json, …).
pub fn read_json(path: impl AsRef<std::path::Path>) -> serde_json::Value {
    let path = path.as_ref();
    let text = std::fs::read_to_string(path)
        .unwrap_or_else(|e| panic!("{}: cannot read: {e}", path.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: not JSON: {e}", path.display()))
}

/// The `__metadata__` of a safetensors file (its header is a JSON object after an 8-byte length).
pub fn read_safetensors_metadata(path: &std::path::Path) -> serde_json::Value {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    header["__metadata__"].clone()
}

/// Runs `prc-learner` with `args`, asserts it succeeded (printing its output if not), returns stdout.
pub fn learner_ok(args: &[&str]) -> String {
    let out = run("prc-learner", args);
    assert!(
        out.status.success(),
        "{args:?}\n{}\n{}",
        stdout(&out),
        stderr(&out)
    );
    stdout(&out)
}

/// `prc-learner evaluate FILE --json EXTRA...`, parsed.
pub fn evaluate_json(file: &std::path::Path, extra: &[&str]) -> serde_json::Value {
    let mut args = vec!["evaluate", file.to_str().expect("a UTF-8 path"), "--json"];
    args.extend(extra);
    serde_json::from_str(&learner_ok(&args)).expect("evaluate --json prints JSON")
}

/// Step 1 on a random Hopper dataset, at test budgets: `DIR/d.hdf5` (6000 steps), `DIR/p.json` and the
/// models in `DIR/models/` (clone, Gaussian clone, reward model). Returns (dataset, models).
pub fn hopper_models(dir: &std::path::Path) -> (PathBuf, PathBuf) {
    let (data, prefs, models) = (dir.join("d.hdf5"), dir.join("p.json"), dir.join("models"));
    let s = |p: &std::path::Path| p.to_str().expect("a UTF-8 path").to_string();
    rollout("hopper-v5", 6000, 5, &data);
    learner_ok(&[
        "prefs",
        "build",
        "--dataset",
        &s(&data),
        "--out",
        &s(&prefs),
    ]);
    learner_ok(&[
        "pretrain",
        "--dataset",
        &s(&data),
        "--prefs",
        &s(&prefs),
        "--out-dir",
        &s(&models),
        "--reward-steps",
        "200",
        "--bc-steps",
        "2000",
    ]);
    (data, models)
}

/// A short PPO run on Hopper (1024 env steps, 4 envs, evaluations of `episodes`) into `run_dir`.
pub fn tiny_ppo_run(run_dir: &std::path::Path, episodes: usize) {
    learner_ok(&[
        "train",
        "--algo",
        "ppo",
        "--env",
        "hopper-v5",
        "--envs-per-actor",
        "4",
        "--ppo-steps",
        "128",
        "--env-steps",
        "1024",
        "--eval-episodes",
        &episodes.to_string(),
        "--run-dir",
        run_dir.to_str().expect("a UTF-8 path"),
    ]);
}

/// `prc-learner dataset rollout`: a uniform-random dataset of `steps` steps of `env` at `out`.
pub fn rollout(env: &str, steps: usize, seed: u64, out: &std::path::Path) {
    learner_ok(&[
        "dataset",
        "rollout",
        "--env",
        env,
        "--steps",
        &steps.to_string(),
        "--seed",
        &seed.to_string(),
        "--out",
        out.to_str().expect("a UTF-8 path"),
    ]);
}

/// Every path under `dir` (hidden ones included) with what it is and, for a regular file, a hash of its
/// bytes: taken before and after a command, it shows whether the command changed anything there.
pub fn tree(dir: &std::path::Path) -> Vec<(PathBuf, String)> {
    use std::hash::{Hash, Hasher};
    use std::os::unix::fs::FileTypeExt;
    let mut out = vec![];
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).expect("a readable directory") {
            let e = e.expect("a directory entry");
            let t = e.file_type().expect("a file type");
            let what = if t.is_dir() {
                stack.push(e.path());
                "dir".to_string()
            } else if t.is_fifo() {
                "fifo".to_string()
            } else if t.is_symlink() {
                format!("link {:?}", std::fs::read_link(e.path()).expect("a link"))
            } else {
                let mut h = std::collections::hash_map::DefaultHasher::new();
                std::fs::read(e.path())
                    .expect("a readable file")
                    .hash(&mut h);
                format!("file {:016x}", h.finish())
            };
            out.push((e.path(), what));
        }
    }
    out.sort();
    out
}

/// Two runs of one command, in `a` and in `b`, wrote the same outputs: the same files, each the same
/// once what two runs may write differently is left out (`prc_common::repro`: wall times, pids, the
/// command line, provenance; each directory's own path read as one placeholder). Names every file that
/// differs, with both contents; returns the number of files compared.
pub fn assert_same_outputs(a: &std::path::Path, b: &std::path::Path) -> usize {
    use prc_common::repro::{canonical, output_files};
    let (fa, fb) = (output_files(a).unwrap(), output_files(b).unwrap());
    assert_eq!(fa, fb, "the two runs wrote other files");
    let mut differ = vec![];
    for rel in &fa {
        let x = canonical(std::fs::read(a.join(rel)).unwrap(), a);
        let y = canonical(std::fs::read(b.join(rel)).unwrap(), b);
        if x != y {
            differ.push(format!(
                "{rel}:\n{}\n---\n{}",
                String::from_utf8_lossy(&x[..x.len().min(1500)]),
                String::from_utf8_lossy(&y[..y.len().min(1500)])
            ));
        }
    }
    assert!(
        differ.is_empty(),
        "{} files differ:\n{}",
        differ.len(),
        differ.join("\n\n")
    );
    fa.len()
}

/// Runs `cmd` (stderr captured) to its end, or kills it and fails the test after `limit`: a command
/// that should refuse at once must not hang the suite.
pub fn output_within(cmd: &mut Command, limit: std::time::Duration) -> Output {
    use std::process::Stdio;
    let mut child = cmd
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn");
    let start = std::time::Instant::now();
    while child.try_wait().expect("wait").is_none() {
        if start.elapsed() > limit {
            let _ = child.kill();
            panic!("{cmd:?}: still running after {limit:?}");
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    child.wait_with_output().expect("output")
}
