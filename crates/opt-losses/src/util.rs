//! Small tensor helpers shared by the losses: host copies of masks, index tensors and a
//! numerically stable logsumexp.

use burn::tensor::{Bool, Device, Int, Tensor, TensorData};
use opt_kernels::reduce::Reductions;

/// Host copy of a boolean tensor in row-major order.
pub(crate) fn host_flags<const D: usize>(mask: Tensor<D, Bool>) -> Vec<bool> {
    let n: usize = mask.dims().iter().product();
    let values = mask
        .float()
        .into_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .expect("mask values");
    debug_assert_eq!(values.len(), n);
    values.iter().map(|v| *v > 0.5).collect()
}

/// A 1-D index tensor.
pub(crate) fn index_tensor(indices: &[usize], device: &Device) -> Tensor<1, Int> {
    let data: Vec<i64> = indices.iter().map(|i| *i as i64).collect();
    Tensor::<1, Int>::from_data(TensorData::new(data, [indices.len()]), device)
}

/// A device bool mask from host flags, built through a comparison so every backend stores it
/// natively.
pub(crate) fn bool_mask<const D: usize>(
    flags: &[bool],
    shape: [usize; D],
    device: &Device,
) -> Tensor<D, Bool> {
    float_mask(flags, shape, device).greater_elem(0.5)
}

/// A 0/1 float tensor from host flags.
pub(crate) fn float_mask<const D: usize>(
    flags: &[bool],
    shape: [usize; D],
    device: &Device,
) -> Tensor<D> {
    let ones: Vec<f32> = flags.iter().map(|f| if *f { 1.0 } else { 0.0 }).collect();
    Tensor::<D>::from_data(TensorData::new(ones, shape), device)
}

/// `logsumexp` over dimension 1 of `[N, K]`, skipping the entries where `drop` is true; returns
/// `[N]`. The row maximum is subtracted (and detached: its gradient cancels), as torch does.
pub(crate) fn logsumexp_rows(x: Tensor<2>, drop: Option<Tensor<2, Bool>>) -> Tensor<1> {
    let [n, _] = x.dims();
    let x = match drop {
        Some(drop) => x.mask_fill(drop, f32::NEG_INFINITY),
        None => x,
    };
    let m = x.clone().max_dim(1).detach();
    ((x - m.clone()).exp().sum_over(1).log() + m).reshape([n])
}

/// A scalar `[1]` zero that stays connected to `anchor` (zero gradient), like the reference's
/// `(x * 0).mean_all()`.
pub(crate) fn connected_zero<const D: usize>(anchor: &Tensor<D>) -> Tensor<1> {
    (anchor.clone() * 0.0).mean_all()
}

/// Euclidean norm over the last dimension (kept, size 1) with torch's gradient at zero: where
/// the vector is exactly zero the norm is 0 and passes no gradient (instead of `0·∞ = NaN`).
pub(crate) fn norm_last<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    let squared = x.square().sum_over(D - 1);
    let zero = squared.clone().equal_elem(0.0);
    squared
        .mask_fill(zero.clone(), 1.0)
        .sqrt()
        .mask_fill(zero, 0.0)
}
