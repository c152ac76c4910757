//! `prc-learner label serve`: a local web page on which people label pairs of the dataset's clips
//! (docs/preference-files.md, "Labelling in a browser"). The clips play side by side as GIFs rendered
//! offscreen from the dataset's states; keys answer left, right, equal, skip or undo. Every answer is
//! saved at once (the session file, then the preference file of the labels so far, each written
//! atomically), so a stopped server started again goes on where it stopped.
//!
//! The server listens on the loopback interface by default and answers only requests that carry the
//! random token of the URL it prints. It runs on one thread: requests are answered in turn (a clip is
//! rendered on its first request), and the reward-model ensemble that orders the pairs and shows each
//! clip's learned return is refitted on a thread of its own.

mod clips;
mod page;
pub mod queries;
pub mod session;

use std::net::{IpAddr, SocketAddr};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::mpsc::{Receiver, channel};

use anyhow::{Context, Result, bail};
use prc_common::data::D4rlDataset;
use prc_common::env::EnvId;
use prc_common::nets::file::{MlpFile, ModelKind};
use prc_common::output::Existing;

use clips::ClipRenderer;
use queries::{PoolSource, Scores};
use session::{Identity, QueryRule, Session};

/// Labels before the ensemble is first fitted.
const FIRST_FIT: usize = 10;

/// Everything `label serve` runs on, resolved from its flags.
pub struct ServeSettings {
    pub dataset: PathBuf,
    pub env: Option<EnvId>,
    pub pairs: Option<usize>,
    pub queries: Option<PathBuf>,
    pub clip_len: usize,
    pub seed: u64,
    pub rule: QueryRule,
    pub pool_factor: usize,
    pub members: usize,
    pub refit_every: usize,
    pub reward_model: Option<PathBuf>,
    pub out: PathBuf,
    pub bind: IpAddr,
    pub port: u16,
    pub width: usize,
    pub height: usize,
}

/// `LABELS.json` → `LABELS.session.json`.
pub fn session_path(out: &Path) -> PathBuf {
    let stem = out
        .file_stem()
        .map_or("labels".into(), |s| s.to_string_lossy());
    out.with_file_name(format!("{stem}.session.json"))
}

/// The server's state: the session, the clips, the scores and the background refit.
pub struct Labeller {
    session: Session,
    data: D4rlDataset,
    sa: Arc<Vec<f32>>,
    renderer: ClipRenderer,
    /// Each query's clip returns under a step-1 reward model given with --reward-model.
    model_returns: Option<(PathBuf, Vec<(f64, f64)>)>,
    /// The last fit of the ensemble.
    ensemble: Option<Scores>,
    out: PathBuf,
    session_file: PathBuf,
    token: String,
    members: usize,
    refit_every: usize,
    seed: u64,
    refit: Option<Receiver<Result<Scores>>>,
    /// Labels the last fit started with.
    fitted_at: usize,
}

impl Labeller {
    pub fn open(s: &ServeSettings, token: String) -> Result<Labeller> {
        let session_file = session_path(&s.out);
        prc_common::output::check_file(&s.out, Existing::Replace, &[&s.dataset])?;
        let data = prc_common::data::read_any(&s.dataset)?;
        let env = crate::datasets::io::dataset_env(s.env, &data, &s.dataset)?;
        let source = match (&s.queries, s.pairs) {
            (Some(q), None) => PoolSource::File(q),
            (None, Some(n)) => PoolSource::Random {
                n,
                clip_len: s.clip_len,
                seed: s.seed,
                pool_factor: s.pool_factor,
            },
            _ => bail!("give --pairs N or --queries FILE"),
        };
        let (pool, target) = queries::pool(&data, &source, s.rule)?;
        let identity = Identity {
            dataset_hash: data.content_hash(),
            dataset_len: data.len,
            rule: s.rule,
            target,
            pool,
        };
        let resumed = session_file.is_file();
        let session = if resumed {
            let text = prc_common::input::read_to_string(&session_file)?;
            Session::resume(&text, identity)
                .map_err(|e| anyhow::anyhow!("{}: {e}", session_file.display()))?
        } else if s.out.exists() {
            bail!(
                "{} exists and {} does not: it is not a labelling session's file (choose another --out)",
                s.out.display(),
                session_file.display()
            );
        } else {
            Session::new(identity)
        };
        let renderer = ClipRenderer::new(env, &data, s.width, s.height)?;
        let sa = Arc::new(crate::datasets::io::sa_rows(&data));
        let model_returns = match &s.reward_model {
            Some(path) => {
                let m = MlpFile::load(path, ModelKind::RewardModel, env)?;
                let sums = queries::clip_returns(&m.spec, &m.params, &sa, &session.identity.pool)?;
                Some((path.clone(), sums))
            }
            None => None,
        };
        let mut l = Labeller {
            session,
            data,
            sa,
            renderer,
            model_returns,
            ensemble: None,
            out: s.out.clone(),
            session_file,
            token,
            members: s.members,
            refit_every: s.refit_every.max(1),
            seed: s.seed,
            refit: None,
            fitted_at: 0,
        };
        if resumed {
            // A stop between the two writes of an answer leaves the labels one behind the session.
            l.save()?;
        }
        l.maybe_refit();
        Ok(l)
    }

    /// Writes the session, then the labels so far (or removes a preference file left with none).
    fn save(&self) -> Result<()> {
        prc_common::output::write_file(
            &self.session_file,
            Existing::Replace,
            self.session.to_json().as_bytes(),
        )?;
        match self.session.preference_set() {
            Some(set) => crate::run::report::write_json_atomic(&self.out, &set, Existing::Replace),
            None if self.out.is_file() => std::fs::remove_file(&self.out)
                .with_context(|| format!("{}: cannot remove", self.out.display())),
            None => Ok(()),
        }
    }

    /// Whether an ensemble is wanted: for the disagreement rule, and for the shown returns where no
    /// reward model was given.
    fn wants_ensemble(&self) -> bool {
        self.members > 0
            && (self.session.identity.rule == QueryRule::Disagreement
                || self.model_returns.is_none())
    }

    /// Starts a refit when enough new labels came in since the last one (and none is running).
    fn maybe_refit(&mut self) {
        let n = self.session.labelled();
        if !self.wants_ensemble()
            || self.refit.is_some()
            || n < FIRST_FIT
            || (self.fitted_at > 0 && n < self.fitted_at + self.refit_every)
        {
            return;
        }
        let labelled: Vec<(usize, f32)> = self
            .session
            .answers()
            .iter()
            .filter_map(|a| Some((a.query, a.choice.target()?)))
            .collect();
        let (sa, pool) = (self.sa.clone(), self.session.identity.pool.clone());
        let (obs, act, members, seed) = (
            self.data.obs_dim,
            self.data.act_dim,
            self.members,
            self.seed,
        );
        let (tx, rx) = channel();
        std::thread::spawn(move || {
            let _ = tx.send(queries::fit_ensemble(
                &sa, obs, act, &pool, &labelled, members, seed,
            ));
        });
        self.refit = Some(rx);
        self.fitted_at = n;
    }

    /// Takes a finished refit's scores.
    fn poll_refit(&mut self) {
        let Some(rx) = &self.refit else { return };
        match rx.try_recv() {
            Ok(Ok(scores)) => {
                tracing::info!(labels = scores.labels, "reward-model ensemble refitted");
                self.ensemble = Some(scores);
                self.refit = None;
                self.maybe_refit();
            }
            Ok(Err(e)) => {
                tracing::warn!("the reward-model ensemble could not be fitted: {e:#}");
                self.refit = None;
            }
            Err(std::sync::mpsc::TryRecvError::Empty) => {}
            Err(std::sync::mpsc::TryRecvError::Disconnected) => self.refit = None,
        }
    }
}

/// Runs the server until SIGINT or SIGTERM.
pub fn serve(s: &ServeSettings) -> Result<()> {
    let token = format!("{:032x}", rand::random::<u128>());
    let mut l = Labeller::open(s, token)?;
    let server = tiny_http::Server::http(SocketAddr::new(s.bind, s.port))
        .map_err(|e| anyhow::anyhow!("--bind {} --port {}: cannot listen: {e}", s.bind, s.port))?;
    let addr = server
        .server_addr()
        .to_ip()
        .context("the server's address")?;
    if !s.bind.is_loopback() {
        tracing::warn!(
            "--bind {}: the page is reachable from other machines (with its token)",
            s.bind
        );
    }
    let _graceful = crate::run::interrupt::Graceful::enter();
    println!("label page: http://{addr}/?token={}", l.token);
    println!(
        "{} of {} labels so far; each answer is saved to {} at once; stop with Ctrl-C and start again to go on",
        l.session.labelled(),
        l.session.identity.target,
        s.out.display()
    );
    use std::io::Write;
    std::io::stdout().flush()?;
    loop {
        if let Some(signal) = crate::run::interrupt::requested() {
            return Err(crate::run::interrupt::Stopped::new(
                signal,
                format!(
                    "{} labels in {}; start the same command again to go on",
                    l.session.labelled(),
                    s.out.display()
                ),
            )
            .into());
        }
        l.poll_refit();
        if let Some(request) = server
            .recv_timeout(std::time::Duration::from_millis(100))
            .context("the label server")?
        {
            server::respond(&mut l, request);
        }
    }
}

mod server;
