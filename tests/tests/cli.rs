//! The binaries through their real interfaces: help, the demo job, and `dataset verify`'s exit statuses.

use prc_tests::{run, stderr, stdout};

#[test]
fn both_binaries_answer_help_with_their_subcommands() {
    let out = run("prc-learner", &["--help"]);
    assert!(out.status.success());
    for cmd in ["demo", "dataset", "envs"] {
        assert!(stdout(&out).contains(cmd), "prc-learner --help lists {cmd}");
    }
    let out = run("prc-learner", &["dataset", "--help"]);
    for cmd in ["verify", "info", "rollout"] {
        assert!(
            stdout(&out).contains(cmd),
            "prc-learner dataset --help lists {cmd}"
        );
    }
    let out = run("prc-actor", &["--help"]);
    assert!(out.status.success() && stdout(&out).contains("rollout"));
}

#[test]
fn bad_flags_are_rejected_with_a_message() {
    let out = run(
        "prc-learner",
        &[
            "dataset",
            "rollout",
            "--env",
            "ant-v5",
            "--out",
            "/tmp/x.hdf5",
        ],
    );
    assert_eq!(out.status.code(), Some(2));
    assert!(
        stderr(&out).contains("unknown environment 'ant-v5'"),
        "{}",
        stderr(&out)
    );
    let out = run("prc-actor", &["rollout", "--num-envs", "0"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(stderr(&out).contains("num-envs"), "{}", stderr(&out));
    // The kernels' instruction-set override is checked before any work starts.
    let out = std::process::Command::new(prc_tests::bin("prc-learner"))
        .args(["envs"])
        .env("PRC_NATIVE_ISA", "avx3")
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(
        stderr(&out).contains("PRC_NATIVE_ISA=avx3: expected avx512, avx2 or portable"),
        "{}",
        stderr(&out)
    );
}

#[test]
fn demo_reports_random_policy_returns() {
    let out = run(
        "prc-learner",
        &["demo", "--steps", "4000", "--num-envs", "4"],
    );
    assert!(out.status.success(), "{}", stderr(&out));
    let text = stdout(&out);
    for env in ["hopper-v5", "walker2d-v5", "halfcheetah-v5"] {
        assert!(text.contains(env), "{text}");
    }
    let out = run(
        "prc-actor",
        &[
            "rollout",
            "--env",
            "walker2d-v5",
            "--steps",
            "2000",
            "--num-envs",
            "2",
        ],
    );
    assert!(
        out.status.success() && stdout(&out).contains("steps/s"),
        "{}",
        stderr(&out)
    );
}

#[test]
fn dataset_verify_exit_status_tells_match_mismatch_and_bad_input() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("hopper.hdf5");
    let f = file.to_str().unwrap();
    let out = run(
        "prc-learner",
        &[
            "dataset",
            "rollout",
            "--env",
            "hopper-v5",
            "--steps",
            "3000",
            "--out",
            f,
        ],
    );
    assert!(out.status.success(), "{}", stderr(&out));

    let out = run(
        "prc-learner",
        &["dataset", "verify", "--env", "hopper-v5", f, "--json"],
    );
    assert_eq!(
        out.status.code(),
        Some(0),
        "{}{}",
        stdout(&out),
        stderr(&out)
    );
    let report: serde_json::Value = serde_json::from_str(&stdout(&out)).unwrap();
    assert_eq!(report["matches"], true);
    assert_eq!(report["steps"], 3000);
    assert!(report["max_obs_error"]["error"].as_f64().unwrap() < 1e-4);

    // The same data against the D4RL-compatible variant: the terminating steps' rewards differ by 1.
    let out = run(
        "prc-learner",
        &["dataset", "verify", "--env", "hopper-d4rl", f],
    );
    assert_eq!(out.status.code(), Some(1));
    assert!(stdout(&out).contains("MISMATCH"), "{}", stdout(&out));

    // Other dimensions, a corrupt file, a missing file: exit 2 with the file named.
    let out = run(
        "prc-learner",
        &["dataset", "verify", "--env", "walker2d-v5", f],
    );
    assert_eq!(out.status.code(), Some(2));
    assert!(stderr(&out).contains("obs_dim = 11"), "{}", stderr(&out));
    let bad = dir.path().join("corrupt.hdf5");
    let mut bytes = std::fs::read(&file).unwrap();
    bytes.truncate(bytes.len() / 3);
    std::fs::write(&bad, bytes).unwrap();
    let out = run(
        "prc-learner",
        &[
            "dataset",
            "verify",
            "--env",
            "hopper-v5",
            bad.to_str().unwrap(),
        ],
    );
    assert_eq!(out.status.code(), Some(2));
    assert!(stderr(&out).contains("corrupt.hdf5"), "{}", stderr(&out));
    let out = run(
        "prc-learner",
        &[
            "dataset",
            "info",
            dir.path().join("nope.hdf5").to_str().unwrap(),
        ],
    );
    assert_eq!(out.status.code(), Some(2));
    assert!(stderr(&out).contains("nope.hdf5"));

    let out = run("prc-learner", &["dataset", "info", f, "--json"]);
    assert!(out.status.success());
    let info: serde_json::Value = serde_json::from_str(&stdout(&out)).unwrap();
    assert_eq!(info["env"], "hopper-v5");
    assert_eq!(info["transitions"], 3000);
}
