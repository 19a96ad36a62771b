//! The error type of every fallible geometry routine.

use thiserror::Error;

/// Why a geometric computation could not produce a meaningful answer.
///
/// Solvers return one of these instead of NaN or a panic, so a caller can skip a frame, fall
/// back to another estimate, or report the input that caused it.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum GeometryError {
    /// Fewer correspondences (with positive weight) than the problem needs.
    #[error("need at least {needed} point correspondences with positive weight, got {got}")]
    TooFewPoints { needed: usize, got: usize },
    /// Two inputs that must have the same length do not.
    #[error("{what}: lengths differ ({left} vs {right})")]
    LengthMismatch {
        what: &'static str,
        left: usize,
        right: usize,
    },
    /// A NaN or infinity in an input.
    #[error("non-finite value in {what} at index {index}")]
    NonFinite { what: &'static str, index: usize },
    /// Weights that are negative or do not sum to a positive value.
    #[error("invalid weights: {reason}")]
    InvalidWeights { reason: String },
    /// The points do not determine the transform (coincident, collinear, ...).
    #[error("degenerate configuration: {reason}")]
    Degenerate { reason: &'static str },
    /// RANSAC found no hypothesis with enough inliers.
    #[error("RANSAC found no consensus: best hypothesis had {best} inliers, {needed} needed")]
    NoConsensus { best: usize, needed: usize },
    /// A symmetry code outside the reference's table.
    #[error("invalid symmetry: {reason}")]
    InvalidSymmetry { reason: String },
    /// Camera parameters that cannot describe a pinhole camera.
    #[error("invalid camera: {reason}")]
    InvalidCamera { reason: String },
    /// A matrix that is not a member of the requested group.
    #[error("not a valid {kind} matrix: {reason}")]
    InvalidTransform { kind: &'static str, reason: String },
    /// An image-shaped buffer whose length does not match its stated size.
    #[error("{what} has {got} values, expected {expected} for {width}x{height}")]
    ShapeMismatch {
        what: &'static str,
        got: usize,
        expected: usize,
        width: usize,
        height: usize,
    },
}

/// Result alias of this crate.
pub type Result<T> = std::result::Result<T, GeometryError>;
