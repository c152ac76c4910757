//! Careless and hostile input through the real binaries: every case exits with status 2 (or a signal's
//! 128 + n), names the input and what was expected, and creates, replaces or leaves behind nothing (the
//! directory the case ran in is compared before and after, temporaries included).

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use prc_common::nets::file::TensorFile;
use prc_common::output::Existing;
use prc_tests::{bin, learner_ok, run, stderr};

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

use prc_tests::tree as snapshot;

/// Runs `prc-learner args` in a state where `dir` holds the inputs; asserts exit `code`, that stderr
/// names every one of `mentions`, and that nothing under `dir` changed.
fn refused(dir: &Path, args: &[&str], mentions: &[&str]) -> String {
    let before = snapshot(dir);
    let out = run("prc-learner", args);
    let err = stderr(&out);
    assert_eq!(out.status.code(), Some(2), "{args:?}: {err}");
    for m in mentions {
        assert!(err.contains(m), "{args:?}: the message names {m:?}: {err}");
    }
    assert!(!err.contains("panicked"), "{args:?}: {err}");
    assert_eq!(before, snapshot(dir), "{args:?} changed {}", dir.display());
    err
}

/// A small hopper dataset, its preferences and step-1 models (a few hundred gradient steps).
struct Inputs {
    dir: tempfile::TempDir,
    data: PathBuf,
    prefs: PathBuf,
    models: PathBuf,
}

fn inputs() -> Inputs {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("d.hdf5");
    prc_tests::rollout("hopper-v5", 3000, 1, &data);
    let prefs = dir.path().join("p.json");
    learner_ok(&["prefs", "build", "--dataset", s(&data), "--out", s(&prefs)]);
    let models = dir.path().join("m");
    learner_ok(&[
        "pretrain",
        "--dataset",
        s(&data),
        "--prefs",
        s(&prefs),
        "--out-dir",
        s(&models),
        "--reward-steps",
        "50",
        "--bc-steps",
        "50",
    ]);
    Inputs {
        dir,
        data,
        prefs,
        models,
    }
}

#[test]
fn outputs_are_never_written_over_what_exists() {
    let i = inputs();
    let d = i.dir.path();
    // prefs build over an existing preference file, over its own dataset, onto a device.
    refused(
        d,
        &[
            "prefs",
            "build",
            "--dataset",
            s(&i.data),
            "--out",
            s(&i.prefs),
        ],
        &[s(&i.prefs), "already exists", "--force"],
    );
    refused(
        d,
        &[
            "prefs",
            "build",
            "--dataset",
            s(&i.data),
            "--out",
            s(&i.data),
            "--force",
        ],
        &[s(&i.data), "input"],
    );
    refused(
        d,
        &[
            "prefs",
            "build",
            "--dataset",
            s(&i.data),
            "--out",
            "/dev/full",
            "--force",
        ],
        &["/dev/full", "a device"],
    );
    assert!(
        std::fs::metadata("/dev/full")
            .map(|m| !m.file_type().is_file())
            .unwrap_or(true),
        "/dev/full is still a device"
    );
    // dataset rollout, import and export over an existing file; a directory as --out.
    refused(
        d,
        &[
            "dataset",
            "rollout",
            "--env",
            "hopper-v5",
            "--steps",
            "50",
            "--out",
            s(&i.data),
        ],
        &[s(&i.data), "already exists"],
    );
    refused(
        d,
        &["dataset", "import", s(&i.data), "--out", s(&i.prefs)],
        &[s(&i.prefs), "already exists"],
    );
    refused(
        d,
        &[
            "dataset",
            "rollout",
            "--env",
            "hopper-v5",
            "--steps",
            "50",
            "--out",
            s(d),
            "--force",
        ],
        &[s(d), "a directory"],
    );
    // pretrain into a non-empty directory, or onto a file.
    refused(
        d,
        &[
            "pretrain",
            "--dataset",
            s(&i.data),
            "--prefs",
            s(&i.prefs),
            "--out-dir",
            s(&i.models),
        ],
        &[s(&i.models), "already exists"],
    );
    refused(
        d,
        &[
            "pretrain",
            "--dataset",
            s(&i.data),
            "--prefs",
            s(&i.prefs),
            "--out-dir",
            s(&i.prefs),
        ],
        &[s(&i.prefs), "is also an input"],
    );
    // A file that is not an input is still no directory.
    let plain = d.join("plain.txt");
    std::fs::write(&plain, b"x").unwrap();
    refused(
        d,
        &[
            "pretrain",
            "--dataset",
            s(&i.data),
            "--prefs",
            s(&i.prefs),
            "--out-dir",
            s(&plain),
        ],
        &[s(&plain), "not a directory"],
    );
    // --force replaces a regular file, and only that.
    let fresh = d.join("p2.json");
    std::fs::write(&fresh, b"old").unwrap();
    learner_ok(&[
        "prefs",
        "build",
        "--dataset",
        s(&i.data),
        "--out",
        s(&fresh),
        "--force",
    ]);
    assert!(
        std::fs::read_to_string(&fresh)
            .unwrap()
            .contains("dataset_hash")
    );
}

#[test]
fn a_terminated_write_leaves_no_temporary_file() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("big.hdf5");
    let mut child = Command::new(bin("prc-learner"))
        .args([
            "dataset",
            "rollout",
            "--env",
            "halfcheetah-v5",
            "--steps",
            "400000",
            "--out",
            s(&out),
        ])
        .env("RUST_LOG", "warn")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // SIGTERM as soon as the temporary appears (the write has begun).
    let start = Instant::now();
    let temp = loop {
        let found = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .find(|n| n.starts_with(".big.hdf5."));
        if let Some(t) = found {
            break t;
        }
        assert!(
            start.elapsed() < Duration::from_secs(300),
            "no temporary file appeared"
        );
        assert!(
            child.try_wait().unwrap().is_none(),
            "the rollout ended before writing"
        );
        std::thread::sleep(Duration::from_millis(5));
    };
    Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap();
    let status = child.wait().unwrap();
    assert_eq!(status.code(), Some(143), "exit 128 + SIGTERM");
    let left: Vec<String> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert!(
        left.is_empty(),
        "left behind: {left:?} (the temporary was {temp})"
    );
}

#[test]
fn impossible_sizes_and_budgets_are_refused_before_anything_starts() {
    let i = inputs();
    let d = i.dir.path();
    let models = |name: &str| i.models.join(name).display().to_string();
    let run_dir = d.join("run");
    refused(
        d,
        &[
            "prefs",
            "build",
            "--dataset",
            s(&i.data),
            "--out",
            s(&d.join("q.json")),
            "--pairs",
            "1000000000000",
        ],
        &["--pairs 1000000000000", "at most"],
    );
    refused(
        d,
        &[
            "offline",
            "--method",
            "oracle-iql",
            "--dataset",
            s(&i.data),
            "--run-dir",
            s(&run_dir),
            "--hidden",
            "0",
        ],
        &["--hidden", "positive"],
    );
    refused(
        d,
        &[
            "pretrain",
            "--dataset",
            s(&i.data),
            "--prefs",
            s(&i.prefs),
            "--out-dir",
            s(&d.join("m2")),
            "--reward-steps",
            "0",
        ],
        &["--reward-steps"],
    );
    let prc = |extra: &[&str]| -> Vec<String> {
        let mut v: Vec<String> = [
            "train",
            "--method",
            "prc",
            "--env",
            "hopper-v5",
            "--run-dir",
            s(&run_dir),
            "--clone",
            &models("clone.safetensors"),
            "--reward-model",
            &models("reward_model.safetensors"),
        ]
        .iter()
        .map(|x| x.to_string())
        .collect();
        v.extend(extra.iter().map(|x| x.to_string()));
        v
    };
    for (extra, mentions) in [
        (vec!["--radius", "1e30"], vec!["--radius 1e30", "(0, 2]"]),
        (
            vec![
                "--batch-size",
                "3000",
                "--env-steps",
                "2000",
                "--warmup",
                "100",
            ],
            vec!["--batch-size 3000", "2000"],
        ),
        (vec!["--eval-every", "0"], vec!["--eval-every 0"]),
        (
            vec!["--checkpoint-every", "0"],
            vec!["--checkpoint-every 0"],
        ),
        (
            vec!["--checkpoint-seconds", "0"],
            vec!["--checkpoint-seconds 0"],
        ),
        (
            vec!["--env-steps", "4000", "--warmup", "5000"],
            vec!["--env-steps 4000", "--warmup 5000"],
        ),
    ] {
        let args = prc(&extra);
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        refused(d, &args, &mentions);
    }
    // The pipeline checks its flags, in its own words, before its first stage.
    let out_dir = d.join("pipe");
    for (flag, value) in [
        ("--rl-steps", "0"),
        ("--jobs", "0"),
        ("--transitions", "0"),
        ("--behaviour-steps", "0"),
    ] {
        refused(
            d,
            &["pipeline", "--out-dir", s(&out_dir), flag, value],
            &[flag],
        );
    }
    refused(
        d,
        &["pipeline", "--out-dir", s(&out_dir), "--radius", "5"],
        &["--radius 5"],
    );
    // More pairs than the dataset it would generate can hold: refused before the behaviour run.
    refused(
        d,
        &[
            "pipeline",
            "--out-dir",
            s(&out_dir),
            "--transitions",
            "1000",
            "--pairs",
            "1000000000000",
        ],
        &["--pairs 1000000000000", "--transitions 1000"],
    );
    // The sweep's overrides and the pipeline go through one check of the budgets, even with
    // --dry-run; seeds past what a config.toml stores, more jobs than the machine can run and a
    // repeated list entry are refused before anything is written.
    let sweep_dir = d.join("sweep");
    for (extra, mentions) in [
        (
            vec!["--reward-steps", "0"],
            vec!["--reward-steps 0", "at least 1"],
        ),
        (vec!["--eval-episodes", "0"], vec!["--eval-episodes 0"]),
        (vec!["--bc-steps", "0"], vec!["--bc-steps 0"]),
        (
            vec!["--behaviour-steps", "0", "--snapshot-every", "0"],
            vec!["--behaviour-steps 0"],
        ),
        (
            vec!["--transitions", "0", "--pairs", "0"],
            vec!["--transitions 0"],
        ),
        (
            vec!["--offline-steps", "9223372036854775808"],
            vec!["--offline-steps 9223372036854775808", "at most"],
        ),
        (vec!["--seeds", "0,0"], vec!["--seeds", "twice"]),
        (
            vec!["--methods", "prc,naive,prc"],
            vec!["--methods", "twice"],
        ),
        (
            vec!["--envs", "hopper-v5,hopper-v5"],
            vec!["--envs", "twice"],
        ),
        (
            vec!["--seeds", "9223372036854775808"],
            vec!["--seeds 9223372036854775808", "at most"],
        ),
        (
            vec!["--jobs", "1000000"],
            vec!["--jobs 1000000", "per core"],
        ),
    ] {
        let mut args = vec!["sweep", "--out-dir", s(&sweep_dir)];
        args.extend(&extra);
        refused(d, &args, &mentions);
        if !extra.contains(&"--jobs") {
            args.push("--dry-run");
            refused(d, &args, &mentions);
        }
    }
    let big = prc(&["--seed", "9223372036854775808"]);
    let big: Vec<&str> = big.iter().map(String::as_str).collect();
    refused(d, &big, &["--seed 9223372036854775808", "at most"]);
    for (flag, value) in [("--seed", "9223372036854775808"), ("--jobs", "1000000")] {
        refused(
            d,
            &["pipeline", "--out-dir", s(&out_dir), flag, value],
            &[&format!("{flag} {value}")],
        );
    }
    // A dataset recorded in one env is not trained in another whose dimensions happen to agree.
    let walker = d.join("walker.prcd");
    prc_tests::rollout("walker2d-v5", 1200, 0, &walker);
    refused(
        d,
        &[
            "pipeline",
            "--out-dir",
            s(&out_dir),
            "--env",
            "halfcheetah-v5",
            "--dataset",
            s(&walker),
        ],
        &[
            "--env halfcheetah-v5",
            s(&walker),
            "recorded in walker2d-v5",
        ],
    );
    refused(
        d,
        &[
            "dataset",
            "export",
            s(&walker),
            "--format",
            "minari",
            "--env",
            "halfcheetah-v5",
            "--out",
            s(&d.join("cheetah-minari")),
        ],
        &["recorded in walker2d-v5"],
    );
    refused(
        d,
        &[
            "offline",
            "--method",
            "oracle-iql",
            "--env",
            "halfcheetah-v5",
            "--dataset",
            s(&walker),
            "--run-dir",
            s(&d.join("off")),
        ],
        &["--env halfcheetah-v5", "recorded in walker2d-v5"],
    );
    // An unreadable dataset leaves no lock, no directory: nothing.
    let corrupt = d.join("corrupt.hdf5");
    std::fs::write(&corrupt, b"not an HDF5 file").unwrap();
    refused(
        d,
        &[
            "pipeline",
            "--env",
            "hopper-v5",
            "--dataset",
            s(&corrupt),
            "--out-dir",
            s(&out_dir),
        ],
        &[s(&corrupt)],
    );
}

#[test]
fn models_and_datasets_of_the_wrong_shape_or_range_are_refused() {
    let i = inputs();
    let d = i.dir.path();
    // A clone's file relabelled as a reward model: its network takes obs (11), a reward model obs + act.
    let fake = d.join("fake_rm.safetensors");
    let mut file = TensorFile::load(&i.models.join("clone.safetensors")).unwrap();
    file.metadata
        .insert("prc.kind".into(), "reward-model".into());
    file.save(&fake, Existing::Refuse).unwrap();
    let run_dir = d.join("run");
    refused(
        d,
        &[
            "train",
            "--method",
            "prc",
            "--env",
            "hopper-v5",
            "--run-dir",
            s(&run_dir),
            "--clone",
            s(&i.models.join("clone.safetensors")),
            "--reward-model",
            s(&fake),
        ],
        &[s(&fake), "maps 11 inputs to 3 outputs", "14 to 1"],
    );
    // Actions outside [-1, 1]: refused by import, offline, prefs build, the pipeline and pretrain,
    // before anything is written.
    let mut data = prc_common::data::read_any(&i.data).unwrap();
    data.actions.iter_mut().for_each(|a| *a *= 3.0);
    let wide = d.join("wide.hdf5");
    data.write(&wide, Existing::Refuse).unwrap();
    refused(
        d,
        &["dataset", "import", s(&wide), "--out", s(&d.join("w.prcd"))],
        &[s(&wide), "outside [-1, 1]"],
    );
    refused(
        d,
        &[
            "offline",
            "--method",
            "oracle-iql",
            "--dataset",
            s(&wide),
            "--run-dir",
            s(&run_dir),
        ],
        &[s(&wide), "outside [-1, 1]"],
    );
    refused(
        d,
        &[
            "prefs",
            "build",
            "--dataset",
            s(&wide),
            "--out",
            s(&d.join("w.json")),
        ],
        &[s(&wide), "outside [-1, 1]"],
    );
    refused(
        d,
        &[
            "pipeline",
            "--env",
            "hopper-v5",
            "--dataset",
            s(&wide),
            "--out-dir",
            s(&d.join("pipe")),
        ],
        &[s(&wide), "outside [-1, 1]"],
    );
    // A directory given as a dataset.
    refused(
        d,
        &["dataset", "info", s(&i.models)],
        &[s(&i.models), "is a directory"],
    );
    // A file given as the run directory.
    refused(
        d,
        &[
            "offline",
            "--method",
            "oracle-iql",
            "--dataset",
            s(&i.data),
            "--run-dir",
            s(&i.prefs),
        ],
        &["--run-dir", s(&i.prefs), "not a directory"],
    );
    // A sweep plan whose lists are empty: sweep-task blames the file, not a flag it was not given.
    let plan_dir = d.join("plan");
    std::fs::create_dir(&plan_dir).unwrap();
    learner_ok(&[
        "sweep",
        "--out-dir",
        s(&plan_dir),
        "--envs",
        "hopper-v5",
        "--kinds",
        "medium",
        "--methods",
        "bc",
        "--seeds",
        "0",
        "--slurm",
        s(&d.join("scripts")),
    ]);
    let plan_file = plan_dir.join("sweep.json");
    let mut plan = prc_tests::read_json(&plan_file);
    plan["seeds"] = serde_json::json!([]);
    std::fs::write(&plan_file, plan.to_string()).unwrap();
    refused(
        d,
        &[
            "sweep-task",
            "--out-dir",
            s(&plan_dir),
            "--stage",
            "behaviour",
            "--task",
            "0",
        ],
        &[s(&plan_file), "not a valid sweep plan"],
    );
    // --slurm on a dangling symbolic link.
    let dangling = d.join("dangling");
    std::os::unix::fs::symlink(d.join("nowhere"), &dangling).unwrap();
    refused(
        d,
        &[
            "sweep",
            "--out-dir",
            s(&d.join("sweep2")),
            "--slurm",
            s(&dangling),
        ],
        &["--slurm", s(&dangling), "not a directory"],
    );
}

/// What a user can type is bounded by what the machine has: networks, datasets and rollouts that would
/// not fit in memory are refused with the estimate and the limit, before anything is allocated.
#[test]
fn sizes_beyond_the_machines_memory_are_refused_with_the_figures() {
    let i = inputs();
    let d = i.dir.path();
    let huge = "100000,100000";
    let models = |name: &str| i.models.join(name).display().to_string();
    refused(
        d,
        &[
            "train",
            "--method",
            "prc",
            "--clone",
            &models("clone.safetensors"),
            "--reward-model",
            &models("reward_model.safetensors"),
            "--env",
            "hopper-v5",
            "--run-dir",
            s(&d.join("run")),
            "--hidden",
            huge,
        ],
        &[huge, "needs about", "GiB"],
    );
    refused(
        d,
        &[
            "offline",
            "--method",
            "oracle-iql",
            "--dataset",
            s(&i.data),
            "--run-dir",
            s(&d.join("off")),
            "--hidden",
            huge,
        ],
        &["--hidden", huge, "needs about"],
    );
    let out = run(
        "prc-actor",
        &["bench", "--env", "hopper-v5", "--hidden", huge],
    );
    assert_eq!(out.status.code(), Some(2), "{}", stderr(&out));
    assert!(stderr(&out).contains("needs about"), "{}", stderr(&out));
    for args in [
        vec![
            "dataset",
            "generate",
            "--env",
            "hopper-v5",
            "--kind",
            "random",
            "--transitions",
            "1000000000000",
            "--out",
            "x.prcd",
        ],
        vec![
            "dataset",
            "rollout",
            "--env",
            "hopper-v5",
            "--steps",
            "1000000000000",
            "--out",
            "x.prcd",
        ],
        vec![
            "pipeline",
            "--transitions",
            "1000000000000",
            "--out-dir",
            "p",
        ],
    ] {
        let mut args = args;
        let out_arg = args
            .iter()
            .position(|a| *a == "--out" || *a == "--out-dir")
            .unwrap()
            + 1;
        let target = d.join(args[out_arg]);
        let target = target.to_str().unwrap().to_string();
        args[out_arg] = &target;
        refused(d, &args, &["1000000000000", "needs about", "GiB"]);
    }
}

#[test]
fn edited_preference_files_are_refused_by_every_reader() {
    let i = inputs();
    let d = i.dir.path();
    let original: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&i.prefs).unwrap()).unwrap();
    let data = prc_common::data::read_any(&i.data).unwrap();
    // A clip start whose 20 steps cross the first episode end.
    let first_end = (0..data.len)
        .find(|&k| data.terminals[k] || data.timeouts[k])
        .unwrap();
    let crossing = first_end.saturating_sub(5);
    type Edit = Box<dyn Fn(&mut serde_json::Value)>;
    let cases: Vec<(&str, Edit, &str)> = vec![
        (
            "label",
            Box::new(|v| v["labels"][0] = 2.into()),
            "label 2 of pair 0",
        ),
        (
            "prob",
            Box::new(|v| v["probabilities"][1] = 1.5.into()),
            "probability 1.5 of pair 1",
        ),
        (
            "cliplen",
            Box::new(|v| v["clip_len"] = 0.into()),
            "clip_len 0",
        ),
        (
            "cross",
            Box::new(move |v| v["pairs"][0][0] = crossing.into()),
            "crosses an episode end",
        ),
    ];
    for (name, edit, expect) in cases {
        let mut v = original.clone();
        edit(&mut v);
        let path = d.join(format!("bad-{name}.json"));
        std::fs::write(&path, serde_json::to_vec(&v).unwrap()).unwrap();
        refused(
            d,
            &[
                "pretrain",
                "--dataset",
                s(&i.data),
                "--prefs",
                s(&path),
                "--out-dir",
                s(&d.join("mm")),
            ],
            &[s(&path), expect],
        );
        refused(
            d,
            &[
                "offline",
                "--method",
                "ipl",
                "--dataset",
                s(&i.data),
                "--prefs",
                s(&path),
                "--run-dir",
                s(&d.join("ipl")),
            ],
            &[s(&path), expect],
        );
    }
}

#[test]
fn an_actor_without_a_learner_says_what_it_waits_for_and_gives_up() {
    let dir = tempfile::tempdir().unwrap();
    let out = run(
        "prc-actor",
        &["run", "--run", s(dir.path()), "--actor-id", "0"],
    );
    assert_eq!(out.status.code(), Some(2));
    assert!(
        stderr(&out).contains("not a run directory"),
        "{}",
        stderr(&out)
    );
    // A finished run.
    std::fs::write(dir.path().join("config.toml"), "").unwrap();
    std::fs::write(
        dir.path().join("summary.json"),
        r#"{"stopped_early": false}"#,
    )
    .unwrap();
    let out = run(
        "prc-actor",
        &["run", "--run", s(dir.path()), "--actor-id", "0"],
    );
    assert_eq!(out.status.code(), Some(2));
    assert!(stderr(&out).contains("finished"), "{}", stderr(&out));
}

#[test]
fn messages_name_what_is_wrong() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    // A float64 file whose values are float32-rounded verifies with float32 tolerances.
    let h5 = d.join("r.hdf5");
    prc_tests::rollout("hopper-v5", 500, 2, &h5);
    let mut data = prc_common::data::read_any(&h5).unwrap();
    data.float_bits = 64;
    let native = d.join("r64.prcd");
    prc_common::data::native::write(&data, &native, Existing::Refuse).unwrap();
    let out = run(
        "prc-learner",
        &["dataset", "verify", "--env", "hopper-v5", s(&native)],
    );
    assert_eq!(
        out.status.code(),
        Some(0),
        "{}{}",
        prc_tests::stdout(&out),
        stderr(&out)
    );
    // No complete episode: said, not "0.0 ± 0.0"; null in JSON.
    let cut = d.join("cut.prcd");
    data.terminals.iter_mut().for_each(|t| *t = false);
    data.timeouts.iter_mut().for_each(|t| *t = false);
    prc_common::data::native::write(&data, &cut, Existing::Refuse).unwrap();
    let text = learner_ok(&["dataset", "info", s(&cut)]);
    assert!(text.contains("no complete episode"), "{text}");
    let json: serde_json::Value =
        serde_json::from_str(&learner_ok(&["dataset", "info", s(&cut), "--json"])).unwrap();
    assert!(json["return_mean"].is_null(), "{json}");
}

#[test]
fn a_pipeline_stopped_by_sigterm_says_so_and_how_to_continue() {
    let dir = tempfile::tempdir().unwrap();
    let out_dir = dir.path().join("pipe");
    let child = Command::new(bin("prc-learner"))
        .args([
            "pipeline",
            "--out-dir",
            s(&out_dir),
            "--behaviour-steps",
            "100000",
        ])
        .env("RUST_LOG", "info")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Stop it once the behaviour run has started training (its metrics log exists).
    let start = Instant::now();
    let behaviour_running = || {
        std::fs::read_dir(out_dir.join("data"))
            .ok()
            .is_some_and(|mut d| {
                d.any(|e| {
                    e.unwrap()
                        .path()
                        .join("behaviour")
                        .join("metrics.jsonl")
                        .is_file()
                })
            })
    };
    while !behaviour_running() {
        assert!(
            start.elapsed() < Duration::from_secs(120),
            "the behaviour run did not start"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap();
    let out = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(143), "{err}");
    assert!(
        err.contains("stopped by SIGTERM") && err.contains("the same command continues"),
        "{err}"
    );
    assert!(!err.contains("no summary"), "{err}");
}

/// A signal during any stage of the pipeline (the behaviour run, the preferences, step 1, the methods)
/// ends it within seconds with 128 + the signal, SIGINT and SIGTERM in turn; the same command then
/// goes on from what was kept and finishes.
#[test]
fn every_pipeline_stage_stops_on_a_signal_and_the_same_command_finishes() {
    use std::io::BufRead;
    let dir = tempfile::tempdir().unwrap();
    let out_dir = dir.path().join("pipe");
    let args = [
        "pipeline",
        "--env",
        "hopper-v5",
        "--kind",
        "medium",
        "--out-dir",
        s(&out_dir),
        "--behaviour-steps",
        "8000",
        "--snapshot-every",
        "4000",
        "--target-return",
        "-1000",
        "--transitions",
        "6000",
        "--pairs",
        "2000",
        "--reward-steps",
        "2000",
        "--bc-steps",
        "2000",
        "--rl-steps",
        "8000",
        "--offline-steps",
        "3000",
        "--eval-episodes",
        "2",
        "--jobs",
        "2",
    ];
    // Each stage announces itself in the log; the signal goes out just after.
    let stages = [
        ("the behaviour run", "training the behaviour policy"),
        ("the preferences", "preference pairs of"),
        ("step 1", "step 1: reward model"),
        ("the methods", "offline training on"),
    ];
    for (i, (stage, marker)) in stages.iter().enumerate() {
        let (signal, code) = if i % 2 == 0 {
            ("-INT", 130)
        } else {
            ("-TERM", 143)
        };
        let mut child = Command::new(bin("prc-learner"))
            .args(args)
            .env("RUST_LOG", "info")
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let (tx, rx) = std::sync::mpsc::channel();
        let stderr = child.stderr.take().unwrap();
        let reader = std::thread::spawn(move || {
            for line in std::io::BufReader::new(stderr)
                .lines()
                .map_while(Result::ok)
            {
                let _ = tx.send(line);
            }
        });
        // Waits on the progress the program reports, not on a guess of the machine's speed: the
        // pipeline logs a line every few seconds while it works, so only two minutes without one (or
        // half an hour in all) means it is stuck.
        let mut log = String::new();
        let start = Instant::now();
        loop {
            let wait = Duration::from_secs(120)
                .min(Duration::from_secs(1800).saturating_sub(start.elapsed()));
            let line = rx.recv_timeout(wait).unwrap_or_else(|_| {
                panic!(
                    "{stage} did not begin ({:.0} s, the last line {wait:?} ago): {log}",
                    start.elapsed().as_secs_f64()
                )
            });
            log.push_str(&line);
            log.push('\n');
            if line.contains(marker) {
                break;
            }
        }
        std::thread::sleep(Duration::from_millis(300));
        Command::new("kill")
            .args([signal, &child.id().to_string()])
            .status()
            .unwrap();
        let signalled = Instant::now();
        let status = loop {
            if let Some(status) = child.try_wait().unwrap() {
                break status;
            }
            if signalled.elapsed() > Duration::from_secs(15) {
                let _ = child.kill();
                panic!("{stage}: still running 15 s after kill {signal}: {log}");
            }
            std::thread::sleep(Duration::from_millis(50));
        };
        reader.join().unwrap();
        log.extend(rx.try_iter().map(|l| l + "\n"));
        assert_eq!(status.code(), Some(code), "{stage}, kill {signal}: {log}");
        assert!(log.contains("stopped"), "{stage}: {log}");
    }
    let out = prc_tests::run_logged("prc-learner", &args, "info");
    let err = stderr(&out);
    assert!(out.status.success(), "{err}");
    let results = prc_tests::read_json(out_dir.join("medium-data0/seed0/results.json"));
    let rows = results["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 7, "{results}");
    assert!(
        rows.iter()
            .all(|r| r["best_score"].as_f64().is_some_and(f64::is_finite)),
        "{results}"
    );
}

/// A fifo, a directory or a device where a file is read is refused at once, naming it: no reader
/// blocks on a fifo with no writer.
#[test]
fn non_regular_inputs_are_refused_at_once() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let fifo = d.join("data.hdf5");
    assert!(
        Command::new("mkfifo")
            .arg(&fifo)
            .status()
            .unwrap()
            .success()
    );
    // A Minari directory whose metadata is a fifo.
    let minari = d.join("mds");
    let data = d.join("real.prcd");
    prc_tests::rollout("hopper-v5", 300, 0, &data);
    learner_ok(&[
        "dataset",
        "export",
        s(&data),
        "--format",
        "minari",
        "--out",
        s(&minari),
    ]);
    let meta = minari.join("data/metadata.json");
    std::fs::remove_file(&meta).unwrap();
    assert!(
        Command::new("mkfifo")
            .arg(&meta)
            .status()
            .unwrap()
            .success()
    );
    // A report directory whose results.json is a fifo.
    let runs = d.join("runs/seed0");
    std::fs::create_dir_all(&runs).unwrap();
    assert!(
        Command::new("mkfifo")
            .arg(runs.join("results.json"))
            .status()
            .unwrap()
            .success()
    );
    let out_dir = d.join("pipe");
    let prefs = d.join("p.json");
    let runs_root = d.join("runs");
    let cases: Vec<(Vec<&str>, Vec<&str>)> = vec![
        (
            vec![
                "pipeline",
                "--env",
                "hopper-v5",
                "--dataset",
                s(&fifo),
                "--out-dir",
                s(&out_dir),
            ],
            vec![s(&fifo), "a fifo"],
        ),
        (vec!["dataset", "info", s(&fifo)], vec![s(&fifo), "a fifo"]),
        (
            vec!["dataset", "info", s(&minari)],
            vec!["metadata.json", "a fifo"],
        ),
        (
            vec![
                "prefs",
                "build",
                "--dataset",
                "/dev/zero",
                "--out",
                s(&prefs),
            ],
            vec!["/dev/zero", "a device"],
        ),
        (
            vec!["report", s(&runs_root)],
            vec!["results.json", "a fifo"],
        ),
    ];
    for (args, mentions) in cases {
        let before = snapshot(d);
        let out = prc_tests::output_within(
            Command::new(bin("prc-learner")).args(&args),
            Duration::from_secs(60),
        );
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {err}");
        for m in mentions {
            assert!(err.contains(m), "{args:?}: the message names {m:?}: {err}");
        }
        assert_eq!(before, snapshot(d), "{args:?} changed {}", d.display());
    }
}

/// Settings that used to be ignored without a word are refused, naming the setting.
#[test]
fn settings_that_would_be_ignored_are_refused() {
    use std::os::unix::ffi::OsStrExt;
    let i = inputs();
    let d = i.dir.path();
    for (var, value, mentions) in [
        (
            "PRC_PROGRESS",
            std::ffi::OsStr::new("fancy"),
            "PRC_PROGRESS=fancy",
        ),
        (
            "PRC_NATIVE_ISA",
            std::ffi::OsStr::from_bytes(b"avx\xff"),
            "not UTF-8",
        ),
    ] {
        let out = Command::new(bin("prc-learner"))
            .args(["dataset", "info", s(&i.data)])
            .env(var, value)
            .output()
            .unwrap();
        let err = stderr(&out);
        assert_eq!(out.status.code(), Some(2), "{var}: {err}");
        assert!(err.contains(mentions), "{var}: {err}");
    }
    let models = |name: &str| i.models.join(name).display().to_string();
    refused(
        d,
        &[
            "train",
            "--method",
            "prc",
            "--algo",
            "ppo",
            "--env",
            "hopper-v5",
            "--run-dir",
            s(&d.join("run")),
            "--clone",
            &models("clone.safetensors"),
            "--reward-model",
            &models("reward_model.safetensors"),
            "--learner-threads",
            "2",
        ],
        &["--learner-threads 2", "SAC only"],
    );
    // `dataset info` says what a Minari directory is.
    let minari = d.join("mds");
    learner_ok(&[
        "dataset",
        "export",
        s(&i.data),
        "--format",
        "minari",
        "--out",
        s(&minari),
    ]);
    let info = learner_ok(&["dataset", "info", s(&minari)]);
    assert!(
        info.contains("Minari dataset directory") && !info.contains("D4RL-layout"),
        "{info}"
    );
}
