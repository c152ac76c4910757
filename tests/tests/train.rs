//! `prc-learner train` with real actor processes (1 learner + 1 actor: CI has two cores).
//! Learning is shown by a margin over the untrained policy, evaluated in the same run (eval.csv's first
//! row is the policy before any update).

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use prc_tests::{bin, run, run_logged, stderr, stdout};

fn summary(dir: &Path) -> serde_json::Value {
    prc_tests::read_json(dir.join("summary.json"))
}

/// (env_steps, return_mean) rows of eval.csv.
fn evals(dir: &Path) -> Vec<(f64, f64)> {
    let text = std::fs::read_to_string(dir.join("eval.csv")).unwrap();
    let mut lines = text.lines();
    assert!(
        lines
            .next()
            .unwrap()
            .starts_with("env_steps,updates,policy_version")
    );
    lines
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            (f[0].parse().unwrap(), f[4].parse().unwrap())
        })
        .collect()
}

fn check_outputs(dir: &Path) {
    for f in [
        "config.toml",
        "metrics.jsonl",
        "eval.csv",
        "summary.json",
        "plots/eval_return.svg",
        "plots/train_return.svg",
        "checkpoints/learner.safetensors",
        "policy.safetensors",
        "policy-best.safetensors",
    ] {
        assert!(dir.join(f).is_file(), "{f} is missing");
    }
    let svg = std::fs::read_to_string(dir.join("plots/eval_return.svg")).unwrap();
    assert!(
        svg.contains("<svg") && svg.contains("polyline"),
        "the plot has a curve"
    );
    let metrics = std::fs::read_to_string(dir.join("metrics.jsonl")).unwrap();
    let first: serde_json::Value = serde_json::from_str(metrics.lines().next().unwrap()).unwrap();
    assert!(first["env_steps"].is_u64());
    let log = std::fs::read_to_string(dir.join("logs/actor-0.log")).unwrap();
    assert!(
        log.contains("learner says stop"),
        "the actor exited on the learner's word:\n{log}"
    );
}

#[test]
fn sac_learns_hopper_with_one_actor_process() {
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("sac");
    let out = run_logged(
        "prc-learner",
        &[
            "train",
            "--env",
            "hopper-v5",
            "--algo",
            "sac",
            "--actors",
            "1",
            "--run-dir",
            run_dir.to_str().unwrap(),
            "--env-steps",
            "15000",
            "--warmup",
            "2000",
            "--eval-every",
            "5000",
            "--eval-episodes",
            "5",
            "--seed",
            "1",
        ],
        "info",
    );
    assert!(out.status.success(), "{}\n{}", stdout(&out), stderr(&out));
    check_outputs(&run_dir);
    let s = summary(&run_dir);
    assert_eq!(s["env"], "hopper-v5");
    assert_eq!(s["algo"], "sac");
    assert_eq!(s["transitions_lost"], 0);
    assert_eq!(s["actor_restarts"], 0);
    assert!(s["env_steps"].as_u64().unwrap() >= 15000);
    // Replay ratio 1 after a 2000-step warm-up: updates = env steps − warm-up.
    let (steps, updates) = (
        s["env_steps"].as_u64().unwrap(),
        s["updates"].as_u64().unwrap(),
    );
    assert_eq!(updates, steps - 2000, "replay ratio 1 is enforced");
    let e = evals(&run_dir);
    let (first_steps, untrained) = e[0];
    assert_eq!(
        first_steps, 0.0,
        "the first evaluation is of the untrained policy"
    );
    let trained = s["final_eval_return"].as_f64().unwrap();
    assert!(
        trained > untrained + 100.0,
        "SAC did not learn: untrained {untrained:.1}, trained {trained:.1}"
    );
}

fn bytes(path: &Path) -> Vec<u8> {
    std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// By default (lockstep) a SAC run is fixed by its seed: on one learner thread and on two (the same
/// arithmetic, other timings) every evaluation and every saved policy agree byte for byte. With
/// `--async` the actor runs ahead of the updates by however much the speeds allow, and such runs differ.
#[test]
fn a_sac_run_is_fixed_by_its_seed() {
    let dir = tempfile::tempdir().unwrap();
    let train = |threads: &str| {
        let run_dir = dir.path().join(format!("lockstep-{threads}"));
        let out = run_logged(
            "prc-learner",
            &[
                "train",
                "--env",
                "hopper-v5",
                "--algo",
                "sac",
                "--learner-threads",
                threads,
                "--run-dir",
                run_dir.to_str().unwrap(),
                "--env-steps",
                "6000",
                "--warmup",
                "1000",
                "--eval-every",
                "1000",
                "--eval-episodes",
                "3",
                "--snapshots",
                "--seed",
                "3",
            ],
            "info",
        );
        assert!(out.status.success(), "{}\n{}", stdout(&out), stderr(&out));
        run_dir
    };
    let (one, two) = (train("1"), train("2"));
    let csv = |d: &Path| std::fs::read_to_string(d.join("eval.csv")).unwrap();
    assert_eq!(csv(&one), csv(&two), "the evaluations differ");
    let e = evals(&one);
    assert_eq!(
        e.iter().map(|r| r.0).collect::<Vec<_>>(),
        [0.0, 1000.0, 2000.0, 3000.0, 4000.0, 5000.0, 6000.0],
        "each evaluation at its step"
    );
    assert!(
        e[6].1 > e[0].1 + 50.0,
        "the runs learned (so the comparison can fail): {e:?}"
    );
    let mut snapshots = 0;
    for entry in std::fs::read_dir(one.join("snapshots")).unwrap() {
        let name = entry.unwrap().file_name();
        assert_eq!(
            bytes(&one.join("snapshots").join(&name)),
            bytes(&two.join("snapshots").join(&name)),
            "{name:?} differs"
        );
        snapshots += 1;
    }
    assert_eq!(snapshots, 7);
    for d in [&one, &two] {
        let s = summary(d);
        assert_eq!(
            (s["env_steps"].as_u64(), s["updates"].as_u64()),
            (Some(6000), Some(5000))
        );
        assert_eq!(
            s["mean_policy_lag"].as_f64(),
            Some(0.0),
            "rows act on the newest weights"
        );
    }
    assert!(
        std::fs::read_to_string(one.join("config.toml"))
            .unwrap()
            .contains("lockstep = true")
    );

    // Killed after its final evaluation, before its summary: resumed, it writes the summary and
    // nothing else new (no second final evaluation).
    let eval_before = csv(&one);
    let summary_before = summary(&one);
    std::fs::remove_file(one.join("summary.json")).unwrap();
    let out = run("prc-learner", &["train", "--resume", one.to_str().unwrap()]);
    assert!(out.status.success(), "{}", stderr(&out));
    assert_eq!(csv(&one), eval_before, "the evaluations are as they were");
    let s = summary(&one);
    for key in [
        "env_steps",
        "updates",
        "best_score",
        "final_score",
        "evaluations",
    ] {
        assert_eq!(s[key], summary_before[key], "{key}");
    }
}

/// Two actors of two envs each (SAC) and two of four (PPO): the rows are taken in one order (vector
/// steps round-robin by actor id) whatever the processes' speeds, so two runs of one command write
/// the same evaluations and the same policy, byte for byte. `--async` is recorded in the run.
#[test]
fn runs_with_two_actors_are_fixed_by_their_seed_for_sac_and_ppo() {
    let dir = tempfile::tempdir().unwrap();
    let train = |name: &str, extra: &[&str]| {
        let run_dir = dir.path().join(name);
        let mut args = vec![
            "train",
            "--env",
            "hopper-v5",
            "--actors",
            "2",
            "--run-dir",
            run_dir.to_str().unwrap(),
            "--eval-episodes",
            "2",
            "--seed",
            "5",
        ];
        args.extend(extra);
        let out = run_logged("prc-learner", &args, "info");
        assert!(out.status.success(), "{}\n{}", stdout(&out), stderr(&out));
        run_dir
    };
    let sac = [
        "--algo",
        "sac",
        "--envs-per-actor",
        "2",
        "--env-steps",
        "3000",
        "--warmup",
        "1000",
        "--eval-every",
        "1000",
        "--learner-threads",
        "1",
        "--snapshots",
    ];
    let ppo = [
        "--algo",
        "ppo",
        "--envs-per-actor",
        "4",
        "--ppo-steps",
        "64",
        "--env-steps",
        "3072",
        "--eval-every",
        "768",
    ];
    // PPO's rounds are 512 rows: its evaluations at 768 and 2304 fall inside a round.
    let sac_evals = [0.0, 1000.0, 2000.0, 3000.0];
    let ppo_evals = [0.0, 768.0, 1536.0, 2304.0, 3072.0];
    for (name, flags, at) in [
        ("sac", &sac[..], &sac_evals[..]),
        ("ppo", &ppo[..], &ppo_evals[..]),
    ] {
        let (a, b) = (
            train(&format!("{name}-a"), flags),
            train(&format!("{name}-b"), flags),
        );
        let csv = |d: &Path| std::fs::read_to_string(d.join("eval.csv")).unwrap();
        assert_eq!(csv(&a), csv(&b), "{name}: the evaluations differ");
        let steps: Vec<f64> = evals(&a).iter().map(|r| r.0).collect();
        assert_eq!(steps, at, "{name}: each at its step");
        // SAC's policy at every evaluation; PPO's whole state at its end (its last checkpoint); the
        // final and best policies of both.
        let mut files: Vec<String> = if name == "sac" {
            at.iter()
                .map(|step| format!("snapshots/policy-{:010}.safetensors", *step as u64))
                .collect()
        } else {
            vec!["checkpoints/learner.safetensors".into()]
        };
        files.extend([
            "policy.safetensors".into(),
            "policy-best.safetensors".into(),
        ]);
        for file in files {
            assert_eq!(
                bytes(&a.join(&file)),
                bytes(&b.join(&file)),
                "{name}: {file}"
            );
        }
        for d in [&a, &b] {
            let s = summary(d);
            assert_eq!(s["transitions_lost"], 0, "{name}");
            assert_eq!(s["actor_restarts"], 0, "{name}");
        }
    }
    // Each run says what made it: its settings, its outputs' hashes, the revision, CPU, kernels and
    // command line (`run::stage`).
    let record = prc_tests::read_json(dir.path().join("ppo-a/.prc-stage.json"));
    assert_eq!(record["identity"]["config"]["env_steps"], 3072, "{record}");
    assert_eq!(record["identity"]["config"]["algo"], "ppo", "{record}");
    let eval_hash = record["outputs"]["eval.csv"].as_str().unwrap();
    assert_eq!(eval_hash.len(), 64, "{record}");
    assert!(
        record["outputs"]
            .get("checkpoints/learner.safetensors")
            .is_none()
    );
    for key in ["revision", "cpu", "isa"] {
        assert!(
            record[key].as_str().is_some_and(|v| !v.is_empty()),
            "{key}: {record}"
        );
    }
    assert!(
        record["command"]
            .as_array()
            .unwrap()
            .iter()
            .any(|a| a == "--ppo-steps")
    );
    let run_dir = train("sac-async", &[&sac[..], &["--async"]].concat());
    let config = std::fs::read_to_string(run_dir.join("config.toml")).unwrap();
    assert!(config.contains("lockstep = false"), "{config}");
}

#[test]
fn ppo_learns_hopper_with_one_actor_process() {
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("ppo");
    let out = run_logged(
        "prc-learner",
        &[
            "train",
            "--env",
            "hopper-v5",
            "--algo",
            "ppo",
            "--actors",
            "1",
            "--envs-per-actor",
            "8",
            "--ppo-steps",
            "256",
            "--run-dir",
            run_dir.to_str().unwrap(),
            "--env-steps",
            "49152",
            "--eval-every",
            "16384",
            "--eval-episodes",
            "5",
            "--seed",
            "2",
        ],
        "info",
    );
    assert!(out.status.success(), "{}\n{}", stdout(&out), stderr(&out));
    check_outputs(&run_dir);
    let s = summary(&run_dir);
    assert_eq!(s["transitions_lost"], 0);
    // 49152 steps = 24 rounds of 8 × 256: one update per round, each round collected with one version.
    assert_eq!(s["updates"], 24);
    assert_eq!(
        s["mean_policy_lag"], 0.0,
        "PPO rounds use exactly the broadcast version"
    );
    let untrained = evals(&run_dir)[0].1;
    let trained = s["final_eval_return"].as_f64().unwrap();
    assert!(
        trained > untrained + 100.0,
        "PPO did not learn: untrained {untrained:.1}, trained {trained:.1}"
    );
    // The run's policy files play, by `evaluate` on the run's own evaluation states (its seed and
    // episodes, read from the file), exactly the returns its eval.csv recorded for them.
    let played = prc_tests::evaluate_json(&run_dir.join("policy.safetensors"), &[]);
    assert_eq!(played["kind"], "ppo-policy");
    assert_eq!(played["episodes"], 5);
    assert_eq!(played["return_mean"].as_f64(), Some(trained));
    let best = prc_tests::evaluate_json(&run_dir.join("policy-best.safetensors"), &[]);
    let best_eval = evals(&run_dir).iter().map(|r| r.1).fold(f64::MIN, f64::max);
    assert_eq!(best["return_mean"].as_f64(), Some(best_eval));
    assert_eq!(best["info"]["selection"], "best");
    // A run on the true reward has no learned reward to select by.
    assert!(!run_dir.join("policy-selected.safetensors").exists());
}

#[test]
fn an_actor_started_by_hand_serves_a_learner() {
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("byhand");
    let learner = Command::new(bin("prc-learner"))
        .args([
            "train",
            "--env",
            "walker2d-v5",
            "--algo",
            "ppo",
            "--no-spawn",
            "--envs-per-actor",
            "2",
            "--ppo-steps",
            "64",
        ])
        .args([
            "--env-steps",
            "512",
            "--eval-every",
            "100000",
            "--eval-episodes",
            "1",
            "--run-dir",
        ])
        .arg(&run_dir)
        .env("RUST_LOG", "warn")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let start = Instant::now();
    while !run_dir.join("config.toml").exists() {
        assert!(
            start.elapsed() < Duration::from_secs(30),
            "the learner never wrote config.toml"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    let actor = run(
        "prc-actor",
        &["run", "--run", run_dir.to_str().unwrap(), "--actor-id", "0"],
    );
    assert!(actor.status.success(), "{}", stderr(&actor));
    let out = learner.wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let s = summary(&run_dir);
    assert_eq!(s["env_steps"], 512);
    assert_eq!(s["transitions_lost"], 0);
}

#[test]
fn bad_train_flags_fail_before_anything_is_written() {
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("bad");
    let r = run_dir.to_str().unwrap();
    for (args, expected) in [
        (vec!["--actors", "0"], "--actors 0"),
        (vec!["--env-steps", "0"], "--env-steps"),
        (vec!["--batch-size", "0"], "batch sizes must be positive"),
        (vec!["--replay-ratio=-1"], "--replay-ratio"),
        (vec!["--hidden", "64,x"], "layer sizes"),
    ] {
        let mut all = vec!["train", "--env", "hopper-v5", "--run-dir", r];
        all.extend(args);
        let out = run("prc-learner", &all);
        assert_eq!(out.status.code(), Some(2), "{all:?}");
        assert!(stderr(&out).contains(expected), "{all:?}: {}", stderr(&out));
        assert!(
            !run_dir.join("config.toml").exists(),
            "nothing is written for bad flags"
        );
    }
    // A directory that already holds a run is refused.
    std::fs::create_dir_all(&run_dir).unwrap();
    std::fs::write(run_dir.join("summary.json"), "{}").unwrap();
    let out = run(
        "prc-learner",
        &["train", "--env", "hopper-v5", "--run-dir", r],
    );
    assert_eq!(out.status.code(), Some(2));
    assert!(
        stderr(&out).contains("already holds files"),
        "{}",
        stderr(&out)
    );
    // An actor pointed at a run no learner serves gives up with a clear message.
    let out = run(
        "prc-actor",
        &["run", "--run", dir.path().join("nope").to_str().unwrap()],
    );
    assert_eq!(out.status.code(), Some(2));
    assert!(
        stderr(&out).contains("no such run directory"),
        "{}",
        stderr(&out)
    );
}

/// `train --config FILE`: a run's own config.toml starts another run; only the flags given go on top.
#[test]
fn a_runs_config_starts_another_with_the_given_flags_on_top() {
    let dir = tempfile::tempdir().unwrap();
    let first = dir.path().join("first");
    let s = |p: &Path| p.to_str().unwrap().to_string();
    let out = run(
        "prc-learner",
        &[
            "train",
            "--env",
            "hopper-v5",
            "--run-dir",
            &s(&first),
            "--env-steps",
            "1200",
            "--warmup",
            "1000",
            "--eval-episodes",
            "1",
            "--seed",
            "3",
            "--batch-size",
            "32",
        ],
    );
    assert!(out.status.success(), "{}", stderr(&out));
    let config = dir.path().join("c.toml");
    std::fs::copy(first.join("config.toml"), &config).unwrap();
    let second = dir.path().join("second");
    let out = run(
        "prc-learner",
        &[
            "train",
            "--config",
            &s(&config),
            "--run-dir",
            &s(&second),
            "--seed",
            "0",
        ],
    );
    assert!(out.status.success(), "{}", stderr(&out));
    let read = |d: &Path| -> toml::Value {
        toml::from_str(&std::fs::read_to_string(d.join("config.toml")).unwrap()).unwrap()
    };
    let (mut a, b) = (read(&first), read(&second));
    assert_eq!(a["seed"].as_integer(), Some(3));
    assert_eq!(b["seed"].as_integer(), Some(0), "the flag given");
    assert_eq!(
        b["sac"]["batch_size"].as_integer(),
        Some(32),
        "the file's, not the flag's default"
    );
    a["seed"] = toml::Value::Integer(0);
    assert_eq!(a, b, "everything else as in the file");
    // A method's flag on a config of another method is refused before anything is written.
    let third = dir.path().join("third");
    let out = run(
        "prc-learner",
        &[
            "train",
            "--config",
            &s(&config),
            "--run-dir",
            &s(&third),
            "--radius",
            "0.5",
        ],
    );
    assert_eq!(out.status.code(), Some(2));
    assert!(
        stderr(&out).contains("--radius does not apply"),
        "{}",
        stderr(&out)
    );
    assert!(!third.exists());
}
