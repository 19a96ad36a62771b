//! Reductions that stay correct on Burn 0.22.1's CubeCL backends.
//!
//! burn-cubecl's `reduce_dim` over an axis of length one of a strided tensor (a view made by
//! `swap_dims`/`permute` and then `reshape`/`unsqueeze`, which only rewrites strides) writes its
//! output in the wrong order, and the full `mean()`, `max()` and `min()` reduce every axis in
//! turn, so they return a wrong number for such a tensor (`sum()` takes another path and is
//! right). Found on the software Vulkan device: the mean of `[2, 128, 3]` swapped and unsqueezed
//! to `[1, 2, 3, 128]` read 0.0452 instead of 0.0114 (`tests/backend.rs`).
//!
//! Reducing over a unit axis is the identity, and a full mean is the sum over the count, so these
//! helpers avoid the broken kernel without copying. On flex they are Burn's own ops, bit for bit.

use burn::tensor::Tensor;

use crate::bridge::{self, Route};

/// The mean of every element, `[1]`.
pub fn mean<const D: usize>(x: Tensor<D>) -> Tensor<1> {
    match bridge::route(&x) {
        Route::Other => {
            let n = x.shape().num_elements();
            x.sum() / n as f64
        }
        _ => x.mean(),
    }
}

/// The mean over `dim`, kept with length one.
pub fn mean_dim<const D: usize>(x: Tensor<D>, dim: usize) -> Tensor<D> {
    if x.dims()[dim] == 1 {
        x
    } else {
        x.mean_dim(dim)
    }
}

/// The sum over `dim`, kept with length one.
pub fn sum_dim<const D: usize>(x: Tensor<D>, dim: usize) -> Tensor<D> {
    if x.dims()[dim] == 1 {
        x
    } else {
        x.sum_dim(dim)
    }
}

/// The maximum over `dim`, kept with length one.
pub fn max_dim<const D: usize>(x: Tensor<D>, dim: usize) -> Tensor<D> {
    if x.dims()[dim] == 1 {
        x
    } else {
        x.max_dim(dim)
    }
}

/// The helpers as methods, for reductions at the end of a chain of tensor ops.
pub trait Reductions<const D: usize> {
    /// [`mean`].
    fn mean_all(self) -> Tensor<1>;
    /// [`mean_dim`].
    fn mean_over(self, dim: usize) -> Tensor<D>;
    /// [`sum_dim`].
    fn sum_over(self, dim: usize) -> Tensor<D>;
    /// [`max_dim`].
    fn max_over(self, dim: usize) -> Tensor<D>;
}

impl<const D: usize> Reductions<D> for Tensor<D> {
    fn mean_all(self) -> Tensor<1> {
        mean(self)
    }

    fn mean_over(self, dim: usize) -> Tensor<D> {
        mean_dim(self, dim)
    }

    fn sum_over(self, dim: usize) -> Tensor<D> {
        sum_dim(self, dim)
    }

    fn max_over(self, dim: usize) -> Tensor<D> {
        max_dim(self, dim)
    }
}
