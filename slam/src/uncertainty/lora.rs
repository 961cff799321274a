//! The low-rank adapter of the tracking uncertainty adapter (TUA): on every MUNet layer
//! `W = W0 + B·A`, `A ∈ ℝ^{r×in}`, `B ∈ ℝ^{out×r}`, with the base `W0` and every bias frozen.
//!
//! As in the SCOUT code: rank 8, no `α/r` scaling, `A` Kaiming-normal with fan-in and unit gain
//! (`N(0, 1/in)`), `B` zero, so a fresh adapter reproduces its base network exactly. For MUNet
//! that is `8·(384+64) + 8·(64+64) + 8·(64+1) = 5,128` trainable parameters.
//!
//! The forward pass builds the effective weights once (`out·r·in` multiply-adds per layer, far
//! less than a batch) and runs the plain [`Mlp`] on them; the backward pass maps the weight
//! gradient `G = ∂L/∂W` to `∂L/∂A = Bᵀ G` and `∂L/∂B = G Aᵀ` without forming `G` (see
//! [`Lora::backward`]).

use nalgebra::DMatrix;

use super::mlp::{Mlp, MlpForward};
use crate::EngineError;
use crate::features::FeatureMap;
use crate::rng::SplitMix64;

/// The TUA's rank (SCOUT code and paper).
pub const DEFAULT_RANK: usize = 8;

/// Low-rank factors for the three layers of an [`Mlp`].
#[derive(Debug, Clone, PartialEq)]
pub struct Lora {
    /// Rank `r` of every update.
    pub rank: usize,
    /// `A_l`, `r × in_l`.
    pub a: [DMatrix<f32>; 3],
    /// `B_l`, `out_l × r`.
    pub b: [DMatrix<f32>; 3],
}

/// A forward pass of the adapted network, kept for [`Lora::backward`].
#[derive(Debug, Clone)]
pub struct LoraForward {
    /// The network with the effective weights `W0 + B·A` (biases of the base).
    pub effective: Mlp,
    /// Its activations on the batch.
    pub forward: MlpForward,
}

impl LoraForward {
    /// `u` per cell.
    pub fn u(&self) -> &[f32] {
        &self.forward.u
    }
}

impl Lora {
    /// A fresh adapter of rank `rank` for `base`: `A` drawn from `seed`, `B = 0`.
    pub fn new(base: &Mlp, rank: usize, seed: u64) -> Result<Self, EngineError> {
        base.validate()?;
        if rank == 0 {
            return Err(EngineError::InvalidInput("LoRA rank must be positive".into()));
        }
        let mut rng = SplitMix64::new(seed);
        let mut a_for = |inputs: usize| {
            let std = 1.0 / (inputs as f64).sqrt();
            DMatrix::from_fn(rank, inputs, |_, _| (std * rng.normal()) as f32)
        };
        let a = [a_for(base.layers[0].inputs()), a_for(base.layers[1].inputs()), a_for(base.layers[2].inputs())];
        let b = [0, 1, 2].map(|l| DMatrix::zeros(base.layers[l].outputs(), rank));
        Ok(Self { rank, a, b })
    }

    /// Number of trainable parameters (`Σ r·(in_l + out_l)`).
    pub fn parameter_count(&self) -> usize {
        self.a.iter().chain(&self.b).map(|m| m.len()).sum()
    }

    /// Every parameter in one vector: per layer `A_l` then `B_l`, each column-major.
    pub fn parameters(&self) -> Vec<f32> {
        let mut out = Vec::with_capacity(self.parameter_count());
        for l in 0..3 {
            out.extend_from_slice(self.a[l].as_slice());
            out.extend_from_slice(self.b[l].as_slice());
        }
        out
    }

    /// Overwrites every parameter from a vector in [`Self::parameters`] order.
    pub fn set_parameters(&mut self, values: &[f32]) -> Result<(), EngineError> {
        if values.len() != self.parameter_count() {
            return Err(EngineError::InvalidInput(format!(
                "{} values for a LoRA with {} parameters",
                values.len(),
                self.parameter_count()
            )));
        }
        let mut rest = values;
        for l in 0..3 {
            for m in [&mut self.a[l], &mut self.b[l]] {
                let (head, tail) = rest.split_at(m.len());
                m.as_mut_slice().copy_from_slice(head);
                rest = tail;
            }
        }
        Ok(())
    }

    /// Fails unless the factors fit `base`'s layer shapes.
    pub fn check_compatible(&self, base: &Mlp) -> Result<(), EngineError> {
        base.validate()?;
        for (l, layer) in base.layers.iter().enumerate() {
            let fits =
                self.a[l].shape() == (self.rank, layer.inputs()) && self.b[l].shape() == (layer.outputs(), self.rank);
            if !fits {
                return Err(EngineError::InvalidInput(format!(
                    "LoRA layer {l} ({:?}, {:?}) does not fit a {}x{} base layer",
                    self.a[l].shape(),
                    self.b[l].shape(),
                    layer.outputs(),
                    layer.inputs()
                )));
            }
        }
        Ok(())
    }

    /// The network with weights `W0 + B·A` and the base's biases.
    pub fn effective(&self, base: &Mlp) -> Result<Mlp, EngineError> {
        self.check_compatible(base)?;
        let mut net = base.clone();
        for (l, layer) in net.layers.iter_mut().enumerate() {
            layer.weight += &self.b[l] * &self.a[l];
        }
        Ok(net)
    }

    /// `u_track` per cell of the batch `inputs` (`N × in`, row-major), with activations kept.
    pub fn forward_cached(&self, base: &Mlp, inputs: &[f32]) -> Result<LoraForward, EngineError> {
        let effective = self.effective(base)?;
        let forward = effective.forward_cached(inputs)?;
        Ok(LoraForward { effective, forward })
    }

    /// [`Self::forward_cached`] on every cell of a feature map, through its shorter basis when
    /// it carries one ([`Mlp::forward_features`]).
    pub fn forward_features(&self, base: &Mlp, features: &FeatureMap) -> Result<LoraForward, EngineError> {
        let effective = self.effective(base)?;
        let forward = effective.forward_features(features)?;
        Ok(LoraForward { effective, forward })
    }

    /// Gradients with respect to every `A_l` and `B_l` (in [`Self::parameters`] order), given
    /// `∂L/∂u` per cell of the batch of `forward`.
    ///
    /// With `Δ_l = ∂L/∂z_l` and layer input `X_l`, `∂L/∂W_l = Δ_l X_lᵀ`, so
    /// `∂L/∂A_l = (B_lᵀ Δ_l) X_lᵀ` and `∂L/∂B_l = Δ_l (A_l X_l)ᵀ`: computed in that order the
    /// full `out × in` weight gradient is never formed (for MUNet's first layer that is 7 M
    /// instead of 24 M multiply-adds per 972 cells).
    pub fn backward(&self, forward: &LoraForward, du: &[f32]) -> Result<Vec<f32>, EngineError> {
        let dz = forward.effective.pre_activation_gradients(&forward.forward, du)?;
        let mut out = Vec::with_capacity(self.parameter_count());
        for l in 0..3 {
            let x = forward.forward.layer_input(l);
            let q = self.b[l].transpose() * &dz[l];
            let da = x.mul_transpose(&q).transpose();
            let ax = x.left_mul(&self.a[l]);
            let db = &dz[l] * ax.transpose();
            out.extend_from_slice(da.as_slice());
            out.extend_from_slice(db.as_slice());
        }
        Ok(out)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::uncertainty::mlp::tests::{compact_map, linear_loss, random_batch};

    #[test]
    fn munet_adapter_has_5128_parameters() {
        let lora = Lora::new(&Mlp::munet(1), DEFAULT_RANK, 2).unwrap();
        assert_eq!(lora.parameter_count(), 8 * (384 + 64) + 8 * (64 + 64) + 8 * (64 + 1));
        assert_eq!(lora.parameter_count(), 5128);
        // A ~ N(0, 1/in): the sample standard deviation of the first layer's 3,072 entries.
        let a0 = &lora.a[0];
        let var = a0.iter().map(|v| f64::from(*v).powi(2)).sum::<f64>() / a0.len() as f64;
        assert!((var.sqrt() * 384f64.sqrt() - 1.0).abs() < 0.05);
        assert!(lora.b.iter().all(|b| b.iter().all(|v| *v == 0.0)));
    }

    /// The adapter with its zero `B` factors replaced by `U(±0.5)` values from `seed`, so that
    /// every gradient is non-trivial.
    fn with_random_b(mut lora: Lora, seed: u64) -> Lora {
        let mut rng = SplitMix64::new(seed);
        let with_b: Vec<f32> =
            lora.parameters().iter().map(|&v| if v == 0.0 { rng.uniform(-0.5, 0.5) as f32 } else { v }).collect();
        lora.set_parameters(&with_b).unwrap();
        lora
    }

    #[test]
    fn zero_b_reproduces_the_base_exactly() {
        let base = Mlp::munet(5);
        let lora = Lora::new(&base, DEFAULT_RANK, 6).unwrap();
        let inputs = random_batch(50, 384, 7);
        assert_eq!(lora.forward_cached(&base, &inputs).unwrap().u(), base.forward(&inputs).unwrap().as_slice());
    }

    #[test]
    fn the_compact_basis_gives_the_dense_gradients() {
        let base = Mlp::new([24, 16, 8, 1], 31).unwrap();
        let lora = with_random_b(Lora::new(&base, 3, 32).unwrap(), 33);
        let map = compact_map(30, 24, 7, 34);
        let g = random_batch(30, 1, 35);
        let dense = lora.forward_cached(&base, &map.data).unwrap();
        let compact = lora.forward_features(&base, &map).unwrap();
        for (a, b) in dense.u().iter().zip(compact.u()) {
            assert!((a - b).abs() < 1e-5 * a.abs().max(1.0), "u {a} against {b}");
        }
        let (gd, gc) = (lora.backward(&dense, &g).unwrap(), lora.backward(&compact, &g).unwrap());
        for (k, (a, b)) in gd.iter().zip(&gc).enumerate() {
            assert!((a - b).abs() < 1e-4 * a.abs().max(1.0), "parameter {k}: {a} against {b}");
        }
    }

    #[test]
    fn parameters_round_trip_and_shapes_are_checked() {
        let base = Mlp::new([6, 5, 4, 1], 1).unwrap();
        let lora = Lora::new(&base, 3, 2).unwrap();
        let mut other = Lora::new(&base, 3, 9).unwrap();
        other.set_parameters(&lora.parameters()).unwrap();
        assert_eq!(lora, other);
        assert!(other.set_parameters(&[1.0]).is_err());
        assert!(lora.effective(&Mlp::new([7, 5, 4, 1], 1).unwrap()).is_err());
        assert!(Lora::new(&base, 0, 1).is_err());
    }

    #[test]
    fn backward_matches_central_differences() {
        // Non-zero B so every gradient is non-trivial; same tolerance reasoning as the MLP test:
        // f32 parameters, f64 loss, step 1e-2, tolerance 1e-3 absolute + 1e-3 relative.
        let base = Mlp::new([6, 5, 4, 1], 21).unwrap();
        let lora = with_random_b(Lora::new(&base, 2, 22).unwrap(), 23);
        let inputs = random_batch(7, 6, 24);
        let g = random_batch(7, 1, 25);
        let analytic = lora.backward(&lora.forward_cached(&base, &inputs).unwrap(), &g).unwrap();
        let params = lora.parameters();
        let h = 1e-2f32;
        let mut probe = lora.clone();
        let loss = |probe: &Lora| linear_loss(probe.forward_cached(&base, &inputs).unwrap().u(), &g);
        for (k, &p) in params.iter().enumerate() {
            let mut shifted = params.clone();
            shifted[k] = p + h;
            probe.set_parameters(&shifted).unwrap();
            let lp = loss(&probe);
            shifted[k] = p - h;
            probe.set_parameters(&shifted).unwrap();
            let lm = loss(&probe);
            let numeric = (lp - lm) / (2.0 * f64::from(h));
            let a = f64::from(analytic[k]);
            assert!((numeric - a).abs() < 1e-3 + 1e-3 * a.abs(), "parameter {k}: analytic {a}, numeric {numeric}");
        }
    }
}
