//! PyTorch's antialiased bicubic resampling of a feature grid (`F.interpolate(mode="bicubic", antialias=True,
//! align_corners=False)`), as DINOv2 uses it to fit its position embedding to a patch grid.
//!
//! The resampling is separable and linear, so it is expressed as two weight matrices applied by
//! matrix products: exact, differentiable, and on any device.

use burn::tensor::{Device, Tensor, TensorData};
use opt_geometry::resample::bicubic_aa_weights;

/// Resamples a grid of feature vectors `[H, W, C]` to `[out_h, out_w, C]`.
pub fn resize_bicubic_aa(
    grid: Tensor<3>,
    out_h: usize,
    out_w: usize,
    device: &Device,
) -> Tensor<3> {
    let [h, w, c] = grid.dims();
    let to_tensor = |v: Vec<f64>, rows: usize, cols: usize| {
        Tensor::<2>::from_data(
            TensorData::new(
                v.into_iter().map(|x| x as f32).collect::<Vec<_>>(),
                [rows, cols],
            ),
            device,
        )
    };
    let wy = to_tensor(bicubic_aa_weights(h, out_h), out_h, h);
    let wx = to_tensor(bicubic_aa_weights(w, out_w), out_w, w);
    let along_y = wy.matmul(grid.reshape([h, w * c])).reshape([out_h, w, c]);
    let along_x = along_y
        .swap_dims(1, 2)
        .matmul(wx.transpose().unsqueeze_dim::<3>(0));
    along_x.swap_dims(1, 2)
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;

    #[test]
    fn a_constant_grid_stays_constant_and_same_size_is_exact() {
        let device = Device::flex();
        let grid = Tensor::<3>::ones([37, 37, 3], &device) * 0.25;
        let out = resize_bicubic_aa(grid, 8, 11, &device);
        assert_eq!(out.dims(), [8, 11, 3]);
        let d = (out - 0.25).abs().max().into_scalar::<f32>();
        assert!(d < 1e-6);
        let g = Tensor::<3>::random([5, 6, 2], Distribution::Normal(0.0, 1.0), &device);
        let same = resize_bicubic_aa(g.clone(), 5, 6, &device);
        assert!((same - g).abs().max().into_scalar::<f32>() < 1e-6);
    }
}
