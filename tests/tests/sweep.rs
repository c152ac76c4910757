//! `prc-learner sweep`, `sweep-task` and `report` through the real binary: a tiny grid runs as a graph of
//! jobs, a failed job blocks only what needs it, the same command resumes, one directory keeps one
//! sweep's budgets, the Slurm arrays list the graph's jobs, and the report's cells are the runs' scores.

use std::os::unix::fs::FileTypeExt;
use std::path::Path;
use std::process::Command;

use prc_tests::{read_json, run, stderr, stdout};

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// A grid of one dataset, two seeds and three methods at budgets of seconds.
fn tiny(out: &Path) -> Vec<String> {
    [
        "sweep",
        "--out-dir",
        s(out),
        "--envs",
        "hopper-v5",
        "--kinds",
        "medium",
        "--methods",
        "bc,prc,rm-iql",
        "--seeds",
        "0,1",
        "--jobs",
        "2",
        "--behaviour-steps",
        "6000",
        "--snapshot-every",
        "2000",
        "--transitions",
        "3000",
        "--pairs",
        "200",
        "--reward-steps",
        "200",
        "--bc-steps",
        "200",
        "--rl-steps",
        "6000",
        "--offline-steps",
        "200",
        "--offline-eval-every",
        "100",
        "--eval-episodes",
        "1",
    ]
    .map(String::from)
    .to_vec()
}

fn learner(args: &[String]) -> std::process::Output {
    let args: Vec<&str> = args.iter().map(|a| a.as_str()).collect();
    run("prc-learner", &args)
}

#[test]
fn a_tiny_sweep_fails_in_part_resumes_and_reports() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("sweep");
    let set = out.join("hopper-v5/medium-data0");
    // A file where seed 1's directory goes: its step 1 fails, and with it only what needs it.
    std::fs::create_dir_all(&set).unwrap();
    std::fs::write(set.join("seed1"), "in the way").unwrap();
    let first = learner(&tiny(&out));
    assert_eq!(first.status.code(), Some(2), "{}", stderr(&first));
    // 1 behaviour, 1 dataset, 1 prefs, 2 step 1, 4 methods, 2 results: seed 1's step 1 fails and
    // blocks its 2 methods and its results.
    assert!(
        stdout(&first).contains("7 jobs ran, 0 were already finished, 1 failed, 3 blocked"),
        "{}",
        stdout(&first)
    );
    assert!(
        stderr(&first).contains("step1/hopper-v5/medium/seed1"),
        "{}",
        stderr(&first)
    );
    assert!(set.join("seed0/results.json").is_file());
    assert!(!set.join("seed1/results.json").exists());

    std::fs::remove_file(set.join("seed1")).unwrap();
    let second = learner(&tiny(&out));
    assert!(second.status.success(), "{}", stderr(&second));
    // Seed 0's jobs and the shared ones are skipped; the two results are rebuilt from the runs.
    assert!(
        stdout(&second).contains("5 jobs ran, 6 were already finished, 0 failed, 0 blocked"),
        "{}",
        stdout(&second)
    );

    // One directory, one sweep's budgets.
    let mut other = tiny(&out);
    let at = other.iter().position(|a| a == "--rl-steps").unwrap();
    other[at + 1] = "7000".into();
    let refused = learner(&other);
    assert_eq!(refused.status.code(), Some(2));
    assert!(
        stderr(&refused).contains("holds a sweep with other budgets"),
        "{}",
        stderr(&refused)
    );

    // The report: each cell the mean of the seeds' scores; the datasets not run are missing, not 0.
    let report = out.join("report");
    let printed = prc_tests::learner_ok(&["report", s(&out), "--out", s(&report)]);
    assert!(printed.contains("2 dataset-seed runs"), "{printed}");
    let scores: Vec<f64> = (0..2)
        .map(|seed| {
            let r = read_json(set.join(format!("seed{seed}/results.json")));
            let rows = r["rows"].as_array().unwrap();
            let prc = rows.iter().find(|x| x["method"] == "prc").unwrap();
            prc["best_score"].as_f64().unwrap()
        })
        .collect();
    let csv = std::fs::read_to_string(report.join("table1.csv")).unwrap();
    let line = csv
        .lines()
        .find(|l| l.starts_with("best,hopper-v5,medium,prc,"))
        .unwrap_or_else(|| panic!("no PRC cell in:\n{csv}"));
    let fields: Vec<&str> = line.split(',').collect();
    assert_eq!(fields[4], "2", "{line}");
    let mean: f64 = fields[5].parse().unwrap();
    assert!(
        (mean - (scores[0] + scores[1]) / 2.0).abs() < 1e-3,
        "{line} vs {scores:?}"
    );
    // Oracle IQL was not run: its cell has no value.
    let oracle = csv
        .lines()
        .find(|l| l.starts_with("best,hopper-v5,medium,oracle-iql,"))
        .unwrap();
    assert!(oracle.contains(",0,,"), "{oracle}");
    let md = std::fs::read_to_string(report.join("table1.md")).unwrap();
    assert!(
        md.contains("| HalfCheetah medium | —<br>paper 47.3 |"),
        "{md}"
    );
    assert!(md.contains("— (1/9 datasets)"), "{md}");
    assert!(report.join("figure1.svg").is_file() && report.join("figure2.svg").is_file());
    let json = read_json(report.join("table1.json"));
    assert_eq!(json.as_array().unwrap().len(), 3, "best, final, selected");
    // Every result names the program's revision (the one `--version` prints), its ISA and command;
    // the report says which revisions made its table, and marks a table made by several.
    let version = prc_tests::learner_ok(&["--version"]);
    let revision = version
        .trim()
        .rsplit_once('(')
        .and_then(|(_, r)| r.strip_suffix(')'))
        .unwrap_or_else(|| panic!("{version}"))
        .to_string();
    assert!(revision == "unknown" || revision.len() >= 40, "{version}");
    let seed0 = set.join("seed0/results.json");
    let r0 = read_json(&seed0);
    assert_eq!(r0["revision"], revision.as_str(), "{r0}");
    assert!(r0["isa"].as_str().is_some_and(|s| !s.is_empty()), "{r0}");
    assert_eq!(r0["command"][1], "sweep", "{r0}");
    assert!(
        md.contains(&format!("made by prc {revision} (2 runs)")),
        "{md}"
    );
    let mut other = r0.clone();
    other["revision"] = "0123456789abcdef0123456789abcdef01234567".into();
    std::fs::write(&seed0, other.to_string()).unwrap();
    let mixed = dir.path().join("mixed-report");
    prc_tests::learner_ok(&["report", s(&out), "--out", s(&mixed)]);
    let md2 = std::fs::read_to_string(mixed.join("table1.md")).unwrap();
    assert!(md2.contains("**several revisions**"), "{md2}");
    std::fs::write(&seed0, r0.to_string()).unwrap();
    // A report whose figure's place holds a fifo is refused before it writes anything, naming it.
    let blocked = dir.path().join("blocked-report");
    std::fs::create_dir(&blocked).unwrap();
    let fifo = blocked.join("figure1.png");
    assert!(
        Command::new("mkfifo")
            .arg(&fifo)
            .status()
            .unwrap()
            .success()
    );
    let o = run("prc-learner", &["report", s(&out), "--out", s(&blocked)]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("figure1.png") && stderr(&o).contains("a fifo"),
        "{}",
        stderr(&o)
    );
    let left: Vec<_> = std::fs::read_dir(&blocked).unwrap().collect();
    assert_eq!(left.len(), 1, "only the fifo: {left:?}");
    assert!(
        std::fs::symlink_metadata(&fifo)
            .unwrap()
            .file_type()
            .is_fifo()
    );

    // Slurm: one array per stage with the stage's jobs, each after the previous one.
    let slurm = dir.path().join("slurm");
    let mut args = tiny(&out);
    args.extend(["--slurm".into(), s(&slurm).into()]);
    let written = learner(&args);
    assert!(written.status.success(), "{}", stderr(&written));
    let method = std::fs::read_to_string(slurm.join("stage4-method.sbatch")).unwrap();
    assert!(method.contains("#SBATCH --array=0-3"), "{method}");
    assert!(method.contains("#SBATCH --cpus-per-task=2"), "{method}");
    assert!(method.contains("sweep-task --out-dir"), "{method}");
    let submit = std::fs::read_to_string(slurm.join("submit.sh")).unwrap();
    assert_eq!(submit.matches("sbatch --parsable").count(), 6, "{submit}");
    assert!(submit.contains("--dependency=afterok:$prev"), "{submit}");

    // A Slurm task of a finished job does nothing; an index past the stage is an error.
    let task = |i: &str| {
        run(
            "prc-learner",
            &[
                "sweep-task",
                "--out-dir",
                s(&out),
                "--stage",
                "method",
                "--task",
                i,
            ],
        )
    };
    let done = task("0");
    assert!(
        stdout(&done).contains("already finished"),
        "{}",
        stderr(&done)
    );
    let past = task("9");
    assert_eq!(past.status.code(), Some(2));
    assert!(
        stderr(&past).contains("stage method has 4 tasks"),
        "{}",
        stderr(&past)
    );
}

/// A given Hopper file (3000 random transitions) and the tiny sweep's flags on it: BC and RM+IQL, seed
/// 0, into `DIR/sweep`; with the indices of the `--methods` and `--seeds` values.
fn given_sweep(dir: &Path) -> (Vec<String>, std::path::PathBuf, usize, usize) {
    let data = dir.join("hopper-medium-given.hdf5");
    prc_tests::rollout("hopper-v5", 3000, 4, &data);
    let out = dir.join("sweep");
    let mut args = tiny(&out);
    let methods = args.iter().position(|a| a == "--methods").unwrap();
    args[methods + 1] = "bc,rm-iql".into();
    let seeds = args.iter().position(|a| a == "--seeds").unwrap();
    args[seeds + 1] = "0".into();
    args.extend(["--dataset".into(), format!("hopper-v5={}", s(&data))]);
    (args, out, methods, seeds)
}

#[test]
fn a_sweep_runs_on_a_given_dataset_file_and_reports_it_under_its_kind() {
    let dir = tempfile::tempdir().unwrap();
    let (args, out, methods, seeds) = given_sweep(dir.path());
    let o = learner(&args);
    assert!(o.status.success(), "{}", stderr(&o));
    // prefs, step 1, RM+IQL, results: no behaviour run, no generated dataset.
    assert!(
        stdout(&o).contains("4 jobs ran, 0 were already finished"),
        "{}",
        stdout(&o)
    );
    assert!(!out.join("hopper-v5/data").exists());
    let r = read_json(out.join("hopper-v5/hopper-medium-given/seed0/results.json"));
    assert_eq!(r["kind"], "medium");
    assert_eq!(r["dataset_transitions"], 3000);
    let report = out.join("report");
    prc_tests::learner_ok(&["report", s(&out), "--out", s(&report)]);
    let csv = std::fs::read_to_string(report.join("table1.csv")).unwrap();
    assert!(
        csv.lines()
            .any(|l| l.starts_with("best,hopper-v5,medium,rm-iql,1,")),
        "{csv}"
    );
    // A given file recorded in another env (the same dimensions) fails at its preference job, naming
    // the file and both envs, and writes no preference file.
    let walker = dir.path().join("walker-medium-given.prcd");
    prc_tests::rollout("walker2d-v5", 2000, 1, &walker);
    let out2 = dir.path().join("sweep2");
    let mut args = tiny(&out2);
    args[methods + 1] = "bc".into();
    args[seeds + 1] = "0".into();
    args.extend(["--dataset".into(), format!("halfcheetah-v5={}", s(&walker))]);
    let o = learner(&args);
    assert_eq!(o.status.code(), Some(2), "{}", stdout(&o));
    let err = stderr(&o);
    assert!(
        err.contains("recorded in walker2d-v5") && err.contains("--env halfcheetah-v5"),
        "{err}"
    );
    let prefs: Vec<_> = walk(&out2)
        .into_iter()
        .filter(|p| p.ends_with("prefs.json"))
        .collect();
    assert!(prefs.is_empty(), "{prefs:?}");
}

/// Two sweeps started at once on one directory: each job runs once, the other sweep waiting for it and
/// then finding it done; neither fails.
#[test]
fn two_sweeps_on_one_directory_wait_for_each_others_jobs() {
    let dir = tempfile::tempdir().unwrap();
    let (args, out, _, _) = given_sweep(dir.path());
    let first = std::process::Command::new(prc_tests::bin("prc-learner"))
        .args(&args)
        .env("RUST_LOG", "info")
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let refs: Vec<&str> = args.iter().map(|a| a.as_str()).collect();
    let second = prc_tests::run_logged("prc-learner", &refs, "info");
    let first = first.wait_with_output().unwrap();
    for (name, o) in [("first", &first), ("second", &second)] {
        assert!(o.status.success(), "{name}: {}\n{}", stdout(o), stderr(o));
        assert!(
            stdout(o).contains(", 0 failed, 0 blocked"),
            "{name}: {}",
            stdout(o)
        );
    }
    // They overlapped (the sweep takes seconds): one waited for the other's job at least once.
    let logs = stderr(&first) + &stderr(&second);
    assert!(
        logs.contains("another process runs this sweep job"),
        "{logs}"
    );
    let seed_dir = out.join("hopper-v5/hopper-medium-given/seed0");
    assert!(seed_dir.join("results.json").is_file());
    let summary = read_json(seed_dir.join("rm-iql/summary.json"));
    assert_eq!(summary["gradient_steps"], 200, "{summary}");
}

fn walk(dir: &Path) -> Vec<std::path::PathBuf> {
    let mut out = vec![];
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).into_iter().flatten().flatten() {
            if e.file_type().is_ok_and(|t| t.is_dir()) {
                stack.push(e.path());
            }
            out.push(e.path());
        }
    }
    out
}

#[test]
fn a_sweep_refuses_bad_flags_before_writing() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("sweep");
    for (flag, value, expected) in [
        ("--preset", "huge", "unknown preset"),
        ("--envs", "cartpole", "--envs cartpole"),
        ("--kinds", "random", "--kinds random"),
        ("--seeds", "", "--seeds"),
        ("--methods", "dqn", "unknown method 'dqn'"),
        ("--rl-steps", "100", "SAC's 5000 warm-up steps"),
        ("--jobs", "0", "--jobs 0"),
        ("--dataset", "hopper-v5", "expected ENV=FILE"),
        (
            "--dataset",
            "hopper-v5=/nonexistent/hopper-medium-v2.hdf5",
            "no such file",
        ),
    ] {
        let o = run("prc-learner", &["sweep", "--out-dir", s(&out), flag, value]);
        assert_eq!(o.status.code(), Some(2), "{flag} {value}: {}", stdout(&o));
        assert!(
            stderr(&o).contains(expected),
            "{flag} {value}: {}",
            stderr(&o)
        );
        assert!(!out.exists(), "{flag} {value} left {}", out.display());
    }
    let o = run("prc-learner", &["report", s(&out)]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("not a directory"), "{}", stderr(&o));
    let presets = prc_tests::learner_ok(&["sweep", "--list-presets"]);
    assert!(
        presets.contains("quick:") && presets.contains("paper:"),
        "{presets}"
    );
}

#[test]
fn pretrain_regresses_the_reward_model_on_the_true_rewards() {
    // Figure 3's control: û's network fitted to the dataset's rewards in [-1, 1]; on a random-policy
    // Hopper dataset the reward (alive bonus + forward velocity − control cost) is a smooth function of
    // (s, a), so the held-out fit must explain most of its variance.
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("random.prcd");
    prc_tests::rollout("hopper-v5", 4000, 0, &data);
    let out = dir.path().join("true");
    let printed = prc_tests::learner_ok(&[
        "pretrain",
        "--reward-target",
        "true",
        "--dataset",
        s(&data),
        "--out-dir",
        s(&out),
        "--reward-steps",
        "1500",
    ]);
    assert!(printed.contains("held-out R²"), "{printed}");
    let fit = read_json(out.join("true-fit.json"));
    let r2 = fit["heldout_r2"].as_f64().unwrap();
    assert!(r2 > 0.5, "held-out R² {r2}");
    assert_eq!(fit["transitions_heldout"].as_u64(), Some(400));
    assert!(out.join("reward_model.safetensors").is_file());
    // Without --reward-target true, preferences are needed.
    let o = run(
        "prc-learner",
        &[
            "pretrain",
            "--dataset",
            s(&data),
            "--out-dir",
            s(&dir.path().join("bt")),
        ],
    );
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("--prefs FILE"), "{}", stderr(&o));
    assert!(!dir.path().join("bt").exists());
}

/// `sweep --slurm DIR` replaces only scripts an earlier `sweep --slurm` wrote there (its marker), never a
/// user's own `submit.sh`, and writes nothing (not even `sweep.json`) when it refuses; every path in the
/// scripts is one shell word, whatever it contains.
#[test]
fn slurm_scripts_replace_only_their_own_and_quote_every_path() {
    let dir = tempfile::tempdir().unwrap();
    // An out-dir whose name would run a command if a script left it unquoted.
    let out = dir.path().join("it's $(touch INJECTED) `touch INJECTED` x");
    let slurm = dir.path().join("slurm dir");
    let mut args = tiny(&out);
    args.extend(["--slurm".into(), s(&slurm).into()]);
    let written = learner(&args);
    assert!(written.status.success(), "{}", stderr(&written));
    // Run the stage script with `exec` replaced by a printer of its words: each path comes back whole.
    let script = std::fs::read_to_string(slurm.join("stage4-method.sbatch")).unwrap();
    assert!(
        script.contains(&format!(
            "#SBATCH --output=\"{}/logs/method-%a.out\"",
            s(&slurm)
        )),
        "{script}"
    );
    let probe = script.replace("exec ", "printf '%s\\n' ");
    let words = Command::new("bash")
        .args(["-c", &probe])
        .env("SLURM_ARRAY_TASK_ID", "3")
        .current_dir(dir.path())
        .output()
        .unwrap();
    let words = String::from_utf8(words.stdout).unwrap();
    let words: Vec<&str> = words.lines().collect();
    assert_eq!(
        &words[1..],
        [
            "sweep-task",
            "--out-dir",
            s(&out),
            "--stage",
            "method",
            "--task",
            "3"
        ],
        "{script}"
    );
    assert!(!dir.path().join("INJECTED").exists());
    // A second call rewrites its own scripts.
    let again = learner(&args);
    assert!(again.status.success(), "{}", stderr(&again));

    // A user's directory with their own submit.sh: refused, nothing written anywhere.
    let theirs = dir.path().join("theirs");
    std::fs::create_dir(&theirs).unwrap();
    std::fs::write(theirs.join("submit.sh"), "echo mine\n").unwrap();
    let fresh = dir.path().join("fresh-sweep");
    let mut args = tiny(&fresh);
    args.extend(["--slurm".into(), s(&theirs).into()]);
    let o = learner(&args);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("submit.sh") && stderr(&o).contains("was not made by prc"),
        "{}",
        stderr(&o)
    );
    assert_eq!(
        std::fs::read_to_string(theirs.join("submit.sh")).unwrap(),
        "echo mine\n"
    );
    assert_eq!(std::fs::read_dir(&theirs).unwrap().count(), 1);
    assert!(!fresh.exists(), "no sweep.json for a refused --slurm");
}

/// `--radius 0.2,0.5`: one sweep runs PRC at each radius in its own directory, and its report has a
/// column per value; a list for a method the sweep does not run is refused.
#[test]
fn a_radius_ablation_is_one_sweep_with_a_column_per_value() {
    let dir = tempfile::tempdir().unwrap();
    let (mut args, out, methods, _) = given_sweep(dir.path());
    args[methods + 1] = "bc,prc".into();
    args.extend(["--radius".into(), "0.2,0.5".into()]);
    let o = learner(&args);
    assert!(o.status.success(), "{}", stderr(&o));
    let seed = out.join("hopper-v5/hopper-medium-given/seed0");
    for r in ["0.2", "0.5"] {
        let config = std::fs::read_to_string(seed.join(format!("prc-r{r}/config.toml"))).unwrap();
        assert!(config.contains(&format!("radius = {r}")), "{config}");
    }
    assert!(!seed.join("prc").exists());
    let results = read_json(seed.join("results.json"));
    let variants: Vec<String> = results["rows"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|r| r["method"] == "prc")
        .map(|r| r["variant"].as_str().unwrap().to_string())
        .collect();
    assert_eq!(variants, ["r = 0.2", "r = 0.5"]);
    // One `tensorboard --logdir` over the sweep names each run by dataset, seed and method.
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("python/read_tensorboard.py");
    let o = std::process::Command::new(prc_tests::python())
        .arg(&script)
        .args(["--runs", s(&out)])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let runs: Vec<String> = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(
        runs,
        [
            "hopper-v5/hopper-medium-given/seed0/prc-r0.2",
            "hopper-v5/hopper-medium-given/seed0/prc-r0.5"
        ]
    );
    let report = out.join("report");
    prc_tests::learner_ok(&["report", s(&out), "--out", s(&report)]);
    let md = std::fs::read_to_string(report.join("table1.md")).unwrap();
    assert!(md.contains("| PRC r = 0.2 | PRC r = 0.5 |"), "{md}");
    let csv = std::fs::read_to_string(report.join("table1.csv")).unwrap();
    for r in ["0.2", "0.5"] {
        assert!(
            csv.lines()
                .any(|l| l.starts_with(&format!("best,hopper-v5,medium,prc (r = {r}),1,"))),
            "{csv}"
        );
    }
    // The same sweep directory refuses another ablation (its runs would mix in one table).
    let mut other = args.clone();
    let at = other.iter().position(|a| a == "--radius").unwrap();
    other[at + 1] = "0.2,0.3".into();
    let o = learner(&other);
    assert_eq!(o.status.code(), Some(2), "{}", stdout(&o));
    assert!(stderr(&o).contains("other budgets"), "{}", stderr(&o));
    // A list for a method that is not run, or a repeated value, is refused before anything runs.
    for (methods_value, radius, want) in [
        ("bc", "0.2,0.5", "--methods does not run"),
        ("bc,prc", "0.2,0.2", "repeated"),
    ] {
        let mut bad = tiny(&dir.path().join("never"));
        let m = bad.iter().position(|a| a == "--methods").unwrap();
        bad[m + 1] = methods_value.into();
        bad.extend(["--radius".into(), radius.into()]);
        let o = learner(&bad);
        assert_eq!(o.status.code(), Some(2));
        assert!(stderr(&o).contains(want), "{}", stderr(&o));
        assert!(!dir.path().join("never").exists());
    }
}
