//! afl binary for the `session_options` target (`scout_server::fuzz_targets`).

#[global_allocator]
static ALLOCATOR: scout_fuzz::CappedAllocator = scout_fuzz::CappedAllocator;

fn main() {
    scout_fuzz::fuzz("session_options");
}
