//! The offline baselines (`prc-learner offline`: Oracle IQL, RM+IQL, IPL) through the real binary, on the
//! same dataset, preference set and reward model as PRC; and their bad inputs.

use std::path::Path;

use prc_tests::{run, stderr, stdout};

fn ok(args: &[&str]) -> String {
    prc_tests::learner_ok(args)
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// A uniform-random hopper-v5 dataset of `steps` steps.
fn rollout(out: &Path, steps: usize, seed: u64) {
    prc_tests::rollout("hopper-v5", steps, seed, out);
}

#[test]
fn oracle_iql_rm_iql_and_ipl_train_and_evaluate_on_the_same_data() {
    let dir = tempfile::tempdir().unwrap();
    let (data, prefs, models) = (
        dir.path().join("d.hdf5"),
        dir.path().join("p.json"),
        dir.path().join("models"),
    );
    rollout(&data, 6000, 3);
    ok(&["prefs", "build", "--dataset", s(&data), "--out", s(&prefs)]);
    ok(&[
        "pretrain",
        "--dataset",
        s(&data),
        "--prefs",
        s(&prefs),
        "--out-dir",
        s(&models),
        "--reward-steps",
        "200",
        "--bc-steps",
        "200",
    ]);
    let rm = models.join("reward_model.safetensors");
    let common = |method: &str, run_dir: &Path| -> Vec<String> {
        [
            "offline",
            "--method",
            method,
            "--dataset",
            s(&data),
            "--run-dir",
            s(run_dir),
            "--steps",
            "300",
            "--eval-every",
            "150",
            "--eval-episodes",
            "2",
            "--hidden",
            "32,32",
        ]
        .iter()
        .map(|x| x.to_string())
        .collect()
    };
    for (method, extra) in [
        ("oracle-iql", vec![]),
        ("rm-iql", vec!["--reward-model".to_string(), s(&rm).into()]),
        ("ipl", vec!["--prefs".to_string(), s(&prefs).into()]),
    ] {
        let run_dir = dir.path().join(method);
        let mut args = common(method, &run_dir);
        args.extend(extra);
        let argv: Vec<&str> = args.iter().map(String::as_str).collect();
        let text = ok(&argv);
        assert!(text.contains("best eval return"), "{text}");
        let sm = prc_tests::read_json(run_dir.join("summary.json"));
        assert_eq!(sm["method"], method);
        assert_eq!(sm["gradient_steps"], 300);
        assert_eq!(sm["evaluations"], 3, "at 0, 150 and 300 steps: {sm}");
        let (best, last) = (
            sm["best_eval_return"].as_f64().unwrap(),
            sm["final_eval_return"].as_f64().unwrap(),
        );
        assert!(best.is_finite() && best >= last, "{sm}");
        // Selection by the method's own reward picks one of the evaluations; the oracle's is the best.
        let selected = sm["selected_eval_return"].as_f64().unwrap();
        let returns: Vec<f64> = eval_column(&run_dir, "return_mean");
        assert!(returns.contains(&selected), "{selected} among {returns:?}");
        let own = eval_column(&run_dir, "learned_return_mean");
        assert!(own.iter().all(|v| v.is_finite()), "{own:?}");
        if method == "oracle-iql" {
            assert_eq!(selected, best);
            assert_eq!(own, returns, "the oracle's own reward is the true one");
        }
        // The IQL recipe scales the true rewards; û and IPL are used as they are.
        let scale = sm["reward_scale"].as_f64().unwrap();
        if method == "oracle-iql" {
            assert!(scale > 1.0 && scale.is_finite(), "{sm}");
        } else {
            assert_eq!(scale, 1.0);
        }
        let csv = std::fs::read_to_string(run_dir.join("eval.csv")).unwrap();
        let steps: Vec<&str> = csv
            .lines()
            .skip(1)
            .map(|l| l.split(',').next().unwrap())
            .collect();
        assert_eq!(steps, ["0", "150", "300"]);
        assert!(run_dir.join("plots/eval_return.svg").is_file());
        // The policy file is a model of its own kind, refused where a clone is expected.
        let policy = prc_tests::read_safetensors_metadata(&run_dir.join("policy.safetensors"));
        assert_eq!(policy["prc.kind"], "offline-policy");
        assert_eq!(policy["prc.env"], "hopper-v5");
    }

    // Bad inputs: a clear message, exit 2, and no run directory (nor a hidden temporary one) left.
    let bad = |args: Vec<String>, expected: &str| {
        let argv: Vec<&str> = args.iter().map(String::as_str).collect();
        let out = run("prc-learner", &argv);
        assert_eq!(out.status.code(), Some(2), "{argv:?}: {}", stdout(&out));
        assert!(
            stderr(&out).contains(expected),
            "{argv:?}: expected '{expected}' in {}",
            stderr(&out)
        );
    };
    let nowhere = dir.path().join("bad");
    bad(common("rm-iql", &nowhere), "needs --reward-model");
    bad(common("ipl", &nowhere), "needs --prefs");
    let mut a = common("rm-iql", &nowhere);
    a.extend([
        "--reward-model".into(),
        s(&models.join("clone.safetensors")).into(),
    ]);
    bad(a, "expected a reward-model");
    // Preferences of another dataset.
    let other = dir.path().join("other.hdf5");
    rollout(&other, 3000, 9);
    let mut a = common("ipl", &nowhere);
    a[4] = s(&other).into();
    a.extend(["--prefs".into(), s(&prefs).into()]);
    bad(a, "another dataset");
    // A finished run directory is never written over.
    bad(
        common("oracle-iql", &dir.path().join("oracle-iql")),
        "already holds files",
    );
    bad(
        {
            let mut a = common("oracle-iql", &nowhere);
            a[10] = "0".into();
            a
        },
        "must be positive",
    );
    let leftovers: Vec<String> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with(".bad") || n == "bad")
        .collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");
}

/// `kill -9` after a checkpoint, then SIGTERM of the resumed run, then a second resume: the finished run
/// is bit for bit the uninterrupted one (same evaluations, same policy), and the hidden partial directory
/// refuses to be silently restarted or continued with other settings.
#[test]
fn an_interrupted_offline_run_resumes_to_exactly_the_uninterrupted_one() {
    use std::process::{Command, Stdio};
    use std::time::{Duration, Instant};
    let dir = tempfile::tempdir().unwrap();
    let (data, prefs) = (dir.path().join("d.hdf5"), dir.path().join("p.json"));
    rollout(&data, 3000, 4);
    ok(&["prefs", "build", "--dataset", s(&data), "--out", s(&prefs)]);
    let args = |run_dir: &Path, steps: &str, resume: bool| -> Vec<String> {
        let mut v: Vec<String> = [
            "offline",
            "--method",
            "ipl",
            "--dataset",
            s(&data),
            "--prefs",
            s(&prefs),
            "--run-dir",
            s(run_dir),
            "--steps",
            steps,
            "--eval-every",
            "500",
            "--eval-episodes",
            "1",
            "--hidden",
            "32,32",
            "--seed",
            "7",
        ]
        .iter()
        .map(|x| x.to_string())
        .collect();
        if resume {
            v.push("--resume".into());
        }
        v
    };
    let run_args = |argv: Vec<String>| {
        run(
            "prc-learner",
            &argv.iter().map(String::as_str).collect::<Vec<_>>(),
        )
    };
    let spawn = |argv: Vec<String>| {
        Command::new(prc_tests::bin("prc-learner"))
            .args(&argv)
            .env("RUST_LOG", "info")
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap()
    };
    let checkpoint_step = |path: &Path| -> Option<u64> {
        path.is_file().then(|| {
            prc_tests::read_safetensors_metadata(path)["prc.gradient_steps"]
                .as_str()
                .unwrap()
                .parse()
                .unwrap()
        })
    };
    let wait_for = |what: &str, mut done: Box<dyn FnMut() -> bool + '_>| {
        let t = Instant::now();
        while !done() {
            assert!(t.elapsed() < Duration::from_secs(120), "waited for {what}");
            std::thread::sleep(Duration::from_millis(5));
        }
    };

    let reference = dir.path().join("reference");
    let out = run_args(args(&reference, "6000", false));
    assert!(out.status.success(), "{}", stderr(&out));

    let run_dir = dir.path().join("interrupted");
    let partial = dir.path().join(".interrupted.partial");
    let ckpt = partial.join("checkpoint.safetensors");
    // 1. kill -9 after the first checkpoint (500 steps).
    let mut child = spawn(args(&run_dir, "6000", false));
    wait_for("the first checkpoint", Box::new(|| ckpt.is_file()));
    child.kill().unwrap();
    child.wait().unwrap();
    let killed_at = checkpoint_step(&ckpt).unwrap();
    assert!((500..6000).contains(&killed_at), "{killed_at}");
    assert!(
        !run_dir.exists(),
        "an unfinished run is never the run directory"
    );
    // 2. Without --resume, the interrupted run is neither restarted over nor continued.
    let out = run_args(args(&run_dir, "6000", false));
    assert_eq!(out.status.code(), Some(2));
    let err = stderr(&out);
    assert!(
        err.contains("--resume") && err.contains(".interrupted.partial"),
        "{err}"
    );
    assert_eq!(checkpoint_step(&ckpt), Some(killed_at));
    // 3. Nor with other settings: the message names the setting.
    let out = run_args(args(&run_dir, "7000", true));
    assert_eq!(out.status.code(), Some(2));
    let err = stderr(&out);
    assert!(
        err.contains("other inputs or settings") && err.contains("steps 7000 here, 6000 there"),
        "{err}"
    );
    // 4. Resume, then SIGTERM after its next checkpoint: a checkpoint where it stopped, exit 143.
    let child = spawn(args(&run_dir, "6000", true));
    wait_for(
        "a checkpoint past the first",
        Box::new(|| checkpoint_step(&ckpt).is_some_and(|s| s > killed_at)),
    );
    let status = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(status.success());
    let out = child.wait_with_output().unwrap();
    let err = stderr(&out);
    assert_eq!(out.status.code(), Some(143), "{err}");
    assert!(err.contains("resuming the interrupted run at"), "{err}");
    let stopped_at = checkpoint_step(&ckpt).unwrap();
    assert!(stopped_at > killed_at && stopped_at < 6000, "{stopped_at}");
    assert!(
        err.contains(&format!("stopped by SIGTERM at {stopped_at} of 6000")),
        "{err}"
    );
    assert!(!run_dir.exists());
    // 5. Resume to the end: the same evaluations, the same policy, bit for bit.
    let out = run_args(args(&run_dir, "6000", true));
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(
        !partial.exists(),
        "the partial directory became the run directory"
    );
    let sm = prc_tests::read_json(run_dir.join("summary.json"));
    assert_eq!(sm["resumed"], true);
    assert_eq!(sm["gradient_steps"], 6000);
    assert_eq!(sm["evaluations"], 13, "at 0, 500, …, 6000: {sm}");
    for file in ["eval.csv", "metrics.jsonl"] {
        let (a, b) = (
            std::fs::read(reference.join(file)).unwrap(),
            std::fs::read(run_dir.join(file)).unwrap(),
        );
        assert!(a == b, "{file} differs from the uninterrupted run's");
    }
    // The policy's parameters byte for byte (the header's metadata is a map written in any order).
    let params = |p: &Path| {
        let bytes = std::fs::read(p.join("policy.safetensors")).unwrap();
        let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
        bytes[8 + n..].to_vec()
    };
    assert!(
        params(&reference) == params(&run_dir),
        "the policies differ"
    );
    assert_eq!(
        prc_tests::read_safetensors_metadata(&reference.join("policy.safetensors")),
        prc_tests::read_safetensors_metadata(&run_dir.join("policy.safetensors"))
    );
}

/// One column of a run's eval.csv.
fn eval_column(run_dir: &std::path::Path, name: &str) -> Vec<f64> {
    let csv = std::fs::read_to_string(run_dir.join("eval.csv")).unwrap();
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = header.iter().position(|h| *h == name).unwrap();
    lines
        .map(|l| l.split(',').nth(col).unwrap().parse().unwrap())
        .collect()
}
