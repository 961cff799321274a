//! The GPU backend: the WGSL kernels chained into forward, backward and Adam calls.
//!
//! Forward, in two submits: (1) `project` (one thread per Gaussian), a 32-bit radix sort of the
//! splats by depth, `gather` of their tile counts into depth order and a prefix sum, whose total
//! (the number of intersections) is read back to size the intersection buffers; (2)
//! `map_intersections` (one thread per splat), a stable radix sort of the intersections by tile
//! id (only as many bits as there are tiles), `tile_ranges` (one thread per intersection) and
//! `rasterize_forward` (one workgroup per 16×16 tile, one thread per pixel). Backward reuses the
//! forward's buffers: `rasterize_backward` (per tile, per pixel, float atomics into per-splat
//! accumulators) then `project_backward` (one thread per Gaussian, pose gradient reduced per
//! workgroup, partials summed on the host). Buffers grow and are kept across calls.

use nalgebra::{Isometry3, Vector6};

use super::backend::{RasterBackend, RasterResult, Viewpoint};
use super::context::{GpuContext, RasterError};
use super::kernels::{COTANGENT_STRIDE, PIXEL_STRIDE, PROJ_STRIDE, RASTER_GRAD_STRIDE, WORKGROUP_SIZE};
use super::kernels::{GrowBuffer, Kernel, KernelName, Readback, Recorder, as_f32};
use super::sort::{Sorter, bits_for};
use super::types::{AdamConfig, GAUSSIAN_PARAMS, Gaussian, Gradients, PixelCotangents, RenderOutput, TILE_SIZE};
use super::types::{check_gradients, flatten, unflatten};
use crate::geom::PinholeCamera;

#[derive(Debug)]
struct Kernels {
    project: Kernel,
    gather: Kernel,
    map_intersections: Kernel,
    tile_ranges: Kernel,
    forward: Kernel,
    backward: Kernel,
    project_backward: Kernel,
    adam: Kernel,
}

/// Every device buffer, named by content; all grow-only.
#[derive(Debug)]
struct Buffers {
    params: GrowBuffer,
    proj: GrowBuffer,
    rects: GrowBuffer,
    counts: GrowBuffer,
    depth_keys: [GrowBuffer; 2],
    order: [GrowBuffer; 2],
    offsets: GrowBuffer,
    tile_ids: [GrowBuffer; 2],
    splat_ids: [GrowBuffer; 2],
    ranges: GrowBuffer,
    pixels: GrowBuffer,
    last: GrowBuffer,
    cotangents: GrowBuffer,
    raster_grads: GrowBuffer,
    param_grads: GrowBuffer,
    partials: GrowBuffer,
    adam_params: GrowBuffer,
    adam_grads: GrowBuffer,
    adam_m: GrowBuffer,
    adam_v: GrowBuffer,
}

impl Buffers {
    fn new() -> Self {
        Self {
            params: GrowBuffer::new("params"),
            proj: GrowBuffer::new("projected splats"),
            rects: GrowBuffer::new("tile rectangles"),
            counts: GrowBuffer::new("tile counts"),
            depth_keys: [GrowBuffer::new("depth keys 0"), GrowBuffer::new("depth keys 1")],
            order: [GrowBuffer::new("depth order 0"), GrowBuffer::new("depth order 1")],
            offsets: GrowBuffer::new("intersection offsets"),
            tile_ids: [GrowBuffer::new("tile ids 0"), GrowBuffer::new("tile ids 1")],
            splat_ids: [GrowBuffer::new("splat ids 0"), GrowBuffer::new("splat ids 1")],
            ranges: GrowBuffer::new("tile ranges"),
            pixels: GrowBuffer::new("pixels"),
            last: GrowBuffer::new("last contributor"),
            cotangents: GrowBuffer::new("cotangents"),
            raster_grads: GrowBuffer::new("raster gradients"),
            param_grads: GrowBuffer::new("parameter gradients"),
            partials: GrowBuffer::new("pose gradient partials"),
            adam_params: GrowBuffer::new("adam params"),
            adam_grads: GrowBuffer::new("adam grads"),
            adam_m: GrowBuffer::new("adam first moment"),
            adam_v: GrowBuffer::new("adam second moment"),
        }
    }
}

/// What the backward pass needs of the last forward pass.
#[derive(Debug, Clone)]
struct Frame {
    camera_words: [u32; 24],
    raster_words: [u32; 4],
    num_splats: u32,
    tiles: [u32; 2],
    /// Number of (splat, tile) intersections.
    intersections: u32,
    /// The buffer holding the splat ids sorted by (tile, depth).
    sorted_splats: wgpu::Buffer,
}

/// The uniform words of `Camera` in common.wgsl.
fn camera_words(camera: &PinholeCamera, camera_from_world: &Isometry3<f64>, num_splats: u32) -> [u32; 24] {
    let r = camera_from_world.rotation.to_rotation_matrix().into_inner();
    let t = camera_from_world.translation.vector;
    let f = |v: f64| (v as f32).to_bits();
    [
        f(r[(0, 0)]),
        f(r[(0, 1)]),
        f(r[(0, 2)]),
        f(r[(1, 0)]),
        f(r[(1, 1)]),
        f(r[(1, 2)]),
        f(r[(2, 0)]),
        f(r[(2, 1)]),
        f(r[(2, 2)]),
        f(t.x),
        f(t.y),
        f(t.z),
        f(camera.fx),
        f(camera.fy),
        f(camera.cx),
        f(camera.cy),
        camera.width,
        camera.height,
        camera.width.div_ceil(TILE_SIZE),
        camera.height.div_ceil(TILE_SIZE),
        num_splats,
        0,
        0,
        0,
    ]
}

/// Bytes of `n` 32-bit words.
fn words(n: usize) -> u64 {
    4 * n as u64
}

fn count_u32(n: usize, what: &str) -> Result<u32, RasterError> {
    u32::try_from(n).map_err(|_| RasterError::InvalidInput(format!("{n} {what} exceed the u32 range")))
}

/// The WGSL rasteriser on one device.
#[derive(Debug)]
pub struct GpuRasterizer {
    ctx: GpuContext,
    kernels: Kernels,
    sorter: Sorter,
    uniform_slots: Vec<wgpu::Buffer>,
    readback: Readback,
    buffers: Buffers,
    frame: Option<Frame>,
    adam_len: usize,
    adam_steps: u32,
}

impl GpuRasterizer {
    /// Compiles every kernel for `ctx` (the float-atomic variant the device supports).
    pub fn new(ctx: GpuContext) -> Result<Self, RasterError> {
        let kernels = Kernels {
            project: Kernel::new(&ctx, KernelName::Project)?,
            gather: Kernel::new(&ctx, KernelName::Gather)?,
            map_intersections: Kernel::new(&ctx, KernelName::MapIntersections)?,
            tile_ranges: Kernel::new(&ctx, KernelName::TileRanges)?,
            forward: Kernel::new(&ctx, KernelName::RasterizeForward)?,
            backward: Kernel::new(&ctx, KernelName::RasterizeBackward { native_atomics: ctx.native_float_atomics() })?,
            project_backward: Kernel::new(&ctx, KernelName::ProjectBackward)?,
            adam: Kernel::new(&ctx, KernelName::Adam)?,
        };
        let sorter = Sorter::new(&ctx)?;
        Ok(Self {
            ctx,
            kernels,
            sorter,
            uniform_slots: Vec::new(),
            readback: Readback::new(),
            buffers: Buffers::new(),
            frame: None,
            adam_len: 0,
            adam_steps: 0,
        })
    }

    /// The device this rasteriser runs on.
    pub fn context(&self) -> &GpuContext {
        &self.ctx
    }

    /// The number of (splat, tile) intersections of the last forward pass, which sizes the
    /// sort buffers; `None` before the first.
    pub fn last_intersection_count(&self) -> Option<u32> {
        self.frame.as_ref().map(|f| f.intersections)
    }
}

impl RasterBackend for GpuRasterizer {
    fn forward(&mut self, gaussians: &[Gaussian], view: &Viewpoint) -> RasterResult<RenderOutput> {
        let (camera, camera_from_world) = (view.camera(), view.camera_from_world());
        let ctx = self.ctx.clone();
        let n = count_u32(gaussians.len(), "Gaussians")?;
        let nu = gaussians.len();
        let b = &mut self.buffers;
        let cam = camera_words(camera, camera_from_world, n);
        let (tiles_x, tiles_y) = (cam[18], cam[19]);
        let num_tiles = tiles_x * tiles_y;
        let num_pixels = camera.width as usize * camera.height as usize;

        let params = b.params.ensure(&ctx, words(nu * GAUSSIAN_PARAMS))?;
        ctx.queue.write_buffer(&params, 0, bytemuck::cast_slice(&flatten(gaussians)));
        let proj = b.proj.ensure(&ctx, words(nu * PROJ_STRIDE as usize))?;
        let rects = b.rects.ensure(&ctx, words(nu * 4))?;
        let counts = b.counts.ensure(&ctx, words(nu))?;
        let keys = [b.depth_keys[0].ensure(&ctx, words(nu))?, b.depth_keys[1].ensure(&ctx, words(nu))?];
        let order = [b.order[0].ensure(&ctx, words(nu))?, b.order[1].ensure(&ctx, words(nu))?];
        let offsets = b.offsets.ensure(&ctx, words(nu))?;
        let ranges = b.ranges.ensure(&ctx, words(2 * num_tiles as usize))?;
        let pixels = b.pixels.ensure(&ctx, words(num_pixels * PIXEL_STRIDE as usize))?;
        let last = b.last.ensure(&ctx, words(num_pixels))?;

        let k = &self.kernels;
        let mut rec = Recorder::new(&ctx, &mut self.uniform_slots);
        let (intersections, depth_sorted) =
            ctx.checked("forward pass (projection and depth sort)", || -> Result<(u32, usize), RasterError> {
                if n == 0 {
                    return Ok((0, 0));
                }
                rec.dispatch_1d(&k.project, &cam, &[&params, &proj, &rects, &counts, &keys[0], &order[0]], n);
                let sorted = self.sorter.radix_sort(&mut rec, [&keys[0], &keys[1]], [&order[0], &order[1]], n, 32)?;
                rec.dispatch_1d(&k.gather, &[n, 0, 0, 0], &[&counts, &order[sorted], &offsets], n);
                let total = self.sorter.prefix_sum(&mut rec, &offsets, n)?;
                let read = self.readback.read(&mut rec, &[(&total, 4)])?;
                Ok((read.first().and_then(|w| w.first()).copied().unwrap_or(0), sorted))
            })??;
        let depth_order = &order[depth_sorted];

        let m = intersections as usize;
        let tile_ids = [b.tile_ids[0].ensure(&ctx, words(m))?, b.tile_ids[1].ensure(&ctx, words(m))?];
        let splat_ids = [b.splat_ids[0].ensure(&ctx, words(m))?, b.splat_ids[1].ensure(&ctx, words(m))?];
        let raster = [camera.width, camera.height, tiles_x, tiles_y];
        let (out, sorted_splats) = ctx.checked("forward pass (binning and rasterisation)", || {
            let mut sorted = 0;
            rec.clear(&ranges);
            if intersections > 0 {
                rec.dispatch_1d(
                    &k.map_intersections,
                    &[n, tiles_x, 0, 0],
                    &[depth_order, &offsets, &rects, &tile_ids[0], &splat_ids[0]],
                    n,
                );
                sorted = self.sorter.radix_sort(
                    &mut rec,
                    [&tile_ids[0], &tile_ids[1]],
                    [&splat_ids[0], &splat_ids[1]],
                    intersections,
                    bits_for(num_tiles),
                )?;
                rec.dispatch_1d(
                    &k.tile_ranges,
                    &[intersections, 0, 0, 0],
                    &[&tile_ids[sorted], &ranges],
                    intersections,
                );
            }
            rec.dispatch(
                &k.forward,
                &raster,
                &[&ranges, &splat_ids[sorted], &proj, &pixels, &last],
                [tiles_x, tiles_y],
            );
            let out = self.readback.read(&mut rec, &[(&pixels, words(num_pixels * PIXEL_STRIDE as usize))])?;
            Ok::<_, RasterError>((out, splat_ids[sorted].clone()))
        })??;
        let pixels_out = as_f32(out.first().map_or(&[][..], |v| v.as_slice()));
        let stride = PIXEL_STRIDE as usize;
        let mut render = RenderOutput {
            width: camera.width,
            height: camera.height,
            rgb: Vec::with_capacity(3 * num_pixels),
            depth: Vec::with_capacity(num_pixels),
            alpha: Vec::with_capacity(num_pixels),
        };
        for px in pixels_out.chunks_exact(stride) {
            render.rgb.extend_from_slice(&px[..3]);
            render.depth.push(px[3]);
            render.alpha.push(px[4]);
        }
        self.frame = Some(Frame {
            camera_words: cam,
            raster_words: raster,
            num_splats: n,
            tiles: [tiles_x, tiles_y],
            intersections,
            sorted_splats,
        });
        Ok(render)
    }

    fn backward(&mut self, cotangents: &PixelCotangents) -> RasterResult<Gradients> {
        let frame = self.frame.clone().ok_or_else(|| RasterError::InvalidInput("backward before forward".into()))?;
        let [width, height, ..] = frame.raster_words;
        cotangents.check_size(width, height)?;
        let num_pixels = width as usize * height as usize;
        let ctx = self.ctx.clone();
        let b = &mut self.buffers;
        let n = frame.num_splats as usize;
        let mut packed = Vec::with_capacity(num_pixels * COTANGENT_STRIDE as usize);
        for p in 0..num_pixels {
            packed.extend_from_slice(&cotangents.rgb[3 * p..3 * p + 3]);
            packed.push(cotangents.depth[p]);
            packed.push(cotangents.alpha[p]);
        }
        let cot = b.cotangents.ensure(&ctx, words(packed.len()))?;
        ctx.queue.write_buffer(&cot, 0, bytemuck::cast_slice(&packed));
        let blocks = (n as u32).div_ceil(WORKGROUP_SIZE);
        let raster_grads = b.raster_grads.ensure(&ctx, words(n * RASTER_GRAD_STRIDE as usize))?;
        let param_grads = b.param_grads.ensure(&ctx, words(n * GAUSSIAN_PARAMS))?;
        let partials = b.partials.ensure(&ctx, words(6 * blocks as usize))?;
        let params = b.params.ensure(&ctx, words(n * GAUSSIAN_PARAMS))?;
        let proj = b.proj.ensure(&ctx, words(n * PROJ_STRIDE as usize))?;
        let counts = b.counts.ensure(&ctx, words(n))?;
        let ranges = b.ranges.ensure(&ctx, words(2 * (frame.tiles[0] * frame.tiles[1]) as usize))?;
        let pixels = b.pixels.ensure(&ctx, words(num_pixels * PIXEL_STRIDE as usize))?;
        let last = b.last.ensure(&ctx, words(num_pixels))?;
        let k = &self.kernels;
        let mut rec = Recorder::new(&ctx, &mut self.uniform_slots);
        let out = ctx.checked("backward pass", || {
            rec.clear(&raster_grads);
            rec.dispatch(
                &k.backward,
                &frame.raster_words,
                &[&ranges, &frame.sorted_splats, &proj, &pixels, &last, &cot, &raster_grads],
                frame.tiles,
            );
            rec.dispatch_1d(
                &k.project_backward,
                &frame.camera_words,
                &[&params, &counts, &raster_grads, &param_grads, &partials],
                frame.num_splats,
            );
            self.readback.read(
                &mut rec,
                &[
                    (&param_grads, words(n * GAUSSIAN_PARAMS)),
                    (&raster_grads, words(n * RASTER_GRAD_STRIDE as usize)),
                    (&partials, words(6 * blocks as usize)),
                ],
            )
        })??;
        let [param_words, raster_words, partial_words] = <[Vec<u32>; 3]>::try_from(out)
            .map_err(|_| RasterError::Gpu("readback returned the wrong number of buffers".into()))?;
        let mean2d = as_f32(&raster_words).chunks_exact(RASTER_GRAD_STRIDE as usize).map(|g| [g[0], g[1]]).collect();
        let mut camera_twist = Vector6::zeros();
        for chunk in as_f32(&partial_words).chunks_exact(6) {
            for (c, v) in chunk.iter().enumerate() {
                camera_twist[c] += f64::from(*v);
            }
        }
        Ok(Gradients { gaussians: unflatten(&as_f32(&param_words)), mean2d, camera_twist })
    }

    /// The moments stay on the device.
    fn adam_step(&mut self, gaussians: &mut [Gaussian], grads: &[Gaussian], config: &AdamConfig) -> RasterResult<()> {
        check_gradients(gaussians, grads)?;
        let ctx = self.ctx.clone();
        let len = gaussians.len() * GAUSSIAN_PARAMS;
        let n = count_u32(len, "parameters")?;
        let b = &mut self.buffers;
        let params = b.adam_params.ensure(&ctx, words(len))?;
        let grad_buf = b.adam_grads.ensure(&ctx, words(len))?;
        let m = b.adam_m.ensure(&ctx, words(len))?;
        let v = b.adam_v.ensure(&ctx, words(len))?;
        ctx.queue.write_buffer(&params, 0, bytemuck::cast_slice(&flatten(gaussians)));
        ctx.queue.write_buffer(&grad_buf, 0, bytemuck::cast_slice(&flatten(grads)));
        let mut rec = Recorder::new(&ctx, &mut self.uniform_slots);
        if len != self.adam_len {
            rec.clear(&m);
            rec.clear(&v);
            self.adam_len = len;
            self.adam_steps = 0;
        }
        self.adam_steps += 1;
        let t = self.adam_steps as i32;
        let correction1 = 1.0 - f64::from(config.beta1).powi(t);
        let correction2 = 1.0 - f64::from(config.beta2).powi(t);
        let mut uniform = vec![
            n,
            config.beta1.to_bits(),
            config.beta2.to_bits(),
            config.eps.to_bits(),
            (correction1 as f32).to_bits(),
            (correction2 as f32).to_bits(),
            0,
            0,
        ];
        let mut lr = [0u32; 16];
        for (slot, rate) in lr.iter_mut().zip(config.per_param_lr()) {
            *slot = rate.to_bits();
        }
        uniform.extend_from_slice(&lr);
        let adam = &self.kernels.adam;
        let out = ctx.checked("adam step", || {
            rec.dispatch_1d(adam, &uniform, &[&params, &grad_buf, &m, &v], n);
            self.readback.read(&mut rec, &[(&params, words(len))])
        })??;
        let updated = unflatten(&as_f32(out.first().map_or(&[][..], |w| w.as_slice())));
        gaussians.copy_from_slice(&updated);
        Ok(())
    }
}

/// The intermediate buffers of the last forward pass, for tests against the reference.
#[cfg(test)]
pub(crate) struct Intermediates {
    /// `PROJ_STRIDE` floats per splat.
    pub(crate) proj: Vec<f32>,
    /// Tile rectangle per splat.
    pub(crate) rects: Vec<[u32; 4]>,
    pub(crate) counts: Vec<u32>,
    /// `[start, end)` per tile.
    pub(crate) ranges: Vec<[u32; 2]>,
    /// Splat ids sorted by (tile, depth).
    pub(crate) sorted_splats: Vec<u32>,
}

#[cfg(test)]
impl GpuRasterizer {
    pub(crate) fn intermediates(&mut self) -> Result<Intermediates, RasterError> {
        let frame = self.frame.clone().ok_or_else(|| RasterError::InvalidInput("no forward pass yet".into()))?;
        let ctx = self.ctx.clone();
        let n = frame.num_splats as usize;
        let b = &mut self.buffers;
        let proj = b.proj.ensure(&ctx, words(n * PROJ_STRIDE as usize))?;
        let rects = b.rects.ensure(&ctx, words(n * 4))?;
        let counts = b.counts.ensure(&ctx, words(n))?;
        let tiles = (frame.tiles[0] * frame.tiles[1]) as usize;
        let ranges = b.ranges.ensure(&ctx, words(2 * tiles))?;
        let mut rec = Recorder::new(&ctx, &mut self.uniform_slots);
        let out = self.readback.read(
            &mut rec,
            &[
                (&proj, words(n * PROJ_STRIDE as usize)),
                (&rects, words(n * 4)),
                (&counts, words(n)),
                (&ranges, words(2 * tiles)),
                (&frame.sorted_splats, words(frame.intersections as usize)),
            ],
        )?;
        Ok(Intermediates {
            proj: as_f32(&out[0]),
            rects: out[1].chunks_exact(4).map(|c| [c[0], c[1], c[2], c[3]]).collect(),
            counts: out[2].clone(),
            ranges: out[3].chunks_exact(2).map(|c| [c[0], c[1]]).collect(),
            sorted_splats: out[4].clone(),
        })
    }
}
