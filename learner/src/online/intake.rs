//! The learner's intake: every waiting transition message drained into the learner, with the handshake
//! of actor incarnations, the exact loss ledger, the policy lag and the training episodes' returns.

use std::collections::VecDeque;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use prc_common::progress::{progress_path, read_progress};
use prc_common::wire::{BatchHeader, MAX_ACTORS, RowLayout, TransitionSubscriber};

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
    /// Each actor id's share of the env steps before a resume.
    resume_base: u64,
    pub env_steps: u64,
    pub episodes: u64,
    lag_sum: f64,
    lag_rows: u64,
    recent_true: VecDeque<f64>,
    recent_learned: VecDeque<f64>,
    /// (env steps, true return, learned-reward return) of every finished training episode.
    pub train_curve: Vec<(f64, f64, f64)>,
    /// Lockstep: the rows of a message past the evaluation it stopped at, and (actor id, current).
    carry: Vec<f32>,
    carry_from: (usize, bool),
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
    pub fn new(layout: RowLayout, actors: usize, run_dir: &Path, from: IntakeStart) -> Intake {
        Intake {
            layout,
            actors,
            run_dir: run_dir.to_path_buf(),
            connected: [0; MAX_ACTORS],
            ledger: Ledger::with_earlier_loss(from.lost),
            resume_base: from.env_steps.div_ceil(actors as u64),
            env_steps: from.env_steps,
            episodes: from.episodes,
            lag_sum: 0.0,
            lag_rows: 0,
            recent_true: VecDeque::with_capacity(RECENT_EPISODES),
            recent_learned: VecDeque::with_capacity(RECENT_EPISODES),
            train_curve: vec![],
            carry: vec![],
            carry_from: (0, false),
        }
    }

    /// Each actor id's share of the env steps before a resume (the status's base steps).
    pub fn resume_base(&self) -> u64 {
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
            learner.insert(
                id,
                data,
                rows,
                current && h.policy_version == out.weights.version(),
            );
            self.env_steps += rows as u64;
            self.count_episodes(data);
            received += 1;
        }
        Ok(received)
    }

    /// Lockstep's drain: rows go into the learner one at a time, each followed by the updates it makes
    /// due (`updates` counts them on), so that every update samples the same rows however they were
    /// split into messages. Stops at `stop_at` env steps (the next evaluation), keeping the rest of
    /// that message for the next call; returns the number of rows taken.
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
        if !self.carry.is_empty() {
            let carry = std::mem::take(&mut self.carry);
            let n = self.take_in_step(&carry, self.carry_from, learner, updates, out, stop_at)?;
            taken += n;
            self.carry = carry;
            self.carry.drain(..n * stride);
        }
        while self.carry.is_empty() && self.env_steps < stop_at {
            let Some(msg) = transitions.receive().context("receive transitions")? else {
                break;
            };
            let h = *msg.user_header();
            let Some(from) = self.admit(&h, msg.payload().len(), learner, out) else {
                continue;
            };
            let data = &msg.payload()[..h.rows as usize * stride];
            let n = self.take_in_step(data, from, learner, updates, out, stop_at)?;
            taken += n;
            self.carry.extend_from_slice(&data[n * stride..]);
            self.carry_from = from;
        }
        Ok(taken)
    }

    /// Takes `data`'s rows (from (actor id, current incarnation)) one by one, each followed by every
    /// update due after it (none before the buffer holds a batch), until the env steps reach
    /// `stop_at`; returns the rows taken.
    fn take_in_step(
        &mut self,
        data: &[f32],
        (id, current): (usize, bool),
        learner: &mut dyn Learner,
        updates: &mut u64,
        out: &mut Broadcast,
        stop_at: u64,
    ) -> Result<usize> {
        let mut taken = 0;
        for row in data.chunks_exact(self.layout.stride()) {
            if self.env_steps >= stop_at {
                break;
            }
            learner.insert(id, row, 1, current);
            self.env_steps += 1;
            self.count_episodes(row);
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
        Ok(taken)
    }

    /// Checks a message's header and does its bookkeeping (the handshake, the ledger, the lag);
    /// returns the actor id its rows come from and whether that is the connected incarnation, or
    /// None when the message carries no rows to take.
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
            out.status.base_steps[id] += rows as u64;
        }
        let version = out.weights.version();
        self.lag_sum += version.saturating_sub(h.policy_version) as f64 * rows as f64;
        self.lag_rows += rows as u64;
        Some((id, current))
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
        out.status.connected[id] = incarnation;
        out.status.base_steps[id] = self.resume_base + self.ledger.received_before(id, incarnation);
        learner.actor_connected(id);
        out.status_changed();
    }

    fn count_episodes(&mut self, data: &[f32]) {
        let l = self.layout;
        for row in data.chunks_exact(l.stride()) {
            if row[l.terminated()] > 0.5 || row[l.truncated()] > 0.5 {
                self.episodes += 1;
                let ret = row[l.episode_true_return()] as f64;
                let learned = row[l.episode_learned_return()] as f64;
                push_recent(&mut self.recent_true, ret);
                push_recent(&mut self.recent_learned, learned);
                self.train_curve.push((self.env_steps as f64, ret, learned));
            }
        }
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
