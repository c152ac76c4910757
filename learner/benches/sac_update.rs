//! The SAC learner's update against the libtorch implementation it replaced, and inside the running
//! system, measured in the same run: (1) the libtorch reference (`sac_tch::SacReference::update`) and
//! (2) the native learner (`sac::Sac`), each in a plain loop on a full replay buffer, one thread;
//! (3) the native learner with a helper thread (`Sac::use_two_threads`: the second critic, the
//! actor's pass on s);
//! (4) a real `prc-learner train` (1 actor process, replay ratio 1, the default learner threads) whose
//! steady-state updates/s come from its metrics.jsonl. Prints the FLOP rate against this core's FP32
//! peak (computed from the CPU's flags and clock) and ends with one JSON line.
//!
//! Run: `cargo bench -p prc-learner --features reference --bench sac_update` (builds the release binaries first). With
//! `PRC_BENCH_NATIVE_ONLY=1` only (2) runs: the kernels' cost under each `PRC_NATIVE_ISA`, or of two
//! builds, compared by running the bench binary once per setting.

mod common;

use std::process::Command;

use prc_common::wire::RowLayout;
use prc_learner::algo::reference::sac::SacReference;
use prc_learner::algo::sac::{Sac, SacConfig};
use prc_learner::nn::InitRng;
use prc_learner::online::replay::ReplayBuffer;
use rand::SeedableRng;
use serde_json::json;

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
    if std::env::var_os("PRC_BENCH_NATIVE_ONLY").is_some() {
        let mut sac = Sac::new(SacConfig::default(), obs, act, 1.0, &mut InitRng::new(0));
        let mut rng = prc_common::rng::ChaCha12Rng::seed_from_u64(0);
        let native_rate = common::rate(200, 2000, || {
            replay.sample_into(&mut rng, sac.batch_mut());
            sac.update_drawn(&mut rng);
        });
        let isa = prc_learner::nn::gemm::Isa::detect();
        println!(
            "native SAC update, batch {batch}, 1 thread, {isa:?}: {:.3} ms/update",
            1e3 / native_rate
        );
        common::json_line(&[
            ("bench", json!("sac_update_native")),
            ("ms_per_update", json!(1e3 / native_rate)),
            ("isa", json!(format!("{isa:?}"))),
            ("cpu", json!(common::fp32_peak().cpu)),
        ]);
        return;
    }
    let mut reference = SacReference::new(SacConfig::default(), obs, act, 1.0);
    let reference_rate = common::rate(200, 2000, || {
        reference.update(&prc_learner::algo::reference::sac::sample(
            replay.stored(),
            replay.layout(),
            batch,
        ));
    });
    let mut sac = Sac::new(SacConfig::default(), obs, act, 1.0, &mut InitRng::new(0));
    let mut rng = prc_common::rng::ChaCha12Rng::seed_from_u64(0);
    let native_rate = common::rate(500, 10000, || {
        replay.sample_into(&mut rng, sac.batch_mut());
        sac.update_drawn(&mut rng);
    });
    let mut twin = Sac::new(SacConfig::default(), obs, act, 1.0, &mut InitRng::new(0));
    twin.use_two_threads();
    let two_thread_rate = common::rate(500, 10000, || {
        replay.sample_into(&mut rng, twin.batch_mut());
        twin.update_drawn(&mut rng);
    });
    let default_threads = if prc_learner::online::learner::two_learner_threads(None) {
        2
    } else {
        1
    };

    // FLOPs, counted as before (so figures compare across revisions): target (actor fwd + 2 target
    // critics fwd on s'), critic fwd+bwd ×2, actor fwd+bwd through both critics, backward ≈ 2 × forward.
    let actor = common::macs(&[obs, 64, 64, 64, 2 * act]);
    let critic = common::macs(&[obs + act, 64, 64, 64, 1]);
    let per_sample = actor + 2.0 * critic + 2.0 * critic * 3.0 + actor * 3.0 + 2.0 * critic * 3.0;
    let flops = 2.0 * per_sample * batch as f64;

    let (system, intervals) = system_updates_per_s();
    let peak = common::fp32_peak();
    let gflops = flops * native_rate / 1e9;
    println!(
        "SAC update, batch {batch}, 3 × 64 actor and twin critics, 1 thread, on {}:",
        peak.cpu
    );
    println!(
        "  libtorch reference (before)  {reference_rate:>8.0} updates/s  ({:.3} ms/update)",
        1e3 / reference_rate
    );
    println!(
        "  native learner               {native_rate:>8.0} updates/s  ({:.3} ms/update)",
        1e3 / native_rate
    );
    println!(
        "  speed-up                     {:>8.2}×",
        native_rate / reference_rate
    );
    println!(
        "  native, 2 learner threads    {two_thread_rate:>8.0} updates/s  ({:.3} ms/update, {:.2}× 1 thread)",
        1e3 / two_thread_rate,
        two_thread_rate / native_rate
    );
    println!(
        "  inside prc-learner train     {system:>8.0} updates/s  (median of {intervals} log intervals, 1 actor, {default_threads} learner threads)"
    );
    println!(
        "  FLOP rate (native)           {gflops:>8.1} GFLOP/s = {:.1} % of peak; {:.1} MFLOP per update",
        100.0 * gflops / peak.gflops,
        flops / 1e6
    );
    println!("  peak: {}", peak.how);
    common::json_line(&[
        ("bench", json!("sac_update")),
        ("ms_per_update", json!(1e3 / native_rate)),
        ("reference_ms_per_update", json!(1e3 / reference_rate)),
        ("speedup", json!(native_rate / reference_rate)),
        ("two_thread_ms_per_update", json!(1e3 / two_thread_rate)),
        ("two_thread_speedup", json!(two_thread_rate / native_rate)),
        ("system_updates_per_s", json!(system)),
        ("system_learner_threads", json!(default_threads)),
        ("gflops", json!(gflops)),
        ("reference_gflops", json!(flops * reference_rate / 1e9)),
        ("peak_gflops", json!(peak.gflops)),
        ("cpu", json!(peak.cpu)),
        ("isa", json!(peak.isa)),
    ]);
}

/// A real `prc-learner train` (1 actor, replay ratio 1, default learner threads): the median updates/s of
/// its log intervals past the warm-up, and how many intervals there were.
fn system_updates_per_s() -> (f64, usize) {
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
        ])
        .args(["--env-steps", "30000", "--warmup", "2000"])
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
        .filter(|v| v["updates"].as_u64().unwrap_or(0) > 2000)
        .filter_map(|v| v["updates_per_second"].as_f64())
        .collect();
    rates.sort_by(f64::total_cmp);
    let system = rates[rates.len() / 2];
    (system, rates.len())
}
