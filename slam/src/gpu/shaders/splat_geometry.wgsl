// splat_geometry: the forward projection of one Gaussian, shared by `project` and
// `project_backward` (which recomputes it rather than storing a dozen matrices per splat).
// Mirrors `geometry` in slam/src/gpu/reference/project.rs line for line.

struct Geometry {
    valid: bool,
    // Camera-frame centre.
    t: vec3<f32>,
    // camera_from_world rotation.
    w: mat3x3<f32>,
    q_unit: vec4<f32>,
    q_norm: f32,
    rq: mat3x3<f32>,
    scale: vec3<f32>,
    // rq * diag(scale).
    m: mat3x3<f32>,
    sigma3: mat3x3<f32>,
    // Projection Jacobian: 3 columns, 2 rows.
    j: mat3x2<f32>,
    // Inverse 2D covariance [A, B, C].
    conic: vec3<f32>,
    mean2d: vec2<f32>,
    opacity: f32,
    radius: f32,
    // Tile rectangle [x0, y0, x1, y1), x1 > x0 and y1 > y0 when valid.
    rect: vec4<u32>,
}

// Rotation matrix of a unit quaternion (w, x, y, z).
fn quat_to_matrix(q: vec4<f32>) -> mat3x3<f32> {
    let w = q.x;
    let x = q.y;
    let y = q.z;
    let z = q.w;
    return mat3x3<f32>(
        vec3<f32>(1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y + w * z), 2.0 * (x * z - w * y)),
        vec3<f32>(2.0 * (x * y - w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z + w * x)),
        vec3<f32>(2.0 * (x * z + w * y), 2.0 * (y * z - w * x), 1.0 - 2.0 * (x * x + y * y)),
    );
}

// Tiles [first, one past last) along one axis covering [centre - r, centre + r], clamped.
fn tile_span(centre: f32, radius: f32, tiles: u32) -> vec2<u32> {
    let size = f32(TILE_SIZE);
    let hi = f32(tiles);
    return vec2<u32>(
        u32(clamp(floor((centre - radius) / size), 0.0, hi)),
        u32(clamp(floor((centre + radius) / size) + 1.0, 0.0, hi)),
    );
}

fn all_finite3(v: vec3<f32>) -> bool {
    return is_finite(v.x) && is_finite(v.y) && is_finite(v.z);
}

fn splat_geometry(cam: Camera, mean: vec3<f32>, log_scale: vec3<f32>, quat: vec4<f32>, logit: f32,
                  color: vec3<f32>) -> Geometry {
    var g: Geometry;
    g.valid = false;
    if !(all_finite3(mean) && all_finite3(log_scale) && all_finite3(quat.xyz) && is_finite(quat.w) && is_finite(logit)
        && all_finite3(color)) {
        return g;
    }
    g.w = camera_rotation(cam);
    g.t = g.w * mean + vec3<f32>(cam.t0, cam.t1, cam.t2);
    if !(g.t.z > NEAR_PLANE_M) {
        return g;
    }
    let z = g.t.z;
    g.mean2d = vec2<f32>(cam.fx * g.t.x / z + cam.cx, cam.fy * g.t.y / z + cam.cy);
    let width = f32(cam.width);
    let height = f32(cam.height);
    if g.mean2d.x < -GUARD_BAND * width || g.mean2d.x > (1.0 + GUARD_BAND) * width
        || g.mean2d.y < -GUARD_BAND * height || g.mean2d.y > (1.0 + GUARD_BAND) * height {
        return g;
    }
    g.q_norm = length(quat);
    if !(g.q_norm > 1e-12) || !is_finite(g.q_norm) {
        return g;
    }
    g.q_unit = quat / g.q_norm;
    g.rq = quat_to_matrix(g.q_unit);
    g.scale = exp(log_scale);
    g.m = g.rq * mat3x3<f32>(vec3<f32>(g.scale.x, 0.0, 0.0), vec3<f32>(0.0, g.scale.y, 0.0), vec3<f32>(0.0, 0.0, g.scale.z));
    g.sigma3 = g.m * transpose(g.m);
    g.j = mat3x2<f32>(
        vec2<f32>(cam.fx / z, 0.0),
        vec2<f32>(0.0, cam.fy / z),
        vec2<f32>(-cam.fx * g.t.x / (z * z), -cam.fy * g.t.y / (z * z)),
    );
    let tm = g.j * g.w;
    let sigma2 = tm * g.sigma3 * transpose(tm);
    let a = sigma2[0][0] + COV_DILATION_PX2;
    let b = sigma2[1][0];
    let c = sigma2[1][1] + COV_DILATION_PX2;
    let det = a * c - b * b;
    if !(det > 0.0) || !is_finite(det) {
        return g;
    }
    g.conic = vec3<f32>(c / det, -b / det, a / det);
    g.opacity = 1.0 / (1.0 + exp(-logit));
    let extent = 2.0 * log(g.opacity / ALPHA_MIN);
    if !(extent > 0.0) {
        return g;
    }
    let mid = 0.5 * (a + c);
    let lambda_max = mid + sqrt(0.25 * (a - c) * (a - c) + b * b);
    g.radius = sqrt(extent * lambda_max);
    if !is_finite(g.radius) || !all_finite3(g.conic) {
        return g;
    }
    let xs = tile_span(g.mean2d.x, g.radius, cam.tiles_x);
    let ys = tile_span(g.mean2d.y, g.radius, cam.tiles_y);
    if xs.x >= xs.y || ys.x >= ys.y {
        return g;
    }
    g.rect = vec4<u32>(xs.x, ys.x, xs.y, ys.y);
    g.valid = true;
    return g;
}
