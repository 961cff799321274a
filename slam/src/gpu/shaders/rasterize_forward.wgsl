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

@group(0) @binding(0) var<uniform> u: ImageParams;
@group(0) @binding(1) var<storage, read> ranges: array<u32>;
@group(0) @binding(2) var<storage, read> splat_ids: array<u32>;
@group(0) @binding(3) var<storage, read> proj: array<f32>;
@group(0) @binding(4) var<storage, read_write> out: array<f32>;
@group(0) @binding(5) var<storage, read_write> last: array<u32>;

// mean2d.xy, opacity, depth
var<workgroup> s_mean_opacity: array<vec4<f32>, BATCH>;
// conic A, B, C and the power cut-off
var<workgroup> s_conic: array<vec4<f32>, BATCH>;
var<workgroup> s_color: array<vec4<f32>, BATCH>;

@compute @workgroup_size(16, 16, 1)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>,
        @builtin(local_invocation_index) lidx: u32) {
    let here = tile_pixel(wid, lid, u);
    let start = ranges[2u * here.tile];
    let end = ranges[2u * here.tile + 1u];

    var t = 1.0;
    var rgb = vec3<f32>(0.0);
    var depth = 0.0;
    var last_index = start;
    var done = !here.inside;
    for (var batch = start; batch < end; batch += BATCH) {
        workgroupBarrier();
        let k_load = batch + lidx;
        if k_load < end {
            let o = splat_ids[k_load] * PROJ_STRIDE;
            s_mean_opacity[lidx] = vec4<f32>(proj[o], proj[o + 1u], proj[o + 5u], proj[o + 6u]);
            // w: the power below which alpha < ALPHA_MIN, ln(ALPHA_MIN / opacity), so that most
            // pixels outside a splat's footprint skip the exp.
            s_conic[lidx] = vec4<f32>(proj[o + 2u], proj[o + 3u], proj[o + 4u], log(ALPHA_MIN / proj[o + 5u]));
            s_color[lidx] = vec4<f32>(proj[o + 7u], proj[o + 8u], proj[o + 9u], 0.0);
        }
        workgroupBarrier();
        let size = min(BATCH, end - batch);
        for (var j = 0u; j < size && !done; j++) {
            let mo = s_mean_opacity[j];
            let conic = s_conic[j].xyz;
            let d = mo.xy - here.pixel;
            let power = -0.5 * (conic.x * d.x * d.x + conic.z * d.y * d.y) - conic.y * d.x * d.y;
            // A margin far above f32 rounding, so the exact test below still decides every pixel.
            if power < s_conic[j].w - POWER_CULL_MARGIN {
                continue;
            }
            let raw = mo.z * exp(power);
            if !(raw >= ALPHA_MIN) {
                continue;
            }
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
