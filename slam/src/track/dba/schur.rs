//! Accumulation of the normal equations and their reduction to the pose system by the Schur
//! complement, without ever forming the depth–pose coupling `E` as a matrix.
//!
//! Ordering the unknowns as `[δξ; δd]`, the Gauss–Newton system is
//! `[[B, E], [Eᵀ, C]] [δξ; δd] = [g; g_d]` with `C` diagonal: each inverse depth `d_s(p)` only
//! enters the edges whose source is `s`. Eliminating `δd` gives
//! `S δξ = g − E C⁻¹ g_d` with `S = B − E C⁻¹ Eᵀ`, and afterwards `δd = C⁻¹ (g_d − Eᵀ δξ)`.
//!
//! Everything per edge is kept in terms of the target pose `j`: since `∂Π/∂δ_i = −(∂Π/∂δ_j) A`
//! with `A = Ad(T_j T_i⁻¹)` (see [`super::residual`]), an edge's blocks are
//! `B_jj = H`, `B_ii = Aᵀ H A`, `B_ij = −Aᵀ H`, `g_j = g`, `g_i = −Aᵀ g`, and a pixel's column of `E`
//! is `u` for pose `j` and `−Aᵀ u` for pose `i`, with `H`, `g`, `u` accumulated from the six
//! target-pose derivatives only. `E C⁻¹ Eᵀ` then needs, per pair `(a, b)` of edges leaving the
//! same keyframe, only `M_ab = Σ_p u_a(p) u_b(p)ᵀ / C(p)`, which the adjoints distribute to the
//! four pose blocks `(j_a, j_b)`, `(i, j_b)`, `(j_a, i)`, `(i, i)` afterwards.

use nalgebra::{DMatrix, DVector, Isometry3, Matrix6, Vector6};

use super::problem::{BaEdge, DepthPrior};
use super::residual::{EdgeGeometry, Gate, Intrinsics, project, project_with_jacobian};

/// A symmetric 6×6 block accumulated in its upper triangle (row ≤ column).
type Block = [[f64; 6]; 6];

/// The read-only view of the current estimate that one linearisation needs.
pub(crate) struct Estimate<'a> {
    /// Grid intrinsics.
    pub(crate) intrinsics: Intrinsics,
    /// Which projections count.
    pub(crate) gate: Gate,
    /// Keyframe poses, camera from world.
    pub(crate) camera_from_world: &'a [Isometry3<f64>],
    /// Keyframe inverse depths.
    pub(crate) inverse_depth: &'a [Vec<f32>],
    /// Optional priors (empty slice: none).
    pub(crate) depth_prior: &'a [Option<DepthPrior>],
    /// The graph.
    pub(crate) edges: &'a [BaEdge],
    /// Relative-pose factors (their cost is counted here; the solver adds their blocks itself).
    pub(crate) pose_factors: &'a [super::pose_factor::PoseFactor],
    /// μ.
    pub(crate) prior_weight: f64,
}

/// Cost and number of valid edge pixels at one estimate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Evaluation {
    /// `Σ w r² + μ Σ m (d − d̃)²`.
    pub(crate) cost: f64,
    /// Edge pixels with a positive weight and a valid projection.
    pub(crate) valid: usize,
}

/// Buffers of the normal equations, sized once per solve and reused by every iteration.
pub(crate) struct Workspace {
    pixels: usize,
    with_depths: bool,
    depth_damping: f64,
    /// Variable index of each keyframe's pose; `None` for the fixed ones.
    pose_var: Vec<Option<usize>>,
    pose_vars: usize,
    /// Edge indices grouped by source keyframe.
    edges_by_source: Vec<Vec<usize>>,
    /// Each edge's slot: its position when the edges are grouped by source, so every per-edge
    /// buffer below holds one source keyframe's edges contiguously (and its linearisation can
    /// run on its own thread).
    slot: Vec<usize>,
    /// Per source keyframe, where its `n²` pair blocks start in `pairs`.
    pair_offset: Vec<usize>,
    geometry: Vec<EdgeGeometry>,
    /// Per edge slot `H = Σ J_jᵀ W J_j` (upper triangle).
    hessian: Vec<Block>,
    /// Per edge slot `g = Σ J_jᵀ W r`.
    gradient: Vec<[f64; 6]>,
    /// Per edge slot `Σ_p u(p) g_d(p) / C(p)`, the edge's share of `E C⁻¹ g_d`.
    reduced_gradient: Vec<[f64; 6]>,
    /// Per edge pair of a common source, `M_ab` (upper triangle for `a = b`).
    pairs: Vec<Block>,
    /// Per edge slot and source pixel (`slot * pixels + pixel`), the coupling `u = J_jᵀ W ∂Π/∂d`.
    coupling: Vec<[f64; 6]>,
    /// Per edge slot and source pixel, whether the pixel has a residual in the edge.
    coupled: Vec<bool>,
    /// Per keyframe pixel (`keyframe * pixels + pixel`), the damped depth diagonal `C`.
    depth_hessian: Vec<f64>,
    /// Per keyframe pixel, `g_d`.
    depth_gradient: Vec<f64>,
    /// Per keyframe pixel, the inverse-depth step of the last back-substitution.
    pub(crate) depth_step: Vec<f64>,
}

impl Workspace {
    /// Buffers for `keyframes` keyframes of `pixels` grid pixels, the first `fixed_poses` fixed.
    pub(crate) fn new(
        keyframes: usize,
        pixels: usize,
        edges: &[BaEdge],
        fixed_poses: usize,
        with_depths: bool,
        depth_damping: f64,
    ) -> Self {
        let pose_var: Vec<Option<usize>> = (0..keyframes).map(|k| k.checked_sub(fixed_poses)).collect();
        let pose_vars = keyframes.saturating_sub(fixed_poses);
        let mut edges_by_source = vec![Vec::new(); keyframes];
        for (e, edge) in edges.iter().enumerate() {
            edges_by_source[edge.source].push(e);
        }
        let mut slot = vec![0; edges.len()];
        for (position, &e) in edges_by_source.iter().flatten().enumerate() {
            slot[e] = position;
        }
        let mut pair_offset = Vec::with_capacity(keyframes);
        let mut pair_count = 0;
        for list in &edges_by_source {
            pair_offset.push(pair_count);
            pair_count += list.len() * list.len();
        }
        let depth_len = if with_depths { keyframes * pixels } else { 0 };
        Self {
            pixels,
            with_depths,
            depth_damping,
            pose_var,
            pose_vars,
            edges_by_source,
            slot,
            pair_offset,
            geometry: Vec::with_capacity(edges.len()),
            hessian: vec![[[0.0; 6]; 6]; edges.len()],
            gradient: vec![[0.0; 6]; edges.len()],
            reduced_gradient: vec![[0.0; 6]; edges.len()],
            pairs: vec![[[0.0; 6]; 6]; if with_depths { pair_count } else { 0 }],
            coupling: vec![[0.0; 6]; if with_depths { edges.len() * pixels } else { 0 }],
            coupled: vec![false; if with_depths { edges.len() * pixels } else { 0 }],
            depth_hessian: vec![0.0; depth_len],
            depth_gradient: vec![0.0; depth_len],
            depth_step: vec![0.0; depth_len],
        }
    }

    /// Number of pose unknowns (non-fixed keyframes).
    pub(crate) fn pose_vars(&self) -> usize {
        self.pose_vars
    }

    /// Each keyframe's pose variable, `None` for the fixed ones.
    pub(crate) fn pose_var(&self) -> &[Option<usize>] {
        &self.pose_var
    }

    /// Linearises every residual at `estimate` and returns the cost there.
    ///
    /// Per source keyframe, first each of its edges in turn over all pixels (so the edge's 6×6
    /// block and gradient stay in registers; the couplings `u` and the per-pixel `C`, `g_d` are
    /// streamed to memory), then each pixel once over its edges for the Schur terms. Source
    /// keyframes write disjoint parts of the buffers, so they are linearised in parallel; the
    /// blocks do not depend on the order, and the cost is summed per source, then over sources
    /// in order, so every thread count gives the same numbers.
    pub(crate) fn linearize(&mut self, estimate: &Estimate<'_>) -> Evaluation {
        let Self {
            pixels,
            with_depths,
            depth_damping,
            edges_by_source,
            geometry,
            hessian,
            gradient,
            reduced_gradient,
            pairs,
            coupling,
            coupled,
            depth_hessian,
            depth_gradient,
            ..
        } = self;
        let (pixels, with_depths, depth_damping) = (*pixels, *with_depths, *depth_damping);
        let edges = estimate.edges;
        let poses = estimate.camera_from_world;
        geometry.clear();
        geometry.extend(edges.iter().map(|e| EdgeGeometry::new(&poses[e.source], &poses[e.target])));
        reduced_gradient.fill([0.0; 6]);
        pairs.fill([[0.0; 6]; 6]);
        let depth_pixels = if with_depths { pixels } else { 0 };
        let mut rest =
            Buffers { hessian, gradient, reduced_gradient, coupling, coupled, pairs, depth_hessian, depth_gradient };
        let mut sources: Vec<SourceLinearization<'_>> = edges_by_source
            .iter()
            .enumerate()
            .map(|(source, list)| SourceLinearization {
                source,
                list,
                buffers: rest.split_source(list.len(), depth_pixels),
            })
            .collect();
        let geometry: &[EdgeGeometry] = geometry;
        let evaluations = crate::parallel::map_ordered_mut(&mut sources, |task| {
            task.linearize(estimate, geometry, pixels, with_depths, depth_damping)
        });
        let factors = Evaluation { cost: super::pose_factor::total_cost(estimate.pose_factors, poses), valid: 0 };
        evaluations
            .into_iter()
            .fold(factors, |total, part| Evaluation { cost: total.cost + part.cost, valid: total.valid + part.valid })
    }

    /// The (undamped) reduced pose system `S δξ = y` of the last [`Self::linearize`]; without
    /// depths it is just `B δξ = g`.
    pub(crate) fn reduced_system(&self, edges: &[BaEdge]) -> (DMatrix<f64>, DVector<f64>) {
        let n = 6 * self.pose_vars;
        let mut s = DMatrix::zeros(n, n);
        let mut y = DVector::zeros(n);
        for (e, edge) in edges.iter().enumerate() {
            let h = symmetric(&self.hessian[self.slot[e]]);
            let g = Vector6::from(self.gradient[self.slot[e]]);
            let a = &self.geometry[e].adjoint;
            let vi = self.pose_var[edge.source];
            let vj = self.pose_var[edge.target];
            if let Some(vj) = vj {
                add_block(&mut s, vj, vj, &h);
                add_segment(&mut y, vj, &g);
            }
            if let Some(vi) = vi {
                add_block(&mut s, vi, vi, &(a.transpose() * h * a));
                add_segment(&mut y, vi, &(-a.transpose() * g));
            }
            if let (Some(vi), Some(vj)) = (vi, vj) {
                let off = -a.transpose() * h;
                add_block(&mut s, vi, vj, &off);
                add_block(&mut s, vj, vi, &off.transpose());
            }
        }
        if !self.with_depths {
            return (s, y);
        }
        for (source, list) in self.edges_by_source.iter().enumerate() {
            let vi = self.pose_var[source];
            let count = list.len();
            let base = self.pair_offset[source];
            for (a, &ea) in list.iter().enumerate() {
                let va = self.pose_var[edges[ea].target];
                let adj_a = &self.geometry[ea].adjoint;
                let v = Vector6::from(self.reduced_gradient[self.slot[ea]]);
                if let Some(va) = va {
                    add_segment(&mut y, va, &-v);
                }
                if let Some(vi) = vi {
                    add_segment(&mut y, vi, &(adj_a.transpose() * v));
                }
                for (b, &eb) in list.iter().enumerate() {
                    // Only `a ≤ b` is accumulated: `M_ba = M_abᵀ`.
                    let m = match a.cmp(&b) {
                        std::cmp::Ordering::Less => rows(&self.pairs[base + a * count + b]),
                        std::cmp::Ordering::Equal => symmetric(&self.pairs[base + a * count + a]),
                        std::cmp::Ordering::Greater => rows(&self.pairs[base + b * count + a]).transpose(),
                    };
                    let vb = self.pose_var[edges[eb].target];
                    let adj_b = &self.geometry[eb].adjoint;
                    if let (Some(va), Some(vb)) = (va, vb) {
                        add_block(&mut s, va, vb, &-m);
                    }
                    if let Some(vi) = vi {
                        if let Some(vb) = vb {
                            add_block(&mut s, vi, vb, &(adj_a.transpose() * m));
                        }
                        if let Some(va) = va {
                            add_block(&mut s, va, vi, &(m * adj_b));
                        }
                        add_block(&mut s, vi, vi, &-(adj_a.transpose() * m * adj_b));
                    }
                }
            }
        }
        (s, y)
    }

    /// Back-substitutes the pose step into `δd = C⁻¹ (g_d − Eᵀ δξ)`, stored in [`Self::depth_step`].
    pub(crate) fn back_substitute(&mut self, edges: &[BaEdge], pose_step: &DVector<f64>) {
        if !self.with_depths {
            return;
        }
        let pose = |k: usize| -> Vector6<f64> {
            self.pose_var[k].map_or_else(Vector6::zeros, |v| pose_step.fixed_rows::<6>(6 * v).into_owned())
        };
        // Δ_e = δ_j − A δ_i: the relative-pose change the edge sees, so `Eᵀ δξ = Σ_e u_e · Δ_e`.
        let relative: Vec<[f64; 6]> = edges
            .iter()
            .enumerate()
            .map(|(e, edge)| {
                let delta = pose(edge.target) - self.geometry[e].adjoint * pose(edge.source);
                [delta[0], delta[1], delta[2], delta[3], delta[4], delta[5]]
            })
            .collect();
        let pixels = self.pixels;
        if pixels == 0 {
            return;
        }
        let (slot, coupled, coupling) = (&self.slot, &self.coupled, &self.coupling);
        let (depth_gradient, depth_hessian) = (&self.depth_gradient, &self.depth_hessian);
        // Each source keyframe writes only its own pixels' steps, so the sources run in parallel.
        let mut sources: Vec<(usize, &[usize], &mut [f64])> = self
            .edges_by_source
            .iter()
            .zip(self.depth_step.chunks_mut(pixels))
            .enumerate()
            .map(|(source, (list, steps))| (source, list.as_slice(), steps))
            .collect();
        crate::parallel::map_ordered_mut(&mut sources, |(source, list, steps)| {
            for (p, step) in steps.iter_mut().enumerate() {
                let index = *source * pixels + p;
                let mut acc = depth_gradient[index];
                for &e in list.iter() {
                    let at = slot[e] * pixels + p;
                    if !coupled[at] {
                        continue;
                    }
                    let u = &coupling[at];
                    let r = &relative[e];
                    acc -= u[0] * r[0] + u[1] * r[1] + u[2] * r[2] + u[3] * r[3] + u[4] * r[4] + u[5] * r[5];
                }
                *step = acc / depth_hessian[index];
            }
        });
    }
}

/// Parts of the [`Workspace`] buffers: those of one source keyframe, or those not yet handed
/// to one.
struct Buffers<'a> {
    hessian: &'a mut [Block],
    gradient: &'a mut [[f64; 6]],
    reduced_gradient: &'a mut [[f64; 6]],
    coupling: &'a mut [[f64; 6]],
    coupled: &'a mut [bool],
    pairs: &'a mut [Block],
    depth_hessian: &'a mut [f64],
    depth_gradient: &'a mut [f64],
}

impl<'a> Buffers<'a> {
    /// Splits off the buffers of the next source keyframe, which has `edges` edges;
    /// `depth_pixels` is the grid size with depths and 0 without.
    fn split_source(&mut self, edges: usize, depth_pixels: usize) -> Buffers<'a> {
        let pairs = if depth_pixels > 0 { edges * edges } else { 0 };
        Buffers {
            hessian: take(&mut self.hessian, edges),
            gradient: take(&mut self.gradient, edges),
            reduced_gradient: take(&mut self.reduced_gradient, edges),
            coupling: take(&mut self.coupling, edges * depth_pixels),
            coupled: take(&mut self.coupled, edges * depth_pixels),
            pairs: take(&mut self.pairs, pairs),
            depth_hessian: take(&mut self.depth_hessian, depth_pixels),
            depth_gradient: take(&mut self.depth_gradient, depth_pixels),
        }
    }
}

/// Splits the first `n` entries off `rest`.
fn take<'a, T>(rest: &mut &'a mut [T], n: usize) -> &'a mut [T] {
    let (head, tail) = std::mem::take(rest).split_at_mut(n);
    *rest = tail;
    head
}

/// One source keyframe's share of the linearisation: its edges (in slot order) and the parts of
/// the buffers they write.
struct SourceLinearization<'a> {
    source: usize,
    list: &'a [usize],
    buffers: Buffers<'a>,
}

impl SourceLinearization<'_> {
    /// The source's prior terms, its edges and (with depths) its Schur terms; its cost.
    fn linearize(
        &mut self,
        estimate: &Estimate<'_>,
        geometry: &[EdgeGeometry],
        pixels: usize,
        with_depths: bool,
        depth_damping: f64,
    ) -> Evaluation {
        let source = self.source;
        let depth = &estimate.inverse_depth[source];
        let prior = estimate.depth_prior.get(source).and_then(Option::as_ref);
        let mut evaluation = Evaluation { cost: 0.0, valid: 0 };
        if with_depths {
            self.buffers.depth_hessian.fill(depth_damping);
            self.buffers.depth_gradient.fill(0.0);
            if let Some(prior) = prior {
                for p in 0..pixels {
                    if let Some((w, r)) = prior_residual(prior, estimate.prior_weight, p, f64::from(depth[p])) {
                        evaluation.cost += w * r * r;
                        self.buffers.depth_hessian[p] += w;
                        self.buffers.depth_gradient[p] -= w * r;
                    }
                }
            }
        } else if let Some(prior) = prior {
            // The prior does not move anything in motion-only mode, but it is part of the cost.
            for p in 0..pixels {
                if let Some((w, r)) = prior_residual(prior, estimate.prior_weight, p, f64::from(depth[p])) {
                    evaluation.cost += w * r * r;
                }
            }
        }
        for (a, &e) in self.list.iter().enumerate() {
            let depth_terms = with_depths.then(|| DepthTerms {
                coupling: &mut self.buffers.coupling[a * pixels..(a + 1) * pixels],
                coupled: &mut self.buffers.coupled[a * pixels..(a + 1) * pixels],
                hessian: &mut *self.buffers.depth_hessian,
                gradient: &mut *self.buffers.depth_gradient,
            });
            let (h, g, edge_evaluation) =
                accumulate_edge(estimate, &estimate.edges[e], &geometry[e], depth, depth_terms);
            self.buffers.hessian[a] = h;
            self.buffers.gradient[a] = g;
            evaluation.cost += edge_evaluation.cost;
            evaluation.valid += edge_evaluation.valid;
        }
        if with_depths && !self.list.is_empty() {
            schur_terms(self.list.len(), pixels, &mut self.buffers);
        }
        evaluation
    }
}

/// Where [`accumulate_edge`] writes its per-pixel depth terms (full BA only).
struct DepthTerms<'a> {
    /// The edge's couplings `u(p)`.
    coupling: &'a mut [[f64; 6]],
    /// Whether pixel `p` has a residual in this edge.
    coupled: &'a mut [bool],
    /// The source keyframe's `C(p)`, added to.
    hessian: &'a mut [f64],
    /// The source keyframe's `g_d(p)`, added to.
    gradient: &'a mut [f64],
}

/// One edge over all source pixels: its target-pose block `H` (upper triangle), gradient `g`
/// and cost, and, given `depth_terms`, the couplings and depth terms of every pixel.
#[inline(never)]
fn accumulate_edge(
    estimate: &Estimate<'_>,
    edge: &BaEdge,
    geometry: &EdgeGeometry,
    depth: &[f32],
    mut depth_terms: Option<DepthTerms<'_>>,
) -> (Block, [f64; 6], Evaluation) {
    let k = &estimate.intrinsics;
    let gate = &estimate.gate;
    let mut h = [[0.0; 6]; 6];
    let mut g = [0.0; 6];
    let mut evaluation = Evaluation { cost: 0.0, valid: 0 };
    let width = k.width;
    let height = depth.len() / width.max(1);
    for row in 0..height {
        let qy = (row as f64 - k.cy) / k.fy;
        for col in 0..width {
            let p = row * width + col;
            if let Some(terms) = depth_terms.as_mut() {
                terms.coupled[p] = false;
            }
            let d = f64::from(depth[p]);
            let [wu, wv] = edge.weight[p].map(f64::from);
            let [tu, tv] = edge.target_px[p].map(f64::from);
            // A non-positive inverse depth (possible only in motion-only mode, where depths are
            // not clamped) has no point to project.
            let usable = (wu > 0.0 || wv > 0.0) && tu.is_finite() && tv.is_finite() && d > 0.0;
            if !usable {
                continue;
            }
            let q = [(col as f64 - k.cx) / k.fx, qy];
            let Some(j) = project_with_jacobian(k, geometry, gate, q, d) else {
                continue;
            };
            let ru = tu - j.projected[0];
            let rv = tv - j.projected[1];
            evaluation.cost += wu * ru * ru + wv * rv * rv;
            evaluation.valid += 1;
            let (ju, jv) = (&j.du_dpose, &j.dv_dpose);
            let wju = ju.map(|x| wu * x);
            let wjv = jv.map(|x| wv * x);
            for a in 0..6 {
                for b in a..6 {
                    h[a][b] += wju[a] * ju[b] + wjv[a] * jv[b];
                }
                g[a] += wju[a] * ru + wjv[a] * rv;
            }
            if let Some(terms) = depth_terms.as_mut() {
                let [du, dv] = j.d_ddepth;
                terms.coupling[p] = std::array::from_fn(|a| wju[a] * du + wjv[a] * dv);
                terms.coupled[p] = true;
                terms.hessian[p] += wu * du * du + wv * dv * dv;
                terms.gradient[p] += wu * du * ru + wv * dv * rv;
            }
        }
    }
    (h, g, evaluation)
}

/// The Schur terms of one source keyframe's pixels: `M_ab += u_a u_bᵀ / C` for its `n` edge
/// pairs `a ≤ b` and each edge's `Σ u g_d / C`, from and into that source's `buffers`.
#[inline(never)]
fn schur_terms(n: usize, pixels: usize, buffers: &mut Buffers<'_>) {
    let Buffers { coupling, coupled, depth_hessian, depth_gradient, reduced_gradient, pairs, .. } = buffers;
    for p in 0..pixels {
        let inv_c = 1.0 / depth_hessian[p];
        let gd = depth_gradient[p];
        for a in 0..n {
            let slot_a = a * pixels + p;
            if !coupled[slot_a] {
                continue;
            }
            let ua = &coupling[slot_a];
            let sa = ua.map(|x| x * inv_c);
            let rg = &mut reduced_gradient[a];
            for r in 0..6 {
                rg[r] += sa[r] * gd;
            }
            let m = &mut pairs[a * n + a];
            for r in 0..6 {
                for s in r..6 {
                    m[r][s] += sa[r] * ua[s];
                }
            }
            for b in a + 1..n {
                let slot_b = b * pixels + p;
                if !coupled[slot_b] {
                    continue;
                }
                let ub = &coupling[slot_b];
                let m = &mut pairs[a * n + b];
                for r in 0..6 {
                    for s in 0..6 {
                        m[r][s] += sa[r] * ub[s];
                    }
                }
            }
        }
    }
}

/// Cost and number of valid edge pixels at `estimate`, without Jacobians.
pub(crate) fn evaluate(estimate: &Estimate<'_>) -> Evaluation {
    let k = &estimate.intrinsics;
    let gate = &estimate.gate;
    let poses = estimate.camera_from_world;
    // Edges are independent: evaluated in parallel, summed in edge order.
    let per_edge = crate::parallel::map_ordered(estimate.edges, |edge| {
        let geometry = EdgeGeometry::new(&poses[edge.source], &poses[edge.target]);
        let depth = &estimate.inverse_depth[edge.source];
        let (mut cost, mut valid) = (0.0, 0);
        for (p, (&[wu, wv], &[tu, tv])) in edge.weight.iter().zip(&edge.target_px).enumerate() {
            let (wu, wv, tu, tv) = (f64::from(wu), f64::from(wv), f64::from(tu), f64::from(tv));
            let d = f64::from(depth[p]);
            let usable = (wu > 0.0 || wv > 0.0) && tu.is_finite() && tv.is_finite() && d > 0.0;
            if !usable {
                continue;
            }
            if let Some([u, v]) = project(k, &geometry, gate, k.ray(p), d) {
                cost += wu * (tu - u) * (tu - u) + wv * (tv - v) * (tv - v);
                valid += 1;
            }
        }
        (cost, valid)
    });
    let (mut cost, valid) = per_edge.into_iter().fold((0.0, 0), |(c, n), (ec, en)| (c + ec, n + en));
    for (keyframe, prior) in estimate.depth_prior.iter().enumerate() {
        let Some(prior) = prior else { continue };
        for (p, &d) in estimate.inverse_depth[keyframe].iter().enumerate() {
            if let Some((w, r)) = prior_residual(prior, estimate.prior_weight, p, f64::from(d)) {
                cost += w * r * r;
            }
        }
    }
    cost += super::pose_factor::total_cost(estimate.pose_factors, poses);
    Evaluation { cost, valid }
}

/// The prior term of pixel `p` at inverse depth `d`: its weight `μ m` and residual `d − d̃`,
/// `None` where the pixel has no prior.
#[inline(always)]
fn prior_residual(prior: &DepthPrior, prior_weight: f64, p: usize, d: f64) -> Option<(f64, f64)> {
    let target = f64::from(prior.inverse_depth[p]);
    let w = prior_weight * f64::from(prior.weight[p]);
    let active = w > 0.0 && target > 0.0 && target.is_finite();
    active.then_some((w, d - target))
}

/// A row-major block as a matrix.
fn rows(block: &Block) -> Matrix6<f64> {
    Matrix6::from_fn(|r, c| block[r][c])
}

/// The full symmetric matrix of an upper-triangle accumulator.
fn symmetric(block: &Block) -> Matrix6<f64> {
    Matrix6::from_fn(|r, c| if r <= c { block[r][c] } else { block[c][r] })
}

fn add_block(s: &mut DMatrix<f64>, row_var: usize, col_var: usize, block: &Matrix6<f64>) {
    let mut view = s.fixed_view_mut::<6, 6>(6 * row_var, 6 * col_var);
    view += block;
}

fn add_segment(y: &mut DVector<f64>, var: usize, segment: &Vector6<f64>) {
    let mut view = y.fixed_rows_mut::<6>(6 * var);
    view += segment;
}
