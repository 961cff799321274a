// tile_ranges: one thread per sorted intersection, WORKGROUP_SIZE (256) per workgroup (2D grid,
// see global_index). Where the tile id changes between neighbours, writes the end of the previous
// tile's range and the start of the next into ranges[2 tile], ranges[2 tile + 1]. The host clears
// `ranges` first, so tiles without intersections read [0, 0).
// CPU reference: bin_tiles in slam/src/gpu/reference/tiles.rs.

@group(0) @binding(0) var<uniform> u: CountParams;
@group(0) @binding(1) var<storage, read> tile_ids: array<u32>;
@group(0) @binding(2) var<storage, read_write> ranges: array<u32>;

@compute @workgroup_size(WORKGROUP_SIZE)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) lidx: u32) {
    let k = global_index(wid, nwg, lidx);
    if k >= u.n {
        return;
    }
    let tile = tile_ids[k];
    if k == 0u || tile_ids[k - 1u] != tile {
        ranges[2u * tile] = k;
    }
    if k + 1u == u.n || tile_ids[k + 1u] != tile {
        ranges[2u * tile + 1u] = k + 1u;
    }
}
