// tile_splats: what both rasteriser kernels read the same way. One workgroup per 16x16 tile; the
// tile's splats pass through workgroup memory in batches of BATCH, one thread loading each.

@group(0) @binding(0) var<uniform> u: ImageParams;
@group(0) @binding(1) var<storage, read> ranges: array<u32>;
@group(0) @binding(2) var<storage, read> splat_ids: array<u32>;
@group(0) @binding(3) var<storage, read> proj: array<f32>;

// mean2d.xy, opacity, depth
var<workgroup> s_mean_opacity: array<vec4<f32>, BATCH>;
// conic A, B, C and w: the power below which alpha < ALPHA_MIN, ln(ALPHA_MIN / opacity), so
// that most pixels outside a splat's footprint skip the exp.
var<workgroup> s_conic: array<vec4<f32>, BATCH>;
var<workgroup> s_color: array<vec4<f32>, BATCH>;

// Splats per batch that pass through workgroup memory.
const BATCH: u32 = 256u;
// How far below a splat's power cut-off the rasterisers still evaluate it: a margin far above
// f32 rounding, so the exact test decides every pixel.
const POWER_CULL_MARGIN: f32 = 1e-3;

// The pixel of one rasteriser thread (one thread per pixel) and its tile's work.
struct TilePixel {
    tile: u32,
    px: u32,
    py: u32,
    // Inside the image (the last row and column of tiles overhang it).
    inside: bool,
    pixel: vec2<f32>,
    // The tile's [start, end) in the sorted intersection list.
    start: u32,
    end: u32,
}

fn tile_pixel(wid: vec3<u32>, lid: vec3<u32>) -> TilePixel {
    let px = wid.x * TILE_SIZE + lid.x;
    let py = wid.y * TILE_SIZE + lid.y;
    let tile = wid.y * u.tiles_x + wid.x;
    return TilePixel(tile, px, py, px < u.width && py < u.height, vec2<f32>(f32(px), f32(py)),
                     ranges[2u * tile], ranges[2u * tile + 1u]);
}

// Puts the projected splat `id` into batch slot `slot`.
fn load_splat(slot: u32, id: u32) {
    let o = id * PROJ_STRIDE;
    s_mean_opacity[slot] = vec4<f32>(proj[o], proj[o + 1u], proj[o + 5u], proj[o + 6u]);
    s_conic[slot] = vec4<f32>(proj[o + 2u], proj[o + 3u], proj[o + 4u], log(ALPHA_MIN / proj[o + 5u]));
    s_color[slot] = vec4<f32>(proj[o + 7u], proj[o + 8u], proj[o + 9u], 0.0);
}

// The Gaussian's exponent at offset `d` (mean minus pixel) for the conic `conic`.
fn splat_power(conic: vec3<f32>, d: vec2<f32>) -> f32 {
    return -0.5 * (conic.x * d.x * d.x + conic.z * d.y * d.y) - conic.y * d.x * d.y;
}

// Batch slot `j` at `pixel`: the offset (mean minus pixel) in xy, the Gaussian's value in z and
// opacity times it (alpha before clamping) in w. Where the exponent is certainly below the
// alpha cut-off (with a margin far above f32 rounding, so the exact test on alpha still
// decides every pixel let through) z = w = 0 and the exp is skipped.
fn splat_at(j: u32, pixel: vec2<f32>) -> vec4<f32> {
    let mo = s_mean_opacity[j];
    let d = mo.xy - pixel;
    let power = splat_power(s_conic[j].xyz, d);
    if power < s_conic[j].w - POWER_CULL_MARGIN {
        return vec4<f32>(d, 0.0, 0.0);
    }
    let gauss = exp(power);
    return vec4<f32>(d, gauss, mo.z * gauss);
}
