//! The Python side of a run's outputs, with the packages users have: the numpy loader
//! (`python/prc_policy.py`) plays a run's policy files in Gymnasium's own envs as `prc-learner evaluate`
//! plays them.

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

#[test]
fn the_python_loader_plays_prc_and_ppo_policies_in_gymnasium_as_prc_does() {
    let dir = tempfile::tempdir().unwrap();
    let (data, prefs, models) = (
        dir.path().join("d.hdf5"),
        dir.path().join("p.json"),
        dir.path().join("models"),
    );
    prc_tests::rollout("hopper-v5", 6000, 5, &data);
    learner_ok(&["prefs", "build", "--dataset", s(&data), "--out", s(&prefs)]);
    learner_ok(&[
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
        "2000",
    ]);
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
    plays_in_gymnasium_as_prc_does(&prc.join("policy.safetensors"), "prc-policy", dir.path());
    let ppo = dir.path().join("ppo");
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
        "3",
        "--run-dir",
        s(&ppo),
    ]);
    plays_in_gymnasium_as_prc_does(&ppo.join("policy.safetensors"), "ppo-policy", dir.path());
}
