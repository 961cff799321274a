// rasterize_backward: one workgroup per 16x16 tile (dispatch tiles_x x tiles_y), one thread per
// pixel. Walks the tile's splats back to front in batches of 256 through workgroup memory,
// starting at each pixel's last contributor, recovering the transmittance in front of each splat
// by dividing out (1 - alpha) (alpha <= 0.99, so the division is safe). Each pixel adds its share
// of a splat's gradient with one float atomic per value; `accumulate` is either the native
// atomic<f32> add (SHADER_FLOAT32_ATOMIC) or a compare-exchange loop on the u32 bits, spliced in
// by the host at the ACCUMULATE marker below (atomic_native.wgsl / atomic_cas.wgsl).
// CPU reference: rasterize_backward in slam/src/gpu/reference/raster.rs (AlphaCutoff::Hard).
//
// grad_accum[10 i ..] = dL/d mean2d.xy, conic ABC, opacity, rgb, depth of splat i.

// Bindings 0-3 and the batch: tile_splats.wgsl.
@group(0) @binding(4) var<storage, read> out: array<f32>;
@group(0) @binding(5) var<storage, read> last: array<u32>;
// dL/d r, g, b, depth, alpha per pixel.
@group(0) @binding(6) var<storage, read> cotangents: array<f32>;
//ACCUMULATE

var<workgroup> s_id: array<u32, BATCH>;

@compute @workgroup_size(16, 16, 1)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>,
        @builtin(local_invocation_index) lidx: u32) {
    let here = tile_pixel(wid, lid);

    var t = 1.0;
    var t_final = 1.0;
    var stop = here.start;
    var g_rgb = vec3<f32>(0.0);
    var g_depth = 0.0;
    var g_alpha = 0.0;
    if here.inside {
        let p = here.py * u.width + here.px;
        t = out[6u * p + 5u];
        t_final = t;
        stop = last[p];
        g_rgb = vec3<f32>(cotangents[5u * p], cotangents[5u * p + 1u], cotangents[5u * p + 2u]);
        g_depth = cotangents[5u * p + 3u];
        g_alpha = cotangents[5u * p + 4u];
    }
    var rgb_behind = vec3<f32>(0.0);
    var depth_behind = 0.0;
    let count = here.end - here.start;
    let batches = (count + BATCH - 1u) / BATCH;
    for (var b = 0u; b < batches; b++) {
        let batch_end = here.end - b * BATCH;
        let size = min(BATCH, batch_end - here.start);
        let batch_start = batch_end - size;
        workgroupBarrier();
        if lidx < size {
            let id = splat_ids[batch_start + lidx];
            s_id[lidx] = id;
            load_splat(lidx, id);
        }
        workgroupBarrier();
        if !here.inside {
            continue;
        }
        for (var jj = size; jj > 0u; jj--) {
            let j = jj - 1u;
            if batch_start + j >= stop {
                continue;
            }
            let at = splat_at(j, here.pixel);
            let raw = at.w;
            if !(raw >= ALPHA_MIN) {
                continue;
            }
            let d = at.xy;
            let gauss = at.z;
            let mo = s_mean_opacity[j];
            let conic = s_conic[j].xyz;
            var alpha = raw;
            var dalpha_draw = 1.0;
            if raw > ALPHA_MAX {
                alpha = ALPHA_MAX;
                dalpha_draw = 0.0;
            }
            let one_minus = 1.0 - alpha;
            let t_before = t / one_minus;
            let color = s_color[j].xyz;
            let weight = alpha * t_before;
            let g_a = dot(g_rgb, color * t_before - rgb_behind / one_minus)
                + g_depth * (mo.w * t_before - depth_behind / one_minus)
                + g_alpha * t_final / one_minus;
            let g_raw = g_a * dalpha_draw;
            let g_power = g_raw * raw;
            let base = s_id[j] * RASTER_GRAD_STRIDE;
            accumulate(base, g_power * -(conic.x * d.x + conic.y * d.y));
            accumulate(base + 1u, g_power * -(conic.z * d.y + conic.y * d.x));
            accumulate(base + 2u, g_power * (-0.5 * d.x * d.x));
            accumulate(base + 3u, g_power * (-d.x * d.y));
            accumulate(base + 4u, g_power * (-0.5 * d.y * d.y));
            accumulate(base + 5u, g_raw * gauss);
            accumulate(base + 6u, g_rgb.x * weight);
            accumulate(base + 7u, g_rgb.y * weight);
            accumulate(base + 8u, g_rgb.z * weight);
            accumulate(base + 9u, g_depth * weight);
            rgb_behind += color * weight;
            depth_behind += mo.w * weight;
            t = t_before;
        }
    }
}
