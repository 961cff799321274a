// prefix_sum_add: the second half of the multi-block prefix sum. One thread per element,
// WORKGROUP_SIZE (256) per workgroup, one workgroup per block of prefix_sum_scan: adds the
// scanned total of all earlier blocks to each element of the block.

@group(0) @binding(0) var<uniform> u: CountParams;
@group(0) @binding(1) var<storage, read_write> data: array<u32>;
@group(0) @binding(2) var<storage, read> block_offsets: array<u32>;

@compute @workgroup_size(WORKGROUP_SIZE)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) lidx: u32) {
    let block = wid.x + wid.y * nwg.x;
    let i = block * WORKGROUP_SIZE + lidx;
    if i < u.n {
        data[i] += block_offsets[block];
    }
}
