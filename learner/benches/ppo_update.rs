//! PPO's update phase (GAE, then 10 epochs of 64-row minibatches over a 2048-row round, 2 × 64 tanh
//! networks, one thread) of the native learner against the libtorch implementation it replaced, in the
//! same run, on the same round. Ends with one JSON line.
//!
//! Run: `cargo bench -p prc-learner --features reference --bench ppo_update`.

mod common;

use prc_common::wire::RowLayout;
use prc_learner::algo::ppo::{Ppo, PpoConfig, Rollout};
use prc_learner::algo::reference::ppo::PpoReference;
use prc_learner::nn::InitRng;
use rand::{Rng, SeedableRng};
use serde_json::json;

fn main() {
    tch::set_num_threads(1);
    tch::manual_seed(0);
    let (obs, act) = (11usize, 3usize);
    let layout = RowLayout::new(obs, act);
    let mut rollout = Rollout::new(layout, 1, 1, 2048);
    let mut rng = prc_common::rng::ChaCha12Rng::seed_from_u64(0);
    let mut rows = vec![0f32; 2048 * layout.stride()];
    for row in rows.chunks_exact_mut(layout.stride()) {
        for v in row.iter_mut() {
            *v = rng.random_range(-1.0..1.0);
        }
        row[layout.terminated()] = (rng.random::<f32>() < 0.01) as u8 as f32;
        row[layout.truncated()] = 0.0;
        row[layout.log_prob()] = rng.random_range(-4.0..-2.0);
    }
    rollout.insert(0, &rows, 2048);
    let cfg = PpoConfig::default();
    let mut reference = PpoReference::new(cfg.clone(), obs, act);
    let reference_rate = common::rate(1, 5, || {
        reference.update(&rollout);
    });
    let mut ppo = Ppo::new(cfg, obs, act, &mut InitRng::new(0));
    let native_rate = common::rate(3, 30, || {
        ppo.update(&rollout, &mut rng);
    });
    let peak = common::fp32_peak();
    let cpu = peak.cpu;
    println!(
        "PPO update phase, 2048 rows × 10 epochs, minibatch 64, 2 × 64 tanh networks, 1 thread, on {cpu}:"
    );
    println!(
        "  libtorch reference (before)  {:>8.1} ms per round",
        1e3 / reference_rate
    );
    println!(
        "  native learner               {:>8.1} ms per round",
        1e3 / native_rate
    );
    println!(
        "  speed-up                     {:>8.2}×",
        native_rate / reference_rate
    );
    common::json_line(&[
        ("bench", json!("ppo_update")),
        ("ms_per_round", json!(1e3 / native_rate)),
        ("reference_ms_per_round", json!(1e3 / reference_rate)),
        ("speedup", json!(native_rate / reference_rate)),
        ("cpu", json!(cpu)),
        ("isa", json!(peak.isa)),
    ]);
}
