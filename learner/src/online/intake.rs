//! The learner's intake: every waiting transition message drained into the learner, with the handshake
//! of actor incarnations, the exact loss ledger, the policy lag and the training episodes' returns.

use std::collections::VecDeque;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use prc_common::progress::{progress_path, read_progress};
use prc_common::resume::{ActorResume, EnvResume};
use prc_common::wire::{
    BatchHeader, MAX_ACTORS, RowLayout, TransitionSubscriber, lockstep_rows_of,
};

use crate::online::broadcast::Broadcast;
use crate::online::learner::Learner;
use crate::online::ledger::Ledger;

/// Training episodes whose mean return a metrics line shows.
const RECENT_EPISODES: usize = 100;

pub struct Intake {
    layout: RowLayout,
    actors: usize,
    run_dir: PathBuf,
    /// The incarnation connected now, per actor id (0: none yet).
    connected: [u32; MAX_ACTORS],
    pub ledger: Ledger,
    /// Each actor id's share of the env steps before a resume (lockstep's order of rows).
    resume_base: [u64; MAX_ACTORS],
    pub env_steps: u64,
    pub episodes: u64,
    lag_sum: f64,
    lag_rows: u64,
    recent_true: VecDeque<f64>,
    recent_learned: VecDeque<f64>,
    /// (env steps, true return, learned-reward return) of every finished training episode.
    pub train_curve: Vec<(f64, f64, f64)>,
    /// Lockstep: rows per vector step of one actor, and each actor's rows received but not yet taken.
    envs_per_actor: u64,
    queued: Vec<Queued>,
    /// Lockstep: the row being taken (a queue's front may wrap around its ring).
    row: Vec<f32>,
    /// Lockstep: each env copy's place in the rows taken (actor-major), which a checkpoint keeps for
    /// the actors of a resumed run to replay (`prc_common::resume`).
    places: Vec<ActorResume>,
}

/// One actor's rows waiting for their turn in lockstep's order, with runs of (rows, whether they come
/// from the connected incarnation under the newest weights). Rings: nothing is allocated once they hold
/// the most that waits.
#[derive(Default)]
struct Queued {
    rows: VecDeque<f32>,
    runs: VecDeque<(usize, bool)>,
}

impl Queued {
    fn push(&mut self, data: &[f32], rows: usize, current: bool) {
        self.rows.extend(data);
        match self.runs.back_mut() {
            Some((n, c)) if *c == current => *n += rows,
            _ => self.runs.push_back((rows, current)),
        }
    }

    /// Moves the front row into `row`; returns whether it is current, or None when nothing waits.
    fn pop(&mut self, row: &mut [f32]) -> Option<bool> {
        let (n, current) = self.runs.front_mut()?;
        let current = *current;
        *n -= 1;
        if *n == 0 {
            self.runs.pop_front();
        }
        let stride = row.len();
        for (x, y) in row.iter_mut().zip(self.rows.drain(..stride)) {
            *x = y;
        }
        Some(current)
    }
}

/// Where a resumed run's counters stand (zeros for a fresh run).
#[derive(Clone, Copy, Debug, Default)]
pub struct IntakeStart {
    pub env_steps: u64,
    pub episodes: u64,
    /// Transitions the ledger had counted lost.
    pub lost: u64,
}

impl Intake {
    pub fn new(
        layout: RowLayout,
        (actors, envs_per_actor): (usize, usize),
        run_dir: &Path,
        from: IntakeStart,
    ) -> Intake {
        let mut resume_base = [0; MAX_ACTORS];
        for (id, base) in resume_base.iter_mut().enumerate().take(actors) {
            *base = lockstep_rows_of(
                from.env_steps,
                id as u64,
                actors as u64,
                envs_per_actor as u64,
            );
        }
        Intake {
            layout,
            actors,
            run_dir: run_dir.to_path_buf(),
            connected: [0; MAX_ACTORS],
            ledger: Ledger::with_earlier_loss(from.lost),
            resume_base,
            env_steps: from.env_steps,
            episodes: from.episodes,
            lag_sum: 0.0,
            lag_rows: 0,
            recent_true: VecDeque::with_capacity(RECENT_EPISODES),
            recent_learned: VecDeque::with_capacity(RECENT_EPISODES),
            train_curve: vec![],
            envs_per_actor: envs_per_actor as u64,
            queued: (0..actors).map(|_| Queued::default()).collect(),
            row: vec![0.0; layout.stride()],
            places: (0..actors)
                .map(|id| ActorResume {
                    base_steps: resume_base[id],
                    stride: layout.stride(),
                    envs: vec![
                        EnvResume {
                            resets: 0,
                            rows: vec![],
                        };
                        envs_per_actor
                    ],
                })
                .collect(),
        }
    }

    /// Where every actor stands in the rows taken (lockstep), for a checkpoint.
    pub fn places(&self) -> &[ActorResume] {
        &self.places
    }

    /// A resumed run's places and training episodes, as its checkpoint has them.
    pub fn restore(&mut self, places: Vec<ActorResume>, train_curve: Vec<(f64, f64, f64)>) {
        self.places = places;
        for &(_, ret, learned) in &train_curve {
            push_recent(&mut self.recent_true, ret);
            push_recent(&mut self.recent_learned, learned);
        }
        self.train_curve = train_curve;
    }

    /// Each actor id's share of the env steps before a resume (the status's base steps).
    pub fn resume_base(&self) -> [u64; MAX_ACTORS] {
        self.resume_base
    }

    /// Closes the incarnations the supervisor saw exit: their progress files say what died in flight.
    pub fn close_exited(&mut self, exits: &crossbeam_channel::Receiver<(usize, u32)>) {
        while let Ok((id, incarnation)) = exits.try_recv() {
            self.close(id, incarnation);
        }
    }

    /// Drains every waiting message into `learner` (receive() also connects new publishers); returns
    /// the number of messages taken.
    pub fn drain(
        &mut self,
        transitions: &TransitionSubscriber,
        learner: &mut dyn Learner,
        out: &mut Broadcast,
    ) -> Result<usize> {
        let stride = self.layout.stride();
        let mut received = 0;
        while let Some(msg) = transitions.receive().context("receive transitions")? {
            let h = *msg.user_header();
            let Some((id, current)) = self.admit(&h, msg.payload().len(), learner, out) else {
                continue;
            };
            let rows = h.rows as usize;
            let data = &msg.payload()[..rows * stride];
            learner.insert(id, data, rows, current);
            self.env_steps += rows as u64;
            self.count_episodes(data);
            received += 1;
        }
        Ok(received)
    }

    /// Lockstep's drain: rows go into the learner one at a time in one order whatever the speeds —
    /// vector steps round-robin by actor id — each followed by the updates it makes due (`updates`
    /// counts them on), so that every update samples the same rows however they arrived. Rows of an
    /// actor whose turn has not come wait in its queue. Stops at `stop_at` env steps (the next
    /// evaluation) or when the actor whose turn it is has sent nothing more; returns the rows taken.
    pub fn drain_in_step(
        &mut self,
        transitions: &TransitionSubscriber,
        learner: &mut dyn Learner,
        out: &mut Broadcast,
        updates: &mut u64,
        stop_at: u64,
    ) -> Result<usize> {
        let stride = self.layout.stride();
        let mut taken = 0;
        loop {
            taken += self.take_in_step(learner, updates, out, stop_at)?;
            if self.env_steps >= stop_at {
                break;
            }
            let mut received = false;
            while let Some(msg) = transitions.receive().context("receive transitions")? {
                let h = *msg.user_header();
                let Some((id, current)) = self.admit(&h, msg.payload().len(), learner, out) else {
                    continue;
                };
                let rows = h.rows as usize;
                self.queued[id].push(&msg.payload()[..rows * stride], rows, current);
                received = true;
            }
            if !received {
                break;
            }
        }
        Ok(taken)
    }

    /// The actor whose row comes next in lockstep's order.
    fn turn(&self) -> usize {
        ((self.env_steps / self.envs_per_actor) % self.actors as u64) as usize
    }

    /// Takes queued rows in lockstep's order one by one, each followed by every update due after it
    /// (none before the buffer holds a batch), until the env steps reach `stop_at` or the actor whose
    /// turn it is has none queued; returns the rows taken.
    fn take_in_step(
        &mut self,
        learner: &mut dyn Learner,
        updates: &mut u64,
        out: &mut Broadcast,
        stop_at: u64,
    ) -> Result<usize> {
        let mut taken = 0;
        let mut row = std::mem::take(&mut self.row);
        while self.env_steps < stop_at {
            let id = self.turn();
            let Some(current) = self.queued[id].pop(&mut row) else {
                break;
            };
            learner.insert(id, &row, 1, current);
            self.place(id, &row);
            self.env_steps += 1;
            self.count_episodes(&row);
            taken += 1;
            while !learner.caught_up(self.env_steps, *updates) {
                if learner
                    .learn(self.env_steps, updates, &mut out.weights)?
                    .updates
                    == 0
                {
                    break;
                }
            }
        }
        self.row = row;
        Ok(taken)
    }

    /// Checks a message's header and does its bookkeeping (the handshake, the ledger, the lag);
    /// returns the actor id its rows come from and whether that is the connected incarnation acting
    /// under the newest weights, or None when the message carries no rows to take.
    fn admit(
        &mut self,
        h: &BatchHeader,
        payload_len: usize,
        learner: &mut dyn Learner,
        out: &mut Broadcast,
    ) -> Option<(usize, bool)> {
        let id = h.actor_id as usize;
        let rows = h.rows as usize;
        if id >= self.actors
            || h.stride as usize != self.layout.stride()
            || payload_len < rows * self.layout.stride()
        {
            tracing::warn!(
                actor = h.actor_id,
                stride = h.stride,
                "message from an unknown actor or layout; ignored"
            );
            return None;
        }
        if h.seq == 0 {
            self.hello(id, h.incarnation, learner, out);
            return None;
        }
        // Rows of a predecessor that arrive after its successor connected were delivered all the
        // same: the learner decides whether it keeps them.
        self.ledger
            .on_message(id, h.incarnation, rows as u64, h.actor_env_steps);
        let current = h.incarnation == self.connected[id];
        if !current {
            out.predecessor_rows(id, rows as u64);
        }
        let version = out.weights.version();
        self.lag_sum += version.saturating_sub(h.policy_version) as f64 * rows as f64;
        self.lag_rows += rows as u64;
        Some((id, current && h.policy_version == version))
    }

    /// An incarnation's first message (seq 0): it is now the one connected for its actor id.
    fn hello(
        &mut self,
        id: usize,
        incarnation: u32,
        learner: &mut dyn Learner,
        out: &mut Broadcast,
    ) {
        if self.connected[id] == incarnation {
            return;
        }
        // A predecessor not yet closed (actors restarted by something other than our supervisor) is
        // gone now: close it from its progress file.
        let before = self.connected[id];
        if before != 0 && !self.ledger.is_closed(id, before) {
            self.close(id, before);
        }
        tracing::info!(actor = id, incarnation, "actor connected");
        self.connected[id] = incarnation;
        out.actor_connected(
            id,
            incarnation,
            self.resume_base[id] + self.ledger.received_before(id, incarnation),
        );
        learner.actor_connected(id);
    }

    /// The row taken next (lockstep's order: its env copy is the row's position within the actor's
    /// vector step) moves that copy's place on.
    fn place(&mut self, id: usize, row: &[f32]) {
        let place = &mut self.places[id];
        place.base_steps += 1;
        place.envs[(self.env_steps % self.envs_per_actor) as usize].take(row, self.layout);
    }

    fn count_episodes(&mut self, data: &[f32]) {
        let l = self.layout;
        for row in data.chunks_exact(l.stride()) {
            if row[l.terminated()] > 0.5 || row[l.truncated()] > 0.5 {
                self.episodes += 1;
                self.record_episode(row, self.env_steps);
            }
        }
    }

    /// A training episode that ended in `row`, taken at `env_steps`: into the recent returns and the
    /// training curve.
    fn record_episode(&mut self, row: &[f32], env_steps: u64) {
        let l = self.layout;
        let ret = row[l.episode_true_return()] as f64;
        let learned = row[l.episode_learned_return()] as f64;
        push_recent(&mut self.recent_true, ret);
        push_recent(&mut self.recent_learned, learned);
        self.train_curve.push((env_steps as f64, ret, learned));
    }

    /// Closes an incarnation in the ledger with the rows its progress file says it wrote.
    fn close(&mut self, id: usize, incarnation: u32) {
        let path = progress_path(&self.run_dir, id as u32, incarnation);
        let written = match read_progress(&path) {
            Ok(p) => p
                .filter(|p| p.incarnation == incarnation)
                .map(|p| p.rows_written),
            Err(e) => {
                tracing::warn!("{e}: counting only the rows its messages reported");
                None
            }
        };
        self.ledger.close(id, incarnation, written);
        tracing::info!(
            actor = id,
            incarnation,
            rows_written = written,
            transitions_lost = self.ledger.lost(),
            "actor incarnation closed"
        );
    }

    /// Versions the received rows' policies were behind the newest, averaged over rows.
    pub fn mean_policy_lag(&self) -> f64 {
        if self.lag_rows > 0 {
            self.lag_sum / self.lag_rows as f64
        } else {
            0.0
        }
    }

    /// The mean true and learned-reward returns of the last 100 training episodes.
    pub fn recent_returns(&self) -> (Option<f64>, Option<f64>) {
        (mean(&self.recent_true), mean(&self.recent_learned))
    }
}

fn push_recent(v: &mut VecDeque<f64>, x: f64) {
    if v.len() == RECENT_EPISODES {
        v.pop_front();
    }
    v.push_back(x);
}

fn mean(v: &VecDeque<f64>) -> Option<f64> {
    (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
}
