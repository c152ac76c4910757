//! `prc-actor bench`: the actor pipeline (observation conversion, batched native policy inference and
//! sampling, env step, rows written into loaned iceoryx2 samples, publish to a subscriber that drains on
//! the other core) against the bare vectorised env loop on the same core, measured in the same run.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use prc_common::action_map::ActionMap;
use prc_common::env::{EnvId, VecEnv};
use prc_common::nets::{Hidden, MlpSpec, Output};
use prc_common::policy::{Policy, PolicyKind};
use prc_common::rng::ChaCha12Rng;
use prc_common::wire::{BatchHeader, RowLayout, Wire};
use rand::SeedableRng;

use crate::run::{Outbox, Stepper};

fn bare(env: EnvId, b: usize, vector_steps: usize) -> Result<f64> {
    let mut venv = VecEnv::new(env, b, 0)?;
    let a = env.act_dim();
    let table: Vec<f64> = (0..4096 * a)
        .map(|i| ((i * 7919) % 2001) as f64 / 1000.0 - 1.0)
        .collect();
    let start = Instant::now();
    for t in 0..vector_steps {
        let off = (t * b * a) % (table.len() - b * a);
        venv.step(&table[off..off + b * a])?;
    }
    Ok((vector_steps * b) as f64 / start.elapsed().as_secs_f64())
}

/// The consumer: another thread (another core) with its own node, draining and counting rows.
struct Drain {
    ready: Arc<AtomicBool>,
    rows_seen: Arc<AtomicU64>,
    done: Arc<AtomicBool>,
    thread: std::thread::JoinHandle<Result<()>>,
}

impl Drain {
    fn spawn(run_id: &str) -> Drain {
        let ready = Arc::new(AtomicBool::new(false));
        let rows_seen = Arc::new(AtomicU64::new(0));
        let done = Arc::new(AtomicBool::new(false));
        let (r, seen, d, run_id) = (
            ready.clone(),
            rows_seen.clone(),
            done.clone(),
            run_id.to_string(),
        );
        let thread = std::thread::spawn(move || -> Result<()> {
            let wire = Wire::new(&run_id, "bench-learner")?;
            let sub = wire.transition_subscriber()?;
            while !d.load(Ordering::Relaxed) {
                while let Some(m) = sub.receive()? {
                    if m.user_header().seq == 0 {
                        r.store(true, Ordering::Relaxed);
                    }
                    seen.fetch_add(m.user_header().rows as u64, Ordering::Relaxed);
                }
                std::hint::spin_loop();
            }
            Ok(())
        });
        Drain {
            ready,
            rows_seen,
            done,
            thread,
        }
    }

    /// Waits (up to 10 s) for `expected` rows, stops the thread; returns the rows it saw.
    fn finish(self, expected: u64) -> Result<u64> {
        let deadline = Instant::now() + Duration::from_secs(10);
        while self.rows_seen.load(Ordering::Relaxed) < expected && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(5));
        }
        self.done.store(true, Ordering::Relaxed);
        self.thread
            .join()
            .map_err(|_| anyhow::anyhow!("drain thread panicked"))??;
        Ok(self.rows_seen.load(Ordering::Relaxed))
    }
}

/// The actor's stepper with a fixed pseudo-random tanh-Gaussian policy of `hidden` layers.
fn bench_stepper(env: EnvId, b: usize, hidden: &[usize]) -> Result<Stepper> {
    let (o, a) = (env.obs_dim(), env.act_dim());
    let spec = MlpSpec::new(o, hidden, 2 * a, Hidden::Relu, Output::Linear);
    let mut policy = Policy::new(PolicyKind::TanhGaussian, &spec, a, 1.0, b);
    let flat: Vec<f32> = (0..policy.num_params())
        .map(|i| (((i * 2654435761) % 1000) as f32 / 1000.0 - 0.5) * 0.2)
        .collect();
    policy.load_flat(&flat)?;
    Ok(Stepper::new(
        VecEnv::new(env, b, 0)?,
        policy,
        ActionMap::Identity,
        None,
        ChaCha12Rng::seed_from_u64(0),
        RowLayout::new(o, a),
        1.0,
    ))
}

/// What one bench measured (best of 3), printed for a person and as one JSON line.
struct Measured<'a> {
    env: EnvId,
    envs: usize,
    hidden: &'a [usize],
    per_message: usize,
    env_steps: usize,
    best_bare: f64,
    best_pipe: f64,
    /// Rows the drain saw, of those sent.
    rows: (u64, u64),
}

impl Measured<'_> {
    fn print(&self) {
        let Measured {
            env,
            envs,
            hidden,
            per_message,
            env_steps,
            best_bare,
            best_pipe,
            rows: (seen, expected),
        } = *self;
        println!(
            "{env}, {envs} envs, policy {hidden:?}, {per_message} vector steps per message, best of 3 × {env_steps} env steps:"
        );
        println!("  bare vectorised env loop   {best_bare:>10.0} env steps/s");
        println!("  actor pipeline             {best_pipe:>10.0} env steps/s");
        println!(
            "  ratio                      {:>10.3}",
            best_pipe / best_bare
        );
        println!(
            "  rows delivered             {seen} of {expected} ({} lost)",
            expected - seen.min(expected)
        );
        // The one JSON line runs and machines are compared by.
        println!(
            "{}",
            serde_json::json!({
                "bench": "actor_pipeline",
                "env": env.to_string(),
                "envs": envs,
                "env_steps_per_second": best_pipe,
                "bare_env_steps_per_second": best_bare,
                "ratio": best_pipe / best_bare,
                "rows_lost": expected - seen.min(expected),
                "cpu": prc_common::machine::cpu_model(),
            })
        );
    }
}

pub fn run(env: EnvId, b: usize, steps: usize, per_message: usize, hidden: &[usize]) -> Result<()> {
    let stride = RowLayout::new(env.obs_dim(), env.act_dim()).stride();
    let run_id = format!("bench-{}", std::process::id());
    let vector_steps = steps.div_ceil(b);
    let drain = Drain::spawn(&run_id);
    let wire = Wire::new(&run_id, "bench-actor")?;
    let publisher = wire.transition_publisher(per_message * b * stride)?;
    let wake = wire.notifier("wake-learner")?;
    while !drain.ready.load(Ordering::Relaxed) {
        let mut hello = publisher.loan_slice_uninit(0)?;
        *hello.user_header_mut() = BatchHeader {
            stride: stride as u32,
            ..Default::default()
        };
        // SAFETY: nothing to initialise in an empty payload.
        unsafe { hello.assume_init() }.send()?;
        std::thread::sleep(Duration::from_millis(5));
    }
    let mut stepper = bench_stepper(env, b, hidden)?;
    // The real actor mirrors its row count into a memory-mapped progress file: so does the bench.
    let progress_dir = std::env::temp_dir().join(format!("prc-actor-bench-{}", std::process::id()));
    let progress = prc_common::progress::ProgressWriter::create(&progress_dir, 0, 0)
        .context("bench progress file")?;
    let mut outbox = Outbox::new(0, std::process::id(), stride).with_progress(progress);
    let pipeline = |stepper: &mut Stepper, outbox: &mut Outbox| -> Result<f64> {
        let start = Instant::now();
        for t in 0..vector_steps {
            stepper.step(false)?;
            if outbox.pending.is_none() {
                let sample = publisher
                    .loan_slice_uninit(per_message * b * stride)
                    .context("loan")?;
                outbox.pending = Some((sample, 0, per_message * b));
            }
            let (sample, rows, capacity) = outbox.pending.as_mut().expect("loaned");
            stepper.write_rows(sample.payload_mut(), *rows);
            *rows += b;
            let full = *rows == *capacity;
            outbox.record_written(((t + 1) * b) as u64);
            if full {
                outbox.send(&wake, 0, 0)?;
            }
        }
        outbox.send(&wake, 0, 0)?;
        Ok((vector_steps * b) as f64 / start.elapsed().as_secs_f64())
    };
    let (mut best_bare, mut best_pipe) = (0f64, 0f64);
    for _ in 0..3 {
        best_bare = best_bare.max(bare(env, b, vector_steps)?);
        best_pipe = best_pipe.max(pipeline(&mut stepper, &mut outbox)?);
    }
    let expected = 3 * (vector_steps * b) as u64;
    let seen = drain.finish(expected)?;
    Measured {
        env,
        envs: b,
        hidden,
        per_message,
        env_steps: vector_steps * b,
        best_bare,
        best_pipe,
        rows: (seen, expected),
    }
    .print();
    let _ = std::fs::remove_dir_all(&progress_dir);
    Ok(())
}
