//! Tile binning: one intersection per (splat, covered tile), sorted by tile then depth, and the
//! range of each tile in the sorted list. The GPU gets the same order from a stable radix sort by
//! depth followed by a stable radix sort by tile id.

use super::Projected;
use crate::geom::PinholeCamera;
use crate::gpu::types::TILE_SIZE;

/// The sorted intersections of one view.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct TileBins {
    /// Tiles per row.
    pub tiles_x: u32,
    /// Tile rows.
    pub tiles_y: u32,
    /// Tile id (`y * tiles_x + x`) of each intersection, non-decreasing.
    pub tile_ids: Vec<u32>,
    /// Splat index of each intersection; within a tile, front to back (ties by splat index).
    pub splat_ids: Vec<u32>,
    /// Per tile, `[start, end)` into the two lists above.
    pub ranges: Vec<[u32; 2]>,
}

impl TileBins {
    /// The splats of tile `tile`, front to back.
    pub fn tile(&self, tile: usize) -> &[u32] {
        let [start, end] = self.ranges[tile];
        &self.splat_ids[start as usize..end as usize]
    }
}

/// Bins projected splats (`None` = culled) into the 16×16 tiles of `camera`'s image.
pub fn bin_tiles(projected: &[Option<Projected>], camera: &PinholeCamera) -> TileBins {
    let tiles_x = camera.width.div_ceil(TILE_SIZE);
    let tiles_y = camera.height.div_ceil(TILE_SIZE);
    let mut order: Vec<u32> = (0..projected.len() as u32).filter(|&i| projected[i as usize].is_some()).collect();
    let depth = |i: u32| projected[i as usize].map_or(f64::INFINITY, |p| p.depth);
    // Stable: equal depths keep splat-index order, as the GPU's stable radix sort does.
    order.sort_by(|&a, &b| depth(a).total_cmp(&depth(b)));
    let mut pairs: Vec<(u32, u32)> = Vec::new();
    for &i in &order {
        let Some(p) = projected[i as usize] else { continue };
        for ty in p.tile_min[1]..p.tile_max[1] {
            for tx in p.tile_min[0]..p.tile_max[0] {
                pairs.push((ty * tiles_x + tx, i));
            }
        }
    }
    pairs.sort_by_key(|&(tile, _)| tile);
    let mut ranges = vec![[0u32; 2]; (tiles_x * tiles_y) as usize];
    for (k, &(tile, _)) in pairs.iter().enumerate() {
        let r = &mut ranges[tile as usize];
        if k == 0 || pairs[k - 1].0 != tile {
            r[0] = k as u32;
        }
        r[1] = k as u32 + 1;
    }
    TileBins {
        tiles_x,
        tiles_y,
        tile_ids: pairs.iter().map(|p| p.0).collect(),
        splat_ids: pairs.iter().map(|p| p.1).collect(),
        ranges,
    }
}
