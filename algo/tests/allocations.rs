//! Training steps of the small networks allocate nothing once their buffers have grown to the
//! minibatch: counted by a global allocator that tallies the allocations of each thread.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use candle_core::DType;
use mscv_algo::data::{synthetic_batch, transitions_from_batch, windows_from_batch};
use mscv_algo::policy::PolicyDensity;
use mscv_algo::{AlgoConfig, Learner, ModelTrainer, ValueTrainer};

struct Counting;

thread_local! {
    static ALLOCATIONS: Cell<u64> = const { Cell::new(0) };
}

// SAFETY: forwards to the system allocator; the counter is a const-initialized thread local
// without a destructor, so touching it never allocates or recurses.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.with(|a| a.set(a.get() + 1));
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        ALLOCATIONS.with(|a| a.set(a.get() + 1));
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn allocations_during(f: impl FnOnce()) -> u64 {
    let before = ALLOCATIONS.with(|a| a.get());
    f();
    ALLOCATIONS.with(|a| a.get()) - before
}

#[test]
fn steady_state_value_and_model_steps_allocate_nothing() {
    // without AVX-512 the products fall back to matrixmultiply and gemm, which allocate their
    // packing buffers on every call
    #[cfg(target_arch = "x86_64")]
    if !std::arch::is_x86_feature_detected!("avx512f") {
        eprintln!("skipped: this CPU has no AVX-512, the allocation-free kernels do not run");
        return;
    }
    let cfg = AlgoConfig::default();
    let learner = Learner::new(cfg.clone(), 11, 3, 0).unwrap();
    let batch = synthetic_batch(learner.policy(), 0, 3000, 1).unwrap();
    let density = PolicyDensity::from_policy(learner.policy()).unwrap();
    let transitions = transitions_from_batch(&batch);
    let mut values = ValueTrainer::new(&cfg, 11, DType::F32, 2).unwrap();
    let mb = cfg.value.minibatch;
    let rows = |i: usize| {
        (i * mb) % (transitions.count() - mb)..(i * mb) % (transitions.count() - mb) + mb
    };
    for i in 0..3 {
        values
            .train_step_rows(&transitions, rows(i), &density)
            .unwrap();
    }
    let n = allocations_during(|| {
        for i in 3..23 {
            values
                .train_step_rows(&transitions, rows(i), &density)
                .unwrap();
        }
    });
    assert_eq!(n, 0, "20 off-policy value steps allocated {n} times");

    let mut windows = windows_from_batch(&batch, cfg.model.window);
    let keep = cfg.model.minibatch;
    let k = windows.k;
    windows.obs.truncate(keep * (k + 1) * 11);
    windows.actions.truncate(keep * k * 3);
    windows.rewards.truncate(keep * k);
    let mut models = ModelTrainer::new(&cfg, 11, 3, DType::F32, 3).unwrap();
    for _ in 0..2 {
        models.train_step(&windows).unwrap();
    }
    let n = allocations_during(|| {
        for _ in 0..5 {
            models.train_step(&windows).unwrap();
        }
    });
    assert_eq!(n, 0, "5 model steps allocated {n} times");
}
