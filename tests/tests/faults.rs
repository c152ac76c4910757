//! Faults driven through the real binaries: a killed actor is restarted and the run completes; a killed
//! learner's actor exits by itself and the run resumes from its checkpoint; corrupt checkpoints and bad
//! configs are refused; SIGTERM stops a run gracefully with its outputs written; run files are private
//! and no network port opens; two runs at once stay apart.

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

/// The sum of `key` over a summary's actor incarnations.
fn summed(incarnations: &[serde_json::Value], key: &str) -> u64 {
    incarnations.iter().map(|i| i[key].as_u64().unwrap()).sum()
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

/// (rows written, rows sent) from an actor incarnation's progress file (32 bytes: magic, incarnation,
/// written, sent, little-endian u64s).
fn progress(run_dir: &Path, pid: u32) -> Option<(u64, u64)> {
    let b = std::fs::read(run_dir.join(format!("actors/actor-0-{pid}.progress"))).ok()?;
    let word = |i: usize| u64::from_le_bytes(b[i..i + 8].try_into().unwrap());
    (b.len() == 32 && &b[..8] == b"PRCPROG1").then(|| (word(16), word(24)))
}

/// Freezes the actor until it is caught with a message half written (rows written but not sent), so that
/// something is in flight, then kills it; returns (rows written, rows sent) from its progress file, which
/// is what it leaves behind (it is frozen while the file is read). Call it while the actor steps freely
/// (the warm-up): an actor held back by the replay ratio sends its partial message whenever it waits.
fn kill_mid_message(run_dir: &Path, pid: u32) -> (u64, u64) {
    wait_for("the actor's first rows", Duration::from_secs(60), || {
        progress(run_dir, pid).is_some_and(|(w, _)| w >= 1000)
    });
    let start = Instant::now();
    let caught = loop {
        kill(pid, "-STOP");
        std::thread::sleep(Duration::from_millis(20));
        match progress(run_dir, pid) {
            Some((w, s)) if w > s => break (w, s),
            _ => kill(pid, "-CONT"),
        }
        assert!(
            start.elapsed() < Duration::from_secs(60),
            "never caught a message half written"
        );
        std::thread::sleep(Duration::from_millis(7));
    };
    kill(pid, "-KILL");
    caught
}

#[test]
fn an_actor_restarted_by_hand_closes_its_predecessor_exactly() {
    // --no-spawn: actors come from elsewhere (systemd, a shell); the learner learns of a death only when
    // the successor says hello, and closes the predecessor from its progress file then.
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    let mut learner = start_learner(
        &run_dir,
        &[
            "--algo",
            "sac",
            "--no-spawn",
            "--env-steps",
            "41000",
            "--warmup",
            "40000",
            "--vector-steps-per-message",
            "100",
            "--eval-every",
            "100000",
        ],
    );
    wait_for("config.toml", Duration::from_secs(30), || {
        run_dir.join("config.toml").is_file()
    });
    let actor = |run_dir: &Path| {
        Command::new(bin("prc-actor"))
            .args(["run", "--run", run_dir.to_str().unwrap(), "--actor-id", "0"])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap()
    };
    let mut first = actor(&run_dir);
    let (written, sent) = kill_mid_message(&run_dir, first.id());
    let _ = first.wait();
    let mut second = actor(&run_dir);
    assert!(learner.wait().unwrap().success());
    assert!(second.wait().unwrap().success());
    let s = prc_tests::read_json(run_dir.join("summary.json"));
    assert_eq!(s["transitions_lost"], written - sent, "{s}");
    let dead = &s["actor_incarnations"][0];
    assert_eq!(dead["incarnation"], first.id());
    assert_eq!(
        (
            dead["rows_written"].as_u64(),
            dead["rows_received"].as_u64()
        ),
        (Some(written), Some(sent))
    );
    assert_eq!(
        s["actor_restarts"], 0,
        "the learner restarted nothing itself"
    );
}

#[test]
fn a_killed_actor_is_restarted_and_what_died_in_flight_is_counted_exactly() {
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    // A long warm-up: the actor steps freely (uniform actions, no waiting on updates) while it is killed.
    let budget = 42000u64;
    let mut learner = start_learner(
        &run_dir,
        &[
            "--algo",
            "sac",
            "--env-steps",
            &budget.to_string(),
            "--warmup",
            "40000",
            "--vector-steps-per-message",
            "100",
            "--eval-every",
            "100000",
        ],
    );
    wait_for("the actor process", Duration::from_secs(60), || {
        !children(learner.id()).is_empty()
    });
    let actor = children(learner.id());
    assert_eq!(actor.len(), 1, "one actor process");
    let pid = actor[0];
    let (written, sent) = kill_mid_message(&run_dir, pid);
    let status = learner.wait().unwrap();
    assert!(status.success());
    assert!(!alive(pid));
    let s = prc_tests::read_json(run_dir.join("summary.json"));
    assert_eq!(s["actor_restarts"], 1);
    let env_steps = s["env_steps"].as_u64().unwrap();
    assert!(env_steps >= budget, "{s}");
    let incarnations = s["actor_incarnations"].as_array().unwrap();
    assert_eq!(incarnations.len(), 2, "{s}");
    let dead = incarnations
        .iter()
        .find(|i| i["incarnation"] == pid)
        .expect("the killed incarnation is listed");
    assert_eq!(dead["exited"], true);
    assert_eq!(
        dead["rows_written"], written,
        "the learner read what the actor left"
    );
    let received = dead["rows_received"].as_u64().unwrap();
    // Everything it sent was delivered (sent rows are in shared memory, which outlives the process):
    // only the half-written message died with it, and the loss counter says exactly that.
    assert_eq!(received, sent, "delivered rows are kept: {s}");
    assert_eq!(s["transitions_lost"], written - sent);
    assert!(written - sent < 100, "less than one message");
    // Nothing counted twice: the incarnations' rows add up to the run's env steps.
    assert_eq!(summed(incarnations, "rows_received"), env_steps);
    assert!(
        env_steps < budget + 1000,
        "stops at its budget: {env_steps}"
    );
}

/// In lockstep (the default) the actor waits on the learner at every publication of the weights: one
/// killed after the warm-up is restarted all the same, and the run reaches its budget with every row
/// accounted.
#[test]
fn a_lockstep_run_restarts_its_killed_actor_and_finishes() {
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    let mut learner = start_learner(
        &run_dir,
        &[
            "--algo",
            "sac",
            "--env-steps",
            "12000",
            "--warmup",
            "1000",
            "--eval-every",
            "100000",
        ],
    );
    wait_for("updates past the warm-up", Duration::from_secs(120), || {
        env_steps_logged(&run_dir) > 2000
    });
    let actor = children(learner.id());
    assert_eq!(actor.len(), 1, "one actor process");
    kill(actor[0], "-KILL");
    assert!(learner.wait().unwrap().success());
    let s = prc_tests::read_json(run_dir.join("summary.json"));
    assert_eq!(s["actor_restarts"], 1, "{s}");
    assert_eq!(s["env_steps"], 12000, "{s}");
    assert_eq!(s["updates"], 11000, "replay ratio 1 after the warm-up: {s}");
    let incarnations = s["actor_incarnations"].as_array().unwrap();
    assert_eq!(incarnations.len(), 2, "{s}");
    let received = summed(incarnations, "rows_received");
    assert_eq!(received, 12000);
    assert_eq!(
        s["transitions_lost"],
        summed(incarnations, "rows_written") - received
    );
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
    assert_eq!(
        status.code(),
        Some(143),
        "a graceful stop exits 128 + SIGTERM, as every command"
    );
    assert!(
        t.elapsed() < Duration::from_secs(10),
        "and within a few seconds"
    );
    let s = prc_tests::read_json(run_dir.join("summary.json"));
    assert_eq!(s["stopped_early"], true);
    assert!(run_dir.join("checkpoints/learner.safetensors").is_file());
    // The best so far is kept; a final policy only comes with the end of the budget.
    assert!(run_dir.join("policy-best.safetensors").is_file());
    assert!(!run_dir.join("policy.safetensors").exists());
    for pid in actor {
        assert!(!alive(pid), "no actor outlives its learner");
    }
}

/// A metadata value of the checkpoint.
fn checkpoint_meta(run_dir: &Path, key: &str) -> Option<String> {
    let path = run_dir.join("checkpoints/learner.safetensors");
    if !path.is_file() {
        return None;
    }
    prc_tests::read_safetensors_metadata(&path)[key]
        .as_str()
        .map(str::to_string)
}

fn checkpoint_steps(run_dir: &Path) -> u64 {
    checkpoint_meta(run_dir, "prc.env_steps")
        .and_then(|s| s.parse().ok())
        .unwrap_or(0)
}

#[test]
fn a_run_killed_before_its_first_checkpoint_resumes_from_step_zero() {
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    let mut learner = start_learner(
        &run_dir,
        &[
            "--algo",
            "sac",
            "--env-steps",
            "3000",
            "--warmup",
            "1000",
            "--checkpoint-every",
            "50000",
            "--eval-every",
            "1000",
        ],
    );
    wait_for("the step-0 evaluation", Duration::from_secs(120), || {
        std::fs::read_to_string(run_dir.join("eval.csv")).is_ok_and(|t| t.lines().count() >= 2)
    });
    kill(learner.id(), "-KILL");
    let _ = learner.wait();
    assert!(!run_dir.join("checkpoints/learner.safetensors").exists());
    let out = prc_tests::run_logged(
        "prc-learner",
        &["train", "--resume", run_dir.to_str().unwrap()],
        "info",
    );
    let err = prc_tests::stderr(&out);
    assert!(out.status.success(), "{err}");
    assert!(err.contains("starting it over from step 0"), "{err}");
    let summary = prc_tests::read_json(run_dir.join("summary.json"));
    assert_eq!(summary["env_steps"], 3000, "{summary}");
    // One evaluation per 1000 env steps from step 0, none left from the killed start.
    let evals = std::fs::read_to_string(run_dir.join("eval.csv")).unwrap();
    assert_eq!(evals.lines().count(), 1 + 4, "{evals}");
}

#[test]
fn a_wall_clock_checkpoint_bounds_what_a_kill_loses() {
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    let mut learner = start_learner(
        &run_dir,
        &[
            "--algo",
            "sac",
            "--env-steps",
            "4000",
            "--warmup",
            "1000",
            // No checkpoint by env steps within the budget: only the clock makes them.
            "--checkpoint-every",
            "1000000",
            "--checkpoint-seconds",
            "1",
        ],
    );
    wait_for(
        "a checkpoint by the clock",
        Duration::from_secs(120),
        || checkpoint_steps(&run_dir) > 0,
    );
    kill(learner.id(), "-KILL");
    let _ = learner.wait();
    let at_kill = checkpoint_steps(&run_dir);
    assert!(at_kill > 0 && at_kill < 4000, "{at_kill}");
    let out = prc_tests::run_logged(
        "prc-learner",
        &["train", "--resume", run_dir.to_str().unwrap()],
        "info",
    );
    let err = prc_tests::stderr(&out);
    assert!(out.status.success(), "{err}");
    assert!(err.contains("resumed from"), "{err}");
    assert!(!err.contains("starting it over"), "{err}");
    let summary = prc_tests::read_json(run_dir.join("summary.json"));
    assert_eq!(summary["env_steps"], 4000, "{summary}");
}

#[test]
fn a_killed_learner_resumes_from_its_checkpoint_to_the_same_budget() {
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    let budget = 9000u64;
    let mut learner = start_learner(
        &run_dir,
        &[
            "--algo",
            "sac",
            "--env-steps",
            &budget.to_string(),
            "--warmup",
            "1000",
            "--checkpoint-every",
            "2000",
            "--eval-every",
            "3000",
        ],
    );
    wait_for(
        "a checkpoint past 2000 env steps",
        Duration::from_secs(120),
        || checkpoint_steps(&run_dir) >= 2000,
    );
    let actor = children(learner.id());
    kill(learner.id(), "-KILL");
    let _ = learner.wait();
    wait_for("the orphaned actor to exit", Duration::from_secs(5), || {
        actor.iter().all(|&p| !alive(p))
    });
    let at_kill = checkpoint_steps(&run_dir);
    assert!(!run_dir.join("summary.json").exists());
    // The checkpoint covers the replay buffer: every row received so far (the buffer holds the budget).
    let replay: Vec<u64> = checkpoint_meta(&run_dir, "prc.replay")
        .expect("a SAC checkpoint records its replay log")
        .split(',')
        .map(|x| x.parse().unwrap())
        .collect();
    let replay_rows = replay[2];
    assert_eq!(replay_rows, at_kill, "{replay:?}");

    // A corrupt checkpoint is an error naming it, and changes nothing.
    let ckpt = run_dir.join("checkpoints/learner.safetensors");
    let good = std::fs::read(&ckpt).unwrap();
    std::fs::write(&ckpt, &good[..good.len() / 2]).unwrap();
    let out = prc_tests::run(
        "prc-learner",
        &["train", "--resume", run_dir.to_str().unwrap()],
    );
    assert_eq!(out.status.code(), Some(2));
    let err = prc_tests::stderr(&out);
    assert!(
        err.contains("learner.safetensors") && err.contains("corrupt"),
        "{err}"
    );
    std::fs::write(&ckpt, &good).unwrap();

    // A config with an unknown key or a wrong type is refused, naming the file and the key.
    let config_path = run_dir.join("config.toml");
    let config = std::fs::read_to_string(&config_path).unwrap();
    for (bad, expect) in [
        (format!("bogus_key = 1\n{config}"), "bogus_key"),
        (config.replacen("seed = 0", "seed = \"zero\"", 1), "seed"),
    ] {
        std::fs::write(&config_path, bad).unwrap();
        let out = prc_tests::run(
            "prc-learner",
            &["train", "--resume", run_dir.to_str().unwrap()],
        );
        assert_eq!(out.status.code(), Some(2));
        let err = prc_tests::stderr(&out);
        assert!(err.contains("config.toml") && err.contains(expect), "{err}");
    }
    std::fs::write(&config_path, &config).unwrap();

    // A truncated replay log is an error naming it, and changes nothing.
    let log = run_dir.join("checkpoints/replay-0.rows");
    let good_log = std::fs::read(&log).unwrap();
    std::fs::write(&log, &good_log[..good_log.len() / 2]).unwrap();
    let out = prc_tests::run(
        "prc-learner",
        &["train", "--resume", run_dir.to_str().unwrap()],
    );
    assert_eq!(out.status.code(), Some(2));
    let err = prc_tests::stderr(&out);
    assert!(
        err.contains("replay-0.rows") && err.contains("truncated"),
        "{err}"
    );
    std::fs::write(&log, &good_log).unwrap();

    // A best policy written after the checkpoint (here: garbage) is replaced by the checkpoint's.
    std::fs::write(
        run_dir.join("policy-best.safetensors"),
        b"from a lost future",
    )
    .unwrap();

    let log_path = dir.path().join("resume.log");
    let mut resumed = Command::new(bin("prc-learner"))
        .args(["train", "--resume", run_dir.to_str().unwrap()])
        .env("RUST_LOG", "info")
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(&log_path).unwrap())
        .spawn()
        .unwrap();
    // While it runs, a second writer of the same run is refused, naming the holder.
    let pid = resumed.id().to_string();
    wait_for(
        "the resumed learner to lock its run",
        Duration::from_secs(30),
        || std::fs::read_to_string(run_dir.join(".lock")).is_ok_and(|l| l.trim() == pid),
    );
    let out = prc_tests::run(
        "prc-learner",
        &["train", "--resume", run_dir.to_str().unwrap()],
    );
    assert_eq!(out.status.code(), Some(2));
    let err = prc_tests::stderr(&out);
    assert!(
        err.contains("another prc-learner train is writing this run") && err.contains(&pid),
        "{err}"
    );
    let status = resumed.wait().unwrap();
    let err = std::fs::read_to_string(&log_path).unwrap();
    assert!(status.success(), "{err}");
    assert!(
        err.contains(&format!("replay_rows={replay_rows}")),
        "the replay buffer is restored: {err}"
    );
    let s = prc_tests::read_json(run_dir.join("summary.json"));
    let steps = s["env_steps"].as_u64().unwrap();
    assert!(
        steps >= budget && steps < budget + 1000,
        "resumed to the same budget: {steps}"
    );
    assert!(
        s["updates"].as_u64().unwrap() > at_kill - 1000,
        "update count carried over: {s}"
    );
    assert_eq!(s["transitions_lost"], 0);
    // The evaluations before the kill are kept, those after it appended.
    let csv = std::fs::read_to_string(run_dir.join("eval.csv")).unwrap();
    let eval_steps: Vec<u64> = csv
        .lines()
        .skip(1)
        .map(|l| l.split(',').next().unwrap().parse().unwrap())
        .collect();
    assert_eq!(eval_steps[0], 0);
    assert!(
        eval_steps.iter().any(|&x| x < at_kill) && eval_steps.iter().any(|&x| x >= budget),
        "{eval_steps:?}"
    );
    assert_eq!(
        csv.lines().filter(|l| l.starts_with("env_steps")).count(),
        1,
        "one header"
    );
    // The best policy file is the best of the whole eval.csv, kept through the kill.
    let best_eval = csv
        .lines()
        .skip(1)
        .map(|l| l.split(',').nth(4).unwrap().parse::<f64>().unwrap())
        .fold(f64::MIN, f64::max);
    let best = prc_tests::evaluate_json(&run_dir.join("policy-best.safetensors"), &[]);
    assert_eq!(best["return_mean"].as_f64(), Some(best_eval), "{csv}");
    // A finished run is not resumed again.
    let out = prc_tests::run(
        "prc-learner",
        &["train", "--resume", run_dir.to_str().unwrap()],
    );
    assert_eq!(out.status.code(), Some(2));
    assert!(prc_tests::stderr(&out).contains("already finished"));
}

/// Socket inodes a process holds open.
fn socket_inodes(pid: u32) -> Vec<String> {
    std::fs::read_dir(format!("/proc/{pid}/fd"))
        .map(|d| {
            d.filter_map(|e| std::fs::read_link(e.ok()?.path()).ok())
                .filter_map(|l| {
                    let l = l.to_string_lossy().into_owned();
                    Some(l.strip_prefix("socket:[")?.strip_suffix(']')?.to_string())
                })
                .collect()
        })
        .unwrap_or_default()
}

/// Inodes of TCP sockets in LISTEN and of bound UDP sockets on this host.
fn network_listeners() -> Vec<String> {
    let mut out = vec![];
    for (file, state) in [("tcp", "0A"), ("tcp6", "0A"), ("udp", "07"), ("udp6", "07")] {
        let text = std::fs::read_to_string(format!("/proc/net/{file}")).unwrap_or_default();
        for line in text.lines().skip(1) {
            let f: Vec<&str> = line.split_whitespace().collect();
            if f.len() > 9 && f[3] == state {
                out.push(f[9].to_string());
            }
        }
    }
    out
}

#[test]
fn run_files_are_private_and_no_network_port_is_opened() {
    use std::os::unix::fs::PermissionsExt;
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    // Even under a permissive umask, nothing the run writes is writable by group or others.
    let mut learner = Command::new("sh")
        .arg("-c")
        .arg("umask 000; exec \"$0\" \"$@\"")
        .arg(bin("prc-learner"))
        .args([
            "train",
            "--env",
            "hopper-v5",
            "--algo",
            "sac",
            "--env-steps",
            "4000",
            "--warmup",
            "1000",
            "--eval-every",
            "2000",
            "--eval-episodes",
            "1",
            "--run-dir",
        ])
        .arg(&run_dir)
        .env("RUST_LOG", "info")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    wait_for("training to start", Duration::from_secs(60), || {
        env_steps_logged(&run_dir) > 0
    });
    let mut pids = vec![learner.id()];
    pids.extend(children(learner.id()));
    assert!(pids.len() >= 2, "learner and its actor");
    // Every shared-memory file of this user's iceoryx2 prefix is owner-only (the node counter, which
    // iceoryx2 makes world-writable, included).
    let prefix = prc_common::wire::iceoryx2_prefix();
    let shm: Vec<_> = std::fs::read_dir("/dev/shm")
        .unwrap()
        .map(|e| e.unwrap())
        .filter(|e| e.file_name().to_string_lossy().starts_with(&prefix))
        .collect();
    assert!(
        shm.iter()
            .any(|e| e.file_name().to_string_lossy().ends_with(".data")),
        "the run's data segments live under /dev/shm/{prefix}*"
    );
    for e in &shm {
        let mode = e.metadata().unwrap().permissions().mode();
        assert_eq!(
            mode & 0o077,
            0,
            "{:?} has mode {:o}",
            e.path(),
            mode & 0o777
        );
    }
    let listeners = network_listeners();
    for pid in &pids {
        for inode in socket_inodes(*pid) {
            assert!(
                !listeners.contains(&inode),
                "pid {pid} listens on the network (socket {inode})"
            );
        }
    }
    assert!(learner.wait().unwrap().success());
    let mut checked = 0;
    let mut stack = vec![run_dir.clone()];
    while let Some(p) = stack.pop() {
        let mode = std::fs::metadata(&p).unwrap().permissions().mode();
        assert_eq!(
            mode & 0o022,
            0,
            "{} has mode {:o}",
            p.display(),
            mode & 0o777
        );
        checked += 1;
        if p.is_dir() {
            stack.extend(std::fs::read_dir(&p).unwrap().map(|e| e.unwrap().path()));
        }
    }
    assert!(checked > 5, "walked the run directory ({checked} entries)");
}

#[test]
fn an_unwritable_run_directory_is_refused_before_anything_starts() {
    // /proc refuses new entries even to root (tests often run as root, so chmod would prove nothing).
    let out = prc_tests::run(
        "prc-learner",
        &[
            "train",
            "--env",
            "hopper-v5",
            "--run-dir",
            "/proc/prc-run-dir",
        ],
    );
    assert_eq!(out.status.code(), Some(2));
    let err = prc_tests::stderr(&out);
    assert!(
        err.contains("--run-dir /proc/prc-run-dir") && err.contains("cannot create"),
        "{err}"
    );
}

#[test]
fn two_runs_at_once_never_see_each_others_samples() {
    // Different envs give different row layouts: a sample of the other run would be reported (and
    // dropped) as "a message from an unknown actor or layout".
    let dir = tempfile::tempdir().unwrap();
    let runs: Vec<_> = ["hopper-v5", "walker2d-v5"]
        .iter()
        .map(|env| {
            let run_dir = dir.path().join(env);
            let child = Command::new(bin("prc-learner"))
                .args([
                    "train",
                    "--env",
                    env,
                    "--algo",
                    "sac",
                    "--env-steps",
                    "4000",
                    "--warmup",
                    "1000",
                    "--eval-every",
                    "100000",
                    "--eval-episodes",
                    "1",
                    "--run-dir",
                ])
                .arg(&run_dir)
                .env("RUST_LOG", "info")
                .stdout(Stdio::null())
                .stderr(Stdio::piped())
                .spawn()
                .unwrap();
            (run_dir, child)
        })
        .collect();
    for (run_dir, child) in runs {
        let out = child.wait_with_output().unwrap();
        let log = String::from_utf8_lossy(&out.stderr);
        assert!(out.status.success(), "{log}");
        assert!(
            !log.contains("unknown actor or layout"),
            "{}: {log}",
            run_dir.display()
        );
        let s = prc_tests::read_json(run_dir.join("summary.json"));
        assert_eq!(s["transitions_lost"], 0);
        assert!(s["env_steps"].as_u64().unwrap() >= 4000);
    }
}

#[test]
fn a_full_disk_is_an_error_naming_the_file_with_nothing_half_written() {
    // A 256 KiB tmpfs in a private mount namespace: room for the config and logs, not for a checkpoint.
    let dir = tempfile::tempdir().unwrap();
    let mnt = dir.path().join("small");
    std::fs::create_dir(&mnt).unwrap();
    let run_dir = mnt.join("run");
    let script = format!(
        "mount -t tmpfs -o size=256k tmpfs '{m}' && \"$0\" \"$@\"; code=$?; ls -aR '{m}' > '{m}.listing'; exit $code",
        m = mnt.display()
    );
    let probe = Command::new("unshare")
        .args(["-rm", "sh", "-c", "mount -t tmpfs tmpfs /mnt"])
        .status();
    if !probe.map(|s| s.success()).unwrap_or(false) {
        panic!("this test needs `unshare -rm` with tmpfs mounts (user namespaces); none here");
    }
    let out = Command::new("unshare")
        .args(["-rm", "sh", "-c", &script])
        .arg(bin("prc-learner"))
        .args([
            "train",
            "--env",
            "hopper-v5",
            "--algo",
            "sac",
            "--env-steps",
            "3000",
            "--warmup",
            "1000",
            "--checkpoint-every",
            "1000",
            "--eval-every",
            "100000",
            "--eval-episodes",
            "1",
            "--run-dir",
        ])
        .arg(&run_dir)
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains("learner.safetensors") && err.contains("No space left"),
        "{err}"
    );
    let listing = std::fs::read_to_string(format!("{}.listing", mnt.display())).unwrap();
    assert!(listing.contains("config.toml"), "{listing}");
    assert!(
        !listing.contains("summary.json"),
        "no summary of a failed run: {listing}"
    );
    assert!(
        !listing.contains(".tmp-"),
        "no temporary file left: {listing}"
    );
    assert!(
        !listing.contains("learner.safetensors"),
        "no partial checkpoint: {listing}"
    );
}

#[test]
fn an_actor_that_keeps_failing_ends_the_run_with_an_error_naming_its_log() {
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    let t = Instant::now();
    let out = Command::new(bin("prc-learner"))
        .args([
            "train",
            "--env",
            "hopper-v5",
            "--algo",
            "sac",
            "--env-steps",
            "5000",
            "--warmup",
            "1000",
            "--run-dir",
        ])
        .arg(&run_dir)
        .env("PRC_ACTOR_BIN", "/bin/false")
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains("failed 5 times in a row") && err.contains("logs/actor-0.log"),
        "{err}"
    );
    // Backoff 0.5 + 1 + 2 + 4 s between the five tries: it gives up, neither at once nor never.
    assert!(t.elapsed() >= Duration::from_secs(7), "{:?}", t.elapsed());
    assert!(t.elapsed() < Duration::from_secs(60));
    // The summary says the run failed and why; it does not pass for a finished run.
    let s = prc_tests::read_json(run_dir.join("summary.json"));
    assert_eq!(s["stopped_early"], true);
    assert!(
        s["failure"].as_str().unwrap().contains("failed 5 times"),
        "{s}"
    );
}

#[test]
fn a_lockstep_run_killed_and_resumed_writes_the_bytes_of_the_uninterrupted_one() {
    let dir = tempfile::tempdir().unwrap();
    let sac = |actors: &'static str, envs: &'static str| -> Vec<&'static str> {
        vec![
            "--algo",
            "sac",
            "--actors",
            actors,
            "--envs-per-actor",
            envs,
            "--env-steps",
            "6000",
            "--warmup",
            "1000",
            "--eval-every",
            "1000",
            "--checkpoint-every",
            "2000",
            // At the checkpoint (1000 updates) the actors' newest weights are 6 updates old.
            "--weights-every",
            "7",
            "--learner-threads",
            "1",
        ]
    };
    // PPO checkpoints between rounds (2 actors × 2 copies × 64 steps: 256 rows).
    let ppo = vec![
        "--algo",
        "ppo",
        "--actors",
        "2",
        "--envs-per-actor",
        "2",
        "--ppo-steps",
        "64",
        "--env-steps",
        "51200",
        "--eval-every",
        "10240",
        "--checkpoint-every",
        "2048",
    ];
    for (name, actors, flags) in [
        ("sac-1x1", 1, sac("1", "1")),
        ("sac-2x2", 2, sac("2", "2")),
        ("ppo-2x2", 2, ppo),
    ] {
        let at = if name.starts_with("ppo") { 2048 } else { 2000 };
        let start = |run_dir: &Path| {
            Command::new(bin("prc-learner"))
                .args([
                    "train",
                    "--env",
                    "hopper-v5",
                    "--eval-episodes",
                    "2",
                    "--run-dir",
                ])
                .arg(run_dir)
                .args(&flags)
                .args(["--seed", "4"])
                .env("RUST_LOG", "info")
                .stdout(Stdio::null())
                .stderr(Stdio::null())
                .spawn()
                .unwrap()
        };
        let whole = dir.path().join(format!("{name}-whole"));
        assert!(start(&whole).wait().unwrap().success());

        // The same run, killed with SIGKILL after its first checkpoint, then resumed.
        let killed = dir.path().join(format!("{name}-killed"));
        let mut learner = start(&killed);
        wait_for("the first checkpoint", Duration::from_secs(300), || {
            checkpoint_steps(&killed) >= at
        });
        let actors_of = children(learner.id());
        kill(learner.id(), "-KILL");
        let _ = learner.wait();
        wait_for(
            "the orphaned actors to exit",
            Duration::from_secs(10),
            || actors_of.iter().all(|&p| !alive(p)),
        );
        assert!(
            !killed.join("summary.json").exists(),
            "{name}: killed too late"
        );
        let out = prc_tests::run_logged(
            "prc-learner",
            &["train", "--resume", killed.to_str().unwrap()],
            "info",
        );
        let log = prc_tests::stderr(&out);
        assert!(out.status.success(), "{log}");
        let compared = prc_tests::assert_same_outputs(&whole, &killed);
        assert!(compared >= 5, "{name}: {compared} files");
        assert!(!log.contains("start their envs afresh"), "{name}: {log}");
        for id in 0..actors {
            let actor_log =
                std::fs::read_to_string(killed.join(format!("logs/actor-{id}.log"))).unwrap();
            assert!(
                actor_log.contains("replayed to the checkpoint"),
                "{name}, actor {id}: {actor_log}"
            );
        }
    }
}
