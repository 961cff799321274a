//! Mapping: the 3D Gaussian Splatting map of a session, optimised online from keyframes with
//! MUNet's uncertainty down-weighting distractors (docs/DESIGN.md §4.5–4.6; WildGS-SLAM's mapper with
//! SCOUT-SLAM's adaptive prior).
//!
//! [`Mapper`] is synchronous: [`Mapper::add_keyframe`] initialises Gaussians from the keyframe's
//! depth and runs its iterations, [`Mapper::update_poses`] deforms the map rigidly after bundle
//! adjustment, [`Mapper::refine`] is the final refinement, [`Mapper::render`] and
//! [`Mapper::render_keyframe`] render, [`Mapper::export_ply`] writes the 3DGS PLY, and
//! [`Mapper::save_checkpoint`] / [`Mapper::load_checkpoint`] persist it. The session runs it on
//! its own thread; nothing here blocks on anything but the rasteriser.
//!
//! Submodules, one job each:
//!
//! - [`config`]: [`MapperConfig`] with the `paper` and `cpu` presets.
//! - `keyframe`: [`KeyframeData`] (input) and the mapper's downsampled copy.
//! - `init`: Gaussians from a depth map.
//! - `free_space`: the pixels of a keyframe that another keyframe, or a frame tracked between
//!   keyframes, sees through (movers).
//! - `loss` and `dssim`: the render loss (L1 + differentiable D-SSIM + depth, weighted by
//!   `1/u²`, exposure, isotropic regulariser) and its cotangents.
//! - `optim`: Adam with per-Gaussian moments that survive densification.
//! - `store`: the Gaussians and their per-Gaussian state in aligned arrays.
//! - `densify`: prune, clone, split.
//! - `uncertainty`: MUNet's online training from the render residuals.
//! - `mapper`: the [`Mapper`] itself.
//! - `mailbox`: the mapping thread's inbox (ordered and urgent lanes, the compute grant).
//! - [`worker`]: the mapping thread, one unit of work per compute permit.
//! - [`ply`]: the 3DGS PLY export.
//! - [`checkpoint`]: the binary checkpoint format.

pub mod checkpoint;
pub mod config;
mod densify;
mod dssim;
pub(crate) mod free_space;
mod init;
mod keyframe;
mod loss;
mod mailbox;
mod mapper;
mod optim;
pub mod ply;
mod store;
mod uncertainty;
pub mod worker;

#[cfg(test)]
mod tests;

pub use config::{DensifyConfig, MapperConfig, MunetTrainingConfig};
pub use densify::DensifyOutcome;
pub use keyframe::{FreeSpaceView, KeyframeData};
pub use loss::Exposure;
pub use mapper::{
    DensifyOutcomeTotals, IterationJob, KeyframeReport, Mapper, MapperStats, RENDER_DEPTH_MIN_ALPHA, RenderedView,
};

impl Mapper {
    /// Writes the map's Gaussians to `out` as a 3DGS PLY file (see [`ply`]); returns the bytes
    /// written.
    pub fn export_ply<W: std::io::Write>(&self, out: W) -> std::io::Result<u64> {
        ply::write_ply(self.gaussians(), out)
    }
}
