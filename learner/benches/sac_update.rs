//! The SAC learner's speed inside the system against the same update in a plain in-process loop, measured
//! in the same run: (1) `Sac::update` on a full replay buffer, no actors, one thread; (2) a real
//! `prc-learner train` (1 actor process, replay ratio 1) whose steady-state updates/s come from its
//! metrics.jsonl. Also prints the update's FLOP rate against one core's FP32 peak.
//!
//! Run: `cargo bench -p prc-learner --bench sac_update` (builds the release binaries first).

mod common;

use std::process::Command;

use prc_common::wire::RowLayout;
use prc_learner::replay::ReplayBuffer;
use prc_learner::sac::{Sac, SacConfig};

fn main() {
    tch::set_num_threads(1);
    tch::manual_seed(0);
    let (obs, act, batch) = (11usize, 3usize, 256usize);
    let layout = RowLayout::new(obs, act);
    let mut replay = ReplayBuffer::new(layout, 100_000);
    let rows: Vec<f32> = (0..100_000 * layout.stride())
        .map(|i| ((i * 7919) % 1000) as f32 / 1000.0 - 0.5)
        .collect();
    replay.insert(&rows, 100_000);
    let mut sac = Sac::new(SacConfig::default(), obs, act, 1.0);
    let plain = common::rate(200, 3000, || {
        sac.update(&replay.sample(batch));
    });

    // FLOPs: target (actor fwd + 2 target critics fwd on s'), critic fwd+bwd ×2, actor fwd+bwd through
    // both critics (backward ≈ 2 × forward).
    let actor = common::macs(&[obs, 64, 64, 64, 2 * act]);
    let critic = common::macs(&[obs + act, 64, 64, 64, 1]);
    let per_sample = actor + 2.0 * critic + 2.0 * critic * 3.0 + actor * 3.0 + 2.0 * critic * 3.0;
    let flops = 2.0 * per_sample * batch as f64;

    let root = common::build_release_bins();
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    let out = Command::new(root.join("target/release/prc-learner"))
        .args([
            "train",
            "--env",
            "hopper-v5",
            "--algo",
            "sac",
            "--actors",
            "1",
            "--env-steps",
            "14000",
            "--warmup",
            "2000",
        ])
        .args([
            "--eval-every",
            "100000000",
            "--eval-episodes",
            "1",
            "--run-dir",
        ])
        .arg(&run_dir)
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let metrics = std::fs::read_to_string(run_dir.join("metrics.jsonl")).unwrap();
    let mut rates: Vec<f64> = metrics
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|v| v["updates"].as_u64().unwrap_or(0) > 1000)
        .filter_map(|v| v["updates_per_second"].as_f64())
        .collect();
    rates.sort_by(f64::total_cmp);
    let system = rates[rates.len() / 2];
    println!("SAC update, batch {batch}, 3 × 64 actor and twin critics, 1 thread:");
    println!(
        "  plain in-process loop      {plain:>8.0} updates/s  ({:.2} ms/update)",
        1e3 / plain
    );
    println!(
        "  inside prc-learner train   {system:>8.0} updates/s  (median of {} log intervals, 1 actor)",
        rates.len()
    );
    println!("  ratio                      {:>8.3}", system / plain);
    println!(
        "  FLOP rate (plain loop)     {:>8.1} GFLOP/s ≈ {:.1} % of one core's FP32 peak (166 GFLOP/s); {:.1} MFLOP per update",
        flops * plain / 1e9,
        100.0 * flops * plain / 166e9,
        flops / 1e6
    );
}
