//! The offline baselines' speed inside the system against the same updates in a plain in-process loop,
//! measured in the same run: (1) `Iql::update` and `Ipl::update` on hopper-sized data, one thread, no
//! I/O; (2) a real `prc-learner offline` run (oracle IQL on a generated dataset, one thread) whose
//! training-loop rate its summary reports (evaluations included). Also prints IQL's FLOP rate against one
//! core's FP32 peak.
//!
//! Run: `cargo bench -p prc-learner --bench offline_update` (builds the release binary first).

mod common;

use std::process::Command;

use prc_learner::ipl::{Clips, Ipl, IplConfig};
use prc_learner::iql::{Iql, IqlConfig, Transitions};
use rand::SeedableRng;
use tch::{Device, Kind, Tensor};

fn main() {
    tch::set_num_threads(1);
    tch::manual_seed(0);
    let (obs, act, n) = (11usize, 3usize, 50_000usize);
    let data = Transitions {
        obs: Tensor::randn([n as i64, obs as i64], (Kind::Float, Device::Cpu)),
        actions: Tensor::rand([n as i64, act as i64], (Kind::Float, Device::Cpu)) * 2.0 - 1.0,
        rewards: Tensor::randn([n as i64], (Kind::Float, Device::Cpu)),
        next_obs: Tensor::randn([n as i64, obs as i64], (Kind::Float, Device::Cpu)),
        masks: Tensor::ones([n as i64], (Kind::Float, Device::Cpu)),
        len: n,
    };
    let cfg = IqlConfig::default();
    let batch = cfg.batch_size;
    let mut iql = Iql::new(cfg, obs, act);
    let plain_iql = common::rate(100, 1000, || {
        iql.update(&data.sample(batch));
    });

    // IPL on clips of a synthetic dataset (every 20-step window a clip).
    let mut d = prc_common::data::D4rlDataset::default();
    d.len = 20_000;
    d.obs_dim = obs;
    d.act_dim = act;
    d.observations = (0..d.len * obs)
        .map(|i| ((i * 7919) % 1000) as f64 / 500.0 - 1.0)
        .collect();
    d.actions = (0..d.len * act)
        .map(|i| ((i * 104_729) % 1000) as f64 / 500.0 - 1.0)
        .collect();
    let pairs: Vec<(u32, u32)> = (0..d.len as u32 / 40)
        .map(|i| (40 * i, 40 * i + 20))
        .collect();
    let labels: Vec<u8> = (0..pairs.len()).map(|i| (i % 2) as u8).collect();
    let clips = Clips::from_starts(&d, &pairs, &labels, 20);
    let mut ipl = Ipl::new(IplConfig::default(), obs, act);
    let mut rng = rand::rngs::StdRng::seed_from_u64(0);
    let plain_ipl = common::rate(100, 1000, || {
        ipl.update(&clips, &data, &mut rng);
    });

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
        "--threads",
        "1",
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
    println!(
        "Offline updates, batch {batch} (+ 8 pairs × 11 steps for IPL), 2 × 256 networks, 1 thread:"
    );
    println!(
        "  IQL plain in-process loop     {plain_iql:>8.0} steps/s  ({:.2} ms/step)",
        1e3 / plain_iql
    );
    println!(
        "  IQL inside prc-learner offline {system:>7.0} steps/s  (oracle-iql, 3000 steps, 2 evaluations)"
    );
    println!(
        "  ratio                         {:>8.3}",
        system / plain_iql
    );
    println!(
        "  IPL plain in-process loop     {plain_ipl:>8.0} steps/s  ({:.2} ms/step)",
        1e3 / plain_ipl
    );
    println!(
        "  IQL FLOP rate (plain loop)    {:>8.1} GFLOP/s ≈ {:.1} % of one core's FP32 peak (166 GFLOP/s); {:.1} MFLOP per step",
        flops * plain_iql / 1e9,
        100.0 * flops * plain_iql / 166e9,
        flops / 1e6
    );
}
