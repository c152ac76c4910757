//! Datasets through the real binaries: `dataset generate` (a SAC behaviour run with actor processes,
//! snapshots, sampled-action rollouts) for every kind, the native file's import/export/info, and the
//! main job (`pipeline`) on a tiny budget.

use std::path::Path;

use prc_tests::{run, run_logged, stderr, stdout};

fn ok(args: &[&str]) -> (String, String) {
    let out = run_logged("prc-learner", args, "info");
    assert!(
        out.status.success(),
        "{args:?}\n{}\n{}",
        stdout(&out),
        stderr(&out)
    );
    (stdout(&out), stderr(&out))
}

fn code(args: &[&str]) -> (Option<i32>, String) {
    let out = run("prc-learner", args);
    (out.status.code(), stderr(&out))
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn info(file: &Path) -> serde_json::Value {
    let (text, _) = ok(&["dataset", "info", "--json", s(file)]);
    serde_json::from_str(&text).unwrap()
}

#[test]
fn generate_every_kind_and_verify_against_its_env() {
    let dir = tempfile::tempdir().unwrap();
    let work = dir.path().join("work");
    let common = |kind: &str, out: &Path| -> Vec<String> {
        [
            "dataset",
            "generate",
            "--env",
            "hopper-v5",
            "--kind",
            kind,
            "--out",
            s(out),
            "--work-dir",
            s(&work),
            "--train-steps",
            "3000",
            "--snapshot-every",
            "1000",
            "--snapshot-episodes",
            "2",
            "--target-return",
            "-1000",
            "--transitions",
            "2500",
            "--seed",
            "3",
        ]
        .iter()
        .map(|x| x.to_string())
        .collect()
    };
    let medium = dir.path().join("medium.prcd");
    let args = common("medium", &medium);
    let (_, log) = ok(&args.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(log.contains("training the behaviour policy"), "{log}");
    let m = info(&medium);
    assert_eq!(m["transitions"], 2500);
    assert_eq!(m["format"], "native (memory-mapped)");
    assert_eq!(m["env"], "hopper-v5");
    assert!(
        m["metadata"].to_string().contains("sac snapshot at"),
        "{}",
        m["metadata"]
    );
    assert!(work.join("behaviour/snapshots").read_dir().unwrap().count() >= 3);
    // Sampled-action rollouts with recorded states replay exactly in the env they were made in…
    let (c, err) = code(&["dataset", "verify", "--env", "hopper-v5", s(&medium)]);
    assert_eq!(c, Some(0), "{err}");
    // …and not in the D4RL-compatible variant? Hopper's variants differ only in the alive bonus on the
    // terminating step, so a mismatch shows where an episode terminated.
    let (c, _) = code(&["dataset", "verify", "--env", "hopper-d4rl", s(&medium)]);
    assert_eq!(c, Some(1));

    // Other kinds reuse the trained snapshots.
    for (kind, min_len) in [
        ("medium-replay", 1000),
        ("medium-expert", 2500),
        ("expert", 2500),
        ("random", 2500),
    ] {
        let out = dir.path().join(format!("{kind}.hdf5"));
        let args = common(kind, &out);
        let (_, log) = ok(&args.iter().map(String::as_str).collect::<Vec<_>>());
        assert!(
            !log.contains("training the behaviour policy"),
            "{kind} retrained: {log}"
        );
        let i = info(&out);
        assert_eq!(i["format"], "D4RL-layout HDF5");
        assert!(i["transitions"].as_u64().unwrap() >= min_len, "{kind}: {i}");
        let (c, err) = code(&["dataset", "verify", "--env", "hopper-v5", s(&out)]);
        assert_eq!(c, Some(0), "{kind}: {err}");
    }
    // An existing output is never overwritten.
    let args = common("medium", &medium);
    let (c, err) = code(&args.iter().map(String::as_str).collect::<Vec<_>>());
    assert_eq!(c, Some(2));
    assert!(err.contains("already exists"), "{err}");
    // A medium level no snapshot reached is an error that says what was reached.
    let unreachable = dir.path().join("never.prcd");
    let mut args = common("medium", &unreachable);
    let t = args.iter().position(|a| a == "-1000").unwrap();
    args[t] = "100000".into();
    let (c, err) = code(&args.iter().map(String::as_str).collect::<Vec<_>>());
    assert_eq!(c, Some(2));
    assert!(
        err.contains("no snapshot") && err.contains("reached the medium level 100000"),
        "{err}"
    );
    assert!(!unreachable.exists());
}

#[test]
fn import_export_info_round_trip() {
    let dir = tempfile::tempdir().unwrap();
    let h5 = dir.path().join("r.hdf5");
    prc_tests::rollout("walker2d-v5", 3000, 4, &h5);
    let native = dir.path().join("r.prcd");
    ok(&["dataset", "import", s(&h5), "--out", s(&native)]);
    let back = dir.path().join("back.hdf5");
    ok(&["dataset", "export", s(&native), "--out", s(&back)]);
    let (a, b, c) = (info(&h5), info(&native), info(&back));
    for key in [
        "transitions",
        "episodes",
        "return_mean",
        "env",
        "terminals",
        "timeouts",
    ] {
        assert_eq!(a[key], b[key], "{key}");
        assert_eq!(a[key], c[key], "{key}");
    }
    let (code_v, err) = code(&["dataset", "verify", "--env", "walker2d-v5", s(&native)]);
    assert_eq!(code_v, Some(0), "{err}");
    // The preference set of one file works with the other: the content hash is the same.
    let prefs = dir.path().join("p.json");
    ok(&["prefs", "build", "--dataset", s(&h5), "--out", s(&prefs)]);
    let models = dir.path().join("m");
    ok(&[
        "pretrain",
        "--dataset",
        s(&native),
        "--prefs",
        s(&prefs),
        "--out-dir",
        s(&models),
        "--reward-steps",
        "50",
        "--bc-steps",
        "50",
    ]);

    // Bad input.
    let (c1, e1) = code(&["dataset", "import", s(&h5), "--out", s(&native)]);
    assert_eq!(c1, Some(2));
    assert!(e1.contains("already exists"), "{e1}");
    let (c2, e2) = code(&[
        "dataset",
        "export",
        s(&h5),
        "--out",
        s(&dir.path().join("x.hdf5")),
    ]);
    assert_eq!(c2, Some(2));
    assert!(e2.contains("not a native dataset"), "{e2}");
    let bytes = std::fs::read(&native).unwrap();
    let cut = dir.path().join("cut.prcd");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let (c3, e3) = code(&["dataset", "info", s(&cut)]);
    assert_eq!(c3, Some(2));
    assert!(e3.contains("cut.prcd") && e3.contains("corrupt"), "{e3}");
    let out = dir.path().join("from-cut.hdf5");
    let (c4, _) = code(&["dataset", "export", s(&cut), "--out", s(&out)]);
    assert_eq!(c4, Some(2));
    assert!(!out.exists(), "no output from a corrupt input");
}

#[test]
fn minari_export_import_verify_and_use() {
    let dir = tempfile::tempdir().unwrap();
    let native = dir.path().join("r.prcd");
    prc_tests::rollout("hopper-v5", 3000, 2, &native);
    let minari = dir.path().join("hopper-random-v0");
    let (text, _) = ok(&[
        "dataset",
        "export",
        s(&native),
        "--format",
        "minari",
        "--out",
        s(&minari),
    ]);
    assert!(text.contains("Minari dataset"), "{text}");
    // The layout the `minari` package reads.
    assert!(minari.join("data/main_data.hdf5").is_file());
    let meta = prc_tests::read_json(minari.join("data/metadata.json"));
    let spec: serde_json::Value = serde_json::from_str(
        meta["env_spec"]
            .as_str()
            .expect("env_spec is a JSON string"),
    )
    .unwrap();
    assert_eq!(spec["id"], "Hopper-v5");
    assert_eq!(meta["total_steps"], 3000);
    // Every dataset command reads the directory: the same content as the native file.
    let (a, b) = (info(&native), info(&minari));
    for key in [
        "transitions",
        "episodes",
        "return_mean",
        "env",
        "terminals",
        "timeouts",
    ] {
        assert_eq!(a[key], b[key], "{key}");
    }
    let (code_v, err) = code(&["dataset", "verify", "--env", "hopper-v5", s(&minari)]);
    assert_eq!(code_v, Some(0), "{err}");
    let back = dir.path().join("back.prcd");
    let (t1, _) = ok(&["dataset", "import", s(&minari), "--out", s(&back)]);
    let hash = |t: &str| {
        t.split("content hash ")
            .nth(1)
            .unwrap()
            .split(')')
            .next()
            .unwrap()
            .to_string()
    };
    let (t0, _) = ok(&[
        "dataset",
        "export",
        s(&native),
        "--out",
        s(&dir.path().join("x.hdf5")),
    ]);
    assert_eq!(hash(&t1), hash(&t0), "{t1} / {t0}");
    // A preference set built on the directory serves the native file (same content hash).
    let prefs = dir.path().join("p.json");
    ok(&[
        "prefs",
        "build",
        "--dataset",
        s(&minari),
        "--out",
        s(&prefs),
    ]);
    ok(&[
        "pretrain",
        "--dataset",
        s(&back),
        "--prefs",
        s(&prefs),
        "--out-dir",
        s(&dir.path().join("m")),
        "--reward-steps",
        "20",
        "--bc-steps",
        "20",
    ]);

    // Refusals: an existing output, a D4RL-variant env, an env id it cannot map.
    let (c1, e1) = code(&[
        "dataset",
        "export",
        s(&native),
        "--format",
        "minari",
        "--out",
        s(&minari),
    ]);
    assert_eq!(c1, Some(2), "{e1}");
    assert!(e1.contains("already exists"), "{e1}");
    let out = dir.path().join("d4rl-v0");
    let (c2, e2) = code(&[
        "dataset",
        "export",
        s(&native),
        "--format",
        "minari",
        "--env",
        "hopper-d4rl",
        "--out",
        s(&out),
    ]);
    assert_eq!(c2, Some(2), "{e2}");
    assert!(e2.contains("v5") && !out.exists(), "{e2}");
    let meta_path = minari.join("data/metadata.json");
    let text = std::fs::read_to_string(&meta_path).unwrap();
    std::fs::write(&meta_path, text.replace("Hopper-v5", "Ant-v5")).unwrap();
    let (c3, e3) = code(&["dataset", "info", s(&minari)]);
    assert_eq!(c3, Some(2), "{e3}");
    assert!(
        e3.contains("metadata.json") && e3.contains("Ant-v5"),
        "{e3}"
    );
}

#[test]
fn pipeline_runs_end_to_end_on_a_tiny_budget() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("pipe");
    let tiny = [
        "--reward-steps",
        "300",
        "--bc-steps",
        "500",
        "--pairs",
        "2000",
        "--rl-steps",
        "6000",
        "--offline-steps",
        "200",
        "--eval-episodes",
        "2",
    ];
    let mut args = vec![
        "pipeline",
        "--env",
        "hopper-v5",
        "--kind",
        "medium",
        "--out-dir",
        s(&out),
        "--behaviour-steps",
        "6000",
        "--snapshot-every",
        "5000",
        "--target-return",
        "-1000",
        "--transitions",
        "6000",
        "--jobs",
        "2",
    ];
    args.extend(tiny);
    let (text, log) = ok(&args);
    // The same command one job at a time in a fresh directory: every stage — the behaviour run, the
    // dataset, preferences, step 1, PRC, naive, KL and the offline methods — writes the same bytes.
    let fresh = dir.path().join("pipe-one-job");
    let mut one_job: Vec<&str> = args
        .iter()
        .map(|&a| if a == s(&out) { s(&fresh) } else { a })
        .collect();
    let jobs = one_job.iter().position(|&a| a == "--jobs").unwrap();
    one_job[jobs + 1] = "1";
    ok(&one_job);
    let compared = prc_tests::assert_same_outputs(&out, &fresh);
    assert!(compared >= 50, "{compared} files compared");
    std::fs::remove_dir_all(&fresh).unwrap();
    // The offline stages run with --resume (a killed one continues from its checkpoint); none had one.
    assert_eq!(
        log.matches("nothing to resume; starting").count(),
        3,
        "{log}"
    );
    for label in [
        "BC (π_b⁰)",
        "PRC (SAC, r = 0.5)",
        "paper (best)",
        "selected",
    ] {
        assert!(text.contains(label), "{label} missing: {text}");
    }
    let seed_dir = out.join("medium-data0/seed0");
    let r = prc_tests::read_json(seed_dir.join("results.json"));
    let rows = r["rows"].as_array().unwrap();
    let methods: Vec<&str> = rows.iter().map(|r| r["method"].as_str().unwrap()).collect();
    assert_eq!(
        methods,
        ["bc", "naive", "kl", "ipl", "rm-iql", "prc", "oracle-iql"]
    );
    for row in rows {
        for key in ["best_score", "final_score", "selected_score"] {
            assert!(row[key].as_f64().unwrap().is_finite(), "{key}: {row}");
        }
        // The paper's hopper-medium row is printed beside ours.
        assert!(row["paper"][0].as_f64().unwrap() > 0.0, "{row}");
    }
    assert_eq!(
        rows[5]["paper"][0], 71.0,
        "the paper's PRC on hopper-medium"
    );
    assert!(r["reward_heldout_accuracy"].as_f64().unwrap() > 0.0);
    assert!(r["cpu"].as_str().is_some_and(|c| !c.is_empty()));
    // The comparison video (BC, PRC and the best baseline side by side): MP4 with ffmpeg, else GIF.
    let video = ["comparison.mp4", "comparison.gif"]
        .map(|f| seed_dir.join(f))
        .into_iter()
        .find(|p| p.is_file())
        .unwrap_or_else(|| panic!("no comparison video:\n{log}"));
    assert!(
        std::fs::metadata(&video).unwrap().len() > 1000,
        "{}",
        video.display()
    );
    // Every RL method leaves its policy files; PRC's embeds the clone.
    for method in ["prc", "naive", "kl"] {
        for file in ["policy.safetensors", "policy-best.safetensors"] {
            assert!(
                seed_dir.join(method).join(file).is_file(),
                "{method}/{file}"
            );
        }
    }
    let figure = std::fs::read_to_string(seed_dir.join("comparison.svg")).unwrap();
    for label in [
        "PRC (SAC, r = 0.5)",
        "RM+IQL",
        "env steps",
        "gradient steps",
    ] {
        assert!(
            figure.contains(label),
            "{label} not in the comparison figure"
        );
    }
    for method in ["rm-iql", "ipl", "oracle-iql"] {
        let sm = prc_tests::read_json(seed_dir.join(format!("{method}/summary.json")));
        assert_eq!(sm["gradient_steps"], 200, "{method}: {sm}");
        assert_eq!(sm["evaluations"], 11, "every 20 steps, a tenth: {sm}");
    }
    let kl_cfg = std::fs::read_to_string(seed_dir.join("kl/config.toml")).unwrap();
    assert!(
        kl_cfg.contains("[method]\nkind = \"kl\"\nalpha = 0.1"),
        "{kl_cfg}"
    );
    let naive_cfg = std::fs::read_to_string(seed_dir.join("naive/config.toml")).unwrap();
    assert!(
        naive_cfg.contains("[method]\nkind = \"naive\"")
            && !naive_cfg.contains("\nalpha = ")
            && naive_cfg.contains("gaussian_clone.safetensors"),
        "{naive_cfg}"
    );
    // A run killed after its checkpoint (no summary and no stage record yet) is resumed, not redone;
    // the rest is reused.
    std::fs::remove_file(seed_dir.join("prc/summary.json")).unwrap();
    std::fs::remove_file(seed_dir.join("prc/.prc-stage.json")).unwrap();
    // The same command (one job at a time).
    let mut again = args.clone();
    again[jobs + 1] = "1";
    let (_, log2) = ok(&again);
    assert!(log2.contains("resuming the unfinished prc"), "{log2}");
    assert!(log2.contains("reusing the dataset"), "{log2}");
    assert!(!log2.contains("training the behaviour policy"), "{log2}");
    assert!(seed_dir.join("prc/summary.json").is_file());

    // Damaged outputs of finished stages are found by their recorded hashes and their stages made
    // again, saying so; being fixed by their seeds, they come out as they were.
    let before = prc_common::repro::manifest(&out).unwrap();
    std::fs::write(seed_dir.join("models/pretrain.json"), "{ damaged").unwrap();
    std::fs::remove_file(seed_dir.join("rm-iql/summary.json")).unwrap();
    let policy = seed_dir.join("kl/policy-best.safetensors");
    let mut bytes = std::fs::read(&policy).unwrap();
    let last = bytes.len() - 1;
    bytes[last] ^= 1;
    std::fs::write(&policy, bytes).unwrap();
    let (_, log3) = ok(&again);
    for said in [
        "step 1 (",
        "damaged: pretrain.json is not as written; making it again",
        "the rm-iql run (",
        "damaged: summary.json is missing; making it again",
        "the kl (",
        "damaged: policy-best.safetensors is not as written; making it again",
    ] {
        assert!(log3.contains(said), "{said}:\n{log3}");
    }
    assert!(log3.contains("reusing the finished naive"), "{log3}");
    assert!(!log3.contains("training the naive"), "{log3}");
    let after = prc_common::repro::manifest(&out).unwrap();
    assert_eq!(prc_common::repro::compare(&before, &after), []);
    assert!(after.files.len() >= 50);

    // Other settings in the same directory are another run's results: refused, naming the setting,
    // and nothing is written over.
    let results = std::fs::read(seed_dir.join("results.json")).unwrap();
    let longer: Vec<&str> = again
        .iter()
        .enumerate()
        .map(|(i, &a)| {
            if again[i.saturating_sub(1)] == "--rl-steps" {
                "7000"
            } else {
                a
            }
        })
        .collect();
    let (c, e) = code(&longer);
    assert_ne!(c, Some(0), "{e}");
    assert!(
        e.contains("was made with other settings (env_steps: 6000 recorded, 7000 now)")
            && e.contains("use another --out-dir"),
        "{e}"
    );
    assert_eq!(
        std::fs::read(seed_dir.join("results.json")).unwrap(),
        results
    );

    // The same dataset given with --dataset, one job at a time: the deterministic stages (preferences,
    // step 1, the offline methods) come out exactly as they did two at a time.
    let data = out.join("data/hopper-v5-medium-data0.prcd");
    let out2 = dir.path().join("pipe2");
    let mut given = vec![
        "pipeline",
        "--env",
        "hopper-v5",
        "--out-dir",
        s(&out2),
        "--dataset",
        s(&data),
        "--jobs",
        "1",
    ];
    given.extend(tiny);
    ok(&given);
    let r2 = prc_tests::read_json(out2.join("hopper-v5-medium-data0/seed0/results.json"));
    // The given file's name says its kind: the table's row is medium, as for the generated one.
    assert_eq!(r2["kind"], "medium");
    assert_eq!(r2["reward_heldout_accuracy"], r["reward_heldout_accuracy"]);
    for (i, method) in [(0, "bc"), (3, "ipl"), (4, "rm-iql"), (6, "oracle-iql")] {
        let (a, b) = (&rows[i], &r2["rows"][i]);
        assert_eq!(a["method"], method);
        for key in ["best_return", "final_return", "selected_return"] {
            assert_eq!(a[key], b[key], "{method} {key}: two jobs at a time vs one");
        }
    }

    // Another file of the same name is another dataset: its run is refused before anything is
    // written, naming the preference pairs of the earlier one, and the earlier results stay.
    let results2 = out2.join("hopper-v5-medium-data0/seed0/results.json");
    let before = std::fs::read(&results2).unwrap();
    let other = dir.path().join("other/hopper-v5-medium-data0.hdf5");
    std::fs::create_dir_all(other.parent().unwrap()).unwrap();
    prc_tests::rollout("hopper-v5", 6000, 9, &other);
    let mut same_name = given.clone();
    let at = same_name.iter().position(|&a| a == s(&data)).unwrap();
    same_name[at] = s(&other);
    let (c, e) = code(&same_name);
    assert_eq!(c, Some(2), "{e}");
    assert!(
        e.contains("prefs.json: the preference pairs of another run (dataset hash")
            && e.contains(s(&other))
            && e.contains("use another --out-dir"),
        "{e}"
    );
    assert_eq!(std::fs::read(&results2).unwrap(), before);

    // Another data seed on the given file: its own preference pairs in its own directory.
    let mut seed3 = given.clone();
    seed3.extend(["--data-seed", "3"]);
    ok(&seed3);
    let set3 = out2.join("hopper-v5-medium-data0-data3");
    let r3 = prc_tests::read_json(set3.join("seed0/results.json"));
    assert_eq!(r3["data_seed"], 3);
    assert_eq!(prc_tests::read_json(set3.join("prefs.json"))["seed"], 3);
    assert_eq!(std::fs::read(&results2).unwrap(), before);
}

#[test]
fn nan_in_a_dataset_is_refused_by_every_command_that_reads_it() {
    let dir = tempfile::tempdir().unwrap();
    let h5 = dir.path().join("r.hdf5");
    prc_tests::rollout("hopper-v5", 600, 5, &h5);
    for (key, ext) in [
        ("observations", "prcd"),
        ("actions", "hdf5"),
        ("rewards", "prcd"),
    ] {
        let mut data = prc_common::data::read_any(&h5).unwrap();
        match key {
            "observations" => data.observations[7 * 11 + 2] = f64::NAN,
            "actions" => data.actions[7 * 3] = f64::INFINITY,
            _ => data.rewards[7] = f64::NAN,
        }
        let bad = dir.path().join(format!("bad-{key}.{ext}"));
        if ext == "prcd" {
            prc_common::data::native::write(&data, &bad, prc_common::output::Existing::Refuse)
                .unwrap();
        } else {
            data.write(&bad, prc_common::output::Existing::Refuse)
                .unwrap();
        }
        let prefs = dir.path().join(format!("p-{key}.json"));
        let (c, err) = code(&["prefs", "build", "--dataset", s(&bad), "--out", s(&prefs)]);
        assert_eq!(c, Some(2), "{key}: {err}");
        assert!(
            err.contains(&format!("bad-{key}")) && err.contains(key) && err.contains("row 7"),
            "{err}"
        );
        assert!(!prefs.exists(), "nothing written for a bad dataset");
        let (c, err) = code(&["dataset", "info", s(&bad)]);
        assert_eq!(c, Some(2), "{key}: {err}");
    }
}

/// A genuine Gymnasium record with float32 states (tests/fixtures/gymnasium/) has rows where the
/// rounding of the stored state is amplified at a contact: verify says they are consistent within the
/// stored precision and exits 0, while a real difference of the same size at another row, or another
/// env's physics, is still a mismatch (exit 1).
#[test]
fn verify_accepts_a_gymnasium_record_whose_contact_rows_amplify_float32_rounding() {
    let fixture = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("fixtures/gymnasium/hopper-v5-float32-contacts.hdf5");
    let out = run(
        "prc-learner",
        &["dataset", "verify", "--env", "hopper-v5", s(&fixture)],
    );
    let printed = stdout(&out);
    assert_eq!(out.status.code(), Some(0), "{printed}{}", stderr(&out));
    assert!(
        printed.contains(
            "2 rows beyond the tolerances are consistent within the stored precision (rows 47, 153)"
        ) && printed.contains("MATCH"),
        "{printed}"
    );
    // The same file with a next observation moved by 0.01 at a row without contact.
    let dir = tempfile::tempdir().unwrap();
    let mut data = prc_common::data::read_any(&fixture).unwrap();
    let dim = data.obs_dim;
    data.next_observations.as_mut().unwrap()[10 * dim + 5] += 0.01;
    let moved = dir.path().join("moved.hdf5");
    data.write(&moved, prc_common::output::Existing::Refuse)
        .unwrap();
    let out = run(
        "prc-learner",
        &[
            "dataset",
            "verify",
            "--env",
            "hopper-v5",
            "--json",
            s(&moved),
        ],
    );
    assert_eq!(out.status.code(), Some(1), "{}", stdout(&out));
    let report: serde_json::Value = serde_json::from_str(&stdout(&out)).unwrap();
    assert_eq!(report["obs_mismatches"], 1, "{report}");
    assert_eq!(report["max_obs_error"]["row"], 47, "{report}");
    assert_eq!(report["precision_rows"], 2, "{report}");
    // Another env's physics: Walker2d's dimensions differ; hopper-d4rl's terminal reward does.
    let (c, _) = code(&["dataset", "verify", "--env", "hopper-d4rl", s(&fixture)]);
    assert_eq!(c, Some(1));
}
