#![allow(dead_code)] // each allocation test uses its own part of these helpers
//! The counting global allocator of the allocation tests (`tests/*_alloc.rs`), which install it
//! with `#[global_allocator] static A: alloc_count::Counting = alloc_count::Counting;` (the
//! file is included as `#[path = "common/alloc_count.rs"] mod alloc_count;`, so the tests of
//! the maths alone need nothing of the runtime's).
//!
//! Two counts: per thread, so the test harness's own threads cannot disturb a count
//! ([`allocations_during`]); and process-wide while switched on, for code whose allocations
//! could happen on a thread of a library's ([`process_allocations_during`]).

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

pub struct Counting;

thread_local! {
    static ALLOCATIONS: Cell<u64> = const { Cell::new(0) };
}
static PROCESS_COUNTING: AtomicBool = AtomicBool::new(false);
static PROCESS_ALLOCATIONS: AtomicU64 = AtomicU64::new(0);

fn count() {
    // `try_with`: the allocator also runs while thread-locals are being torn down.
    let _ = ALLOCATIONS.try_with(|c| c.set(c.get() + 1));
    if PROCESS_COUNTING.load(Ordering::Relaxed) {
        PROCESS_ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
    }
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        count();
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        count();
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

/// Allocations made on this thread so far.
pub fn allocations() -> u64 {
    ALLOCATIONS.with(Cell::get)
}

/// The allocations `f` makes on this thread.
pub fn allocations_during(f: impl FnOnce()) -> u64 {
    let before = allocations();
    f();
    allocations() - before
}

/// What `f` returns and the allocations made on every thread of the process while it ran.
pub fn process_allocations_during<R>(f: impl FnOnce() -> R) -> (R, u64) {
    let before = PROCESS_ALLOCATIONS.load(Ordering::SeqCst);
    PROCESS_COUNTING.store(true, Ordering::SeqCst);
    let r = f();
    PROCESS_COUNTING.store(false, Ordering::SeqCst);
    (r, PROCESS_ALLOCATIONS.load(Ordering::SeqCst) - before)
}
