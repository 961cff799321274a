//! MUNet, the mapping uncertainty network: an MLP `384 → 64 → 64 → 1` with ReLU hidden layers and
//! a Softplus output, so `u > 0`.
//!
//! Inputs are batches of feature vectors (one per cell, `N × 384` row-major, as a [`FeatureMap`]
//! stores them). The batch is a column-major `384 × N` matrix without any reordering, so every
//! layer is one matrix product (nalgebra, backed by `matrixmultiply`). [`Mlp::forward_cached`]
//! keeps the activations that [`Mlp::backward`] needs to turn `∂L/∂u` per cell into gradients of
//! every weight and bias. The same code serves the tracking adapter ([`super::lora`]), which runs
//! it on the effective weights `W0 + B·A`.
//!
//! A feature map that carries its vectors in a shorter basis ([`CompactFeatures`]: the classical
//! descriptor's 178 dimensions, `x = basis · c`) goes through the first layer as `(W·basis)·c`
//! and comes back as `∂L/∂W = basis·(C Δᵀ)` transposed ([`Mlp::forward_features`]): the same
//! numbers up to rounding for about three quarters of the work (`bench_munet`).
//!
//! Initialisation follows the SCOUT / WildGS-SLAM code: weights Kaiming-uniform for ReLU
//! (`U(±√(6/fan_in))`), biases PyTorch's `nn.Linear` default `U(±1/√fan_in)`, from a seed.
//! WildGS-SLAM also applies dropout 0.2 to the hidden layers during training; this network has
//! none (the mapper may add it).

use std::sync::Arc;

use nalgebra::{DMatrix, DVector};

use crate::EngineError;
use crate::features::{CompactFeatures, FeatureMap};
use crate::image::ImageF32;
use crate::rng::SplitMix64;

/// MUNet's input width (DINOv2 ViT-S channels).
pub const MUNET_INPUT: usize = 384;
/// MUNet's hidden width.
pub const MUNET_HIDDEN: usize = 64;

/// One fully connected layer `z = W x + b`.
#[derive(Debug, Clone, PartialEq)]
pub struct Dense {
    /// `out × in` weights.
    pub weight: DMatrix<f32>,
    /// `out` biases.
    pub bias: DVector<f32>,
}

impl Dense {
    /// Input width.
    pub fn inputs(&self) -> usize {
        self.weight.ncols()
    }

    /// Output width.
    pub fn outputs(&self) -> usize {
        self.weight.nrows()
    }

    /// `W X + b 1ᵀ` for a batch `X` (`in × N`).
    fn apply(&self, x: LayerInput<'_>) -> DMatrix<f32> {
        let mut z = x.left_mul(&self.weight);
        for mut column in z.column_iter_mut() {
            column += &self.bias;
        }
        z
    }
}

/// Gradients of a loss with respect to one [`Dense`] layer.
#[derive(Debug, Clone, PartialEq)]
pub struct DenseGradients {
    /// `∂L/∂W`, `out × in`.
    pub weight: DMatrix<f32>,
    /// `∂L/∂b`, `out`.
    pub bias: DVector<f32>,
}

/// The three-layer uncertainty MLP (MUNet). Layer 0 and 1 use ReLU, layer 2 Softplus.
#[derive(Debug, Clone, PartialEq)]
pub struct Mlp {
    /// Hidden 1, hidden 2 and output layers.
    pub layers: [Dense; 3],
}

/// Gradients of a loss with respect to every parameter of an [`Mlp`].
#[derive(Debug, Clone, PartialEq)]
pub struct MlpGradients {
    /// One entry per layer, as in [`Mlp::layers`].
    pub layers: [DenseGradients; 3],
}

/// A batch as the first layer takes it.
#[derive(Debug, Clone)]
enum Batch {
    /// The vectors, `in × N`.
    Dense(DMatrix<f32>),
    /// The vectors in a shorter basis ([`CompactFeatures`]).
    Compact(Arc<CompactFeatures>),
}

impl Batch {
    fn as_layer_input(&self) -> LayerInput<'_> {
        match self {
            Batch::Dense(x) => LayerInput::Dense(x),
            Batch::Compact(c) => LayerInput::Compact(c),
        }
    }
}

/// The input of one layer, for the products that forward and backward passes need.
#[derive(Debug, Clone, Copy)]
pub(crate) enum LayerInput<'a> {
    /// `in × N` vectors.
    Dense(&'a DMatrix<f32>),
    /// `X = basis · C`: every product goes through the `k`-dimensional coefficients.
    Compact(&'a CompactFeatures),
}

impl LayerInput<'_> {
    /// `M X` for an `r × in` matrix `M`; compact, `(M basis) C`.
    pub(crate) fn left_mul(&self, m: &DMatrix<f32>) -> DMatrix<f32> {
        match self {
            LayerInput::Dense(x) => m * *x,
            LayerInput::Compact(c) => (m * &*c.basis) * &c.coefficients,
        }
    }

    /// `X Gᵀ` (`in × r`) for an `r × N` matrix `G`; compact, `basis (C Gᵀ)`.
    pub(crate) fn mul_transpose(&self, g: &DMatrix<f32>) -> DMatrix<f32> {
        match self {
            LayerInput::Dense(x) => *x * g.transpose(),
            LayerInput::Compact(c) => &*c.basis * (&c.coefficients * g.transpose()),
        }
    }
}

/// The activations of one batch, kept for [`Mlp::backward`].
#[derive(Debug, Clone)]
pub struct MlpForward {
    /// The input batch.
    input: Batch,
    /// Pre-activations of the two hidden layers and the output, `out_l × N`.
    pre: [DMatrix<f32>; 3],
    /// Hidden activations after ReLU, `out_l × N`.
    hidden: [DMatrix<f32>; 2],
    /// `u = softplus(z)` per cell.
    pub u: Vec<f32>,
}

impl MlpForward {
    /// The input of layer `l` (`in_l × N`): the batch, then the hidden activations.
    pub(crate) fn layer_input(&self, l: usize) -> LayerInput<'_> {
        match l {
            0 => self.input.as_layer_input(),
            1 => LayerInput::Dense(&self.hidden[0]),
            _ => LayerInput::Dense(&self.hidden[1]),
        }
    }

    /// The activations of the cells `cells` only, in that order (each index below
    /// [`Self::len`]): what a training step back-propagates when it learns from a batch of the
    /// cells.
    pub fn select(&self, cells: &[usize]) -> MlpForward {
        let pick = |m: &DMatrix<f32>| m.select_columns(cells);
        let input = match &self.input {
            Batch::Dense(x) => Batch::Dense(pick(x)),
            Batch::Compact(c) => Batch::Compact(Arc::new(c.select(cells))),
        };
        MlpForward {
            input,
            pre: self.pre.each_ref().map(pick),
            hidden: self.hidden.each_ref().map(pick),
            u: cells.iter().map(|&c| self.u[c]).collect(),
        }
    }

    /// Cells in the batch.
    pub fn len(&self) -> usize {
        self.u.len()
    }

    /// Whether the batch is empty.
    pub fn is_empty(&self) -> bool {
        self.u.is_empty()
    }
}

/// `softplus(z) = ln(1 + eˣ)`, stable for large `|z|` (PyTorch returns `z` itself above 20).
#[inline]
pub fn softplus(z: f32) -> f32 {
    if z > 20.0 { z } else { z.max(0.0) + (-z.abs()).exp().ln_1p() }
}

/// `softplus'(z) = σ(z)` (1 above PyTorch's threshold of 20, matching [`softplus`]).
#[inline]
pub fn softplus_derivative(z: f32) -> f32 {
    if z > 20.0 { 1.0 } else { 1.0 / (1.0 + (-z).exp()) }
}

impl Mlp {
    /// An MLP `dims[0] → dims[1] → dims[2] → dims[3]` initialised from `seed` (see the module
    /// documentation). Fails on a zero width or an output wider than one.
    pub fn new(dims: [usize; 4], seed: u64) -> Result<Self, EngineError> {
        if dims.contains(&0) || dims[3] != 1 {
            return Err(EngineError::InvalidInput(format!(
                "MLP widths {dims:?} must be positive with a single output"
            )));
        }
        Ok(Self::build(dims, seed))
    }

    /// MUNet: `384 → 64 → 64 → 1`, initialised from `seed` (the same network as
    /// `Mlp::new([384, 64, 64, 1], seed)`).
    pub fn munet(seed: u64) -> Self {
        Self::build([MUNET_INPUT, MUNET_HIDDEN, MUNET_HIDDEN, 1], seed)
    }

    /// The initialisation of [`Self::new`] for widths already checked.
    fn build(dims: [usize; 4], seed: u64) -> Self {
        let mut rng = SplitMix64::new(seed);
        let mut layer = |inputs: usize, outputs: usize| {
            let fan_in = inputs as f64;
            let weight_bound = (6.0 / fan_in).sqrt();
            let bias_bound = 1.0 / fan_in.sqrt();
            let weight = DMatrix::from_fn(outputs, inputs, |_, _| rng.uniform(-weight_bound, weight_bound) as f32);
            let bias = DVector::from_fn(outputs, |_, _| rng.uniform(-bias_bound, bias_bound) as f32);
            Dense { weight, bias }
        };
        let l0 = layer(dims[0], dims[1]);
        let l1 = layer(dims[1], dims[2]);
        let l2 = layer(dims[2], dims[3]);
        Self { layers: [l0, l1, l2] }
    }

    /// Layer widths `[in, hidden1, hidden2, out]`.
    pub fn dims(&self) -> [usize; 4] {
        [self.layers[0].inputs(), self.layers[0].outputs(), self.layers[1].outputs(), self.layers[2].outputs()]
    }

    /// Input width.
    pub fn inputs(&self) -> usize {
        self.layers[0].inputs()
    }

    /// Number of scalar parameters (weights and biases).
    pub fn parameter_count(&self) -> usize {
        self.layers.iter().map(|l| l.weight.len() + l.bias.len()).sum()
    }

    /// Every parameter in one vector: per layer, the weight matrix in column-major order, then
    /// the bias. [`Self::set_parameters`] and [`MlpGradients::flatten`] use the same order.
    pub fn parameters(&self) -> Vec<f32> {
        let mut out = Vec::with_capacity(self.parameter_count());
        for layer in &self.layers {
            out.extend_from_slice(layer.weight.as_slice());
            out.extend_from_slice(layer.bias.as_slice());
        }
        out
    }

    /// Overwrites every parameter from a vector in [`Self::parameters`] order.
    pub fn set_parameters(&mut self, values: &[f32]) -> Result<(), EngineError> {
        if values.len() != self.parameter_count() {
            return Err(EngineError::InvalidInput(format!(
                "{} values for an MLP with {} parameters",
                values.len(),
                self.parameter_count()
            )));
        }
        let mut rest = values;
        for layer in &mut self.layers {
            let (w, tail) = rest.split_at(layer.weight.len());
            layer.weight.as_mut_slice().copy_from_slice(w);
            let (b, tail) = tail.split_at(layer.bias.len());
            layer.bias.as_mut_slice().copy_from_slice(b);
            rest = tail;
        }
        Ok(())
    }

    /// Checks the layer widths chain and the output is a single value.
    pub fn validate(&self) -> Result<(), EngineError> {
        let [a, b, c] = &self.layers;
        let chained = a.outputs() == b.inputs() && b.outputs() == c.inputs() && c.outputs() == 1;
        let biases = self.layers.iter().all(|l| l.bias.len() == l.outputs());
        if !chained || !biases {
            return Err(EngineError::InvalidInput(format!("MLP layers do not chain to one output: {:?}", self.dims())));
        }
        Ok(())
    }

    /// The input batch as an `in × N` matrix.
    fn batch(&self, inputs: &[f32]) -> Result<DMatrix<f32>, EngineError> {
        let width = self.inputs();
        if !inputs.len().is_multiple_of(width) {
            return Err(EngineError::InvalidInput(format!(
                "{} input values are not a whole number of {width}-channel cells",
                inputs.len()
            )));
        }
        Ok(DMatrix::from_column_slice(width, inputs.len() / width, inputs))
    }

    /// Runs the batch `inputs` (`N × in`, row-major) and keeps the activations for
    /// [`Self::backward`].
    pub fn forward_cached(&self, inputs: &[f32]) -> Result<MlpForward, EngineError> {
        self.validate()?;
        let input = Batch::Dense(self.batch(inputs)?);
        Ok(self.run(input))
    }

    /// [`Self::forward_cached`] on every cell of a feature map, through its shorter basis when
    /// it carries one ([`FeatureMap::compact`]; the same numbers up to rounding).
    pub fn forward_features(&self, features: &FeatureMap) -> Result<MlpForward, EngineError> {
        self.check_channels(features)?;
        self.validate()?;
        let input = match features.compact() {
            Some(compact) => Batch::Compact(Arc::clone(compact)),
            None => Batch::Dense(self.batch(&features.data)?),
        };
        Ok(self.run(input))
    }

    fn check_channels(&self, features: &FeatureMap) -> Result<(), EngineError> {
        if features.channels != self.inputs() {
            return Err(EngineError::InvalidInput(format!(
                "feature map has {} channels, the MLP takes {}",
                features.channels,
                self.inputs()
            )));
        }
        Ok(())
    }

    /// The forward pass of a checked batch.
    fn run(&self, input: Batch) -> MlpForward {
        let z0 = self.layers[0].apply(input.as_layer_input());
        let h0 = z0.map(|v| v.max(0.0));
        let z1 = self.layers[1].apply(LayerInput::Dense(&h0));
        let h1 = z1.map(|v| v.max(0.0));
        let z2 = self.layers[2].apply(LayerInput::Dense(&h1));
        let u = z2.iter().map(|&z| softplus(z)).collect();
        MlpForward { input, pre: [z0, z1, z2], hidden: [h0, h1], u }
    }

    /// `u` per cell of the batch `inputs` (`N × in`, row-major).
    pub fn forward(&self, inputs: &[f32]) -> Result<Vec<f32>, EngineError> {
        Ok(self.forward_cached(inputs)?.u)
    }

    /// The uncertainty map of a feature map, at the map's resolution, from its vectors as stored
    /// and never through its shorter basis: a map read back from a checkpoint (which keeps no
    /// basis) then predicts exactly what the original did, as the mapper's resumed sessions
    /// need. The tracker's training takes [`Self::forward_features`].
    pub fn predict(&self, features: &FeatureMap) -> Result<ImageF32, EngineError> {
        self.check_channels(features)?;
        let u = self.forward(&features.data)?;
        Ok(ImageF32 { width: features.width as u32, height: features.height as u32, data: u })
    }

    /// Gradients of a loss `L` with respect to every parameter, given `∂L/∂u` per cell of the
    /// batch `forward` was computed on (by this same network).
    pub fn backward(&self, forward: &MlpForward, du: &[f32]) -> Result<MlpGradients, EngineError> {
        let dz = self.pre_activation_gradients(forward, du)?;
        let layers = [0, 1, 2].map(|l| layer_gradients(&dz[l], forward.layer_input(l)));
        Ok(MlpGradients { layers })
    }

    /// `∂L/∂z_l` (`out_l × N`) of every layer's pre-activation, given `∂L/∂u` per cell.
    pub(crate) fn pre_activation_gradients(
        &self,
        forward: &MlpForward,
        du: &[f32],
    ) -> Result<[DMatrix<f32>; 3], EngineError> {
        if du.len() != forward.len() {
            return Err(EngineError::InvalidInput(format!(
                "{} gradients for a batch of {} cells",
                du.len(),
                forward.len()
            )));
        }
        let n = forward.len();
        // Output layer: ∂L/∂z = ∂L/∂u · σ(z).
        let dz2 =
            DMatrix::from_iterator(1, n, forward.pre[2].iter().zip(du).map(|(&z, &g)| g * softplus_derivative(z)));
        let dz1 = relu_backward(self.layers[2].weight.transpose() * &dz2, &forward.pre[1]);
        let dz0 = relu_backward(self.layers[1].weight.transpose() * &dz1, &forward.pre[0]);
        Ok([dz0, dz1, dz2])
    }
}

/// `∂L/∂W = Δ Xᵀ` and `∂L/∂b = Δ 1` for a layer with pre-activation gradient `Δ` (`out × N`) and
/// input `X` (`in × N`). Computed as `(X Δᵀ)ᵀ` so only the small `Δ` is transposed.
fn layer_gradients(dz: &DMatrix<f32>, input: LayerInput<'_>) -> DenseGradients {
    let weight = input.mul_transpose(dz).transpose();
    let bias = dz.column_sum();
    DenseGradients { weight, bias }
}

/// `∂L/∂z = ∂L/∂h ⊙ [z > 0]` through a ReLU.
fn relu_backward(mut dh: DMatrix<f32>, pre: &DMatrix<f32>) -> DMatrix<f32> {
    dh.zip_apply(pre, |g, z| {
        if z <= 0.0 {
            *g = 0.0;
        }
    });
    dh
}

impl MlpGradients {
    /// All gradients in one vector, in [`Mlp::parameters`] order.
    pub fn flatten(&self) -> Vec<f32> {
        let mut out = Vec::new();
        for layer in &self.layers {
            out.extend_from_slice(layer.weight.as_slice());
            out.extend_from_slice(layer.bias.as_slice());
        }
        out
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
pub(crate) mod tests {
    use super::*;

    /// A reproducible batch of `n` inputs of width `width` with entries in `[-1, 1)`.
    pub(crate) fn random_batch(n: usize, width: usize, seed: u64) -> Vec<f32> {
        let mut rng = SplitMix64::new(seed);
        (0..n * width).map(|_| rng.uniform(-1.0, 1.0) as f32).collect()
    }

    /// `L = Σ g_i u_i` in f64, a linear test functional with known `∂L/∂u = g`.
    pub(crate) fn linear_loss(u: &[f32], g: &[f32]) -> f64 {
        u.iter().zip(g).map(|(&u, &g)| f64::from(u) * f64::from(g)).sum()
    }

    #[test]
    fn munet_has_the_documented_shape_and_is_deterministic() {
        let net = Mlp::munet(3);
        assert_eq!(net.dims(), [384, 64, 64, 1]);
        assert_eq!(net.parameter_count(), 384 * 64 + 64 + 64 * 64 + 64 + 64 + 1);
        assert_eq!(net, Mlp::munet(3));
        assert_eq!(net, Mlp::new([384, 64, 64, 1], 3).unwrap());
        assert_ne!(net, Mlp::munet(4));
        let bound = (6.0f32 / 384.0).sqrt();
        assert!(net.layers[0].weight.iter().all(|w| w.abs() <= bound));
        let u = net.forward(&random_batch(10, 384, 1)).unwrap();
        assert!(u.iter().all(|&u| u > 0.0 && u.is_finite()));
    }

    /// A `width`-channel map of `cells` unit-or-zero vectors given as coefficients in a random
    /// `k`-column orthonormal basis, with the basis attached.
    pub(crate) fn compact_map(cells: usize, width: usize, k: usize, seed: u64) -> FeatureMap {
        let random = DMatrix::from_column_slice(width, k, &random_batch(k, width, seed));
        let basis = random.qr().q();
        let mut coefficients = DMatrix::from_column_slice(k, cells, &random_batch(cells, k, seed + 1));
        for mut column in coefficients.column_iter_mut() {
            let norm = column.norm();
            column /= norm;
        }
        let data = (&basis * &coefficients).as_slice().to_vec();
        let compact = CompactFeatures { basis: Arc::new(basis), coefficients };
        FeatureMap::new(cells, 1, width, data).with_compact(compact).unwrap()
    }

    #[test]
    fn the_compact_basis_gives_the_dense_forward_and_backward() {
        let net = Mlp::new([24, 16, 8, 1], 5).unwrap();
        let map = compact_map(40, 24, 9, 6);
        let dense = net.forward_cached(&map.data).unwrap();
        let compact = net.forward_features(&map).unwrap();
        assert!(matches!(compact.input, Batch::Compact(_)));
        for (a, b) in dense.u.iter().zip(&compact.u) {
            assert!((a - b).abs() < 1e-5 * a.abs().max(1.0), "u {a} against {b}");
        }
        let g = random_batch(40, 1, 7);
        let (gd, gc) = (net.backward(&dense, &g).unwrap().flatten(), net.backward(&compact, &g).unwrap().flatten());
        for (k, (a, b)) in gd.iter().zip(&gc).enumerate() {
            assert!((a - b).abs() < 1e-4 * a.abs().max(1.0), "parameter {k}: {a} against {b}");
        }
        // A selection keeps the basis and picks the same cells.
        let picked = compact.select(&[3, 0]);
        assert!(matches!(picked.input, Batch::Compact(_)));
        assert_eq!(picked.u, vec![compact.u[3], compact.u[0]]);
        let (gp, gs) = (
            net.backward(&picked, &[0.5, -1.0]).unwrap().flatten(),
            net.backward(&dense.select(&[3, 0]), &[0.5, -1.0]).unwrap().flatten(),
        );
        assert!(gp.iter().zip(&gs).all(|(a, b)| (a - b).abs() < 1e-4 * a.abs().max(1.0)));
        // Without a basis the map's vectors are used as they are.
        let plain = FeatureMap::new(40, 1, 24, map.data.clone());
        assert_eq!(net.forward_features(&plain).unwrap().u, dense.u);
        assert!(net.forward_features(&FeatureMap::zeros(2, 1, 5)).is_err());
    }

    #[test]
    fn parameters_round_trip_and_bad_inputs_are_errors() {
        let net = Mlp::new([5, 4, 3, 1], 9).unwrap();
        let mut other = Mlp::new([5, 4, 3, 1], 10).unwrap();
        other.set_parameters(&net.parameters()).unwrap();
        assert_eq!(net, other);
        assert!(other.set_parameters(&[0.0; 3]).is_err());
        assert!(net.forward(&[0.0; 7]).is_err());
        let fwd = net.forward_cached(&random_batch(2, 5, 1)).unwrap();
        assert!(net.backward(&fwd, &[1.0]).is_err());
        assert!(Mlp::new([5, 0, 3, 1], 1).is_err());
    }

    #[test]
    fn softplus_is_stable_and_its_derivative_is_the_logistic() {
        assert!((softplus(0.0) - 2.0f32.ln()).abs() < 1e-7);
        assert_eq!(softplus(50.0), 50.0);
        assert!(softplus(-50.0) > 0.0 && softplus(-50.0) < 1e-20);
        for z in [-3.0f32, -0.5, 0.0, 0.7, 4.0] {
            let h = 1e-3;
            let numeric = (f64::from(softplus(z + h)) - f64::from(softplus(z - h))) / (2.0 * f64::from(h));
            assert!((numeric - f64::from(softplus_derivative(z))).abs() < 1e-3);
        }
    }

    #[test]
    fn backward_matches_central_differences() {
        // Small network, f32 parameters, loss accumulated in f64; step 1e-2 on parameters of
        // order 1. Tolerance: 1e-3 absolute + 1e-3 relative (f32 rounding of `u` divided by the
        // step, plus the O(h²) truncation of central differences).
        let net = Mlp::new([6, 5, 4, 1], 11).unwrap();
        let inputs = random_batch(7, 6, 2);
        let g: Vec<f32> = random_batch(7, 1, 3);
        let fwd = net.forward_cached(&inputs).unwrap();
        let analytic = net.backward(&fwd, &g).unwrap().flatten();
        let params = net.parameters();
        let h = 1e-2f32;
        let mut probe = net.clone();
        for (k, &p) in params.iter().enumerate() {
            let mut plus = params.clone();
            plus[k] = p + h;
            probe.set_parameters(&plus).unwrap();
            let lp = linear_loss(&probe.forward(&inputs).unwrap(), &g);
            let mut minus = params.clone();
            minus[k] = p - h;
            probe.set_parameters(&minus).unwrap();
            let lm = linear_loss(&probe.forward(&inputs).unwrap(), &g);
            let numeric = (lp - lm) / (2.0 * f64::from(h));
            let a = f64::from(analytic[k]);
            assert!((numeric - a).abs() < 1e-3 + 1e-3 * a.abs(), "parameter {k}: analytic {a}, numeric {numeric}");
        }
    }
}
