// atomic_cas: `accumulate` as a compare-exchange loop on the u32 bits of the float, for adapters
// without SHADER_FLOAT32_ATOMIC. Spliced into rasterize_backward.wgsl by the host; binding 7 is
// the gradient accumulator. The weak exchange may fail spuriously, so it retries with the value
// it observed.
@group(0) @binding(7) var<storage, read_write> grad_accum: array<atomic<u32>>;

fn accumulate(index: u32, value: f32) {
    var old = atomicLoad(&grad_accum[index]);
    loop {
        let result = atomicCompareExchangeWeak(&grad_accum[index], old, bitcast<u32>(bitcast<f32>(old) + value));
        if result.exchanged {
            break;
        }
        old = result.old_value;
    }
}
