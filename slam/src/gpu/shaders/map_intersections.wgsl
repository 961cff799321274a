// map_intersections: one thread per splat in depth order (k-th nearest first; per_element.wgsl).
// Writes one (tile id, splat id) intersection per tile the splat covers, at offsets[k] (the
// exclusive prefix sum of the tile counts in depth order). The list is then in depth order, and a
// stable sort by tile id makes it (tile, depth) order. Culled splats have an empty rectangle and
// write nothing.
// CPU reference: bin_tiles in slam/src/gpu/reference/tiles.rs.

struct Params {
    n: u32,
    tiles_x: u32,
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<uniform> u: Params;
@group(0) @binding(1) var<storage, read> order: array<u32>;
@group(0) @binding(2) var<storage, read> offsets: array<u32>;
@group(0) @binding(3) var<storage, read> rects: array<u32>;
@group(0) @binding(4) var<storage, read_write> tile_ids: array<u32>;
@group(0) @binding(5) var<storage, read_write> splat_ids: array<u32>;

fn element(k: u32) {
    let i = order[k];
    let x0 = rects[4u * i];
    let y0 = rects[4u * i + 1u];
    let x1 = rects[4u * i + 2u];
    let y1 = rects[4u * i + 3u];
    var slot = offsets[k];
    for (var ty = y0; ty < y1; ty++) {
        for (var tx = x0; tx < x1; tx++) {
            tile_ids[slot] = ty * u.tiles_x + tx;
            splat_ids[slot] = i;
            slot++;
        }
    }
}
