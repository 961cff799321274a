// project_backward: one thread per Gaussian, WORKGROUP_SIZE (256) per workgroup (2D grid, see
// global_index). Recomputes the forward projection (splat_geometry.wgsl) and chains the
// rasteriser's gradients w.r.t. mean2d, conic, opacity, colour and depth back to the 14
// parameters, plus the splat's share of dL/dδ for camera_from_world <- exp(δ) camera_from_world,
// δ = [ρ; ω]. The pose shares are summed per workgroup by a tree reduction in workgroup memory
// into partials[6 block ..]; the host adds the (few) partials.
// CPU reference: project_splat_backward in slam/src/gpu/reference/project.rs, line for line.
// WGSL matrices are indexed [column][row]; the comments use (row, column).

@group(0) @binding(0) var<uniform> cam: Camera;
@group(0) @binding(1) var<storage, read> params: array<f32>;
@group(0) @binding(2) var<storage, read> counts: array<u32>;
@group(0) @binding(3) var<storage, read> raster_grads: array<f32>;
@group(0) @binding(4) var<storage, read_write> param_grads: array<f32>;
@group(0) @binding(5) var<storage, read_write> partials: array<f32>;

var<workgroup> s_twist: array<f32, 1536>;

fn at(m: mat3x3<f32>, row: u32, col: u32) -> f32 {
    return m[col][row];
}

// dL/dq for R = quat_to_matrix(q), q = (w, x, y, z) treated as free, given G = dL/dR.
fn quat_to_matrix_vjp(q: vec4<f32>, g: mat3x3<f32>) -> vec4<f32> {
    let w = q.x;
    let x = q.y;
    let y = q.z;
    let z = q.w;
    let gw = 2.0 * (-z * at(g, 0u, 1u) + y * at(g, 0u, 2u) + z * at(g, 1u, 0u) - x * at(g, 1u, 2u)
        - y * at(g, 2u, 0u) + x * at(g, 2u, 1u));
    let gx = 2.0 * (y * at(g, 0u, 1u) + z * at(g, 0u, 2u) + y * at(g, 1u, 0u) - 2.0 * x * at(g, 1u, 1u)
        - w * at(g, 1u, 2u) + z * at(g, 2u, 0u) + w * at(g, 2u, 1u) - 2.0 * x * at(g, 2u, 2u));
    let gy = 2.0 * (-2.0 * y * at(g, 0u, 0u) + x * at(g, 0u, 1u) + w * at(g, 0u, 2u) + x * at(g, 1u, 0u)
        + z * at(g, 1u, 2u) - w * at(g, 2u, 0u) + z * at(g, 2u, 1u) - 2.0 * y * at(g, 2u, 2u));
    let gz = 2.0 * (-2.0 * z * at(g, 0u, 0u) - w * at(g, 0u, 1u) + x * at(g, 0u, 2u) + w * at(g, 1u, 0u)
        - 2.0 * z * at(g, 1u, 1u) + y * at(g, 1u, 2u) + x * at(g, 2u, 0u) + y * at(g, 2u, 1u));
    return vec4<f32>(gw, gx, gy, gz);
}

@compute @workgroup_size(WORKGROUP_SIZE)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) lidx: u32) {
    let block = wid.x + wid.y * nwg.x;
    let i = block * WORKGROUP_SIZE + lidx;
    var twist = array<f32, 6>(0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
    if i < cam.num_splats {
        let p = i * PARAMS_PER_SPLAT;
        let mean = vec3<f32>(params[p], params[p + 1u], params[p + 2u]);
        let log_scale = vec3<f32>(params[p + 3u], params[p + 4u], params[p + 5u]);
        let quat = vec4<f32>(params[p + 6u], params[p + 7u], params[p + 8u], params[p + 9u]);
        let color = vec3<f32>(params[p + 11u], params[p + 12u], params[p + 13u]);
        let g = splat_geometry(cam, mean, log_scale, quat, params[p + 10u], color);
        var out = array<f32, PARAMS_PER_SPLAT>();
        if g.valid && counts[i] > 0u {
            let r = i * RASTER_GRAD_STRIDE;
            let g_mean2d = vec2<f32>(raster_grads[r], raster_grads[r + 1u]);
            let g_conic = vec3<f32>(raster_grads[r + 2u], raster_grads[r + 3u], raster_grads[r + 4u]);
            let g_opacity = raster_grads[r + 5u];
            let g_color = vec3<f32>(raster_grads[r + 6u], raster_grads[r + 7u], raster_grads[r + 8u]);
            let g_depth = raster_grads[r + 9u];
            let x = g.t.x;
            let y = g.t.y;
            let z = g.t.z;
            let tm = g.j * g.w;

            // B appears twice in the symmetric conic, so its scalar gradient splits.
            let k = mat2x2<f32>(vec2<f32>(g.conic.x, g.conic.y), vec2<f32>(g.conic.y, g.conic.z));
            let g_k = mat2x2<f32>(vec2<f32>(g_conic.x, 0.5 * g_conic.y), vec2<f32>(0.5 * g_conic.y, g_conic.z));
            let g_sigma2 = (k * g_k * k) * -1.0;
            let g_sigma3 = transpose(tm) * g_sigma2 * tm;
            let g_tm = 2.0 * g_sigma2 * tm * g.sigma3;
            let g_j = g_tm * transpose(g.w);
            let g_w = transpose(g.j) * g_tm;

            var g_t = transpose(g.j) * g_mean2d;
            let iz2 = 1.0 / (z * z);
            let iz3 = iz2 / z;
            g_t.x += g_j[2][0] * (-cam.fx * iz2);
            g_t.y += g_j[2][1] * (-cam.fy * iz2);
            g_t.z += g_depth + g_j[0][0] * (-cam.fx * iz2) + g_j[2][0] * (2.0 * cam.fx * x * iz3)
                + g_j[1][1] * (-cam.fy * iz2) + g_j[2][1] * (2.0 * cam.fy * y * iz3);
            let g_mean = transpose(g.w) * g_t;

            let g_m = 2.0 * g_sigma3 * g.m;
            let s = g.scale;
            let g_rq = g_m * mat3x3<f32>(vec3<f32>(s.x, 0.0, 0.0), vec3<f32>(0.0, s.y, 0.0), vec3<f32>(0.0, 0.0, s.z));
            let rtm = transpose(g.rq) * g_m;
            let g_log_scale = vec3<f32>(rtm[0][0], rtm[1][1], rtm[2][2]) * s;
            let g_q_unit = quat_to_matrix_vjp(g.q_unit, g_rq);
            let g_q = (g_q_unit - g.q_unit * dot(g.q_unit, g_q_unit)) / g.q_norm;

            out[0] = g_mean.x;
            out[1] = g_mean.y;
            out[2] = g_mean.z;
            out[3] = g_log_scale.x;
            out[4] = g_log_scale.y;
            out[5] = g_log_scale.z;
            out[6] = g_q.x;
            out[7] = g_q.y;
            out[8] = g_q.z;
            out[9] = g_q.w;
            out[10] = g_opacity * g.opacity * (1.0 - g.opacity);
            out[11] = g_color.x;
            out[12] = g_color.y;
            out[13] = g_color.z;

            // Left perturbation: t <- t + ρ + ω × t and R <- (I + [ω]×) R to first order.
            let a = g_w * transpose(g.w);
            let g_omega = cross(g.t, g_t) + vec3<f32>(a[1][2] - a[2][1], a[2][0] - a[0][2], a[0][1] - a[1][0]);
            twist = array<f32, 6>(g_t.x, g_t.y, g_t.z, g_omega.x, g_omega.y, g_omega.z);
        }
        for (var c = 0u; c < PARAMS_PER_SPLAT; c++) {
            param_grads[p + c] = out[c];
        }
    }
    for (var c = 0u; c < 6u; c++) {
        s_twist[c * WORKGROUP_SIZE + lidx] = twist[c];
    }
    workgroupBarrier();
    for (var half = WORKGROUP_SIZE / 2u; half > 0u; half /= 2u) {
        if lidx < half {
            for (var c = 0u; c < 6u; c++) {
                s_twist[c * WORKGROUP_SIZE + lidx] += s_twist[c * WORKGROUP_SIZE + lidx + half];
            }
        }
        workgroupBarrier();
    }
    if lidx == 0u {
        for (var c = 0u; c < 6u; c++) {
            partials[6u * block + c] = s_twist[c * WORKGROUP_SIZE];
        }
    }
}
