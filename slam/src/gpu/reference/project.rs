//! Projection of 3D Gaussians to screen-space splats (EWA splatting, Zwicker et al. 2002, as in
//! 3DGS) and its vector-Jacobian product, including the camera-pose gradient.
//!
//! Forward: `t = R p + τ` (camera frame), `Σ₃ = (Q S)(Q S)ᵀ` with `Q` the rotation of the
//! normalised quaternion and `S = diag(exp(log_scale))`, `Σ₂ = (J R) Σ₃ (J R)ᵀ + 0.3 I` with `J`
//! the Jacobian of the perspective projection at `t`, conic `= Σ₂⁻¹`.

use nalgebra::{Isometry3, Matrix2, Matrix2x3, Matrix3, Point3, RealField, Vector2, Vector3, Vector6};

use super::{Projected, ProjectedGrad, Splat};
use crate::geom::PinholeCamera;
use crate::gpu::types::{ALPHA_MIN, COV_DILATION_PX2, GUARD_BAND, NEAR_PLANE_M, TILE_SIZE};

/// Everything the forward projection computes that the backward pass needs again.
struct Geometry {
    /// Camera-frame centre.
    t: Vector3<f64>,
    /// `camera_from_world` rotation.
    w: Matrix3<f64>,
    /// World-frame covariance and how it was built.
    cov: WorldCovariance<f64>,
    /// Projection Jacobian at `t`.
    j: Matrix2x3<f64>,
    /// Conic as a symmetric matrix.
    conic: Matrix2<f64>,
    projected: Projected,
}

/// The rotation matrix of a unit quaternion `[w, x, y, z]` (in either precision: the fast CPU
/// path uses it in `f32`).
pub fn quat_to_matrix<T: RealField + Copy>(q: &[T; 4]) -> Matrix3<T> {
    let [w, x, y, z] = *q;
    let one = T::one();
    let two = one + one;
    Matrix3::new(
        one - two * (y * y + z * z),
        two * (x * y - w * z),
        two * (x * z + w * y),
        two * (x * y + w * z),
        one - two * (x * x + z * z),
        two * (y * z - w * x),
        two * (x * z - w * y),
        two * (y * z + w * x),
        one - two * (x * x + y * y),
    )
}

/// `∂L/∂q` given `G = ∂L/∂R` for `R = quat_to_matrix(q)` (q treated as free, not unit).
pub fn quat_to_matrix_vjp<T: RealField + Copy>(q: &[T; 4], g: &Matrix3<T>) -> [T; 4] {
    let [w, x, y, z] = *q;
    let two = T::one() + T::one();
    let gw = two * (-z * g[(0, 1)] + y * g[(0, 2)] + z * g[(1, 0)] - x * g[(1, 2)] - y * g[(2, 0)] + x * g[(2, 1)]);
    let gx = two
        * (y * g[(0, 1)] + z * g[(0, 2)] + y * g[(1, 0)] - two * x * g[(1, 1)] - w * g[(1, 2)]
            + z * g[(2, 0)]
            + w * g[(2, 1)]
            - two * x * g[(2, 2)]);
    let gy = two
        * (-two * y * g[(0, 0)] + x * g[(0, 1)] + w * g[(0, 2)] + x * g[(1, 0)] + z * g[(1, 2)] - w * g[(2, 0)]
            + z * g[(2, 1)]
            - two * y * g[(2, 2)]);
    let gz = two
        * (-two * z * g[(0, 0)] - w * g[(0, 1)] + x * g[(0, 2)] + w * g[(1, 0)] - two * z * g[(1, 1)]
            + y * g[(1, 2)]
            + x * g[(2, 0)]
            + y * g[(2, 1)]);
    [gw, gx, gy, gz]
}

/// A Gaussian's world-frame covariance `Σ₃ = (Q S)(Q S)ᵀ` with what its vector-Jacobian product
/// needs, in either precision (the fast CPU path uses it in `f32`).
pub struct WorldCovariance<T: RealField + Copy> {
    /// Normalised quaternion `[w, x, y, z]`.
    pub q_unit: [T; 4],
    /// The norm the quaternion had.
    pub q_norm: T,
    /// Rotation matrix of `q_unit`.
    pub rq: Matrix3<T>,
    /// `exp(log_scale)`.
    pub scale: Vector3<T>,
    /// `rq · diag(scale)`.
    pub m: Matrix3<T>,
    /// `Σ₃`.
    pub sigma3: Matrix3<T>,
}

impl<T: RealField + Copy> WorldCovariance<T> {
    /// `None` for a quaternion with no rotation to normalise to (zero, non-finite, or so small
    /// that dividing by its norm would overflow).
    pub fn new(log_scale: Vector3<T>, rotation: [T; 4]) -> Option<Self> {
        let q_norm = rotation.iter().fold(T::zero(), |acc, c| acc + *c * *c).sqrt();
        if !q_norm.is_finite() || q_norm <= nalgebra::convert(1e-12) {
            return None;
        }
        let q_unit = rotation.map(|c| c / q_norm);
        let rq = quat_to_matrix(&q_unit);
        let scale = log_scale.map(|v| v.exp());
        let m = rq * Matrix3::from_diagonal(&scale);
        Some(Self { q_unit, q_norm, rq, scale, m, sigma3: m * m.transpose() })
    }

    /// dL/d log-scale and dL/d quaternion (not unit) given `g_sigma3 = dL/dΣ₃`.
    pub fn backward(&self, g_sigma3: &Matrix3<T>) -> (Vector3<T>, [T; 4]) {
        let two = T::one() + T::one();
        let g_m = g_sigma3 * self.m * two;
        let g_rq = g_m * Matrix3::from_diagonal(&self.scale);
        let g_s = (self.rq.transpose() * g_m).diagonal();
        let g_q_unit = quat_to_matrix_vjp(&self.q_unit, &g_rq);
        // Through q / |q|: remove the radial component, scale by 1/|q|.
        let radial = (0..4).fold(T::zero(), |acc, i| acc + self.q_unit[i] * g_q_unit[i]);
        let g_q = std::array::from_fn(|i| (g_q_unit[i] - self.q_unit[i] * radial) / self.q_norm);
        (g_s.component_mul(&self.scale), g_q)
    }
}

fn sigmoid(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

/// The tile index range `[first, one past last)` along one axis covering `[centre - r, centre + r]`,
/// clamped to `[0, tiles]`.
fn tile_span(centre: f64, radius: f64, tiles: u32) -> (u32, u32) {
    let size = f64::from(TILE_SIZE);
    let clamp = |v: f64| v.clamp(0.0, f64::from(tiles)) as u32;
    (clamp(((centre - radius) / size).floor()), clamp(((centre + radius) / size).floor() + 1.0))
}

/// A splat's footprint on the image from its 2-D covariance (dilation included) and opacity: the
/// conic `[A, B, C]` (the inverse covariance) and the opacity-aware radius
/// `√(2 ln(opacity / ALPHA_MIN) λ_max)`. `None` for a covariance that is not positive definite,
/// or where even the centre is below the alpha threshold (the splat is invisible everywhere).
/// Shared by the reference (`f64`) and the fast path (`f32`).
pub fn footprint<T: RealField + Copy>(sigma2: &Matrix2<T>, opacity: T) -> Option<([T; 3], T)> {
    let (a, b, c) = (sigma2[(0, 0)], sigma2[(0, 1)], sigma2[(1, 1)]);
    let det = a * c - b * b;
    if !det.is_finite() || det <= T::zero() {
        return None;
    }
    let conic = [c / det, -b / det, a / det];
    let two = T::one() + T::one();
    let extent = two * (opacity / T::from_subset(&ALPHA_MIN)).ln();
    if !extent.is_finite() || extent <= T::zero() {
        return None;
    }
    let mid = T::from_subset(&0.5) * (a + c);
    let lambda_max = mid + (T::from_subset(&0.25) * (a - c) * (a - c) + b * b).sqrt();
    let radius = (extent * lambda_max).sqrt();
    radius.is_finite().then_some((conic, radius))
}

fn geometry(splat: &Splat, camera: &PinholeCamera, camera_from_world: &Isometry3<f64>) -> Option<Geometry> {
    if !splat.to_array().iter().all(|v| v.is_finite()) {
        return None;
    }
    let t = (camera_from_world * Point3::from(splat.mean)).coords;
    if t.z.is_nan() || t.z <= NEAR_PLANE_M {
        return None;
    }
    let (fx, fy) = (camera.fx, camera.fy);
    let (width, height) = (f64::from(camera.width), f64::from(camera.height));
    let mean2d = Vector2::new(fx * t.x / t.z + camera.cx, fy * t.y / t.z + camera.cy);
    let outside = |v: f64, size: f64| v < -GUARD_BAND * size || v > (1.0 + GUARD_BAND) * size;
    if outside(mean2d.x, width) || outside(mean2d.y, height) {
        return None;
    }
    let cov = WorldCovariance::new(splat.log_scale, splat.rotation)?;
    let sigma3 = cov.sigma3;
    let w = camera_from_world.rotation.to_rotation_matrix().into_inner();
    let j = Matrix2x3::new(fx / t.z, 0.0, -fx * t.x / (t.z * t.z), 0.0, fy / t.z, -fy * t.y / (t.z * t.z));
    let tm = j * w;
    let sigma2 = tm * sigma3 * tm.transpose() + Matrix2::identity() * COV_DILATION_PX2;
    let opacity = sigmoid(splat.opacity_logit);
    let (conic, radius) = footprint(&sigma2, opacity)?;
    let tiles_x = camera.width.div_ceil(TILE_SIZE);
    let tiles_y = camera.height.div_ceil(TILE_SIZE);
    let (x0, x1) = tile_span(mean2d.x, radius, tiles_x);
    let (y0, y1) = tile_span(mean2d.y, radius, tiles_y);
    if x0 >= x1 || y0 >= y1 {
        return None;
    }
    let projected = Projected {
        mean2d,
        conic,
        opacity,
        depth: t.z,
        color: splat.color,
        radius,
        tile_min: [x0, y0],
        tile_max: [x1, y1],
    };
    let conic = Matrix2::new(conic[0], conic[1], conic[1], conic[2]);
    Some(Geometry { t, w, cov, j, conic, projected })
}

/// Projects one Gaussian; `None` when it is culled (non-finite parameters, behind the near plane,
/// centre outside the guard band, degenerate covariance, too transparent to ever reach
/// [`ALPHA_MIN`], or no tile covered).
pub fn project_splat(splat: &Splat, camera: &PinholeCamera, camera_from_world: &Isometry3<f64>) -> Option<Projected> {
    geometry(splat, camera, camera_from_world).map(|g| g.projected)
}

/// [`project_splat`] for every Gaussian.
pub fn project(splats: &[Splat], camera: &PinholeCamera, camera_from_world: &Isometry3<f64>) -> Vec<Option<Projected>> {
    splats.iter().map(|s| project_splat(s, camera, camera_from_world)).collect()
}

/// What the projection's vector-Jacobian product needs of one projected Gaussian, in either
/// precision (the `f64` reference here, the fast CPU path's `f32`).
pub struct ProjectionPoint<T: RealField + Copy> {
    /// Camera-frame centre.
    pub t: Vector3<T>,
    /// `camera_from_world` rotation.
    pub w: Matrix3<T>,
    /// Projection Jacobian at `t`.
    pub j: Matrix2x3<T>,
    /// Conic `Σ₂⁻¹` as a symmetric matrix.
    pub conic: Matrix2<T>,
    /// World-frame covariance `Σ₃`.
    pub sigma3: Matrix3<T>,
    /// Focal lengths, pixels.
    pub focal: (T, T),
}

/// dL/d the projection's inputs, from dL/d its outputs.
pub struct ProjectionVjp<T: RealField + Copy> {
    /// dL/d the world-frame mean.
    pub mean: Vector3<T>,
    /// dL/d `Σ₃` (for [`WorldCovariance::backward`]).
    pub sigma3: Matrix3<T>,
    /// This Gaussian's share of dL/dδ for `camera_from_world ← exp(δ) · camera_from_world`,
    /// `[ρ; ω]`.
    pub twist: Vector6<T>,
}

impl<T: RealField + Copy> ProjectionPoint<T> {
    /// The chain from dL/d the 2-D mean, the conic `[A, B, C]` and the depth back through
    /// `Σ₂ = J W Σ₃ Wᵀ Jᵀ`, `J(t)` and `t = W μ + τ`.
    pub fn vjp(&self, g_mean2d: &Vector2<T>, g_conic: [T; 3], g_depth: T) -> ProjectionVjp<T> {
        let (two, half): (T, T) = (nalgebra::convert(2.0), nalgebra::convert(0.5));
        let (fx, fy) = self.focal;
        let (x, y, z) = (self.t.x, self.t.y, self.t.z);
        let tm = self.j * self.w;
        // Conic K = Σ₂⁻¹. B appears twice in the symmetric matrix, so its scalar gradient splits.
        let g_k = Matrix2::new(g_conic[0], half * g_conic[1], half * g_conic[1], g_conic[2]);
        let g_sigma2 = -(self.conic * g_k * self.conic);
        let g_sigma3 = tm.transpose() * g_sigma2 * tm;
        let g_tm = g_sigma2 * two * tm * self.sigma3;
        let g_j = g_tm * self.w.transpose();
        let g_w = self.j.transpose() * g_tm;

        // Camera-frame centre: through the 2D mean, the depth, and the Jacobian's dependence on t.
        let mut g_t = self.j.transpose() * g_mean2d;
        let iz2 = T::one() / (z * z);
        let iz3 = iz2 / z;
        g_t.x += g_j[(0, 2)] * (-fx * iz2);
        g_t.y += g_j[(1, 2)] * (-fy * iz2);
        g_t.z += g_depth
            + g_j[(0, 0)] * (-fx * iz2)
            + g_j[(0, 2)] * (two * fx * x * iz3)
            + g_j[(1, 1)] * (-fy * iz2)
            + g_j[(1, 2)] * (two * fy * y * iz3);
        let mean = self.w.transpose() * g_t;

        // Left perturbation: t ← t + ρ + ω × t and R ← (I + [ω]×) R to first order.
        let a = g_w * self.w.transpose();
        let g_omega =
            self.t.cross(&g_t) + Vector3::new(a[(2, 1)] - a[(1, 2)], a[(0, 2)] - a[(2, 0)], a[(1, 0)] - a[(0, 1)]);
        let twist = Vector6::new(g_t.x, g_t.y, g_t.z, g_omega.x, g_omega.y, g_omega.z);
        ProjectionVjp { mean, sigma3: g_sigma3, twist }
    }
}

/// The vector-Jacobian product of [`project_splat`]: given `grad` (dL/d of the projected values),
/// returns dL/d the Gaussian's parameters and this splat's contribution to dL/dδ for
/// `camera_from_world ← exp(δ) · camera_from_world`. Zero for a culled splat.
pub fn project_splat_backward(
    splat: &Splat,
    camera: &PinholeCamera,
    camera_from_world: &Isometry3<f64>,
    grad: &ProjectedGrad,
) -> (Splat, Vector6<f64>) {
    let Some(g) = geometry(splat, camera, camera_from_world) else {
        return (Splat::default(), Vector6::zeros());
    };
    let point =
        ProjectionPoint { t: g.t, w: g.w, j: g.j, conic: g.conic, sigma3: g.cov.sigma3, focal: (camera.fx, camera.fy) };
    let vjp = point.vjp(&grad.mean2d, grad.conic, grad.depth);
    // Σ₃ = M Mᵀ with M = Q diag(s).
    let (g_log_scale, g_q) = g.cov.backward(&vjp.sigma3);
    let o = g.projected.opacity;
    let grads = Splat {
        mean: vjp.mean,
        log_scale: g_log_scale,
        rotation: g_q,
        opacity_logit: grad.opacity * o * (1.0 - o),
        color: grad.color,
    };
    let twist = vjp.twist;
    (grads, twist)
}

/// [`project_splat_backward`] for every Gaussian, with the pose gradient summed over them.
pub fn project_backward(
    splats: &[Splat],
    camera: &PinholeCamera,
    camera_from_world: &Isometry3<f64>,
    grads: &[ProjectedGrad],
) -> (Vec<Splat>, Vector6<f64>) {
    let mut twist = Vector6::zeros();
    let out = splats
        .iter()
        .zip(grads)
        .map(|(s, g)| {
            let (gs, tw) = project_splat_backward(s, camera, camera_from_world, g);
            twist += tw;
            gs
        })
        .collect();
    (out, twist)
}
