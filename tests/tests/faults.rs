//! Faults driven through the real binaries: a killed actor is restarted and the run completes; a killed
//! learner's actor exits by itself; SIGTERM stops a run gracefully with its outputs written.

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use prc_tests::bin;

fn start_learner(run_dir: &Path, extra: &[&str]) -> Child {
    Command::new(bin("prc-learner"))
        .args([
            "train",
            "--env",
            "hopper-v5",
            "--actors",
            "1",
            "--eval-episodes",
            "2",
            "--run-dir",
        ])
        .arg(run_dir)
        .args(extra)
        .env("RUST_LOG", "info")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap()
}

/// Pids of the direct children of `pid` (from /proc).
fn children(pid: u32) -> Vec<u32> {
    let path = format!("/proc/{pid}/task/{pid}/children");
    std::fs::read_to_string(path)
        .unwrap_or_default()
        .split_whitespace()
        .filter_map(|s| s.parse().ok())
        .collect()
}

fn alive(pid: u32) -> bool {
    // A zombie (exited, not yet reaped) counts as gone.
    std::fs::read_to_string(format!("/proc/{pid}/stat"))
        .map(|s| s.split_whitespace().nth(2).is_none_or(|state| state != "Z"))
        .unwrap_or(false)
}

fn wait_for(what: &str, timeout: Duration, mut f: impl FnMut() -> bool) {
    let start = Instant::now();
    while !f() {
        assert!(start.elapsed() < timeout, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn env_steps_logged(run_dir: &Path) -> u64 {
    std::fs::read_to_string(run_dir.join("metrics.jsonl"))
        .unwrap_or_default()
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter_map(|v| v["env_steps"].as_u64())
        .max()
        .unwrap_or(0)
}

fn kill(pid: u32, sig: &str) {
    assert!(
        Command::new("kill")
            .args([sig, &pid.to_string()])
            .status()
            .unwrap()
            .success()
    );
}

#[test]
fn a_killed_actor_is_restarted_and_the_run_completes() {
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    let mut learner = start_learner(
        &run_dir,
        &[
            "--algo",
            "sac",
            "--env-steps",
            "9000",
            "--warmup",
            "1000",
            "--eval-every",
            "100000",
        ],
    );
    wait_for("training to start", Duration::from_secs(60), || {
        env_steps_logged(&run_dir) >= 2000
    });
    let actor = children(learner.id());
    assert_eq!(actor.len(), 1, "one actor process");
    kill(actor[0], "-KILL");
    let status = learner.wait().unwrap();
    assert!(status.success());
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run_dir.join("summary.json")).unwrap())
            .unwrap();
    assert_eq!(s["actor_restarts"], 1);
    assert!(s["env_steps"].as_u64().unwrap() >= 9000);
    assert_eq!(
        s["transitions_lost"], 0,
        "delivered messages are all accounted for"
    );
    assert!(!alive(actor[0]));
}

#[test]
fn a_killed_learners_actor_exits_by_itself() {
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    let mut learner = start_learner(
        &run_dir,
        &[
            "--algo",
            "sac",
            "--env-steps",
            "1000000",
            "--eval-every",
            "1000000",
        ],
    );
    wait_for("training to start", Duration::from_secs(60), || {
        env_steps_logged(&run_dir) > 0
    });
    let actor = children(learner.id());
    assert_eq!(actor.len(), 1);
    kill(learner.id(), "-KILL");
    let _ = learner.wait();
    // The actor notices within seconds (it checks the learner's pid every 250 ms) and exits.
    wait_for("the orphaned actor to exit", Duration::from_secs(5), || {
        !alive(actor[0])
    });
}

#[test]
fn sigterm_stops_gracefully_with_outputs_written() {
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    let mut learner = start_learner(
        &run_dir,
        &[
            "--algo",
            "ppo",
            "--envs-per-actor",
            "4",
            "--ppo-steps",
            "128",
            "--env-steps",
            "100000000",
        ],
    );
    wait_for("training to start", Duration::from_secs(60), || {
        env_steps_logged(&run_dir) > 0
    });
    let actor = children(learner.id());
    let t = Instant::now();
    kill(learner.id(), "-TERM");
    let status = learner.wait().unwrap();
    assert!(status.success(), "a graceful stop exits 0");
    assert!(
        t.elapsed() < Duration::from_secs(10),
        "and within a few seconds"
    );
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run_dir.join("summary.json")).unwrap())
            .unwrap();
    assert_eq!(s["stopped_early"], true);
    assert!(run_dir.join("checkpoints/learner.safetensors").is_file());
    for pid in actor {
        assert!(!alive(pid), "no actor outlives its learner");
    }
}
