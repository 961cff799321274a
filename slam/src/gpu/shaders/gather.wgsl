// gather: out[k] = src[index[k]], one thread per output element (per_element.wgsl). Puts the per-
// splat tile counts into depth order before their prefix sum, so intersections come out front to
// back within every tile.

@group(0) @binding(0) var<uniform> u: CountParams;
@group(0) @binding(1) var<storage, read> src: array<u32>;
@group(0) @binding(2) var<storage, read> index: array<u32>;
@group(0) @binding(3) var<storage, read_write> out: array<u32>;

fn element(k: u32) {
    out[k] = src[index[k]];
}
