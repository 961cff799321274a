//! What the afl binaries share: running a target under afl.rs (persistent mode, a panic
//! aborts so afl records a crash) and an allocator that aborts on any single allocation over
//! a limit, so an input that makes a parser allocate far more than it holds is a finding too.

use std::alloc::{GlobalAlloc, Layout, System};
use std::io::Write;
use std::sync::atomic::{AtomicUsize, Ordering};

/// The default allocation limit, MiB (`SCOUT_FUZZ_MALLOC_LIMIT_MB` overrides it): the targets
/// draw sessions of at most 1024 × 1024 pixels and afl's inputs are at most 1 MiB, so nothing
/// legitimate comes near it.
pub const DEFAULT_MALLOC_LIMIT_MB: usize = 64;

static LIMIT_BYTES: AtomicUsize = AtomicUsize::new(DEFAULT_MALLOC_LIMIT_MB << 20);

/// The system allocator, aborting on a single allocation over the limit.
pub struct CappedAllocator;

fn check(size: usize) {
    if size > LIMIT_BYTES.load(Ordering::Relaxed) {
        // No formatting: it would allocate, inside the allocator.
        let _ = std::io::stderr().write_all(b"scout-fuzz: an allocation exceeds the limit\n");
        std::process::abort();
    }
}

// SAFETY: every method forwards to `System` with the caller's arguments unchanged; the limit
// check only reads a size and may abort.
#[allow(unsafe_code)]
unsafe impl GlobalAlloc for CappedAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        check(layout.size());
        // SAFETY: the caller's contract for `alloc` is `System.alloc`'s.
        unsafe { System.alloc(layout) }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        check(layout.size());
        // SAFETY: as `alloc`.
        unsafe { System.alloc_zeroed(layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        check(new_size);
        // SAFETY: as `alloc`; `ptr` and `layout` come from this allocator, which is `System`'s.
        unsafe { System.realloc(ptr, layout, new_size) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: `ptr` was allocated by `System` through this allocator with `layout`.
        unsafe { System.dealloc(ptr, layout) }
    }
}

/// Runs the target `name` under afl (or once on standard input, outside afl).
pub fn fuzz(name: &str) {
    if let Some(mb) = std::env::var("SCOUT_FUZZ_MALLOC_LIMIT_MB").ok().and_then(|v| v.parse::<usize>().ok()) {
        LIMIT_BYTES.store(mb << 20, Ordering::Relaxed);
    }
    let Some(target) = scout_server::fuzz_targets::target(name) else {
        eprintln!("no fuzz target {name}");
        std::process::exit(2);
    };
    afl::fuzz(true, |data: &[u8]| {
        let _ = target(data);
    });
}
