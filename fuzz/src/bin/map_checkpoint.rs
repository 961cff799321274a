//! afl binary for the `map_checkpoint` target (`scout_server::fuzz_targets`).

#[global_allocator]
static ALLOCATOR: scout_fuzz::CappedAllocator = scout_fuzz::CappedAllocator;

fn main() {
    scout_fuzz::fuzz("map_checkpoint");
}
