//! Fused CPU kernels with their own backward for Burn's flex backend.
//!
//! Each op takes and returns ordinary `Tensor`s. When every input lives on flex (float32), with
//! or without autodiff, it runs a kernel of this crate — under autodiff registered as one graph
//! node with a hand-written backward (Burn's backend-extension API) — and on any other device it
//! calls Burn's own op, so GPU backends are unaffected.
//!
//! - [`attention`]: scaled dot-product attention whose backward recomputes scores per block
//!   (no `[B, H, N, N]` tensor is saved);
//! - [`layer_norm`]: LayerNorm in one pass, saving only per-row statistics;
//! - [`gelu`]: exact GELU with a vectorised erf.

mod bridge;
mod math;

pub mod attention;
pub mod gelu;
pub mod layer_norm;

pub use attention::attention;
pub use gelu::gelu;
pub use layer_norm::layer_norm;
