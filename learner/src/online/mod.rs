//! The actor-learner run (`prc-learner train`). The loop (`run`) drives named parts: the config
//! (`config`), the learner behind one trait (`learner`: SAC, PPO), SAC's rate limiter (`pacing`), the
//! intake of transitions (`intake`) with its exact loss ledger (`ledger`), what goes out to the actors
//! (`broadcast`), the periodic schedule (`crate::run::schedule`), the checkpoint (`checkpoint`) with SAC's replay
//! buffer and its incremental log (`replay`, `replay_log`), and the end of a run (`summary`). The
//! supervisor (`supervisor`) runs the actor processes and the signals beside the loop.

pub mod broadcast;
pub mod checkpoint;
pub mod config;
pub mod intake;
pub mod learner;
pub mod ledger;
pub mod pacing;
pub mod policies;
pub mod prefit;
pub mod replay;
pub mod replay_log;
pub mod run;
pub mod summary;
pub mod supervisor;

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use prc_common::wire::run_id_for;

use config::{OnlineMethod, PrcSettings, TrainConfig, load_models};
use summary::Summary;

/// Trains a fresh run into `run_dir` (created; new or empty): checks the config and its models before
/// anything is written, keeps copies of the models with the run, writes `config.toml`, then trains.
pub fn start(mut cfg: TrainConfig, run_dir: &Path) -> Result<Summary> {
    cfg.validate()?;
    load_models(&cfg, cfg.env_id()?)?;
    let run_dir = prepare_run_dir(run_dir)?;
    keep_models(&run_dir, cfg.method.model_files_mut())?;
    let toml = toml::to_string(&cfg).context("serialise the config")?;
    prc_common::output::write_file(
        &run_dir.join("config.toml"),
        prc_common::output::Existing::Replace,
        toml.as_bytes(),
    )?;
    let run_id = run_id_for(&run_dir);
    tracing::info!(run = %run_dir.display(), %run_id, env = %cfg.env, algo = cfg.algo.name(), actors = cfg.actors, "training");
    let stage = stage_of(&run_dir, "run", &cfg)?;
    recorded(supervisor::run(cfg, run_dir, run_id, false), &stage)
}

/// A run that finished its budget writes its stage record (`run::stage`: what made it, its outputs'
/// hashes, where it was made).
fn recorded(summary: Result<Summary>, stage: &crate::run::stage::Stage) -> Result<Summary> {
    let summary = summary?;
    if !summary.stopped_early {
        stage.record()?;
    }
    Ok(summary)
}

/// Continues the run in `dir` from its newest checkpoint to the budget in its `config.toml`.
pub fn resume(dir: &Path) -> Result<Summary> {
    let path = dir.join("config.toml");
    let text = prc_common::input::read_to_string(&path)
        .with_context(|| format!("--resume {}", dir.display()))?;
    let cfg: TrainConfig = toml::from_str(&text)
        .with_context(|| format!("{}: not a valid run config", path.display()))?;
    cfg.validate()
        .with_context(|| format!("{}: invalid run config", path.display()))?;
    load_models(&cfg, cfg.env_id()?)?;
    if finished_summary(dir).is_some() {
        bail!(
            "--resume {}: the run already finished its budget ({} exists)",
            dir.display(),
            dir.join("summary.json").display()
        );
    }
    let run_dir = std::fs::canonicalize(dir)
        .with_context(|| format!("--resume {}: cannot resolve", dir.display()))?;
    let run_id = run_id_for(&run_dir);
    tracing::info!(run = %run_dir.display(), %run_id, "resuming");
    let stage = stage_of(&run_dir, "run", &cfg)?;
    recorded(supervisor::run(cfg, run_dir, run_id, true), &stage)
}

/// Copies the frozen models a run uses into RUN_DIR/models/ and points the config at the copies, so the
/// run stays reproducible when the originals change.
fn keep_models(run_dir: &Path, files: Vec<(&mut PathBuf, &str)>) -> Result<()> {
    if files.is_empty() {
        return Ok(());
    }
    let models = run_dir.join("models");
    std::fs::create_dir_all(&models)
        .with_context(|| format!("{}: cannot create", models.display()))?;
    for (src, name) in files {
        let dst = models.join(name);
        std::fs::copy(&*src, &dst)
            .with_context(|| format!("copy {} to {}", src.display(), dst.display()))?;
        *src = dst;
    }
    Ok(())
}

/// The summary of a run that finished its budget (not one stopped early by a signal or a failure).
pub fn finished_summary(dir: &Path) -> Option<Summary> {
    let text = std::fs::read_to_string(dir.join("summary.json")).ok()?;
    let summary: Summary = serde_json::from_str(&text).ok()?;
    (!summary.stopped_early).then_some(summary)
}

/// Makes sure the run in `dir` is finished with `cfg`, in-process, and returns its summary: a finished
/// run with this configuration and these models (`run::stage`) is reused; one whose outputs are damaged
/// or whose models changed is removed and trained again; an unfinished one with a checkpoint is resumed;
/// anything else (a run that died before its first checkpoint) is removed and trained afresh. A run of
/// another configuration is refused. `what` names the run in the log.
pub fn ensure(dir: &Path, what: &str, cfg: TrainConfig) -> Result<Summary> {
    let stage = stage_of(dir, what, &cfg)?;
    if stage.is_finished(false)
        && let Some(summary) = finished_summary(dir)
    {
        tracing::info!(run = %dir.display(), "reusing the finished {what}");
        return Ok(summary);
    }
    // Two callers of one run (two sweep jobs, a sweep and a pipeline) must not both start it over.
    let _lock = crate::run::lock::lock_beside(dir, what)?;
    let same = same_config(dir, &stage)?;
    if same.is_none() && stage.reuse(finished_summary(dir).is_some())? {
        return finished_summary(dir).with_context(|| format!("{}: no summary", dir.display()));
    }
    let recorded = stage.record_path().is_file();
    let checkpointed = dir.join("checkpoints/learner.safetensors").is_file();
    if !recorded && checkpointed && same.is_none() {
        tracing::info!(run = %dir.display(), "resuming the unfinished {what}");
        resume(dir)?;
    } else {
        if dir.exists() {
            match (&same, recorded) {
                (Some(why), _) => {
                    tracing::warn!(run = %dir.display(), "{what}: {why}; starting again")
                }
                (None, false) => {
                    tracing::warn!(run = %dir.display(), "{what} died before its first checkpoint; starting again")
                }
                (None, true) => {} // `reuse` logged why
            }
            stage.remove()?;
        }
        tracing::info!(run = %dir.display(), "training the {what}");
        start(cfg, dir)?;
    }
    if let Some(signal) = crate::run::interrupt::requested() {
        return Err(crate::run::interrupt::Stopped::new(
            signal,
            format!(
                "the {what} in {} is checkpointed; the same command continues it",
                dir.display()
            ),
        )
        .into());
    }
    let summary = finished_summary(dir)
        .with_context(|| format!("{}: no summary after training", dir.display()))?;
    stage.record()?;
    Ok(summary)
}

/// The stage of an online run: its configuration without paths, threads and checkpoint timing (they
/// change no result), and the hashes of the models it reads.
pub fn stage_of(dir: &Path, what: &str, cfg: &TrainConfig) -> Result<crate::run::stage::Stage> {
    use crate::run::stage::{Identity, Outputs, Stage};
    let mut cfg = cfg.clone();
    let mut inputs = std::collections::BTreeMap::new();
    for (file, name) in cfg.method.model_files_mut() {
        inputs.insert(name.to_string(), crate::run::stage::hash_of(file)?);
        *file = PathBuf::from(name);
    }
    if let OnlineMethod::Prc(PrcSettings {
        critic_prefit: Some(prefit),
        ..
    }) = &mut cfg.method
    {
        inputs.insert(
            "prefit-dataset".into(),
            crate::run::stage::hash_of(&prefit.dataset)?,
        );
        prefit.dataset = PathBuf::new();
    }
    cfg.learner_threads = None;
    cfg.checkpoint_seconds = 0;
    cfg.checkpoint_every = 0;
    let config = serde_json::to_value(&cfg).context("serialise the run's config")?;
    let mut identity = Identity::new("online-run", config);
    identity.inputs = inputs;
    Ok(Stage::new(
        format!("the {what}"),
        Outputs::Dir(dir.to_path_buf()),
        identity,
    ))
}

/// How the run in `dir` stands to the stage's configuration and models, by its `config.toml`: the same
/// (None), or why it cannot be continued (no readable config, other models); an error naming each
/// setting that differs when it was made with other settings.
fn same_config(dir: &Path, stage: &crate::run::stage::Stage) -> Result<Option<String>> {
    let path = dir.join("config.toml");
    let Ok(text) = std::fs::read_to_string(&path) else {
        return Ok(Some("it has no config.toml".into()));
    };
    let Ok(cfg) = toml::from_str::<TrainConfig>(&text) else {
        return Ok(Some("its config.toml is not a run config".into()));
    };
    // The run's own copies of its models stand for the models it was made from.
    match stage_of(dir, "run", &cfg) {
        Ok(theirs) => stage.compare(&theirs.identity, &path),
        Err(e) => Ok(Some(format!("its models are not readable ({e:#})"))),
    }
}

/// The run directory must be new or empty: a run is never written over another.
pub fn prepare_run_dir(dir: &Path) -> Result<PathBuf> {
    if dir.exists() {
        let mut entries = std::fs::read_dir(dir)
            .with_context(|| format!("--run-dir {}: cannot read", dir.display()))?;
        if entries.next().is_some() {
            bail!(
                "--run-dir {}: already holds files (a previous run?); choose a new directory",
                dir.display()
            );
        }
    }
    std::fs::create_dir_all(dir)
        .with_context(|| format!("--run-dir {}: cannot create", dir.display()))?;
    let probe = dir.join(".write-probe");
    std::fs::write(&probe, b"")
        .with_context(|| format!("--run-dir {}: not writable", dir.display()))?;
    let _ = std::fs::remove_file(&probe);
    Ok(std::fs::canonicalize(dir)?)
}
