//! Fused CPU kernels with their own backward for Burn's flex backend, and the routes around
//! what the CubeCL backends lack (docs/architecture.md#backends).
//!
//! Each op takes and returns ordinary `Tensor`s. When every input lives on flex (float32), with
//! or without autodiff, it runs a kernel of this crate — under autodiff registered as one graph
//! node with a hand-written backward (Burn's backend-extension API) — and on any other device it
//! calls Burn's own op, so GPU backends are unaffected.
//!
//! - [`adamw`]: one AdamW update of a parameter in one pass, Burn's `AdamW` to the bit;
//! - [`attention`]: scaled dot-product attention whose backward recomputes scores per block
//!   (no `[B, H, N, N]` tensor is saved); at inference on the CubeCL backends, burn-cubecl's
//!   flash kernel ([`attention::flash`]);
//! - [`layer_norm`]: LayerNorm in one pass, saving only per-row statistics;
//! - [`linear`]: `x·W + b` with the bias as the product's start and a copy-free backward;
//! - [`batched_linear`]: Burn's `linear` on a batch of matrices, to the bit, with a weight
//!   gradient summed as it is made (no `[batch…, d_in, d_out]` tensor);
//! - [`gelu`]: exact GELU with a vectorised erf;
//! - [`relu`]: ReLU whose backward keeps the output, not the input (one activation less);
//! - [`interpolate::bilinear`]: separable bilinear resizing, with its backward;
//! - [`conv2d`]: NCHW im2col convolution for inference (Burn's under autodiff);
//! - [`rope::rope_2d`]: VGGT's 2-D rotary embedding as one op;
//! - [`reduce`]: means and sums that avoid a CubeCL reduction bug on strided views;
//! - [`autocast`]: the routed products in float16/bfloat16 on the GPU backends (mixed
//!   precision, float32 master weights);
//! - [`host`]: where random values are drawn (one seed, one model on every backend);
//! - [`profile`]: wall-time spans of a step's parts, for the training-step benchmark;
//! - [`self_attention::self_attention`]: a block's attention core from the fused `qkv` to the
//!   merged heads (q/k norms and RoPE included), one op.

mod bridge;
mod math;
mod matmul;
mod scratch;
#[cfg(test)]
mod testing;

pub mod adamw;
pub mod attention;
pub mod autocast;
pub mod batched_linear;
pub mod conv;
pub mod conv1d;
pub mod gelu;
pub mod host;
pub mod interpolate;
pub mod layer_norm;
pub mod linear;
pub mod profile;
pub mod reduce;
pub mod relu;
pub mod rope;
pub mod self_attention;

pub use attention::attention;
pub use batched_linear::batched_linear;
pub use bridge::mixed_route_fallbacks;
pub use conv::conv2d;
pub use conv1d::pointwise_conv1d;
pub use gelu::gelu;
pub use layer_norm::layer_norm;
pub use linear::linear;
pub use relu::relu;
