// radix_count: first step of one 4-bit LSD radix-sort pass. One thread per key,
// WORKGROUP_SIZE (256) keys per workgroup (2D grid, see global_index); each workgroup counts
// how many of its keys have each digit `(key >> shift) & 15` with workgroup-memory atomics and
// writes counts[digit * num_blocks + block]. That digit-major layout makes the exclusive prefix
// sum of `counts` the scatter offset of every (digit, block) pair.
// CPU reference: a stable sort by key (slam/src/gpu/sort.rs tests).

@group(0) @binding(0) var<uniform> u: RadixParams;
@group(0) @binding(1) var<storage, read> keys: array<u32>;
@group(0) @binding(2) var<storage, read_write> counts: array<u32>;

var<workgroup> histogram: array<atomic<u32>, RADIX>;

@compute @workgroup_size(WORKGROUP_SIZE)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) lidx: u32) {
    let block = wid.x + wid.y * nwg.x;
    if lidx < RADIX {
        atomicStore(&histogram[lidx], 0u);
    }
    workgroupBarrier();
    let i = block * WORKGROUP_SIZE + lidx;
    if i < u.n {
        let digit = (keys[i] >> u.shift) & (RADIX - 1u);
        atomicAdd(&histogram[digit], 1u);
    }
    workgroupBarrier();
    if lidx < RADIX && block < u.num_blocks {
        counts[lidx * u.num_blocks + block] = atomicLoad(&histogram[lidx]);
    }
}
