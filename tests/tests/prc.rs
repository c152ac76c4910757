//! The PRC pipeline through the real binaries: a dataset, its preference set, step 1 (reward model and
//! clones), and constrained RL with the frozen models in the actor; plus the bad inputs of each step.

use std::path::Path;

use prc_tests::{run, stderr, stdout};

fn ok(args: &[&str]) -> String {
    prc_tests::learner_ok(args)
}

fn fails(args: &[&str], expected: &str) {
    let out = run("prc-learner", args);
    assert_eq!(
        out.status.code(),
        Some(2),
        "{args:?} should fail: {}",
        stdout(&out)
    );
    assert!(
        stderr(&out).contains(expected),
        "{args:?}: expected '{expected}' in: {}",
        stderr(&out)
    );
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn dataset_to_prefs_to_models_to_constrained_rl() {
    let dir = tempfile::tempdir().unwrap();
    let (data, prefs, models) = (
        dir.path().join("d.hdf5"),
        dir.path().join("p.json"),
        dir.path().join("models"),
    );
    prc_tests::rollout("hopper-v5", 8000, 1, &data);
    let text = ok(&[
        "prefs",
        "build",
        "--dataset",
        s(&data),
        "--out",
        s(&prefs),
        "--seed",
        "2",
    ]);
    assert!(text.contains("pairs"), "{text}");
    let set = prc_tests::read_json(&prefs);
    assert!(set["pairs"].as_array().unwrap().len() >= 20);
    ok(&[
        "pretrain",
        "--dataset",
        s(&data),
        "--prefs",
        s(&prefs),
        "--out-dir",
        s(&models),
        "--reward-steps",
        "300",
        "--bc-steps",
        "1000",
    ]);
    for f in [
        "reward_model.safetensors",
        "clone.safetensors",
        "gaussian_clone.safetensors",
        "pretrain.json",
    ] {
        assert!(models.join(f).is_file(), "{f}");
    }
    let report = prc_tests::read_json(models.join("pretrain.json"));
    let acc = report["reward_heldout_accuracy"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&acc));

    let run_dir = dir.path().join("prc");
    ok(&[
        "train",
        "--env",
        "hopper-v5",
        "--method",
        "prc",
        "--radius",
        "0.1",
        "--clone",
        s(&models.join("clone.safetensors")),
        "--reward-model",
        s(&models.join("reward_model.safetensors")),
        "--algo",
        "sac",
        "--env-steps",
        "3000",
        "--warmup",
        "1000",
        "--eval-every",
        "1000",
        "--eval-episodes",
        "2",
        "--run-dir",
        s(&run_dir),
    ]);
    let summary = prc_tests::read_json(run_dir.join("summary.json"));
    assert_eq!(summary["method"], "prc");
    assert_eq!(summary["transitions_lost"], 0);
    assert!(
        run_dir.join("models/clone.safetensors").is_file()
            && run_dir.join("models/reward_model.safetensors").is_file()
    );
    let config = std::fs::read_to_string(run_dir.join("config.toml")).unwrap();
    assert!(config.contains("radius = 0.1"), "{config}");
    // Every evaluation logs the return under û beside the true one (the paper's Figure 1).
    let csv = std::fs::read_to_string(run_dir.join("eval.csv")).unwrap();
    for line in csv.lines().skip(1) {
        let learned = line.rsplit(',').next().unwrap();
        let v: f64 = learned
            .parse()
            .unwrap_or_else(|_| panic!("learned return missing in {line}"));
        assert!(
            v.is_finite() && (0.0..=2000.0).contains(&v),
            "the RL reward û + 1 is in [0, 2] per step: {v}"
        );
    }

    // PPO in the same constrained box (Gaussian policy, std starting at r, actions clipped to the box).
    let ppo_dir = dir.path().join("prc-ppo");
    let clone_file = models.join("clone.safetensors");
    let reward_file = models.join("reward_model.safetensors");
    ok(&[
        "train",
        "--env",
        "hopper-v5",
        "--method",
        "prc",
        "--radius",
        "0.1",
        "--clone",
        s(&clone_file),
        "--reward-model",
        s(&reward_file),
        "--algo",
        "ppo",
        "--envs-per-actor",
        "4",
        "--ppo-steps",
        "128",
        "--env-steps",
        "4096",
        "--eval-every",
        "2048",
        "--eval-episodes",
        "2",
        "--run-dir",
        s(&ppo_dir),
    ]);
    let ppo = prc_tests::read_json(ppo_dir.join("summary.json"));
    assert_eq!(
        (ppo["method"].as_str(), ppo["algo"].as_str()),
        (Some("prc"), Some("ppo"))
    );
    assert_eq!(ppo["transitions_lost"], 0);
    assert!(ppo["updates"].as_u64().unwrap() >= 7, "{ppo}");
    let ppo_csv = std::fs::read_to_string(ppo_dir.join("eval.csv")).unwrap();
    assert!(
        ppo_csv.lines().skip(1).all(|l| !l.ends_with(',')),
        "learned return in every row: {ppo_csv}"
    );

    // Bad inputs, each an error naming the input, with nothing written.
    let other = dir.path().join("other.hdf5");
    prc_tests::rollout("hopper-v5", 3000, 9, &other);
    let out2 = dir.path().join("m2");
    fails(
        &[
            "pretrain",
            "--dataset",
            s(&other),
            "--prefs",
            s(&prefs),
            "--out-dir",
            s(&out2),
        ],
        "built from another dataset",
    );
    assert!(
        !out2.exists(),
        "a failed pretrain leaves no output directory"
    );
    let bad = dir.path().join("bad-run");
    let clone = models.join("clone.safetensors");
    let reward = models.join("reward_model.safetensors");
    let base = [
        "train",
        "--method",
        "prc",
        "--algo",
        "sac",
        "--run-dir",
        s(&bad),
    ];
    fn with<'a>(base: &[&'a str], extra: &[&'a str]) -> Vec<&'a str> {
        base.iter().chain(extra).copied().collect()
    }
    fails(
        &with(
            &base,
            &[
                "--env",
                "walker2d-v5",
                "--clone",
                s(&clone),
                "--reward-model",
                s(&reward),
            ],
        ),
        "expected one of walker2d-v5",
    );
    fails(
        &with(
            &base,
            &[
                "--env",
                "hopper-v5",
                "--clone",
                s(&clone),
                "--reward-model",
                s(&reward),
                "--radius",
                "-0.1",
            ],
        ),
        "--radius -0.1",
    );
    fails(
        &with(
            &base,
            &[
                "--env",
                "hopper-v5",
                "--clone",
                s(&reward),
                "--reward-model",
                s(&reward),
            ],
        ),
        "holds a reward-model, expected one of bc-deterministic, bc-tanh-gaussian, bc-gaussian",
    );
    fails(
        &with(
            &base,
            &[
                "--env",
                "hopper-v5",
                "--clone",
                s(&dir.path().join("nope")),
                "--reward-model",
                s(&reward),
            ],
        ),
        "nope",
    );
    fails(
        &with(&base, &["--env", "hopper-v5"]),
        "--method prc needs --clone",
    );
    // The naive baseline: with SAC its actor starts from the Gaussian clone, not the deterministic one;
    // with PPO (the paper's Figure 3) the policy starts afresh, so an initial policy is refused.
    let gauss = models.join("gaussian_clone.safetensors");
    let naive = [
        "train",
        "--method",
        "naive",
        "--env",
        "hopper-v5",
        "--run-dir",
        s(&bad),
    ];
    fails(
        &with(
            &naive,
            &[
                "--algo",
                "ppo",
                "--init-policy",
                s(&gauss),
                "--reward-model",
                s(&reward),
            ],
        ),
        "naive two-step with --algo ppo starts its policy afresh, without --init-policy",
    );
    fails(
        &with(
            &naive,
            &["--init-policy", s(&clone), "--reward-model", s(&reward)],
        ),
        "expected one of bc-tanh-gaussian, bc-gaussian",
    );
    fails(
        &with(&naive, &["--reward-model", s(&reward)]),
        "--method naive needs --init-policy",
    );
    assert!(!bad.exists(), "no run directory is created for bad input");
}

/// Every evaluation's return in a run's eval.csv, in order.
fn eval_returns(run_dir: &Path) -> Vec<f64> {
    let csv = std::fs::read_to_string(run_dir.join("eval.csv")).unwrap();
    let header: Vec<&str> = csv.lines().next().unwrap().split(',').collect();
    let col = header.iter().position(|h| *h == "return_mean").unwrap();
    csv.lines()
        .skip(1)
        .map(|l| l.split(',').nth(col).unwrap().parse().unwrap())
        .collect()
}

/// Return of the first evaluation (step 0) in a run's eval.csv.
fn first_eval(run_dir: &Path) -> f64 {
    let csv = std::fs::read_to_string(run_dir.join("eval.csv")).unwrap();
    let header: Vec<&str> = csv.lines().next().unwrap().split(',').collect();
    let col = header.iter().position(|h| *h == "return_mean").unwrap();
    let row: Vec<&str> = csv.lines().nth(1).unwrap().split(',').collect();
    assert_eq!(row[0], "0", "the first evaluation is at step 0: {csv}");
    row[col].parse().unwrap()
}

/// PRC's agent starts at the clone (its deterministic action is a' = 0), and the naive baseline's at the
/// tanh-Gaussian clone: each run's evaluation at step 0 plays exactly what `evaluate` plays for the clone
/// on the same seed's evaluation states.
#[test]
fn prc_and_naive_runs_start_at_their_clones() {
    let dir = tempfile::tempdir().unwrap();
    let (data, models) = prc_tests::hopper_models(dir.path());
    let m = |f: &str| models.join(f).display().to_string();
    let evaluate = |model: &str| -> f64 {
        let out = ok(&[
            "evaluate",
            model,
            "--env",
            "hopper-v5",
            "--episodes",
            "3",
            "--seed",
            "4",
            "--json",
        ]);
        serde_json::from_str::<serde_json::Value>(&out).unwrap()["return_mean"]
            .as_f64()
            .unwrap()
    };
    let common = [
        "--env",
        "hopper-v5",
        "--env-steps",
        "1500",
        "--warmup",
        "1000",
        "--eval-episodes",
        "3",
        "--eval-every",
        "100000",
        "--seed",
        "4",
        "--reward-model",
    ];
    let prc_dir = dir.path().join("prc");
    let mut args: Vec<String> = [
        "train",
        "--method",
        "prc",
        "--clone",
        &m("clone.safetensors"),
    ]
    .iter()
    .chain(common.iter())
    .map(|x| x.to_string())
    .collect();
    args.extend([
        m("reward_model.safetensors"),
        "--run-dir".into(),
        s(&prc_dir).into(),
    ]);
    ok(&args.iter().map(String::as_str).collect::<Vec<_>>());
    let bc = evaluate(&m("clone.safetensors"));
    assert!(
        (first_eval(&prc_dir) - bc).abs() < 1e-3,
        "PRC at step 0 {} vs BC {bc}",
        first_eval(&prc_dir)
    );
    // The PRC agent's policy files embed the clone and the box: `evaluate` plays each on the run's
    // evaluation states (seed and episodes read from the file) to exactly eval.csv's return for it.
    let evals = eval_returns(&prc_dir);
    let best = prc_tests::evaluate_json(&prc_dir.join("policy-best.safetensors"), &[]);
    assert_eq!(best["kind"], "prc-policy");
    assert_eq!(
        (best["seed"].as_u64(), best["episodes"].as_u64()),
        (Some(4), Some(3))
    );
    let best_eval = evals.iter().copied().fold(f64::MIN, f64::max);
    assert_eq!(best["return_mean"].as_f64(), Some(best_eval));
    // The policy its own reward ranks highest: the table's "selected".
    let summary = prc_tests::read_json(prc_dir.join("summary.json"));
    let selected = prc_tests::evaluate_json(&prc_dir.join("policy-selected.safetensors"), &[]);
    assert_eq!(selected["info"]["selection"], "selected");
    assert_eq!(
        selected["return_mean"].as_f64(),
        summary["selected_eval_return"].as_f64()
    );
    let last = prc_tests::evaluate_json(&prc_dir.join("policy.safetensors"), &[]);
    assert_eq!(last["return_mean"].as_f64(), evals.last().copied());
    assert_eq!(last["info"]["env_steps"], "1500");
    // Sampled actions: another return, the same one again for the same seed.
    let sampled = |seed: &str| {
        prc_tests::evaluate_json(
            &prc_dir.join("policy.safetensors"),
            &["--sampled", "--seed", seed],
        )["return_mean"]
            .as_f64()
            .unwrap()
    };
    let (a, b) = (sampled("4"), sampled("4"));
    assert_eq!(a, b);
    assert_ne!(Some(a), evals.last().copied());

    // The critic pre-fit on the dataset: the agent still starts at the clone (only the critics were
    // fitted), the config records it, and the run's updates differ from the plain run's.
    let prefit_dir = dir.path().join("prc-prefit");
    let mut prefit_args = args.clone();
    *prefit_args.last_mut().unwrap() = s(&prefit_dir).into();
    prefit_args.extend([
        "--critic-prefit-updates".into(),
        "300".into(),
        "--critic-prefit-dataset".into(),
        s(&data).into(),
    ]);
    ok(&prefit_args.iter().map(String::as_str).collect::<Vec<_>>());
    assert!((first_eval(&prefit_dir) - bc).abs() < 1e-3);
    let config = std::fs::read_to_string(prefit_dir.join("config.toml")).unwrap();
    assert!(
        config.contains("[method.critic_prefit]")
            && config.contains("updates = 300")
            && config.contains("value = \"clone\""),
        "{config}"
    );
    let last_eval = |run: &Path| {
        let csv = std::fs::read_to_string(run.join("eval.csv")).unwrap();
        csv.lines().last().unwrap().to_string()
    };
    assert_ne!(last_eval(&prefit_dir), last_eval(&prc_dir));
    // Without its dataset the flag is refused before anything starts.
    let mut no_dataset = args.clone();
    *no_dataset.last_mut().unwrap() = s(&dir.path().join("never")).into();
    no_dataset.extend(["--critic-prefit-updates".into(), "300".into()]);
    fails(
        &no_dataset.iter().map(String::as_str).collect::<Vec<_>>(),
        "--critic-prefit-dataset",
    );
    assert!(!dir.path().join("never").exists());

    let naive_dir = dir.path().join("naive");
    let mut args: Vec<String> = [
        "train",
        "--method",
        "naive",
        "--init-policy",
        &m("gaussian_clone.safetensors"),
    ]
    .iter()
    .chain(common.iter())
    .map(|x| x.to_string())
    .collect();
    args.extend([
        m("reward_model.safetensors"),
        "--run-dir".into(),
        s(&naive_dir).into(),
    ]);
    ok(&args.iter().map(String::as_str).collect::<Vec<_>>());
    let clone = evaluate(&m("gaussian_clone.safetensors"));
    assert!(
        (first_eval(&naive_dir) - clone).abs() < 1e-3,
        "naive at step 0 {} vs its clone {clone}",
        first_eval(&naive_dir)
    );
    // The comparison can fail: the deterministic and the Gaussian clone play differently.
    assert!((bc - clone).abs() > 1e-3, "{bc} {clone}");
}

/// A preference file of version 2, as people's labels are: ties, clips of their own length per pair, no
/// true-reward probability, who labelled when. Built with `prefs build --clip-len`, edited into such a
/// file, and used by step 1 and IPL through the real commands; the version-1 form still reads.
#[test]
fn version_2_preference_files_with_ties_and_clip_lengths_train_step_1_and_ipl() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let (data, built) = (d.join("d.hdf5"), d.join("built.json"));
    prc_tests::rollout("hopper-v5", 8000, 1, &data);
    ok(&[
        "prefs",
        "build",
        "--dataset",
        s(&data),
        "--out",
        s(&built),
        "--clip-len",
        "12",
        "--pairs",
        "600",
        "--seed",
        "1",
    ]);
    let mut set = prc_tests::read_json(&built);
    assert_eq!(set["format_version"], 2);
    assert_eq!(set["clip_len"], 12);
    let n = set["pairs"].as_array().unwrap().len();
    assert_eq!(n, 600);
    fails(
        &[
            "prefs",
            "build",
            "--dataset",
            s(&data),
            "--out",
            s(&d.join("x.json")),
            "--clip-len",
            "1",
        ],
        "--clip-len",
    );

    // People's labels: every third pair a tie, clips of 12 and 7 steps in turn (a prefix of each built
    // clip, so inside its episode), no probabilities and no synthetic provenance.
    let obj = set.as_object_mut().unwrap();
    for key in ["probabilities", "mode", "scale", "seed"] {
        obj.remove(key).unwrap();
    }
    let labels = obj["labels"].as_array_mut().unwrap();
    for (i, l) in labels.iter_mut().enumerate() {
        if i % 3 == 2 {
            *l = "equal".into();
        }
    }
    obj.insert(
        "clip_lens".into(),
        (0..n).map(|i| if i % 2 == 0 { 12 } else { 7 }).collect(),
    );
    obj.insert(
        "annotators".into(),
        (0..n).map(|i| format!("annotator-{}", i % 2)).collect(),
    );
    obj.insert("labelled_at".into(), vec!["2026-12-21T20:00:00Z"; n].into());
    let people = d.join("people.json");
    std::fs::write(&people, serde_json::to_vec(&set).unwrap()).unwrap();

    let models = d.join("models");
    let text = ok(&[
        "pretrain",
        "--dataset",
        s(&data),
        "--prefs",
        s(&people),
        "--out-dir",
        s(&models),
        "--reward-steps",
        "300",
        "--bc-steps",
        "300",
    ]);
    let report = prc_tests::read_json(models.join("pretrain.json"));
    let acc = report["reward_heldout_accuracy"].as_f64().unwrap();
    assert!(
        acc > 0.6,
        "û orders held-out clips better than chance: {acc}\n{text}"
    );
    // How often the dataset's true reward agrees with the labels, over the pairs with a preference,
    // each clip summed over its own length (min-max mapped, as `prefs build` maps the rewards).
    let dataset = prc_common::data::read_any(&data).unwrap();
    let map = prc_common::data::prefs::reward_map(
        &dataset.rewards,
        prc_common::data::prefs::RewardScale::MinMax,
    );
    let sum = |start: u64, len: usize| -> f64 {
        (start as usize..start as usize + len)
            .map(|k| map(dataset.rewards[k]))
            .sum()
    };
    let (mut agree, mut strict) = (0, 0);
    for i in 0..n {
        let label = &set["labels"][i];
        if label == "equal" {
            continue;
        }
        let len = set["clip_lens"][i].as_u64().unwrap() as usize;
        let (a, b) = (
            set["pairs"][i][0].as_u64().unwrap(),
            set["pairs"][i][1].as_u64().unwrap(),
        );
        strict += 1;
        agree += usize::from((sum(a, len) > sum(b, len)) == (label == 1));
    }
    let expected = agree as f64 / strict as f64;
    assert_eq!(
        report["labels_true_reward_agreement"].as_f64(),
        Some(expected),
        "{report}"
    );
    assert!(expected > 0.5 && expected < 1.0, "{expected}");
    assert!(
        text.contains("labels' agreement with the true reward"),
        "{text}"
    );

    let ipl = d.join("ipl");
    ok(&[
        "offline",
        "--method",
        "ipl",
        "--dataset",
        s(&data),
        "--prefs",
        s(&people),
        "--run-dir",
        s(&ipl),
        "--steps",
        "100",
        "--eval-every",
        "100",
        "--eval-episodes",
        "1",
        "--hidden",
        "32,32",
    ]);
    assert!(ipl.join("summary.json").is_file());

    // The pipeline on the given labels: no synthetic ones are made, its results stand in a directory of
    // their own, and its table says how the labels agree with the true reward.
    let out = d.join("pipeline");
    let table = ok(&[
        &[
            "pipeline",
            "--env",
            "hopper-v5",
            "--dataset",
            s(&data),
            "--prefs",
            s(&people),
            "--out-dir",
            s(&out),
        ][..],
        prc_tests::TINY_PIPELINE,
    ]
    .concat());
    let results = prc_tests::read_json(out.join("d-labels-people/seed0/results.json"));
    assert_eq!(
        results["labels_true_reward_agreement"].as_f64(),
        Some(expected),
        "{results}"
    );
    assert_eq!(results["rows"].as_array().unwrap().len(), 7, "{results}");
    assert!(!out.join("d-labels-people/prefs.json").exists() && !out.join("d/prefs.json").exists());
    assert!(
        table.contains(&format!(
            "the labels agree with the dataset's true reward on {:.1} %",
            100.0 * expected
        )),
        "{table}"
    );
    fails(
        &[
            "pipeline",
            "--env",
            "hopper-v5",
            "--prefs",
            s(&people),
            "--out-dir",
            s(&d.join("p2")),
        ],
        "--dataset",
    );

    // A version-1 file (no format_version) still reads; a version this build does not know is refused.
    let mut v1 = prc_tests::read_json(&built);
    v1.as_object_mut().unwrap().remove("format_version");
    let v1_path = d.join("v1.json");
    std::fs::write(&v1_path, serde_json::to_vec(&v1).unwrap()).unwrap();
    ok(&[
        "pretrain",
        "--dataset",
        s(&data),
        "--prefs",
        s(&v1_path),
        "--out-dir",
        s(&d.join("models-v1")),
        "--reward-steps",
        "100",
        "--bc-steps",
        "100",
    ]);
    v1["format_version"] = 3.into();
    std::fs::write(&v1_path, serde_json::to_vec(&v1).unwrap()).unwrap();
    fails(
        &[
            "pretrain",
            "--dataset",
            s(&data),
            "--prefs",
            s(&v1_path),
            "--out-dir",
            s(&d.join("models-v3")),
        ],
        "format_version 3: this prc reads versions 1 to 2",
    );
}
