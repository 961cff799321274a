//! The wgpu device the kernels run on: adapter choice, feature negotiation, error capture.
//!
//! All calls are synchronous: wgpu's futures are driven with `pollster`, and readbacks wait for
//! the device (`PollType::wait_indefinitely`). On a machine without a GPU the Vulkan adapter is
//! Mesa's lavapipe ("llvmpipe", device type `Cpu`), which is how CI runs the kernels.

use thiserror::Error;

/// Errors of the rasteriser (either backend).
///
/// Kept apart from [`crate::EngineError`] so that adding the GPU does not change the engine's
/// error type, which other crates match exhaustively.
#[derive(Debug, Error)]
pub enum RasterError {
    /// No usable adapter (no driver, no device); the caller can fall back to
    /// [`crate::gpu::Rasterizer::Cpu`].
    #[error("no GPU adapter available: {0}")]
    GpuUnavailable(String),
    /// Device creation, shader compilation, a buffer past the device's limits, a failed readback.
    #[error("GPU error: {0}")]
    Gpu(String),
    /// The caller's data does not fit the call (sizes disagree, backward before forward).
    #[error("invalid rasteriser input: {0}")]
    InvalidInput(String),
}

/// How to set up the device.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct GpuOptions {
    /// Use the compare-exchange float add even where the adapter has native float atomics (to
    /// test that path on any adapter).
    pub force_cas_atomics: bool,
}

/// What an adapter says about itself, without opening a device (for admission decisions).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct AdapterSummary {
    /// The adapter's name.
    pub name: String,
    /// Its backend (Vulkan, Metal, ...).
    pub backend: String,
    /// A CPU driver (Mesa's lavapipe), on which mapping uses the fast CPU path instead.
    pub is_cpu: bool,
    /// The largest buffer it allows, bytes. wgpu 30 reports no total memory size; this is the
    /// nearest figure it has, and only an upper bound of one allocation.
    pub max_buffer_size: u64,
}

impl AdapterSummary {
    /// The default adapter (as [`GpuContext::new`] would pick it), without creating a device.
    pub fn probe() -> Result<Self, RasterError> {
        let instance = wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env());
        let adapter = pollster::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions {
            power_preference: wgpu::PowerPreference::HighPerformance,
            ..wgpu::RequestAdapterOptions::default()
        }))
        .map_err(|e| RasterError::GpuUnavailable(e.to_string()))?;
        let info = adapter.get_info();
        Ok(Self {
            name: info.name,
            backend: format!("{:?}", info.backend),
            is_cpu: info.device_type == wgpu::DeviceType::Cpu,
            max_buffer_size: adapter.limits().max_buffer_size,
        })
    }
}

/// A wgpu device and queue, and what the kernels need to know about them. Cheap to clone.
#[derive(Debug, Clone)]
pub struct GpuContext {
    pub(crate) device: wgpu::Device,
    pub(crate) queue: wgpu::Queue,
    info: wgpu::AdapterInfo,
    native_float_atomics: bool,
    pub(crate) max_binding_bytes: u64,
}

impl GpuContext {
    /// Opens the default adapter (high performance preference; `WGPU_BACKEND` and friends are
    /// honoured) with [`GpuOptions::default`].
    pub fn new() -> Result<Self, RasterError> {
        Self::with_options(&GpuOptions::default())
    }

    /// Opens the default adapter with `options`, and logs one line naming it.
    pub fn with_options(options: &GpuOptions) -> Result<Self, RasterError> {
        let instance = wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env());
        let adapter = pollster::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions {
            power_preference: wgpu::PowerPreference::HighPerformance,
            ..wgpu::RequestAdapterOptions::default()
        }))
        .map_err(|e| {
            RasterError::GpuUnavailable(format!(
                "{e} (on a machine without a GPU, install Mesa's lavapipe: apt-get install mesa-vulkan-drivers libvulkan1)"
            ))
        })?;
        let info = adapter.get_info();
        let native_float_atomics =
            adapter.features().contains(wgpu::Features::SHADER_FLOAT32_ATOMIC) && !options.force_cas_atomics;
        let adapter_limits = adapter.limits();
        let required_limits = wgpu::Limits {
            max_storage_buffer_binding_size: adapter_limits.max_storage_buffer_binding_size,
            max_buffer_size: adapter_limits.max_buffer_size,
            ..wgpu::Limits::default()
        };
        let required_features =
            if native_float_atomics { wgpu::Features::SHADER_FLOAT32_ATOMIC } else { wgpu::Features::empty() };
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("scout-rasteriser"),
            required_features,
            required_limits,
            ..wgpu::DeviceDescriptor::default()
        }))
        .map_err(|e| RasterError::Gpu(format!("requesting a device from {}: {e}", info.name)))?;
        tracing::info!(
            adapter = %info.name,
            backend = ?info.backend,
            device_type = ?info.device_type,
            native_float_atomics,
            "GPU rasteriser adapter"
        );
        let max_binding_bytes = adapter_limits.max_storage_buffer_binding_size.min(adapter_limits.max_buffer_size);
        Ok(Self { device, queue, info, native_float_atomics, max_binding_bytes })
    }

    /// The adapter's name, backend and type.
    pub fn adapter_info(&self) -> &wgpu::AdapterInfo {
        &self.info
    }

    /// Whether the backward pass uses native `atomic<f32>` adds (else a compare-exchange loop).
    pub fn native_float_atomics(&self) -> bool {
        self.native_float_atomics
    }

    /// Device memory held by this device's allocator (allocated and reserved bytes), where the
    /// backend reports it (Vulkan and DX12 do; others return `None`).
    pub fn memory_bytes(&self) -> Option<(u64, u64)> {
        self.device.generate_allocator_report().map(|r| (r.total_allocated_bytes, r.total_reserved_bytes))
    }

    /// Runs `f` and turns any validation or out-of-memory error wgpu reports meanwhile into a
    /// [`RasterError::Gpu`] (wgpu would otherwise panic in its default error handler).
    pub(crate) fn checked<T>(&self, what: &str, f: impl FnOnce() -> T) -> Result<T, RasterError> {
        let oom = self.device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
        let validation = self.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let value = f();
        let validation = pollster::block_on(validation.pop());
        let oom = pollster::block_on(oom.pop());
        match validation.or(oom) {
            Some(e) => Err(RasterError::Gpu(format!("{what}: {e}"))),
            None => Ok(value),
        }
    }
}
