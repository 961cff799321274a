// atomic_native: `accumulate` as a native float atomic add (needs SHADER_FLOAT32_ATOMIC).
// Spliced into rasterize_backward.wgsl by the host; binding 7 is the gradient accumulator.
@group(0) @binding(7) var<storage, read_write> grad_accum: array<atomic<f32>>;

fn accumulate(index: u32, value: f32) {
    atomicAdd(&grad_accum[index], value);
}
