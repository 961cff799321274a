//! afl binary for the `create_session` target (`scout_server::fuzz_targets`).

#[global_allocator]
static ALLOCATOR: scout_fuzz::CappedAllocator = scout_fuzz::CappedAllocator;

fn main() {
    scout_fuzz::fuzz("create_session");
}
