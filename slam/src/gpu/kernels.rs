//! Compute pipelines built from `shaders/*.wgsl` (beside this file), and the plumbing every kernel's host code
//! shares: grow-only buffers, per-dispatch uniforms, dispatch geometry and readback.
//!
//! Each kernel is compiled from a generated `const` block (the constants of
//! [`crate::gpu::types`], so WGSL and Rust cannot disagree), `common.wgsl`, optional helpers and
//! the kernel file. Bind group layouts are taken from the shader (`layout: None`): binding 0 is
//! the kernel's uniform, bindings 1.. its storage buffers in declaration order.

use std::sync::mpsc::sync_channel;

use super::context::{GpuContext, RasterError};
use super::types::TRANSMITTANCE_MIN;
use super::types::{ALPHA_MAX, ALPHA_MIN, COV_DILATION_PX2, GAUSSIAN_PARAMS, GUARD_BAND, NEAR_PLANE_M, TILE_SIZE};

/// Threads per workgroup of every 1D kernel.
pub(crate) const WORKGROUP_SIZE: u32 = 256;
/// Floats per projected splat in the `proj` buffer.
pub(crate) const PROJ_STRIDE: u32 = 12;
/// Floats per splat of the rasteriser's gradient (mean2d 2, conic 3, opacity, colour 3, depth).
pub(crate) const RASTER_GRAD_STRIDE: u32 = 10;
/// Floats per pixel of the forward output: rgb, depth, alpha, final transmittance.
pub(crate) const PIXEL_STRIDE: u32 = 6;
/// Floats per pixel of the cotangents: rgb, depth, alpha.
pub(crate) const COTANGENT_STRIDE: u32 = 5;
/// Digits of one radix-sort pass (4 bits).
pub(crate) const RADIX: u32 = 16;
/// Bits sorted per radix pass.
pub(crate) const RADIX_BITS: u32 = 4;
/// Bytes reserved for each dispatch's uniform: the largest `min_uniform_buffer_offset_alignment`.
const UNIFORM_SLOT_BYTES: u64 = 256;
/// Most workgroups along one dispatch dimension (WebGPU's guaranteed limit).
const MAX_GROUPS_PER_DIM: u32 = 65_535;

const COMMON: &str = include_str!("shaders/common.wgsl");
const SPLAT_GEOMETRY: &str = include_str!("shaders/splat_geometry.wgsl");
const PER_ELEMENT: &str = include_str!("shaders/per_element.wgsl");
const TILE_SPLATS: &str = include_str!("shaders/tile_splats.wgsl");

/// The `const` block every kernel starts with.
fn constants() -> String {
    format!(
        "const WORKGROUP_SIZE: u32 = {WORKGROUP_SIZE}u;\n\
         const TILE_SIZE: u32 = {TILE_SIZE}u;\n\
         const PARAMS_PER_SPLAT: u32 = {GAUSSIAN_PARAMS}u;\n\
         const PROJ_STRIDE: u32 = {PROJ_STRIDE}u;\n\
         const RASTER_GRAD_STRIDE: u32 = {RASTER_GRAD_STRIDE}u;\n\
         const RADIX: u32 = {RADIX}u;\n\
         const NEAR_PLANE_M: f32 = {:e};\n\
         const GUARD_BAND: f32 = {:e};\n\
         const COV_DILATION_PX2: f32 = {:e};\n\
         const ALPHA_MIN: f32 = {:e};\n\
         const ALPHA_MAX: f32 = {:e};\n\
         const TRANSMITTANCE_MIN: f32 = {:e};\n",
        NEAR_PLANE_M as f32,
        GUARD_BAND as f32,
        COV_DILATION_PX2 as f32,
        ALPHA_MIN as f32,
        ALPHA_MAX as f32,
        TRANSMITTANCE_MIN as f32,
    )
}

/// The kernels, named after their files.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum KernelName {
    Project,
    PrefixSumScan,
    PrefixSumAdd,
    RadixCount,
    RadixScatter,
    Gather,
    MapIntersections,
    TileRanges,
    RasterizeForward,
    RasterizeBackward { native_atomics: bool },
    ProjectBackward,
    Adam,
}

impl KernelName {
    /// The full WGSL source of the kernel.
    pub(crate) fn source(self) -> String {
        let (helpers, body): (&[&str], String) = match self {
            Self::Project => (&[SPLAT_GEOMETRY], include_str!("shaders/project.wgsl").into()),
            Self::PrefixSumScan => (&[], include_str!("shaders/prefix_sum_scan.wgsl").into()),
            Self::PrefixSumAdd => (&[], include_str!("shaders/prefix_sum_add.wgsl").into()),
            Self::RadixCount => (&[], include_str!("shaders/radix_count.wgsl").into()),
            Self::RadixScatter => (&[], include_str!("shaders/radix_scatter.wgsl").into()),
            Self::Gather => (&[PER_ELEMENT], include_str!("shaders/gather.wgsl").into()),
            Self::MapIntersections => (&[PER_ELEMENT], include_str!("shaders/map_intersections.wgsl").into()),
            Self::TileRanges => (&[PER_ELEMENT], include_str!("shaders/tile_ranges.wgsl").into()),
            Self::RasterizeForward => (&[TILE_SPLATS], include_str!("shaders/rasterize_forward.wgsl").into()),
            Self::RasterizeBackward { native_atomics } => {
                let accumulate = if native_atomics {
                    include_str!("shaders/atomic_native.wgsl")
                } else {
                    include_str!("shaders/atomic_cas.wgsl")
                };
                (&[TILE_SPLATS], include_str!("shaders/rasterize_backward.wgsl").replace("//ACCUMULATE", accumulate))
            }
            Self::ProjectBackward => (&[SPLAT_GEOMETRY], include_str!("shaders/project_backward.wgsl").into()),
            Self::Adam => (&[PER_ELEMENT], include_str!("shaders/adam.wgsl").into()),
        };
        let mut source = constants();
        source.push_str(COMMON);
        for helper in helpers {
            source.push_str(helper);
        }
        source.push_str(&body);
        source
    }
}

/// A compiled compute pipeline.
#[derive(Debug)]
pub(crate) struct Kernel {
    name: KernelName,
    pipeline: wgpu::ComputePipeline,
    layout: wgpu::BindGroupLayout,
}

impl Kernel {
    /// Compiles `name`; shader errors come back as [`RasterError::Gpu`] with naga's message.
    pub(crate) fn new(ctx: &GpuContext, name: KernelName) -> Result<Self, RasterError> {
        let label = format!("{name:?}");
        let (pipeline, layout) = ctx.checked(&format!("compiling {label}"), || {
            let module = ctx.device.create_shader_module(wgpu::ShaderModuleDescriptor {
                label: Some(&label),
                source: wgpu::ShaderSource::Wgsl(name.source().into()),
            });
            let pipeline = ctx.device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                label: Some(&label),
                layout: None,
                module: &module,
                entry_point: Some("main"),
                compilation_options: wgpu::PipelineCompilationOptions::default(),
                cache: None,
            });
            let layout = pipeline.get_bind_group_layout(0);
            (pipeline, layout)
        })?;
        Ok(Self { name, pipeline, layout })
    }
}

/// A storage buffer that is reallocated only when a call needs more than it has (to the next
/// power of two), so steady-state calls allocate nothing.
#[derive(Debug)]
pub(crate) struct GrowBuffer {
    label: &'static str,
    buffer: Option<wgpu::Buffer>,
}

impl GrowBuffer {
    pub(crate) const fn new(label: &'static str) -> Self {
        Self { label, buffer: None }
    }

    /// A buffer of at least `bytes` (contents undefined after a reallocation).
    pub(crate) fn ensure(&mut self, ctx: &GpuContext, bytes: u64) -> Result<wgpu::Buffer, RasterError> {
        let bytes = bytes.max(16);
        if let Some(buffer) = &self.buffer
            && buffer.size() >= bytes
        {
            return Ok(buffer.clone());
        }
        if bytes > ctx.max_binding_bytes {
            return Err(RasterError::Gpu(format!(
                "{} needs {bytes} bytes, more than the device's {}-byte storage binding limit",
                self.label, ctx.max_binding_bytes
            )));
        }
        let size = bytes.next_power_of_two().min(ctx.max_binding_bytes.max(bytes));
        let buffer = ctx.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(self.label),
            size: size.div_ceil(4) * 4,
            usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST | wgpu::BufferUsages::COPY_SRC,
            mapped_at_creation: false,
        });
        self.buffer = Some(buffer.clone());
        Ok(buffer)
    }
}

/// Records dispatches into one command encoder, giving each its own uniform slot.
///
/// `queue.write_buffer` lands before the next submit, so uniforms written for this encoder must
/// not share a slot: the slot counter only resets in [`Self::submit`].
pub(crate) struct Recorder<'a> {
    ctx: &'a GpuContext,
    slots: &'a mut Vec<wgpu::Buffer>,
    next_slot: usize,
    encoder: wgpu::CommandEncoder,
}

impl<'a> Recorder<'a> {
    pub(crate) fn new(ctx: &'a GpuContext, slots: &'a mut Vec<wgpu::Buffer>) -> Self {
        let encoder = ctx.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("rasteriser") });
        Self { ctx, slots, next_slot: 0, encoder }
    }

    pub(crate) fn ctx(&self) -> &GpuContext {
        self.ctx
    }

    fn uniform(&mut self, words: &[u32]) -> wgpu::Buffer {
        if self.next_slot == self.slots.len() {
            self.slots.push(self.ctx.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("kernel uniform"),
                size: UNIFORM_SLOT_BYTES,
                usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            }));
        }
        let slot = self.slots[self.next_slot].clone();
        self.next_slot += 1;
        let mut bytes = vec![0u8; UNIFORM_SLOT_BYTES as usize];
        let data: &[u8] = bytemuck::cast_slice(words);
        bytes[..data.len()].copy_from_slice(data);
        self.ctx.queue.write_buffer(&slot, 0, &bytes);
        slot
    }

    /// Records `kernel` over `groups` workgroups with `uniform` at binding 0 and `buffers` at
    /// bindings 1, 2, ...
    pub(crate) fn dispatch(&mut self, kernel: &Kernel, uniform: &[u32], buffers: &[&wgpu::Buffer], groups: [u32; 2]) {
        if groups[0] == 0 || groups[1] == 0 {
            return;
        }
        let uniform = self.uniform(uniform);
        let mut entries = vec![wgpu::BindGroupEntry { binding: 0, resource: uniform.as_entire_binding() }];
        for (k, buffer) in buffers.iter().enumerate() {
            entries.push(wgpu::BindGroupEntry { binding: k as u32 + 1, resource: buffer.as_entire_binding() });
        }
        let label = format!("{:?}", kernel.name);
        let bind_group = self.ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some(&label),
            layout: &kernel.layout,
            entries: &entries,
        });
        let mut pass = self
            .encoder
            .begin_compute_pass(&wgpu::ComputePassDescriptor { label: Some(&label), timestamp_writes: None });
        pass.set_pipeline(&kernel.pipeline);
        pass.set_bind_group(0, &bind_group, &[]);
        pass.dispatch_workgroups(groups[0], groups[1], 1);
    }

    /// Records a 1D kernel over `threads` threads of [`WORKGROUP_SIZE`].
    pub(crate) fn dispatch_1d(&mut self, kernel: &Kernel, uniform: &[u32], buffers: &[&wgpu::Buffer], threads: u32) {
        self.dispatch(kernel, uniform, buffers, grid_1d(threads.div_ceil(WORKGROUP_SIZE)));
    }

    /// Records zeroing `buffer` (whole).
    pub(crate) fn clear(&mut self, buffer: &wgpu::Buffer) {
        self.encoder.clear_buffer(buffer, 0, None);
    }

    /// Records a buffer-to-buffer copy of `bytes` (a multiple of 4).
    pub(crate) fn copy(
        &mut self,
        src: &wgpu::Buffer,
        src_offset: u64,
        dst: &wgpu::Buffer,
        dst_offset: u64,
        bytes: u64,
    ) {
        if bytes > 0 {
            self.encoder.copy_buffer_to_buffer(src, src_offset, dst, dst_offset, bytes);
        }
    }

    /// Submits what was recorded and starts a new encoder.
    pub(crate) fn submit(&mut self) {
        let encoder =
            self.ctx.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("rasteriser") });
        let done = std::mem::replace(&mut self.encoder, encoder);
        self.ctx.queue.submit([done.finish()]);
        self.next_slot = 0;
    }
}

/// Workgroup counts `[x, y]` for `groups` workgroups of a 1D kernel (see `global_index` in
/// common.wgsl): x up to the per-dimension limit, y as many rows as needed.
pub(crate) fn grid_1d(groups: u32) -> [u32; 2] {
    if groups <= MAX_GROUPS_PER_DIM { [groups, 1] } else { [MAX_GROUPS_PER_DIM, groups.div_ceil(MAX_GROUPS_PER_DIM)] }
}

/// Reads byte ranges of device buffers back to the host in one submit, through a grow-only
/// staging buffer.
#[derive(Debug)]
pub(crate) struct Readback {
    staging: Option<wgpu::Buffer>,
}

impl Readback {
    pub(crate) const fn new() -> Self {
        Self { staging: None }
    }

    /// Copies each `(buffer, bytes)` (from offset 0) and returns their contents as `u32` words.
    pub(crate) fn read(
        &mut self,
        recorder: &mut Recorder<'_>,
        sources: &[(&wgpu::Buffer, u64)],
    ) -> Result<Vec<Vec<u32>>, RasterError> {
        // Map offsets must be multiples of MAP_ALIGNMENT (8); 256 also suits every copy.
        let offsets: Vec<u64> = sources
            .iter()
            .scan(0u64, |next, (_, bytes)| {
                let at = *next;
                *next += bytes.div_ceil(256) * 256;
                Some(at)
            })
            .collect();
        let total = sources.iter().map(|(_, b)| b.div_ceil(256) * 256).sum::<u64>().max(256);
        let ctx = recorder.ctx();
        let staging = match &self.staging {
            Some(buffer) if buffer.size() >= total => buffer.clone(),
            _ => {
                let buffer = ctx.device.create_buffer(&wgpu::BufferDescriptor {
                    label: Some("readback"),
                    size: total.next_power_of_two(),
                    usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                    mapped_at_creation: false,
                });
                self.staging = Some(buffer.clone());
                buffer
            }
        };
        for ((buffer, bytes), offset) in sources.iter().zip(&offsets) {
            recorder.copy(buffer, 0, &staging, *offset, *bytes);
        }
        recorder.submit();
        let ctx = recorder.ctx();
        let slice = staging.slice(..total);
        let (sender, receiver) = sync_channel(1);
        slice.map_async(wgpu::MapMode::Read, move |result| {
            // The receiver outlives the poll below; a send can only fail if it is gone.
            let _ = sender.send(result);
        });
        ctx.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| RasterError::Gpu(format!("waiting for the device: {e}")))?;
        receiver
            .recv()
            .map_err(|e| RasterError::Gpu(format!("readback callback lost: {e}")))?
            .map_err(|e| RasterError::Gpu(format!("mapping the readback buffer: {e}")))?;
        let out = {
            let view = slice.get_mapped_range().map_err(|e| RasterError::Gpu(format!("readback view: {e}")))?;
            sources
                .iter()
                .zip(&offsets)
                .map(|((_, bytes), offset)| {
                    let range = &view[*offset as usize..(*offset + *bytes) as usize];
                    range.chunks_exact(4).map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()
                })
                .collect()
        };
        staging.unmap();
        Ok(out)
    }
}

/// `f32` values of `u32` words read back.
pub(crate) fn as_f32(words: &[u32]) -> Vec<f32> {
    words.iter().map(|w| f32::from_bits(*w)).collect()
}
