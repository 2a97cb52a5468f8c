//! The rollout records transitions without allocating per decision step: once its buffers
//! have grown, a recording episode allocates a bounded number of times per flight, not per
//! step. A counting global allocator (this test binary's own) measures it.

// A global allocator is unsafe to implement; this one only forwards to the system's.
#![allow(unsafe_code, clippy::unwrap_used)]

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use skysep_sim::model::{NetSpec, random_weights, to_safetensors};
use skysep_sim::policy::{ActionMode, Policy, Ppoa2cPolicy, Ppoa2cWeights};
use skysep_sim::rollout::Runner;
use skysep_sim::{Env, Scenario, seed};

struct Counting;

static ALLOCS: AtomicU64 = AtomicU64::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        unsafe { System.dealloc(p, l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
        unsafe { System.realloc(p, l, n) }
    }
}

#[global_allocator]
static A: Counting = Counting;

#[test]
fn a_recording_episode_allocates_per_flight_not_per_step() {
    let sc = Arc::new(Scenario::frisco());
    let configs = vec![sc.config("X").unwrap(), sc.config("Y").unwrap()];
    let mut env = Env::new(Arc::clone(&sc), configs);
    let bytes = to_safetensors(&random_weights(NetSpec::default(), 1), 0).unwrap();
    let w = Arc::new(Ppoa2cWeights::from_safetensors(&bytes).unwrap());
    let mut policies: Vec<Box<dyn Policy>> = (0..2)
        .map(|_| Box::new(Ppoa2cPolicy::new(Arc::clone(&w), ActionMode::Sample)) as Box<dyn Policy>)
        .collect();
    let mut runner = Runner::default();
    // Warm-up: the runner's and the policies' buffers grow to their working size.
    for e in 0..3 {
        runner.run_recording(
            &mut env,
            &mut policies,
            &[true, true],
            e,
            seed::train_episode(0, e),
        );
    }
    let before = ALLOCS.load(Ordering::Relaxed);
    let (rec, out) = runner.run_recording(
        &mut env,
        &mut policies,
        &[true, true],
        3,
        seed::train_episode(0, 3),
    );
    let allocs = ALLOCS.load(Ordering::Relaxed) - before;
    let rows: usize = out.iter().map(|t| t.len()).sum();
    let flights: usize = out.iter().map(|t| t.flight_count()).sum();
    println!(
        "{allocs} allocations for {rows} recorded transitions of {flights} flights in {} steps",
        rec.steps
    );
    // (An aircraft removed by an NMAC before it ever acted has no rows, hence "most".)
    assert!(rows > 500 && flights > 15, "{rows} rows, {flights} flights");
    assert!(rec.steps >= 300, "{} steps", rec.steps);
    // The episode's output columns grow by doubling (2 fleets x 8 columns, ~log2(rows) times
    // each) and the record's own vectors are a few dozen: ~280 here. One more allocation per
    // decision step would add rec.steps (360) and fail this.
    assert!(
        allocs < 400,
        "{allocs} allocations for {rows} transitions in {} steps: something allocates per step",
        rec.steps
    );
}
