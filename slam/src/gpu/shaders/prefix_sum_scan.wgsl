// prefix_sum_scan: exclusive prefix sum of u32 within blocks of WORKGROUP_SIZE (256) elements,
// one element per thread, one block per workgroup (2D grid, see global_index). Scans in place
// and writes each block's total to block_sums[block]; the host scans block_sums the same way
// (recursively) and prefix_sum_add adds them back, so any length works. A Hillis-Steele scan in
// workgroup memory: no subgroup operations, so no assumption about the subgroup size.
// CPU reference: an exclusive running sum (slam/src/gpu/sort.rs tests).

@group(0) @binding(0) var<uniform> u: CountParams;
@group(0) @binding(1) var<storage, read_write> data: array<u32>;
@group(0) @binding(2) var<storage, read_write> block_sums: array<u32>;

var<workgroup> scratch: array<u32, WORKGROUP_SIZE>;

@compute @workgroup_size(WORKGROUP_SIZE)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) lidx: u32) {
    let block = wid.x + wid.y * nwg.x;
    let i = block * WORKGROUP_SIZE + lidx;
    var own = 0u;
    if i < u.n {
        own = data[i];
    }
    var running = own;
    scratch[lidx] = running;
    workgroupBarrier();
    for (var offset = 1u; offset < WORKGROUP_SIZE; offset *= 2u) {
        var add = 0u;
        if lidx >= offset {
            add = scratch[lidx - offset];
        }
        workgroupBarrier();
        running += add;
        scratch[lidx] = running;
        workgroupBarrier();
    }
    if i < u.n {
        data[i] = running - own;
    }
    // The 2D grid can have spare workgroups past the last block.
    if lidx == WORKGROUP_SIZE - 1u && block * WORKGROUP_SIZE < u.n {
        block_sums[block] = running;
    }
}
