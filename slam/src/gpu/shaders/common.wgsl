// common: helpers shared by every kernel. The host prepends this file (after a block of `const`
// declarations generated from the Rust constants in slam/src/gpu/types.rs, so the two sides
// cannot drift) to each kernel's source; there is no WGSL import mechanism in naga.

// The camera of one view. Scalars only, so the uniform layout has no vec3 padding surprises;
// the rotation is camera_from_world's, row-major.
struct Camera {
    r00: f32, r01: f32, r02: f32,
    r10: f32, r11: f32, r12: f32,
    r20: f32, r21: f32, r22: f32,
    t0: f32, t1: f32, t2: f32,
    fx: f32, fy: f32, cx: f32, cy: f32,
    width: u32, height: u32, tiles_x: u32, tiles_y: u32,
    num_splats: u32, _pad0: u32, _pad1: u32, _pad2: u32,
}

// The uniform of a kernel over `n` elements with nothing else to know (gather, prefix sums, tile
// ranges); 16 bytes like every uniform.
struct CountParams {
    n: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

// The uniform of one radix-sort pass: `n` keys, the digit's bit `shift`, `num_blocks` blocks of
// per-workgroup counts.
struct RadixParams {
    n: u32,
    shift: u32,
    num_blocks: u32,
    _pad: u32,
}

// The uniform of the per-pixel rasteriser kernels: image and tile-grid size.
struct ImageParams {
    width: u32,
    height: u32,
    tiles_x: u32,
    tiles_y: u32,
}

// WGSL has no isnan/isinf, and a compiler may assume arithmetic never produces NaN, so test the
// exponent bits directly.
fn is_finite(x: f32) -> bool {
    return (bitcast<u32>(x) & 0x7f800000u) != 0x7f800000u;
}

// 1D kernels are dispatched as a 2D grid of workgroups (x fastest) because one dimension is
// limited to 65535 workgroups.
fn global_index(wid: vec3<u32>, nwg: vec3<u32>, lidx: u32) -> u32 {
    return (wid.x + wid.y * nwg.x) * WORKGROUP_SIZE + lidx;
}

fn camera_rotation(c: Camera) -> mat3x3<f32> {
    // mat3x3 takes columns.
    return mat3x3<f32>(vec3<f32>(c.r00, c.r10, c.r20), vec3<f32>(c.r01, c.r11, c.r21), vec3<f32>(c.r02, c.r12, c.r22));
}
