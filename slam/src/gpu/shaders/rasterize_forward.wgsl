// rasterize_forward: one workgroup per 16x16 tile (dispatch tiles_x x tiles_y), one thread per
// pixel. The tile's splats (front to back) pass through workgroup memory in batches of 256, each
// thread loading one; every thread then composites the batch into its pixel. A pixel that is
// done (transmittance would drop below TRANSMITTANCE_MIN) keeps loading for the others, since
// every thread must reach the barriers.
// CPU reference: rasterize_forward in slam/src/gpu/reference/raster.rs (AlphaCutoff::Hard).
//
// Output per pixel p: out[6 p ..] = r, g, b, depth (alpha-weighted camera z, not normalised),
// alpha, final transmittance; last[p] = one past the intersection index of the last splat that
// contributed (the backward pass starts there).

// Bindings 0-3 and the batch: tile_splats.wgsl.
@group(0) @binding(4) var<storage, read_write> out: array<f32>;
@group(0) @binding(5) var<storage, read_write> last: array<u32>;

@compute @workgroup_size(16, 16, 1)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>,
        @builtin(local_invocation_index) lidx: u32) {
    let here = tile_pixel(wid, lid);

    var t = 1.0;
    var rgb = vec3<f32>(0.0);
    var depth = 0.0;
    var last_index = here.start;
    var done = !here.inside;
    for (var batch = here.start; batch < here.end; batch += BATCH) {
        workgroupBarrier();
        let k_load = batch + lidx;
        if k_load < here.end {
            load_splat(lidx, splat_ids[k_load]);
        }
        workgroupBarrier();
        let size = min(BATCH, here.end - batch);
        for (var j = 0u; j < size && !done; j++) {
            let raw = splat_at(j, here.pixel).w;
            if !(raw >= ALPHA_MIN) {
                continue;
            }
            let mo = s_mean_opacity[j];
            let alpha = min(raw, ALPHA_MAX);
            let next_t = t * (1.0 - alpha);
            if next_t < TRANSMITTANCE_MIN {
                done = true;
                break;
            }
            let weight = alpha * t;
            rgb += s_color[j].xyz * weight;
            depth += mo.w * weight;
            t = next_t;
            last_index = batch + j + 1u;
        }
    }
    if here.inside {
        let p = here.py * u.width + here.px;
        out[6u * p] = rgb.x;
        out[6u * p + 1u] = rgb.y;
        out[6u * p + 2u] = rgb.z;
        out[6u * p + 3u] = depth;
        out[6u * p + 4u] = 1.0 - t;
        out[6u * p + 5u] = t;
        last[p] = last_index;
    }
}
