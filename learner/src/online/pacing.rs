//! SAC's rate limiter, the idea of Reverb's sample-to-insert ratio: updates are due at `replay_ratio` per
//! env step after the warm-up, and each actor may run only so far ahead of the updates made, so that
//! the replay ratio holds whatever the actors' and the learner's speeds.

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
}
