//! When a run's periodic work is due (the idea of Sample Factory's periodic callbacks): evaluation and
//! checkpoints every so many steps, metrics and a wall-clock checkpoint every so many seconds, so that a
//! `kill -9` loses at most about a minute of work. The online run's `Schedule` is built of these; the
//! offline run uses the clock alone between its evaluations.

use std::time::{Duration, Instant};

/// Due at multiples of `every` env steps.
#[derive(Clone, Copy, Debug)]
pub struct EverySteps {
    next: u64,
    every: u64,
}

impl EverySteps {
    /// First due at `first`.
    pub fn from(first: u64, every: u64) -> EverySteps {
        EverySteps { next: first, every }
    }

    /// First due at the multiple after `done` steps (a resumed run's).
    pub fn after(done: u64, every: u64) -> EverySteps {
        EverySteps::from((done / every + 1) * every, every)
    }

    /// The env steps at which it is due next.
    pub fn next(&self) -> u64 {
        self.next
    }

    /// Whether it is due at `steps`; a due one moves on by one period.
    pub fn due(&mut self, steps: u64) -> bool {
        let due = steps >= self.next;
        if due {
            self.next += self.every;
        }
        due
    }
}

/// Due every `every` of wall time, counted from the last time it was.
#[derive(Clone, Copy, Debug)]
pub struct EverySeconds {
    last: Instant,
    every: Duration,
}

impl EverySeconds {
    pub fn new(every: Duration) -> EverySeconds {
        EverySeconds {
            last: Instant::now(),
            every,
        }
    }

    pub fn due(&mut self) -> bool {
        let due = self.last.elapsed() >= self.every;
        if due {
            self.reset();
        }
        due
    }

    /// The work was done now by other means: the period counts from here.
    pub fn reset(&mut self) {
        self.last = Instant::now();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_step_schedule_is_due_once_per_period_and_resumes_at_the_next_multiple() {
        let mut e = EverySteps::from(0, 1000);
        let due: Vec<u64> = (0..3500).step_by(250).filter(|&s| e.due(s)).collect();
        assert_eq!(due, vec![0, 1000, 2000, 3000]);
        let mut r = EverySteps::after(2500, 1000);
        assert!(!r.due(2999));
        assert!(r.due(3001));
        assert!(!r.due(3500));
    }

    #[test]
    fn a_clock_schedule_waits_its_period() {
        let mut c = EverySeconds::new(Duration::from_millis(30));
        assert!(!c.due());
        std::thread::sleep(Duration::from_millis(40));
        assert!(c.due());
        assert!(!c.due());
    }
}
