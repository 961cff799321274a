// gather: out[k] = src[index[k]], one thread per output element, WORKGROUP_SIZE (256) per
// workgroup (2D grid, see global_index). Puts the per-splat tile counts into depth order before
// their prefix sum, so intersections come out front to back within every tile.

@group(0) @binding(0) var<uniform> u: CountParams;
@group(0) @binding(1) var<storage, read> src: array<u32>;
@group(0) @binding(2) var<storage, read> index: array<u32>;
@group(0) @binding(3) var<storage, read_write> out: array<u32>;

@compute @workgroup_size(WORKGROUP_SIZE)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) lidx: u32) {
    let k = global_index(wid, nwg, lidx);
    if k < u.n {
        out[k] = src[index[k]];
    }
}
