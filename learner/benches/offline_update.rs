//! The offline baselines' speed, measured in the same run: (1) the libtorch IQL and IPL steps the native
//! ones replaced (`iql_tch`, `ipl_tch`) and (2) the native steps, each in a plain loop on hopper-sized
//! data, one thread, in alternating blocks (the median block of each); (3) a real `prc-learner offline` run (oracle IQL on a generated dataset, one thread)
//! whose training-loop rate its summary reports (evaluations included). Prints IQL's FLOP rate against
//! this core's FP32 peak and ends with one JSON line.
//!
//! Run: `cargo bench -p prc-learner --features reference --bench offline_update` (builds the release binary first).

mod common;

use std::process::Command;

use prc_learner::algo::ipl::{Clips, Ipl, IplConfig};
use prc_learner::algo::iql::{Iql, IqlConfig, Transitions};
use prc_learner::nn::InitRng;
use rand::SeedableRng;
use serde_json::json;

fn main() {
    tch::set_num_threads(1);
    tch::manual_seed(0);
    let (obs, act, n) = (11usize, 3usize, 50_000usize);
    let mut rng = prc_common::rng::ChaCha12Rng::seed_from_u64(0);
    use rand::Rng;
    let mut uniform =
        |len: usize| -> Vec<f32> { (0..len).map(|_| rng.random_range(-1.0..1.0)).collect() };
    let data = Transitions {
        obs_dim: obs,
        act_dim: act,
        len: n,
        obs: uniform(n * obs),
        actions: uniform(n * act),
        rewards: uniform(n),
        next_obs: uniform(n * obs),
        masks: vec![1.0; n],
    };
    let tch_data = prc_learner::algo::reference::iql::Transitions::from_native(&data);
    let cfg = IqlConfig::default();
    let batch = cfg.batch_size;
    let mut reference_iql = prc_learner::algo::reference::iql::Iql::new(cfg.clone(), obs, act);
    let mut iql = Iql::new(cfg, obs, act, &mut InitRng::new(0));
    let mut rng = prc_common::rng::ChaCha12Rng::seed_from_u64(1);
    let rates = common::interleaved_rates(
        5,
        60,
        &mut [
            &mut || {
                reference_iql.update(&tch_data.sample(batch));
            },
            &mut || {
                iql.step(&data, &mut rng);
            },
        ],
    );
    let (reference_iql_rate, plain_iql) = (rates[0], rates[1]);

    // IPL on clips of a synthetic dataset (every 20-step window a clip).
    let mut d = prc_common::data::D4rlDataset {
        len: 20_000,
        obs_dim: obs,
        act_dim: act,
        ..Default::default()
    };
    d.observations = (0..d.len * obs)
        .map(|i| ((i * 7919) % 1000) as f64 / 500.0 - 1.0)
        .collect();
    d.actions = (0..d.len * act)
        .map(|i| ((i * 104_729) % 1000) as f64 / 500.0 - 1.0)
        .collect();
    let pairs: Vec<(u32, u32)> = (0..d.len as u32 / 40)
        .map(|i| (40 * i, 40 * i + 20))
        .collect();
    use prc_common::data::prefs::Label;
    let labels: Vec<Label> = (0..pairs.len())
        .map(|i| [Label::Second, Label::First][i % 2])
        .collect();
    let ref_clips = prc_learner::algo::reference::ipl::Clips::from_starts(&d, &pairs, &labels, 20);
    let mut reference_ipl =
        prc_learner::algo::reference::ipl::Ipl::new(IplConfig::default(), obs, act);
    let clips = Clips::from_starts(&d, &pairs, &labels, 20);
    let mut ipl = Ipl::new(IplConfig::default(), obs, act, &mut InitRng::new(0));
    let mut rng2 = rng.clone();
    let rates = common::interleaved_rates(
        5,
        40,
        &mut [
            &mut || {
                reference_ipl.update(&ref_clips, &tch_data, &mut rng);
            },
            &mut || {
                ipl.update(&clips, &data, &mut rng2);
            },
        ],
    );
    let (reference_ipl_rate, plain_ipl) = (rates[0], rates[1]);

    // Value (3 forward passes: s twice, s'), target and online critics (2 each), actor; backward of
    // value, both critics and actor at ≈ 2 × forward.
    let (v, q, a) = (
        common::macs(&[obs, 256, 256, 1]),
        common::macs(&[obs + act, 256, 256, 1]),
        common::macs(&[obs, 256, 256, act]),
    );
    let flops = 2.0 * (5.0 * v + 8.0 * q + 3.0 * a) * batch as f64;

    let root = common::build_release_bins();
    let bin = root.join("target/release/prc-learner");
    let dir = tempfile::tempdir().unwrap();
    let dataset = dir.path().join("d.hdf5");
    let run = |args: &[&str]| {
        let out = Command::new(&bin)
            .args(args)
            .env("RUST_LOG", "warn")
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
    };
    run(&[
        "dataset",
        "rollout",
        "--env",
        "hopper-v5",
        "--steps",
        "50000",
        "--out",
        dataset.to_str().unwrap(),
    ]);
    let run_dir = dir.path().join("run");
    run(&[
        "offline",
        "--method",
        "oracle-iql",
        "--dataset",
        dataset.to_str().unwrap(),
        "--run-dir",
        run_dir.to_str().unwrap(),
        "--steps",
        "3000",
        "--eval-every",
        "3000",
        "--eval-episodes",
        "1",
    ]);
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run_dir.join("summary.json")).unwrap())
            .unwrap();
    let system = summary["steps_per_second"].as_f64().unwrap();
    let peak = common::fp32_peak();
    let gflops = flops * plain_iql / 1e9;
    println!(
        "Offline updates, batch {batch} (+ 8 pairs × 11 steps for IPL), 2 × 256 networks, 1 thread, on {}:",
        peak.cpu
    );
    println!(
        "  IQL libtorch reference (before) {reference_iql_rate:>7.0} steps/s  ({:.2} ms/step)",
        1e3 / reference_iql_rate
    );
    println!(
        "  IQL native, plain loop          {plain_iql:>7.0} steps/s  ({:.2} ms/step), {:.2}× the reference",
        1e3 / plain_iql,
        plain_iql / reference_iql_rate
    );
    println!(
        "  IQL inside prc-learner offline  {system:>7.0} steps/s  (oracle-iql, 3000 steps, 2 evaluations), {:.3}× the plain loop",
        system / plain_iql
    );
    println!(
        "  IPL libtorch reference (before) {reference_ipl_rate:>7.0} steps/s  ({:.2} ms/step)",
        1e3 / reference_ipl_rate
    );
    println!(
        "  IPL native, plain loop          {plain_ipl:>7.0} steps/s  ({:.2} ms/step), {:.2}× the reference",
        1e3 / plain_ipl,
        plain_ipl / reference_ipl_rate
    );
    println!(
        "  IQL FLOP rate (native)          {gflops:>7.1} GFLOP/s = {:.1} % of peak; {:.1} MFLOP per step",
        100.0 * gflops / peak.gflops,
        flops / 1e6
    );
    println!("  peak: {}", peak.how);
    common::json_line(&[
        ("bench", json!("offline_update")),
        ("iql_ms_per_step", json!(1e3 / plain_iql)),
        ("iql_reference_ms_per_step", json!(1e3 / reference_iql_rate)),
        ("iql_speedup", json!(plain_iql / reference_iql_rate)),
        ("ipl_ms_per_step", json!(1e3 / plain_ipl)),
        ("ipl_reference_ms_per_step", json!(1e3 / reference_ipl_rate)),
        ("ipl_speedup", json!(plain_ipl / reference_ipl_rate)),
        ("system_iql_steps_per_s", json!(system)),
        ("gflops", json!(gflops)),
        ("peak_gflops", json!(peak.gflops)),
        ("cpu", json!(peak.cpu)),
        ("isa", json!(peak.isa)),
    ]);
}
