//! Runs the training thread and supervises the actor processes beside it (tokio): spawns N `prc-actor`
//! processes, restarts one that dies with exponential backoff (giving up after repeated fast failures),
//! turns SIGINT/SIGTERM into a graceful stop, and makes sure no actor outlives the run.

use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use tokio::process::{Child, Command};

use crate::online::config::TrainConfig;
use crate::online::run::{Shared, train};
use crate::online::summary::Summary;

/// An actor that lived shorter than this before dying counts as a fast failure.
const FAST_FAILURE: Duration = Duration::from_secs(10);
/// This many fast failures in a row of one actor end the run with an error.
const MAX_FAST_FAILURES: u32 = 5;
/// Actors get this long to exit after the learner says stop before they are killed.
const SHUTDOWN_GRACE: Duration = Duration::from_secs(5);

/// The `prc-actor` binary: `$PRC_ACTOR_BIN`, else beside this executable.
pub fn actor_binary() -> Result<PathBuf> {
    if let Some(p) = std::env::var_os("PRC_ACTOR_BIN") {
        return Ok(PathBuf::from(p));
    }
    let exe = std::env::current_exe().context("locate prc-learner")?;
    let path = exe.with_file_name("prc-actor");
    if !path.is_file() {
        bail!(
            "{}: prc-actor not found beside prc-learner (build it, or set PRC_ACTOR_BIN)",
            path.display()
        );
    }
    Ok(path)
}

struct Slot {
    id: usize,
    child: Option<Child>,
    /// The child's pid: the incarnation its messages and progress file carry.
    pid: u32,
    started: Instant,
    fast_failures: u32,
    restart_at: Option<Instant>,
}

fn spawn_actor(bin: &Path, run_dir: &Path, id: usize) -> Result<Child> {
    let logs = run_dir.join("logs");
    std::fs::create_dir_all(&logs).with_context(|| format!("{}: cannot create", logs.display()))?;
    let log_path = logs.join(format!("actor-{id}.log"));
    let log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log_path)
        .with_context(|| format!("{}: cannot open", log_path.display()))?;
    let mut cmd = Command::new(bin);
    cmd.arg("run")
        .arg("--run")
        .arg(run_dir)
        .arg("--actor-id")
        .arg(id.to_string())
        .stdin(Stdio::null())
        .stdout(log.try_clone()?)
        .stderr(log)
        .kill_on_drop(true);
    // The actor dies with this process even when it exits without dropping the child (`_exit` on a
    // second signal, a crash): the kernel sends SIGKILL when the parent goes, and a reused pid cannot
    // fool it the way the actor's own liveness check could be fooled. The signal follows the spawning
    // *thread*: that is the one blocked in `run`'s `block_on` for the whole run, so it outlives the actors.
    // SAFETY: prctl is async-signal-safe and touches only the child's own attributes.
    unsafe {
        cmd.pre_exec(|| {
            if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
    cmd.spawn()
        .with_context(|| format!("spawn {} for actor {id}", bin.display()))
}

/// A run killed before its first checkpoint has nothing to resume from: under the run's lock, its
/// partial outputs (all but `config.toml` and the kept models) are removed and it starts over from
/// step 0. Returns whether it does.
fn start_over_without_checkpoint(run_dir: &Path) -> Result<bool> {
    if run_dir.join("checkpoints/learner.safetensors").is_file() {
        return Ok(false);
    }
    tracing::warn!(
        run = %run_dir.display(),
        "no checkpoint to resume from (the run stopped before its first one): starting it over from step 0 with its config.toml"
    );
    for stale in [
        "eval.csv",
        "metrics.jsonl",
        "summary.json",
        "checkpoints",
        "plots",
        "actors",
        "logs",
    ] {
        let path = run_dir.join(stale);
        let removed = if path.is_dir() {
            std::fs::remove_dir_all(&path)
        } else if path.exists() {
            std::fs::remove_file(&path)
        } else {
            Ok(())
        };
        removed.with_context(|| format!("{}: cannot remove", path.display()))?;
    }
    Ok(true)
}

impl Slot {
    fn start(bin: &Path, run_dir: &Path, id: usize) -> Result<Slot> {
        let child = spawn_actor(bin, run_dir, id)?;
        Ok(Slot {
            id,
            pid: child.id().unwrap_or(0),
            child: Some(child),
            started: Instant::now(),
            fast_failures: 0,
            restart_at: None,
        })
    }

    /// Notices the actor's exit (its restart is scheduled with backoff, or the run fails after too
    /// many fast failures) and restarts it when due. `ending`: the run is over; nothing restarts.
    fn supervise(
        &mut self,
        bin: Option<&Path>,
        run_dir: &Path,
        shared: &Shared,
        ending: bool,
    ) -> Result<()> {
        if let Some(child) = self.child.as_mut() {
            if let Some(status) = child.try_wait()? {
                self.child = None;
                // The training thread closes the incarnation: what it wrote, less what arrived, was lost.
                let _ = shared.exit_tx.send((self.id, self.pid));
                if !ending {
                    self.exited(status, run_dir, shared);
                }
            }
        } else if let (Some(at), Some(bin)) = (self.restart_at, bin)
            && Instant::now() >= at
            && !ending
        {
            *self = Slot {
                fast_failures: self.fast_failures,
                ..Slot::start(bin, run_dir, self.id)?
            };
            shared.actor_restarts.fetch_add(1, Ordering::Relaxed);
        }
        Ok(())
    }

    fn exited(&mut self, status: std::process::ExitStatus, run_dir: &Path, shared: &Shared) {
        let lived = self.started.elapsed();
        self.fast_failures = if lived < FAST_FAILURE {
            self.fast_failures + 1
        } else {
            0
        };
        if self.fast_failures >= MAX_FAST_FAILURES {
            let msg = format!(
                "actor {} failed {MAX_FAST_FAILURES} times in a row within {} s of starting (last: {status}); see {}",
                self.id,
                FAST_FAILURE.as_secs(),
                run_dir
                    .join("logs")
                    .join(format!("actor-{}.log", self.id))
                    .display()
            );
            tracing::error!("{msg}");
            *shared.fatal.lock().expect("fatal lock") = Some(msg);
            shared.stop.store(true, Ordering::Relaxed);
            return;
        }
        let backoff = Duration::from_millis(500 * (1u64 << self.fast_failures.min(4)));
        tracing::warn!(
            actor = self.id,
            %status,
            "actor died; restarting in {:.1} s",
            backoff.as_secs_f64()
        );
        self.restart_at = Some(Instant::now() + backoff);
    }
}

/// Spawns the actors (unless they are started elsewhere) and watches them and the signals until the
/// training thread ends; then gives the actors a moment to exit and kills what is left.
async fn supervise(
    cfg: &TrainConfig,
    bin: Option<&Path>,
    run_dir: &Path,
    shared: &Shared,
    trainer: &std::thread::JoinHandle<Result<Summary>>,
) -> Result<()> {
    let mut slots: Vec<Slot> = vec![];
    // The actors start once the learner is ready (or never, when it failed to start).
    while !shared.learner_ready.load(Ordering::Acquire) && !trainer.is_finished() {
        tokio::time::sleep(Duration::from_millis(20)).await;
        if let Some(signal) = crate::run::interrupt::requested()
            && !shared.stop.swap(true, Ordering::Relaxed)
        {
            tracing::warn!("{signal}: stopping gracefully");
        }
    }
    if let Some(bin) = bin
        && !trainer.is_finished()
    {
        for id in 0..cfg.actors {
            slots.push(Slot::start(bin, run_dir, id)?);
        }
    }
    while !trainer.is_finished() {
        tokio::time::sleep(Duration::from_millis(100)).await;
        if let Some(signal) = crate::run::interrupt::requested()
            && !shared.stop.swap(true, Ordering::Relaxed)
        {
            tracing::warn!("{signal}: stopping gracefully");
        }
        if trainer.is_finished() {
            break;
        }
        let ending = shared.finished.load(Ordering::Relaxed) || shared.stop.load(Ordering::Relaxed);
        for slot in &mut slots {
            slot.supervise(bin, run_dir, shared, ending)?;
        }
    }
    // The learner has told the actors to stop; give them a moment, then make sure.
    let deadline = Instant::now() + SHUTDOWN_GRACE;
    for slot in &mut slots {
        if let Some(child) = slot.child.as_mut() {
            let left = deadline.saturating_duration_since(Instant::now());
            if tokio::time::timeout(left, child.wait()).await.is_err() {
                tracing::warn!(actor = slot.id, "actor did not exit in time; killing it");
                let _ = child.kill().await;
            }
        }
    }
    Ok(())
}

/// Trains with supervised actors; returns the summary, or the first fatal error.
pub fn run(cfg: TrainConfig, run_dir: PathBuf, run_id: String, resume: bool) -> Result<Summary> {
    let _graceful = crate::run::interrupt::Graceful::enter();
    let _lock = crate::run::lock::lock(&run_dir, "prc-learner train")?;
    let resume = resume && !start_over_without_checkpoint(&run_dir)?;
    let shared = Arc::new(Shared::default());
    let bin = if cfg.spawn_actors {
        Some(actor_binary()?)
    } else {
        None
    };
    let trainer = {
        let (cfg, run_dir, shared) = (cfg.clone(), run_dir.clone(), shared.clone());
        std::thread::Builder::new()
            .name("train".into())
            .spawn(move || train(&cfg, &run_dir, &run_id, shared, resume))
            .context("spawn the training thread")?
    };
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("tokio runtime")?;
    let supervised = rt.block_on(supervise(&cfg, bin.as_deref(), &run_dir, &shared, &trainer));
    let result = trainer
        .join()
        .map_err(|_| anyhow::anyhow!("the training thread panicked"))?;
    supervised?;
    if let Some(msg) = shared.fatal.lock().expect("fatal lock").take() {
        bail!("{msg}");
    }
    result
}
