//! Env throughput against a bare `mj_step` loop on the same model, measured in the same run.
//!
//! The bare loop replays exactly the physics the env did: the same actions, and at each episode start the
//! same initial state (recorded in an untimed pass), so both loops visit the same states and differ only
//! by what the env adds (action checks, observation, reward, termination, reset noise, bookkeeping).
//!
//! Run: `cargo bench -p prc-common --bench env_step` (add `-- --steps N` to change the budget).

use std::hint::black_box;
use std::sync::Arc;
use std::time::Instant;

use mujoco_rs::mujoco_c::{mj_forward, mj_resetData, mj_step};
use mujoco_rs::prelude::{MjData, MjModel};
use prc_common::env::{EnvId, VecEnv, load_model};

/// For each copy: the initial (qpos, qvel) and length of every episode it ran.
type Schedule = Vec<Vec<(Vec<f64>, Vec<f64>, usize)>>;

fn action_table(act_dim: usize) -> Vec<f64> {
    // A fixed pseudo-random table in [-1, 1] (splitmix64), cycled through by both loops.
    let mut s: u64 = 0x1234_5678;
    (0..4096 * act_dim)
        .map(|_| {
            s = s.wrapping_add(0x9e37_79b9_7f4a_7c15);
            let mut z = s;
            z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
            (z ^ (z >> 31)) as f64 / u64::MAX as f64 * 2.0 - 1.0
        })
        .collect()
}

fn vector_steps(steps: usize, copies: usize) -> usize {
    steps.div_ceil(copies)
}

/// Untimed pass: the episode schedule of every copy.
fn record_schedule(id: EnvId, copies: usize, steps: usize, actions: &[f64]) -> Schedule {
    let nu = id.act_dim();
    let mut venv = VecEnv::new(id, copies, 0).unwrap();
    let state = |v: &VecEnv, i: usize| (v.env(i).qpos().to_vec(), v.env(i).qvel().to_vec());
    let mut schedule: Schedule = (0..copies)
        .map(|i| vec![(state(&venv, i).0, state(&venv, i).1, 0)])
        .collect();
    let mut row = 0;
    for _ in 0..vector_steps(steps, copies) {
        let a = &actions[row * copies * nu % actions.len()..][..copies * nu];
        row = (row + 1) % (4096 / copies);
        venv.step(a).unwrap();
        for (i, s) in schedule.iter_mut().enumerate() {
            s.last_mut().unwrap().2 += 1;
            if venv.outcomes()[i].done() {
                let (q, v) = state(&venv, i);
                s.push((q, v, 0));
            }
        }
    }
    schedule
}

fn time_env(id: EnvId, copies: usize, steps: usize, actions: &[f64]) -> f64 {
    let nu = id.act_dim();
    let mut venv = VecEnv::new(id, copies, 0).unwrap();
    let mut row = 0;
    let start = Instant::now();
    for _ in 0..vector_steps(steps, copies) {
        let a = &actions[row * copies * nu % actions.len()..][..copies * nu];
        row = (row + 1) % (4096 / copies);
        venv.step(a).unwrap();
        black_box(venv.observations());
    }
    start.elapsed().as_secs_f64()
}

fn time_bare(
    id: EnvId,
    model: &Arc<MjModel>,
    schedule: &Schedule,
    steps: usize,
    actions: &[f64],
) -> f64 {
    let copies = schedule.len();
    let nu = id.act_dim();
    let frame_skip = id.spec().frame_skip;
    let mut datas: Vec<MjData<Arc<MjModel>>> =
        (0..copies).map(|_| MjData::new(model.clone())).collect();
    let mut episode = vec![0usize; copies];
    let mut remaining = vec![0usize; copies];
    let m = model.ffi() as *const _;
    let mut row = 0;
    let start = Instant::now();
    for _ in 0..vector_steps(steps, copies) {
        let a = &actions[row * copies * nu % actions.len()..][..copies * nu];
        row = (row + 1) % (4096 / copies);
        for (i, data) in datas.iter_mut().enumerate() {
            if remaining[i] == 0 {
                let (q, v, len) = &schedule[i][episode[i]];
                episode[i] += 1;
                remaining[i] = *len;
                // SAFETY: model and data belong together.
                unsafe { mj_resetData(m, data.ffi_mut()) };
                data.qpos_mut().copy_from_slice(q);
                data.qvel_mut().copy_from_slice(v);
                unsafe { mj_forward(m, data.ffi_mut()) };
            }
            data.ctrl_mut().copy_from_slice(&a[i * nu..(i + 1) * nu]);
            for _ in 0..frame_skip {
                unsafe { mj_step(m, data.ffi_mut()) };
            }
            remaining[i] -= 1;
        }
        black_box(&datas);
    }
    start.elapsed().as_secs_f64()
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let steps: usize = args
        .iter()
        .position(|a| a == "--steps")
        .and_then(|i| args.get(i + 1))
        .map(|s| s.parse().expect("--steps takes a number"))
        .unwrap_or(50_000);
    let repeats = 3;
    println!(
        "env steps/s, one core, {steps} steps per measurement, best of {repeats} (interleaved)"
    );
    println!(
        "{:16} {:>7} {:>14} {:>14} {:>7}",
        "env", "copies", "bare mj_step/s", "env steps/s", "ratio"
    );
    let mut figures = vec![];
    for name in ["hopper-v5", "walker2d-v5", "halfcheetah-v5"] {
        let id: EnvId = name.parse().unwrap();
        let model = Arc::new(load_model(id).unwrap());
        let actions = action_table(id.act_dim());
        for copies in [1, 8] {
            let schedule = record_schedule(id, copies, steps, &actions);
            let (mut best_env, mut best_bare) = (f64::INFINITY, f64::INFINITY);
            for _ in 0..repeats {
                best_bare = best_bare.min(time_bare(id, &model, &schedule, steps, &actions));
                best_env = best_env.min(time_env(id, copies, steps, &actions));
            }
            let done = (vector_steps(steps, copies) * copies) as f64;
            println!(
                "{:16} {:>7} {:>14.0} {:>14.0} {:>7.3}",
                name,
                copies,
                done / best_bare,
                done / best_env,
                best_bare / best_env
            );
            figures.push(serde_json::json!({
                "env": name,
                "copies": copies,
                "bare_steps_per_second": done / best_bare,
                "env_steps_per_second": done / best_env,
                "ratio": best_bare / best_env,
            }));
        }
    }
    // The one JSON line runs and machines are compared by.
    println!(
        "{}",
        serde_json::json!({
            "bench": "env_step",
            "envs": figures,
            "cpu": prc_common::machine::cpu_model(),
        })
    );
}
