//! SAC's rate limiter, the idea of Reverb's sample-to-insert ratio: updates are due at `replay_ratio` per
//! env step after the warm-up, and each actor may run only so far ahead of the updates made, so that
//! the replay ratio holds whatever the actors' and the learner's speeds.
//!
//! In lockstep (the default; `train --async` turns it off) the allowance instead ends at the row whose
//! updates publish the next weights, the rows of all actors counted in one order (vector steps
//! round-robin by actor id, `prc_common::wire::lockstep_position`): every actor then steps every row
//! under the newest weights the rows before it allow, whatever the speeds, so that a run is fixed by
//! its seed.

use crate::online::config::TrainConfig;

#[derive(Clone, Copy, Debug)]
pub struct RateLimiter {
    warmup: u64,
    ratio: f64,
    /// Env steps (all actors together) before the first update may run: at least a batch, whatever
    /// the warm-up, since a batch larger than the warm-up would otherwise hold every actor back with no
    /// update ever starting.
    first_update: u64,
    /// Room for the messages in flight: two messages per actor.
    slack: u64,
    /// A resumed run without its replay log refills the buffer first (a warm-up's worth more).
    refill_extra: u64,
    actors: u64,
    budget_per_actor: u64,
    /// SAC updates between two publications of the weights.
    weights_every: u64,
    batch: u64,
    lockstep: bool,
}

impl RateLimiter {
    pub fn new(cfg: &TrainConfig, refill: bool) -> RateLimiter {
        let first_update = cfg.sac.warmup_steps.max(cfg.sac.batch_size as u64);
        RateLimiter {
            warmup: cfg.sac.warmup_steps,
            ratio: cfg.sac.replay_ratio,
            first_update,
            slack: (cfg.vector_steps_per_message * cfg.envs_per_actor * 2) as u64,
            refill_extra: if refill { first_update } else { 0 },
            actors: cfg.actors as u64,
            budget_per_actor: cfg.env_steps.div_ceil(cfg.actors as u64),
            weights_every: cfg.weights_every,
            batch: cfg.sac.batch_size as u64,
            lockstep: cfg.lockstep,
        }
    }

    /// The env steps each actor id may have taken once `updates` updates were made: by the ratio, or
    /// in lockstep its share of the budget (the order of rows limits it there, [`Self::lockstep_rows`]).
    pub fn allowed(&self, updates: u64) -> u64 {
        if self.lockstep {
            self.budget_per_actor
        } else {
            self.allowed_steps_per_actor(updates)
        }
    }

    /// Lockstep: the rows all actors together may have stepped once `env_steps` rows arrived
    /// (`replay_len` of them in the buffer) and `updates` updates were made; u64::MAX otherwise.
    pub fn lockstep_rows(&self, env_steps: u64, updates: u64, replay_len: u64) -> u64 {
        if self.lockstep {
            self.lockstep_allowed_steps(env_steps, updates, replay_len)
        } else {
            u64::MAX
        }
    }

    /// The updates due once `env_steps` env steps have arrived.
    pub fn updates_due(&self, env_steps: u64) -> u64 {
        (env_steps.saturating_sub(self.warmup) as f64 * self.ratio) as u64
    }

    /// Env steps each actor id may have taken since the run began (its base steps plus those of the
    /// incarnation now connected) once `updates` updates are made.
    pub fn allowed_steps_per_actor(&self, updates: u64) -> u64 {
        (self.first_update + (updates as f64 / self.ratio) as u64 + self.slack + self.refill_extra)
            .div_ceil(self.actors)
            .min(self.budget_per_actor)
    }

    /// Lockstep: the rows the actors together may have stepped once the learner holds `env_steps` rows
    /// (`replay_len` of them in its buffer) and has made every update they allow (`updates`). That is
    /// the first row count at which the next publication of the weights (at the next multiple of
    /// `weights_every` updates) is due, so that no weights newer than an actor's can exist before the
    /// rows ahead of it are stepped. Always above `env_steps` (or at the budget), so the two never wait
    /// on each other.
    pub fn lockstep_allowed_steps(&self, env_steps: u64, updates: u64, replay_len: u64) -> u64 {
        let next_publication = (updates / self.weights_every + 1) * self.weights_every;
        // The smallest t with updates_due(t) >= next_publication, found from a guess by the same
        // rounding updates_due uses.
        let mut t = self.warmup + (next_publication as f64 / self.ratio).ceil() as u64;
        while t > self.warmup && self.updates_due(t - 1) >= next_publication {
            t -= 1;
        }
        while self.updates_due(t) < next_publication {
            t += 1;
        }
        // No update runs before the buffer holds a batch.
        let batch_at = env_steps + self.batch.saturating_sub(replay_len);
        t.max(batch_at)
            .max(env_steps + 1)
            .min(self.budget_per_actor * self.actors)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use prc_common::env::{EnvId, Task, Variant};
    use prc_common::wire::Algo;

    #[test]
    fn the_limiter_lets_actors_run_a_warm_up_and_the_ratio_ahead_of_the_updates() {
        let mut cfg = TrainConfig::new(EnvId::new(Task::Hopper, Variant::V5), Algo::Sac);
        cfg.actors = 2;
        cfg.envs_per_actor = 1;
        cfg.vector_steps_per_message = 8;
        cfg.env_steps = 100_000;
        cfg.sac.warmup_steps = 5_000;
        cfg.sac.batch_size = 256;
        cfg.sac.replay_ratio = 0.5;
        let limiter = RateLimiter::new(&cfg, false);
        // (5000 + 0 + 16) / 2 actors.
        assert_eq!(limiter.allowed_steps_per_actor(0), 2508);
        // 1000 updates at ratio 0.5 are 2000 env steps.
        assert_eq!(limiter.allowed_steps_per_actor(1000), 3508);
        assert_eq!(limiter.allowed_steps_per_actor(1_000_000), 50_000);
        assert_eq!(limiter.updates_due(4_000), 0);
        assert_eq!(limiter.updates_due(7_001), 1000);
        // A refill adds a warm-up's worth.
        assert_eq!(
            RateLimiter::new(&cfg, true).allowed_steps_per_actor(0),
            5008
        );
    }

    #[test]
    fn in_lockstep_the_actor_may_step_to_where_the_next_weights_are_due() {
        let mut cfg = TrainConfig::new(EnvId::new(Task::Hopper, Variant::V5), Algo::Sac);
        cfg.actors = 1;
        cfg.env_steps = 100_005;
        cfg.weights_every = 10;
        cfg.sac.warmup_steps = 1_000;
        cfg.sac.batch_size = 256;
        cfg.sac.replay_ratio = 1.0;
        cfg.lockstep = true;
        let limiter = RateLimiter::new(&cfg, false);
        // Fresh: updates 1..=10 are due at rows 1001..=1010, and the 10th publishes.
        assert_eq!(limiter.lockstep_allowed_steps(0, 0, 0), 1010);
        assert_eq!(limiter.lockstep_allowed_steps(1010, 10, 1010), 1020);
        // A resumed learner at 13 updates publishes next at 20.
        assert_eq!(limiter.lockstep_allowed_steps(1013, 13, 1013), 1020);
        // A buffer refilling from empty holds no batch before 256 more rows.
        assert_eq!(limiter.lockstep_allowed_steps(5000, 4000, 0), 5256);
        // The budget caps it.
        assert_eq!(
            limiter.lockstep_allowed_steps(99_991, 98_991, 99_991),
            100_000
        );
        assert_eq!(
            limiter.lockstep_allowed_steps(100_001, 99_001, 100_001),
            100_005
        );
        // Two actors: the same rows in all, counted in the learner's order; each may take its share.
        cfg.actors = 2;
        let two = RateLimiter::new(&cfg, false);
        assert_eq!(two.lockstep_rows(1010, 10, 1010), 1020);
        assert_eq!(two.allowed(10), 50_003);
        assert_eq!(
            two.lockstep_allowed_steps(100_001, 99_001, 100_001),
            100_006
        );
        cfg.actors = 1;
        cfg.lockstep = false;
        assert_eq!(
            RateLimiter::new(&cfg, false).lockstep_rows(0, 0, 0),
            u64::MAX
        );
        cfg.lockstep = true;
        // Half a replay ratio: 2 rows an update, 20 rows a publication.
        cfg.sac.replay_ratio = 0.5;
        let half = RateLimiter::new(&cfg, false);
        assert_eq!(half.lockstep_allowed_steps(1020, 10, 1020), 1040);
        assert_eq!(half.updates_due(1040), 20);
        assert_eq!(half.updates_due(1039), 19);
        // Three updates a row: from 12, the publication at 20 is due at row 1007 (21 updates).
        cfg.sac.replay_ratio = 3.0;
        let triple = RateLimiter::new(&cfg, false);
        assert_eq!(triple.lockstep_allowed_steps(1004, 12, 1004), 1007);
    }
}
