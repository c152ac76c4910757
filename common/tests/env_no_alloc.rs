//! The env hot path allocates nothing: a counting global allocator sees zero allocations across
//! thousands of vectorised steps, auto-resets included. (Its own test binary: the allocator is global.)

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

use prc_common::env::{EnvId, VecEnv};

struct Counting;
static ALLOCATIONS: AtomicUsize = AtomicUsize::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn vectorised_steps_allocate_nothing() {
    for name in ["hopper-v5", "walker2d-d4rl", "halfcheetah-v5"] {
        let id: EnvId = name.parse().unwrap();
        let mut venv = VecEnv::new(id, 8, 0).unwrap();
        let mut actions = vec![0.0f32; 8 * venv.act_dim()];
        let mut resets = 0;
        let before = ALLOCATIONS.load(Ordering::Relaxed);
        for t in 0..1500 {
            for (k, a) in actions.iter_mut().enumerate() {
                *a = ((t * 7 + k * 13) % 17) as f32 / 8.5 - 1.0;
            }
            venv.step(&actions).unwrap();
            resets += venv.outcomes().iter().filter(|o| o.done()).count();
        }
        let allocated = ALLOCATIONS.load(Ordering::Relaxed) - before;
        assert!(resets > 0, "{name}: the loop must cover auto-resets");
        assert_eq!(
            allocated, 0,
            "{name}: {allocated} allocations in 12000 env steps"
        );
    }
}
