// adam: one bias-corrected Adam step, one thread per packed parameter (per_element.wgsl). The
// learning rate is looked up by the parameter's slot within its Gaussian (mean, log-scale,
// rotation, opacity, colour); the host computes the bias corrections 1 - beta^t in f64. A
// non-finite gradient counts as zero so that it cannot poison the moments.
// CPU reference: adam_step in slam/src/gpu/reference/adam.rs.

struct Params {
    n: u32,
    beta1: f32,
    beta2: f32,
    eps: f32,
    correction1: f32,
    correction2: f32,
    _pad0: u32,
    _pad1: u32,
    // Learning rate of slot k at lr[k / 4][k % 4].
    lr: array<vec4<f32>, 4>,
}

@group(0) @binding(0) var<uniform> u: Params;
@group(0) @binding(1) var<storage, read_write> params: array<f32>;
@group(0) @binding(2) var<storage, read> grads: array<f32>;
@group(0) @binding(3) var<storage, read_write> m: array<f32>;
@group(0) @binding(4) var<storage, read_write> v: array<f32>;

fn element(k: u32) {
    var g = grads[k];
    if !is_finite(g) {
        g = 0.0;
    }
    let m_new = u.beta1 * m[k] + (1.0 - u.beta1) * g;
    let v_new = u.beta2 * v[k] + (1.0 - u.beta2) * g * g;
    m[k] = m_new;
    v[k] = v_new;
    let slot = k % PARAMS_PER_SPLAT;
    let lr = u.lr[slot / 4u][slot % 4u];
    params[k] -= lr * (m_new / u.correction1) / (sqrt(v_new / u.correction2) + u.eps);
}
