//! What the learner tells its actors: the run's config once, every new policy's weights, and the status
//! (pacing, PPO's rounds, the stop) on change and at least every 100 ms as a heartbeat.

use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::ipc;
use prc_common::wire::{
    ActorConfig, ConfigPublisher, LearnerStatus, StatusPublisher, WeightsHeader, WeightsPublisher,
    Wire,
};

/// The weights service and the newest policy version published on it.
pub struct WeightsOut {
    publisher: WeightsPublisher,
    num_params: usize,
    version: u64,
    /// The newest weights sent (a checkpoint keeps them: a resumed run's actors act under them until
    /// the next publication, as the uninterrupted run's did).
    last: Vec<f32>,
}

impl WeightsOut {
    /// The version of the newest weights sent.
    pub fn version(&self) -> u64 {
        self.version
    }

    /// The newest weights sent (empty before the first).
    pub fn last(&self) -> &[f32] {
        &self.last
    }

    /// Sends the next version of the policy, written by `write` straight into the shared-memory sample.
    pub fn publish(&mut self, write: impl FnOnce(&mut [f32])) -> Result<()> {
        let n = self.num_params;
        let mut sample = self.publisher.loan_slice(n).context("loan weights")?;
        write(sample.payload_mut());
        self.last.clear();
        self.last.extend_from_slice(sample.payload());
        self.version += 1;
        *sample.user_header_mut() = WeightsHeader {
            version: self.version,
            num_params: n as u64,
        };
        sample.send().context("publish weights")?;
        Ok(())
    }
}

/// The learner's publishers and the status it keeps.
pub struct Broadcast {
    config: ConfigPublisher,
    pub weights: WeightsOut,
    status_pub: StatusPublisher,
    wake_actors: Notifier<ipc::Service>,
    /// Changed only through the methods below, each of which has it sent at the next heartbeat.
    status: LearnerStatus,
    /// When the status went out last; None: it changed and goes out at the next heartbeat.
    sent: Option<Instant>,
}

impl Broadcast {
    /// Opens the services of `wire` and publishes `config` (actors that connect later get it as the
    /// service's history). Weights versions continue from `version`.
    pub fn open(
        wire: &Wire,
        config: &ActorConfig,
        num_params: usize,
        version: u64,
        status: LearnerStatus,
    ) -> Result<Broadcast> {
        let bytes = config.to_bytes();
        let config_pub = wire.config_publisher(bytes.len())?;
        let mut sample = config_pub
            .loan_slice_uninit(bytes.len())
            .context("loan config")?;
        for (d, s) in sample.payload_mut().iter_mut().zip(&bytes) {
            d.write(*s);
        }
        // SAFETY: every byte was written above.
        unsafe { sample.assume_init() }
            .send()
            .context("publish config")?;
        Ok(Broadcast {
            config: config_pub,
            weights: WeightsOut {
                publisher: wire.weights_publisher(num_params)?,
                num_params,
                version,
                last: Vec::with_capacity(num_params),
            },
            status_pub: wire.status_publisher()?,
            wake_actors: wire.notifier("wake-actors")?,
            status,
            sent: None,
        })
    }

    /// The status changed: it goes out at the next heartbeat, whatever the time.
    fn status_changed(&mut self) {
        self.sent = None;
    }

    /// PPO's next round is collected under the weights published last.
    pub fn new_round(&mut self) {
        self.status.round_version = self.weights.version();
        self.status_changed();
    }

    /// Incarnation `incarnation` is now the one connected for actor `id`, its steps counted from
    /// `base_steps`.
    pub fn actor_connected(&mut self, id: usize, incarnation: u32, base_steps: u64) {
        self.status.connected[id] = incarnation;
        self.status.base_steps[id] = base_steps;
        self.status_changed();
    }

    /// `rows` of a predecessor of actor `id`'s current incarnation arrived late: its base moves on.
    pub fn predecessor_rows(&mut self, id: usize, rows: u64) {
        self.status.base_steps[id] += rows;
        self.status_changed();
    }

    /// How far the actors may step: sent when any of the three changed.
    pub fn set_pacing(
        &mut self,
        allowed_steps_per_actor: u64,
        lockstep_rows: u64,
        lockstep_version: u64,
    ) {
        let s = &mut self.status;
        if (allowed_steps_per_actor, lockstep_rows, lockstep_version)
            != (
                s.allowed_steps_per_actor,
                s.lockstep_rows,
                s.lockstep_version,
            )
        {
            s.allowed_steps_per_actor = allowed_steps_per_actor;
            s.lockstep_rows = lockstep_rows;
            s.lockstep_version = lockstep_version;
            self.status_changed();
        }
    }

    /// Sends the status when it changed or 100 ms passed, with the update count.
    pub fn heartbeat(&mut self, updates: u64) -> Result<()> {
        if self
            .sent
            .is_some_and(|t| t.elapsed() < Duration::from_millis(100))
        {
            return Ok(());
        }
        // Publishers hand their history (config, newest weights) to subscribers they have not met yet
        // only when they look for connections: do so with every heartbeat.
        let _ = self.config.update_connections();
        let _ = self.weights.publisher.update_connections();
        self.status.sequence += 1;
        self.status.updates = updates;
        self.status_pub
            .send_copy(self.status)
            .context("publish status")?;
        let _ = self.wake_actors.notify();
        self.sent = Some(Instant::now());
        Ok(())
    }

    /// Tells the actors the run is over (best effort: they also exit when the learner does).
    pub fn stop_actors(&mut self) {
        self.status.stop = 1;
        self.status.sequence += 1;
        let _ = self.status_pub.send_copy(self.status);
        let _ = self.wake_actors.notify();
    }
}
