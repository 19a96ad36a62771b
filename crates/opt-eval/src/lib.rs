//! The evaluation protocols of `shared/EVAL.md`, exactly as the reference code computes them,
//! and the inference paths.
//!
//! Present so far: [`average_precision`], the VOC all-point AP of the NOCS evaluation. The
//! protocols are added by the evaluation issue.

pub mod average_precision;

pub use average_precision::{ApError, voc_average_precision};
