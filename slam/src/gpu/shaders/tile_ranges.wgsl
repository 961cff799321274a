// tile_ranges: one thread per sorted intersection (per_element.wgsl). Where the tile id changes
// between neighbours, writes the end of the previous tile's range and the start of the next into
// ranges[2 tile], ranges[2 tile + 1]. The host clears `ranges` first, so tiles without
// intersections read [0, 0).
// CPU reference: bin_tiles in slam/src/gpu/reference/tiles.rs.

@group(0) @binding(0) var<uniform> u: CountParams;
@group(0) @binding(1) var<storage, read> tile_ids: array<u32>;
@group(0) @binding(2) var<storage, read_write> ranges: array<u32>;

fn element(k: u32) {
    let tile = tile_ids[k];
    if k == 0u || tile_ids[k - 1u] != tile {
        ranges[2u * tile] = k;
    }
    if k + 1u == u.n || tile_ids[k + 1u] != tile {
        ranges[2u * tile + 1u] = k + 1u;
    }
}
