//! Tile binning into buffers that are kept between renders: the visible splats sorted by depth
//! (ties by index, the reference's stable order), then a counting sort by tile that keeps the
//! depth order inside each tile. Each intersection's splat is copied next to its neighbours in
//! the tile ([`TileSplat`]), so a tile reads its splats from one contiguous run.

use super::project::Splat2d;
use super::raster::TileSplat;

/// The sorted intersections of one render.
#[derive(Debug, Clone, Default)]
pub(super) struct Bins {
    pub tiles_x: u32,
    pub tiles_y: u32,
    /// Depth key (`depth bits << 32 | index`) of every visible splat, sorted.
    keys: Vec<u64>,
    /// Per tile, the start of its intersections; one more entry holds the total.
    pub offsets: Vec<u32>,
    cursor: Vec<u32>,
    /// The splat of each intersection.
    pub splat_ids: Vec<u32>,
    /// The splat's raster values, in intersection order.
    pub tile_splats: Vec<TileSplat>,
}

impl Bins {
    /// Bins `splats` into `tiles_x × tiles_y` tiles.
    pub(super) fn build(&mut self, splats: &[Splat2d], tiles_x: u32, tiles_y: u32) {
        self.tiles_x = tiles_x;
        self.tiles_y = tiles_y;
        let tiles = (tiles_x * tiles_y) as usize;
        self.keys.clear();
        // Camera depths are beyond the near plane, so positive, and positive floats order as
        // their bits do.
        self.keys.extend(
            splats
                .iter()
                .enumerate()
                .filter(|(_, s)| s.visible)
                .map(|(i, s)| (u64::from(s.raster.depth.to_bits()) << 32) | i as u64),
        );
        self.keys.sort_unstable();

        self.offsets.clear();
        self.offsets.resize(tiles + 1, 0);
        for &key in &self.keys {
            let s = &splats[(key & 0xffff_ffff) as usize];
            for ty in s.tile_min[1]..s.tile_max[1] {
                for tx in s.tile_min[0]..s.tile_max[0] {
                    self.offsets[(ty * tiles_x + tx) as usize + 1] += 1;
                }
            }
        }
        for t in 0..tiles {
            self.offsets[t + 1] += self.offsets[t];
        }
        let total = self.offsets[tiles] as usize;
        self.cursor.clear();
        self.cursor.extend_from_slice(&self.offsets[..tiles]);
        self.splat_ids.clear();
        self.splat_ids.resize(total, 0);
        self.tile_splats.clear();
        self.tile_splats.resize(total, TileSplat::default());
        for &key in &self.keys {
            let index = (key & 0xffff_ffff) as u32;
            let s = &splats[index as usize];
            for ty in s.tile_min[1]..s.tile_max[1] {
                for tx in s.tile_min[0]..s.tile_max[0] {
                    let slot = &mut self.cursor[(ty * tiles_x + tx) as usize];
                    self.splat_ids[*slot as usize] = index;
                    self.tile_splats[*slot as usize] = s.raster;
                    *slot += 1;
                }
            }
        }
    }

    /// The intersections of tile `tile`: `[start, end)`.
    pub(super) fn range(&self, tile: usize) -> std::ops::Range<usize> {
        self.offsets[tile] as usize..self.offsets[tile + 1] as usize
    }

    pub(super) fn intersections(&self) -> usize {
        self.splat_ids.len()
    }
}
