//! The learner's arithmetic is the same bit for bit on every instruction set its native kernels have
//! (`PRC_NATIVE_ISA` = avx512, avx2, portable): step 1, an offline method and a PRC run (SAC, lockstep)
//! under each one this CPU has write the same bytes. So a result does not depend on whether the machine
//! that made it had AVX-512. `repro record` / `repro check` compare such outputs through their hashes.

use std::path::Path;

use prc_tests::{learner_ok, stderr, stdout};

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// The `PRC_NATIVE_ISA` values this CPU runs.
fn isas() -> Vec<&'static str> {
    let info = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let flags: Vec<&str> = info
        .lines()
        .find(|l| l.starts_with("flags"))
        .map(|l| l.split_whitespace().collect())
        .unwrap_or_default();
    let mut isas = vec![];
    if flags.contains(&"avx512f") {
        isas.push("avx512");
    }
    if flags.contains(&"avx2") && flags.contains(&"fma") {
        isas.push("avx2");
    }
    isas.push("portable");
    isas
}

fn learner_with_isa(isa: &str, args: &[&str]) {
    let out = std::process::Command::new(prc_tests::bin("prc-learner"))
        .args(args)
        .env("PRC_NATIVE_ISA", isa)
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "PRC_NATIVE_ISA={isa} {args:?}:\n{}\n{}",
        stdout(&out),
        stderr(&out)
    );
}

#[test]
fn every_instruction_set_writes_the_same_bytes() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("d.hdf5");
    prc_tests::rollout("hopper-v5", 3000, 1, &data);
    let prefs = dir.path().join("p.json");
    learner_ok(&["prefs", "build", "--dataset", s(&data), "--out", s(&prefs)]);
    let isas = isas();
    assert!(
        isas.len() >= 2,
        "this CPU has only {isas:?}: nothing to compare"
    );
    for isa in &isas {
        let out = dir.path().join(isa);
        let models = out.join("models");
        learner_with_isa(
            isa,
            &[
                "pretrain",
                "--dataset",
                s(&data),
                "--prefs",
                s(&prefs),
                "--out-dir",
                s(&models),
                "--reward-steps",
                "100",
                "--bc-steps",
                "100",
            ],
        );
        let reward_model = models.join("reward_model.safetensors");
        learner_with_isa(
            isa,
            &[
                "offline",
                "--method",
                "rm-iql",
                "--dataset",
                s(&data),
                "--reward-model",
                s(&reward_model),
                "--run-dir",
                s(&out.join("rm-iql")),
                "--steps",
                "100",
                "--eval-every",
                "50",
                "--eval-episodes",
                "1",
            ],
        );
        learner_with_isa(
            isa,
            &[
                "train",
                "--env",
                "hopper-v5",
                "--method",
                "prc",
                "--clone",
                s(&models.join("clone.safetensors")),
                "--reward-model",
                s(&reward_model),
                "--run-dir",
                s(&out.join("prc")),
                "--env-steps",
                "1300",
                "--warmup",
                "1000",
                "--eval-every",
                "650",
                "--eval-episodes",
                "1",
                "--snapshots",
                "--learner-threads",
                "1",
            ],
        );
    }
    let first = dir.path().join(isas[0]);
    for isa in &isas[1..] {
        let compared = prc_tests::assert_same_outputs(&first, &dir.path().join(isa));
        assert!(compared >= 15, "{compared} files compared");
    }

    // The same through `repro record` and `repro check`, as a user on another machine runs them.
    let hashes = dir.path().join("hashes.json");
    let recorded = learner_ok(&["repro", "record", s(&first), "--out", s(&hashes)]);
    assert!(recorded.contains("recorded"), "{recorded}");
    let other = dir.path().join(isas[1]);
    let checked = learner_ok(&["repro", "check", s(&other), s(&hashes)]);
    assert!(
        checked.starts_with("all ") && checked.contains(" match "),
        "{checked}"
    );
    // One evaluation changed: exit 1, naming the file.
    let eval = other.join("prc/eval.csv");
    let text = std::fs::read_to_string(&eval).unwrap();
    std::fs::write(&eval, text + "9,9,9\n").unwrap();
    let out = prc_tests::run("prc-learner", &["repro", "check", s(&other), s(&hashes)]);
    assert_eq!(out.status.code(), Some(1), "{}", stderr(&out));
    assert!(
        stdout(&out).contains("1 of ") && stdout(&out).contains("prc/eval.csv: other content"),
        "{}",
        stdout(&out)
    );
    // A file that is not a manifest, and a missing directory: exit 2, naming them.
    let out = prc_tests::run("prc-learner", &["repro", "check", s(&other), s(&eval)]);
    assert_eq!(out.status.code(), Some(2));
    assert!(stderr(&out).contains("not a manifest"), "{}", stderr(&out));
    let nowhere = dir.path().join("nowhere");
    let out = prc_tests::run("prc-learner", &["repro", "check", s(&nowhere), s(&hashes)]);
    assert_eq!(out.status.code(), Some(2));
    assert!(
        stderr(&out).contains("nowhere: not a directory"),
        "{}",
        stderr(&out)
    );
}
