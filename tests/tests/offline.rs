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
    ok(&[
        "dataset",
        "rollout",
        "--env",
        "hopper-v5",
        "--steps",
        &steps.to_string(),
        "--seed",
        &seed.to_string(),
        "--out",
        s(out),
    ]);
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
