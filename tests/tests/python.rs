//! The Python side of a run's outputs, with the packages users have: the numpy loader
//! (`python/prc_policy.py`) plays a run's policy files in Gymnasium's own envs as `prc-learner evaluate`
//! plays them, and TensorBoard's own reader reads a run's event files as `metrics.jsonl` and `eval.csv`
//! have them.

use std::path::Path;
use std::process::Command;

use prc_tests::{learner_ok, python};

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// `evaluate --trace` of `policy`, then the loader on the trace's observations and in Gymnasium from each
/// episode's initial state: the same actions (≤ 1e-5) and the same returns.
fn plays_in_gymnasium_as_prc_does(policy: &Path, kind: &str, dir: &Path) {
    let trace = dir.join(format!("{kind}.jsonl"));
    let played = prc_tests::evaluate_json(policy, &["--episodes", "3", "--trace", s(&trace)]);
    assert_eq!(played["kind"], kind);
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("python/play_in_gymnasium.py");
    let out = Command::new(python())
        .arg(&script)
        .arg(policy)
        .arg(&trace)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{kind}: {stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let checked: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    eprintln!("{kind}: {checked}");
    assert_eq!(checked["kind"], kind);
    let episodes = checked["episodes"].as_array().unwrap();
    assert_eq!(episodes.len(), 3);
    // The returns Gymnasium gave the loader's actions are evaluate's own, episode by episode.
    let returns: Vec<f64> = played["returns"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r.as_f64().unwrap())
        .collect();
    for (e, want) in episodes.iter().zip(&returns) {
        let got = e["gymnasium_return"].as_f64().unwrap();
        assert!(
            (got - want).abs() <= 1e-6 * want.abs().max(1.0),
            "{kind}: {e} vs {want}"
        );
        assert!(e["gymnasium_length"].as_u64().unwrap() > 1, "{kind}: {e}");
    }
    assert!(
        checked["max_action_diff"].as_f64().unwrap() <= 1e-5,
        "{checked}"
    );
}

/// The scalars TensorBoard reads from `dir`'s event files: tag → [(step, value)].
fn tensorboard_scalars(dir: &Path) -> serde_json::Map<String, serde_json::Value> {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("python/read_tensorboard.py");
    let out = Command::new(python())
        .arg(&script)
        .arg(dir)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    match serde_json::from_slice(&out.stdout).unwrap() {
        serde_json::Value::Object(m) => m,
        other => panic!("{other}"),
    }
}

/// Every number of every line of `metrics.jsonl` is TensorBoard's `GROUP/KEY` at the line's step (its
/// `step_key`), every evaluation of `eval.csv` its `eval/*` (as float32, TensorBoard's scalar type), and
/// each of `tags` is there. Two lines at one step (the last periodic one and the final one, when the
/// run ends as a periodic line is due) are TensorBoard's two points at that step, in order.
fn tensorboard_has_the_runs_metrics(run: &Path, group: &str, step_key: &str, tags: &[&str]) {
    let tb = tensorboard_scalars(run);
    // The k-th point of `tag` at `step`.
    let nth = |tag: &str, step: u64, k: usize| -> Option<f64> {
        tb.get(tag)?
            .as_array()?
            .iter()
            .filter(|p| p[0].as_u64() == Some(step))
            .nth(k)
            .and_then(|p| p[1].as_f64())
    };
    let at = |tag: &str, step: u64| nth(tag, step, 0);
    let metrics = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    let mut checked = 0;
    let mut lines_at = std::collections::HashMap::<u64, usize>::new();
    for line in metrics.lines() {
        let v: serde_json::Value = serde_json::from_str(line).unwrap();
        let step = v[step_key].as_u64().unwrap();
        let k = *lines_at.entry(step).and_modify(|k| *k += 1).or_insert(0);
        for (key, x) in v.as_object().unwrap() {
            if let (Some(x), true) = (x.as_f64(), key != step_key) {
                assert_eq!(
                    nth(&format!("{group}/{key}"), step, k),
                    Some(x as f32 as f64),
                    "{group}/{key} at {step} (line {k} at that step)"
                );
                checked += 1;
            }
        }
    }
    let csv = std::fs::read_to_string(run.join("eval.csv")).unwrap();
    let header: Vec<&str> = csv.lines().next().unwrap().split(',').collect();
    let col = |name: &str| header.iter().position(|h| *h == name).unwrap();
    for row in csv.lines().skip(1) {
        let f: Vec<&str> = row.split(',').collect();
        let step: u64 = f[0].parse().unwrap();
        for key in ["score", "return_mean"] {
            let x: f64 = f[col(key)].parse().unwrap();
            assert_eq!(
                at(&format!("eval/{key}"), step),
                Some(x as f32 as f64),
                "eval/{key} at {step}"
            );
            checked += 1;
        }
    }
    // One metrics line at least (the last is written at the end), and every evaluation.
    assert!(
        checked >= 10,
        "{checked} scalars checked in {}",
        run.display()
    );
    for &tag in tags {
        assert!(tb.contains_key(tag), "{tag} missing: {:?}", tb.keys());
    }
}

#[test]
fn python_plays_the_policies_in_gymnasium_and_tensorboard_reads_the_event_files() {
    let dir = tempfile::tempdir().unwrap();
    let (data, models) = prc_tests::hopper_models(dir.path());
    let prc = dir.path().join("prc");
    learner_ok(&[
        "train",
        "--method",
        "prc",
        "--clone",
        s(&models.join("clone.safetensors")),
        "--reward-model",
        s(&models.join("reward_model.safetensors")),
        "--env",
        "hopper-v5",
        "--env-steps",
        "1500",
        "--warmup",
        "1000",
        "--eval-episodes",
        "3",
        "--seed",
        "4",
        "--run-dir",
        s(&prc),
    ]);
    let online = [
        "train/updates_per_second",
        "train/mean_policy_lag",
        "eval/score",
    ];
    tensorboard_has_the_runs_metrics(&prc, "train", "env_steps", &online);
    let sac_tags = [
        "train/sac/alpha",
        "train/sac/q_loss",
        "train/train_learned_return",
    ];
    tensorboard_has_the_runs_metrics(&prc, "train", "env_steps", &sac_tags);
    plays_in_gymnasium_as_prc_does(&prc.join("policy.safetensors"), "prc-policy", dir.path());
    let ppo = dir.path().join("ppo");
    prc_tests::tiny_ppo_run(&ppo, 3);
    tensorboard_has_the_runs_metrics(&ppo, "train", "env_steps", &online);
    // An offline run's metrics are its evaluations.
    let iql = dir.path().join("iql");
    learner_ok(&[
        "offline",
        "--method",
        "oracle-iql",
        "--dataset",
        s(&data),
        "--run-dir",
        s(&iql),
        "--steps",
        "300",
        "--eval-every",
        "150",
        "--eval-episodes",
        "2",
        "--hidden",
        "32,32",
    ]);
    tensorboard_has_the_runs_metrics(&iql, "eval", "steps", &["eval/score"]);
    plays_in_gymnasium_as_prc_does(&ppo.join("policy.safetensors"), "ppo-policy", dir.path());
}
