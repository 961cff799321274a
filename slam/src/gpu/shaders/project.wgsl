// project: one thread per Gaussian, WORKGROUP_SIZE (256) threads per workgroup, workgroups in a
// 2D grid (see global_index). Culls, projects (EWA covariance, conic, opacity-aware extent) and
// counts the covered 16x16 tiles; also writes the identity permutation that the depth sort
// permutes. Needs common.wgsl and splat_geometry.wgsl.
// CPU reference: project_splat in slam/src/gpu/reference/project.rs.
//
// Outputs per splat i: proj[12 i ..] = mean2d.xy, conic ABC, opacity, depth, rgb, radius, 0;
// rects[4 i ..] = tile rectangle; counts[i] = tiles covered (0 = culled); depth_keys[i] = the bits
// of the camera z (ordered like the float because z > 0), all ones when culled.

@group(0) @binding(0) var<uniform> cam: Camera;
@group(0) @binding(1) var<storage, read> params: array<f32>;
@group(0) @binding(2) var<storage, read_write> proj: array<f32>;
@group(0) @binding(3) var<storage, read_write> rects: array<u32>;
@group(0) @binding(4) var<storage, read_write> counts: array<u32>;
@group(0) @binding(5) var<storage, read_write> depth_keys: array<u32>;
@group(0) @binding(6) var<storage, read_write> order: array<u32>;

@compute @workgroup_size(WORKGROUP_SIZE)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) lidx: u32) {
    let i = global_index(wid, nwg, lidx);
    if i >= cam.num_splats {
        return;
    }
    let p = i * PARAMS_PER_SPLAT;
    let mean = vec3<f32>(params[p], params[p + 1u], params[p + 2u]);
    let log_scale = vec3<f32>(params[p + 3u], params[p + 4u], params[p + 5u]);
    let quat = vec4<f32>(params[p + 6u], params[p + 7u], params[p + 8u], params[p + 9u]);
    let logit = params[p + 10u];
    let color = vec3<f32>(params[p + 11u], params[p + 12u], params[p + 13u]);
    let g = splat_geometry(cam, mean, log_scale, quat, logit, color);
    order[i] = i;
    let o = i * PROJ_STRIDE;
    if !g.valid {
        counts[i] = 0u;
        depth_keys[i] = 0xffffffffu;
        rects[4u * i] = 0u;
        rects[4u * i + 1u] = 0u;
        rects[4u * i + 2u] = 0u;
        rects[4u * i + 3u] = 0u;
        for (var k = 0u; k < PROJ_STRIDE; k++) {
            proj[o + k] = 0.0;
        }
        return;
    }
    proj[o] = g.mean2d.x;
    proj[o + 1u] = g.mean2d.y;
    proj[o + 2u] = g.conic.x;
    proj[o + 3u] = g.conic.y;
    proj[o + 4u] = g.conic.z;
    proj[o + 5u] = g.opacity;
    proj[o + 6u] = g.t.z;
    proj[o + 7u] = color.x;
    proj[o + 8u] = color.y;
    proj[o + 9u] = color.z;
    proj[o + 10u] = g.radius;
    proj[o + 11u] = 0.0;
    rects[4u * i] = g.rect.x;
    rects[4u * i + 1u] = g.rect.y;
    rects[4u * i + 2u] = g.rect.z;
    rects[4u * i + 3u] = g.rect.w;
    counts[i] = (g.rect.z - g.rect.x) * (g.rect.w - g.rect.y);
    depth_keys[i] = bitcast<u32>(g.t.z);
}
