//! PyTorch's antialiased bicubic resampling (`F.interpolate(mode="bicubic", antialias=True,
//! align_corners=False)`), as DINOv2 uses it to fit its position embedding to a patch grid.
//!
//! The resampling is separable and linear, so it is expressed as two weight matrices applied by
//! matrix products: exact, differentiable, and on any device.

use burn::tensor::{Device, Tensor, TensorData};

/// Keys' cubic kernel with `a = −0.5`, PyTorch's antialias filter (`aa_filter`).
fn cubic_aa(x: f64) -> f64 {
    let a = -0.5;
    let x = x.abs();
    if x < 1.0 {
        ((a + 2.0) * x - (a + 3.0)) * x * x + 1.0
    } else if x < 2.0 {
        ((a * x - 5.0 * a) * x + 8.0 * a) * x - 4.0 * a
    } else {
        0.0
    }
}

/// The `[output, input]` weight matrix of antialiased bicubic resampling along one axis
/// (`_compute_indices_min_size_weights_aa` of ATen): output pixel `i` is centred at
/// `scale·(i + ½)` with `scale = input/output`; when downsampling the kernel is stretched by
/// `scale`; weights are normalised to sum to one.
pub fn bicubic_aa_weights(input: usize, output: usize) -> Vec<f64> {
    let scale = input as f64 / output as f64;
    let support = if scale >= 1.0 { 2.0 * scale } else { 2.0 };
    let inv_scale = if scale >= 1.0 { 1.0 / scale } else { 1.0 };
    let mut weights = vec![0.0; output * input];
    for i in 0..output {
        let center = scale * (i as f64 + 0.5);
        // `static_cast<int64_t>` truncates towards zero.
        let xmin = ((center - support + 0.5) as i64).max(0) as usize;
        let xmax = ((center + support + 0.5) as i64).min(input as i64) as usize;
        let row = &mut weights[i * input..(i + 1) * input];
        let mut total = 0.0;
        for (j, slot) in row.iter_mut().enumerate().take(xmax).skip(xmin) {
            *slot = cubic_aa((j as f64 - center + 0.5) * inv_scale);
            total += *slot;
        }
        if total != 0.0 {
            row[xmin..xmax].iter_mut().for_each(|w| *w /= total);
        }
    }
    weights
}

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
    fn same_size_is_the_identity() {
        let w = bicubic_aa_weights(7, 7);
        for i in 0..7 {
            for j in 0..7 {
                assert!((w[i * 7 + j] - if i == j { 1.0 } else { 0.0 }).abs() < 1e-12);
            }
        }
    }

    #[test]
    fn rows_sum_to_one_and_stay_in_the_support() {
        for (input, output) in [(37, 8), (37, 11), (37, 50), (5, 2)] {
            let w = bicubic_aa_weights(input, output);
            let scale = input as f64 / output as f64;
            for i in 0..output {
                let row = &w[i * input..(i + 1) * input];
                assert!((row.iter().sum::<f64>() - 1.0).abs() < 1e-12);
                let center = scale * (i as f64 + 0.5);
                for (j, v) in row.iter().enumerate() {
                    if *v != 0.0 {
                        assert!((j as f64 + 0.5 - center).abs() <= 2.0 * scale.max(1.0) + 0.5);
                    }
                }
            }
        }
    }

    #[test]
    fn halving_by_two_matches_a_hand_computation() {
        // 4 → 2: scale 2, support 4; output 0 is centred at 1.0 and sees inputs 0..3 at
        // distances (j + 0.5 − 1) / 2 = −0.25, 0.25, 0.75, 1.25.
        let w = bicubic_aa_weights(4, 2);
        let k: Vec<f64> = [-0.25, 0.25, 0.75, 1.25]
            .iter()
            .map(|x| cubic_aa(*x))
            .collect();
        let total: f64 = k.iter().sum();
        for j in 0..4 {
            assert!((w[j] - k[j] / total).abs() < 1e-12);
        }
    }

    #[test]
    fn a_constant_grid_stays_constant() {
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
