// per_element: the entry point of a kernel with one thread per element, WORKGROUP_SIZE (256) per
// workgroup (2D grid, see global_index). It calls the kernel's `element(k)` for k < u.n, so the
// kernel declares a uniform `u` with a field `n` and that function, and nothing else of its own.

@compute @workgroup_size(WORKGROUP_SIZE)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) lidx: u32) {
    let k = global_index(wid, nwg, lidx);
    if k < u.n {
        element(k);
    }
}
