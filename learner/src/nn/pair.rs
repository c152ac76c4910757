//! Two closures at once: one on the calling thread, one on a helper thread kept for the purpose. SAC's
//! twin critics are independent networks (their own weights, optimiser, inputs in common), so their
//! forward and backward passes can run side by side; with one actor, the second core is mostly idle.
//!
//! A hand-off costs far less than spawning a thread (tens of µs): the helper spins for a short while
//! after each job, since the next one usually follows within an update, and parks after that. A job
//! the helper has not started by the time the caller's own is done runs on the caller instead: on a
//! machine busier than its cores (another run, a test suite) the helper may wait for the scheduler.
//! When that happens to more than a quarter of the jobs in a window of 64, the pair runs both closures
//! on the caller for the next 256 joins (its helper parks, leaving the cores to the others), then tries
//! again, doubling that (up to 8192) while the windows keep failing: two 2-thread learners on two cores
//! otherwise went at a tenth of one thread's speed, and a lone learner whose helper loses its core now
//! and then (to the actor, an evaluation) goes back to two threads soon after.

use std::any::Any;
use std::cell::UnsafeCell;
use std::panic::{AssertUnwindSafe, catch_unwind, resume_unwind};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU32, Ordering};
use std::thread::{self, JoinHandle};
use std::time::{Duration, Instant};

use super::{mxcsr, set_mxcsr};

const IDLE: u32 = 0;
const POSTED: u32 = 1;
/// The helper took the posted job and runs it.
const RUNNING: u32 = 2;
const DONE: u32 = 3;
const EXIT: u32 = 4;

/// How long the helper keeps spinning for the next job before it parks.
const SPIN_FOR: Duration = Duration::from_micros(300);
/// Joins over which the share the caller took back is counted.
const WINDOW: u32 = 64;
/// Joins run on the caller alone after a window with over a quarter taken back: the first time, and
/// at most (doubling while the windows after keep failing).
const ALONE_MIN: u32 = 256;
const ALONE_MAX: u32 = 8192;

/// A job lent to the helper: a closure on the caller's stack (its lifetime erased) and the caller's
/// floating-point control word, so that the helper computes exactly as the caller would.
struct Job {
    run: *mut (dyn FnMut() + Send + 'static),
    mxcsr: u32,
}

struct Slot {
    state: AtomicU32,
    sleeping: AtomicBool,
    /// The helper leaves posted jobs to the caller.
    #[cfg(test)]
    paused: AtomicBool,
    /// Written by the caller before `POSTED`, read by the helper after; the panic the other way round.
    job: UnsafeCell<Option<Job>>,
    panic: UnsafeCell<Option<Box<dyn Any + Send>>>,
}

// SAFETY: `job` and `panic` are handed over by the `state` protocol (Release stores, Acquire loads):
// only one thread touches them between two state changes.
unsafe impl Sync for Slot {}
unsafe impl Send for Slot {}

/// The helper thread and its hand-off slot.
pub struct Pair {
    slot: Arc<Slot>,
    helper: Option<JoinHandle<()>>,
    /// Joins of the current window, and how many of their jobs the caller took back.
    window: (u32, u32),
    /// Joins left to run on the caller alone (a busy machine), and how many the next failing window
    /// sends there.
    alone_left: u32,
    alone_next: u32,
    counts: JoinCounts,
}

/// How a pair's joins ran, since it was made.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct JoinCounts {
    /// Jobs the helper ran.
    pub on_helper: u64,
    /// Jobs posted but taken back by the caller, the helper not having started them.
    pub taken_back: u64,
    /// Joins run on the caller alone without posting.
    pub alone: u64,
}

impl Pair {
    pub fn new() -> Pair {
        let slot = Arc::new(Slot {
            state: AtomicU32::new(IDLE),
            sleeping: AtomicBool::new(false),
            #[cfg(test)]
            paused: AtomicBool::new(false),
            job: UnsafeCell::new(None),
            panic: UnsafeCell::new(None),
        });
        let theirs = Arc::clone(&slot);
        let helper = thread::Builder::new()
            .name("prc-pair".into())
            .spawn(move || serve(&theirs))
            .expect("spawn the learner's helper thread");
        Pair {
            slot,
            helper: Some(helper),
            window: (0, 0),
            alone_left: 0,
            alone_next: ALONE_MIN,
            counts: JoinCounts::default(),
        }
    }

    /// How the joins so far ran.
    pub fn counts(&self) -> JoinCounts {
        self.counts
    }

    /// Runs `here` on this thread and `there` on the helper, and returns both results once both are
    /// done. A panic in either is raised here, after both have finished. (`&mut`: one job at a time.)
    pub fn join<A, B: Send>(
        &mut self,
        here: impl FnOnce() -> A,
        there: impl FnOnce() -> B + Send,
    ) -> (A, B) {
        if self.alone_left > 0 {
            self.alone_left -= 1;
            self.counts.alone += 1;
            return (here(), there());
        }
        let mut there = Some(there);
        let mut result = None;
        let mut task = || result = Some((there.take().expect("runs once"))());
        let task: &mut (dyn FnMut() + Send + '_) = &mut task;
        // SAFETY: only the lifetime is erased; this frame does not end before the job is withdrawn or
        // done: by `Wait` while `here` unwinds, by the take-back or `await_done` below otherwise.
        let run: *mut (dyn FnMut() + Send + 'static) = unsafe { std::mem::transmute(task) };
        // SAFETY: the slot is IDLE, so the helper does not read `job` now.
        unsafe {
            *self.slot.job.get() = Some(Job {
                run,
                mxcsr: mxcsr(),
            })
        };
        self.slot.state.store(POSTED, Ordering::SeqCst);
        if self.slot.sleeping.load(Ordering::SeqCst) {
            self.helper.as_ref().expect("alive").thread().unpark();
        }
        let wait = Wait(&self.slot);
        let mine = here();
        std::mem::forget(wait);
        let taken_back = self.slot.take_back();
        self.count(taken_back);
        if taken_back {
            // The helper had not started it: run it here (a panic in it unwinds from here).
            // SAFETY: taken back from POSTED, so the helper never reads `job`.
            let job = unsafe { (*self.slot.job.get()).take() }.expect("a posted job");
            // SAFETY: `task` lives in this frame.
            unsafe { (*job.run)() };
        } else {
            self.slot.await_done();
            // SAFETY: the helper has stored DONE, after which it touches neither field.
            if let Some(payload) = unsafe { (*self.slot.panic.get()).take() } {
                resume_unwind(payload);
            }
        }
        (mine, result.expect("the job ran"))
    }

    /// Counts a posted job; a window with over a quarter taken back sends the next joins to the caller.
    fn count(&mut self, taken_back: bool) {
        if taken_back {
            self.counts.taken_back += 1;
        } else {
            self.counts.on_helper += 1;
        }
        let (joins, back) = &mut self.window;
        *joins += 1;
        *back += taken_back as u32;
        if *joins == WINDOW {
            if *back * 4 > WINDOW {
                self.alone_left = self.alone_next;
                self.alone_next = (2 * self.alone_next).min(ALONE_MAX);
            } else {
                self.alone_next = ALONE_MIN;
            }
            self.window = (0, 0);
        }
    }

    /// Tests: the helper takes no job until `paused` is cleared.
    #[cfg(test)]
    fn pause_helper(&self) {
        self.slot.paused.store(true, Ordering::SeqCst);
    }
}

impl Slot {
    /// Tests can pause the helper; it never is otherwise.
    fn paused(&self) -> bool {
        #[cfg(test)]
        return self.paused.load(Ordering::Relaxed);
        #[cfg(not(test))]
        false
    }

    /// Takes a posted job back before the helper starts it (the slot is then IDLE again).
    fn take_back(&self) -> bool {
        self.state
            .compare_exchange(POSTED, IDLE, Ordering::AcqRel, Ordering::Acquire)
            .is_ok()
    }

    /// Waits until the helper has finished the job it took, then leaves the slot IDLE.
    fn await_done(&self) {
        let mut spins = 0u32;
        while self.state.load(Ordering::Acquire) != DONE {
            spins += 1;
            if spins < 4096 {
                std::hint::spin_loop();
            } else {
                // The helper was descheduled mid-job: give this core away meanwhile.
                thread::yield_now();
            }
        }
        self.state.store(IDLE, Ordering::Release);
    }
}

impl Default for Pair {
    fn default() -> Self {
        Pair::new()
    }
}

impl Drop for Pair {
    fn drop(&mut self) {
        let c = self.counts;
        tracing::debug!(
            on_helper = c.on_helper,
            taken_back = c.taken_back,
            alone = c.alone,
            "learner helper thread: how its jobs ran"
        );
        self.slot.state.store(EXIT, Ordering::SeqCst);
        if let Some(helper) = self.helper.take() {
            helper.thread().unpark();
            let _ = helper.join();
        }
    }
}

/// While `here` unwinds: withdraws the posted job, or waits until the helper has finished it, so that
/// the closure it borrows outlives its use.
struct Wait<'a>(&'a Slot);

impl Drop for Wait<'_> {
    fn drop(&mut self) {
        if self.0.take_back() {
            // SAFETY: taken back from POSTED, so the helper never reads `job`.
            unsafe { (*self.0.job.get()).take() };
        } else {
            self.0.await_done();
        }
    }
}

fn serve(slot: &Slot) {
    loop {
        let since = Instant::now();
        loop {
            match slot.state.load(Ordering::Acquire) {
                POSTED
                    if !slot.paused()
                        && slot
                            .state
                            .compare_exchange(POSTED, RUNNING, Ordering::AcqRel, Ordering::Acquire)
                            .is_ok() =>
                {
                    break;
                }
                EXIT => return,
                _ if since.elapsed() < SPIN_FOR => std::hint::spin_loop(),
                _ => {
                    slot.sleeping.store(true, Ordering::SeqCst);
                    if slot.state.load(Ordering::SeqCst) == IDLE {
                        thread::park_timeout(Duration::from_millis(100));
                    }
                    slot.sleeping.store(false, Ordering::SeqCst);
                }
            }
        }
        // SAFETY: POSTED was stored after `job` was written, and this thread moved it to RUNNING, so
        // the caller waits for DONE before its closure goes away.
        unsafe {
            let job = (*slot.job.get()).take().expect("a posted job");
            let saved = mxcsr();
            set_mxcsr(job.mxcsr);
            let outcome = catch_unwind(AssertUnwindSafe(|| (*job.run)()));
            set_mxcsr(saved);
            *slot.panic.get() = outcome.err();
        }
        slot.state.store(DONE, Ordering::Release);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn both_closures_run_and_return_their_results() {
        let mut pair = Pair::new();
        let mut left = vec![0u64; 1000];
        let mut right = vec![0u64; 1000];
        let mut on_helper = 0;
        for round in 0..200u64 {
            let (a, b) = pair.join(
                || {
                    left.iter_mut().for_each(|x| *x += round);
                    // Time for the helper to take its job (else the caller runs it).
                    thread::sleep(Duration::from_micros(200));
                    left.iter().sum::<u64>()
                },
                || {
                    right.iter_mut().for_each(|x| *x += 2 * round);
                    thread::current().name().map(str::to_owned)
                },
            );
            assert_eq!(a, 1000 * (0..=round).sum::<u64>());
            on_helper += (b.as_deref() == Some("prc-pair")) as u32;
        }
        assert!(right.iter().all(|&x| x == 2 * (0..200u64).sum::<u64>()));
        assert!(on_helper > 0, "the helper ran none of the jobs");
    }

    #[test]
    fn a_job_the_helper_has_not_started_runs_on_the_caller() {
        let mut pair = Pair::new();
        pair.pause_helper();
        let here = thread::current().id();
        for round in 0..20u32 {
            let (a, (b, ran_on)) = pair.join(|| round, || (2 * round, thread::current().id()));
            assert_eq!((a, b), (round, 2 * round));
            assert_eq!(ran_on, here);
        }
        let caught = catch_unwind(AssertUnwindSafe(|| {
            pair.join(|| 1, || -> u32 { panic!("job failed") })
        }));
        assert_eq!(
            caught.expect_err("raised").downcast_ref::<&str>(),
            Some(&"job failed")
        );
        // A panic on the caller's side withdraws the job it posted.
        let caught = catch_unwind(AssertUnwindSafe(|| {
            pair.join(|| -> u32 { panic!("here failed") }, || 5)
        }));
        assert!(caught.is_err());
        pair.slot.paused.store(false, Ordering::SeqCst);
        assert_eq!(pair.join(|| 2, || 3), (2, 3));
    }

    #[test]
    fn a_window_of_jobs_taken_back_sends_the_next_joins_to_the_caller_alone() {
        let mut pair = Pair::new();
        // A window of joins. With the helper running, the caller's job waits (up to 2 s) for the
        // helper to start its own, so that the window passes however loaded the machine is; a paused
        // helper starts none, and the caller takes every job back.
        let posted = |pair: &mut Pair| {
            let live = !pair.slot.paused.load(Ordering::SeqCst);
            for _ in 0..WINDOW {
                let started = AtomicBool::new(false);
                pair.join(
                    || {
                        let t0 = Instant::now();
                        while live
                            && !started.load(Ordering::SeqCst)
                            && t0.elapsed() < Duration::from_secs(2)
                        {
                            thread::yield_now();
                        }
                    },
                    || {
                        started.store(true, Ordering::SeqCst);
                        thread::current().name().map(str::to_owned)
                    },
                );
            }
        };
        let alone = |pair: &mut Pair| {
            let before = pair.counts().alone;
            // The joins run alone now are the ones counted so.
            while pair.alone_left > 0 {
                pair.join(|| (), || ());
            }
            pair.counts().alone - before
        };
        pair.pause_helper();
        posted(&mut pair);
        assert_eq!(pair.counts().taken_back, WINDOW as u64);
        assert_eq!(alone(&mut pair), ALONE_MIN as u64);
        // Still failing: twice as long.
        posted(&mut pair);
        assert_eq!(alone(&mut pair), 2 * ALONE_MIN as u64);
        // The helper back: jobs go to it (on a busy machine after a few windows, maybe), and after a
        // window that passed the next failure waits the shortest again.
        pair.slot.paused.store(false, Ordering::SeqCst);
        let mut windows = 3;
        loop {
            posted(&mut pair);
            windows += 1;
            if pair.alone_left == 0 {
                break;
            }
            alone(&mut pair);
            assert!(
                windows < 100,
                "the helper never came back: {:?}",
                pair.counts()
            );
        }
        assert!(pair.counts().on_helper > 0);
        pair.pause_helper();
        posted(&mut pair);
        assert_eq!(alone(&mut pair), ALONE_MIN as u64);
        let c = pair.counts();
        assert_eq!(
            c.on_helper + c.taken_back,
            windows * WINDOW as u64,
            "every posted job counted once"
        );
    }

    #[test]
    fn a_panic_on_the_helper_reaches_the_caller_and_the_pair_still_works() {
        let mut pair = Pair::new();
        let caught = catch_unwind(AssertUnwindSafe(|| {
            pair.join(
                || thread::sleep(Duration::from_micros(200)),
                || -> u32 { panic!("helper job failed") },
            )
        }));
        let payload = caught.expect_err("the helper's panic is raised");
        assert_eq!(payload.downcast_ref::<&str>(), Some(&"helper job failed"));
        assert_eq!(pair.join(|| 2, || 3), (2, 3));
    }

    #[test]
    #[cfg(target_arch = "x86_64")]
    fn the_helper_computes_under_the_callers_floating_point_flags() {
        let mut pair = Pair::new();
        let tiny = f32::MIN_POSITIVE;
        let halve = |x: f32| std::hint::black_box(x) * 0.5;
        let (_, without) = pair.join(|| (), || halve(tiny));
        assert!(without > 0.0, "subnormal kept by default");
        let _flush = super::super::FlushSubnormals::on();
        let (_, with) = pair.join(|| (), || halve(tiny));
        assert_eq!(with, 0.0, "flushed as on the caller");
    }
}
