//! Uncertainty: MUNet, the tracking uncertainty adapter (TUA), multi-view feature consistency
//! (MFC), AdamW, the BA confidence, and MUNet's training loss with the spatially-adaptive prior
//! (docs/DESIGN.md §4.5, §4.6; SCOUT-SLAM §3).
//!
//! How the pieces connect:
//!
//! ```text
//!  keyframe image ─ FeatureExtractor ─ patch features F (27×36×384) ─ resized ─ grid features (48×64)
//!                                          │                                        │
//!   mapper:  MUNet (mlp) ── u_map ── loss::uncertainty_loss (+ loss::variance_regulariser)
//!            residuals: ssim::modified_ssim → ssim::to_feature_grid, depth |D̂ − D̃|
//!            confidence w of the TUA ─────────┘ (adaptive prior λ(w, R))
//!                                          │ snapshot of MUNet weights (frozen base)
//!   tracker: tua::TrackingAdapter = base + lora (W0 + B·A), per local BA call:
//!            mfc::edge_mfc over the window's edges ─ mfc::source_nll ─ backward through
//!            upsample::Resample and the LoRA ─ one adamw step
//!            u_track (patch) ─ spatial::smooth ─ upsampled to the grid ─ confidence::confidence ─ BA weights
//! ```
//!
//! - [`mlp`]: MUNet `384 → 64 → 64 → 1`, ReLU, Softplus; batch forward with cached activations
//!   and analytic backward.
//! - [`lora`]: the rank-8 adapter (5,128 parameters for MUNet) and its backward to `A`, `B`.
//! - [`adamw`]: AdamW with bias correction and decoupled weight decay.
//! - [`upsample`]: bilinear patch → grid resampling and its adjoint.
//! - [`mfc`]: the MFC map of an edge and the per-source NLL with its gradient.
//! - [`tua`]: the adapter's training step and `u_track`.
//! - [`confidence`]: `w` from `u` (the paper's rule or the code's).
//! - [`spatial`]: the normalised binomial smoothing the tracker applies to `u_track`.
//! - [`ssim`]: WildGS-SLAM's modified SSIM residual `L'_SSIM`.
//! - [`loss`]: `L_uncer` with `λ(w, R)` and the variance regulariser `L_reg`.
//! - [`rng`]: the seeded generator behind every initialisation.
//!
//! Everything is plain CPU code in `f32` (losses accumulate in `f64`), deterministic for given
//! seeds; every gradient is analytic and tested against central differences.

pub mod adamw;
pub mod confidence;
pub mod lora;
pub mod loss;
pub mod mfc;
pub mod mlp;
pub mod spatial;
pub mod ssim;
pub mod tua;
pub mod upsample;
