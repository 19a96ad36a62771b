use std::sync::Arc;

use burn::tensor::{Device, Tensor, TensorData};
use opt_kernels::rope::RopeTables;

/// Patch positions of VGGT's aggregator: `(y, x)` of every patch of an `h × w` grid in
/// row-major order, shifted by one, after `special` tokens at position `(0, 0)` (camera and
/// register tokens), as `PositionGetter` + the `patch_start_idx` offset of the reference.
pub fn grid_positions(special: usize, h: usize, w: usize) -> Vec<(usize, usize)> {
    let mut pos = vec![(0, 0); special];
    pos.extend((0..h).flat_map(|y| (0..w).map(move |x| (y + 1, x + 1))));
    pos
}

/// Cosine and sine tables of VGGT's 2D rotary position embedding for one token sequence.
///
/// The head dimension is split in halves: the first half rotates by the y position, the second
/// by the x position. Within a half of width `d`, frequency `k` (of `d/2`) is
/// `100^(−2k/d)` and the angle table is `[θ, θ]` (repeated, not interleaved), with
/// `rotate(t) = [−t₂, t₁]` on the two quarters — `RotaryPositionEmbedding2D` exactly, computed
/// in `f32` as the reference does.
#[derive(Debug, Clone)]
pub struct Rope2d {
    cos_y: Tensor<4>,
    sin_y: Tensor<4>,
    cos_x: Tensor<4>,
    sin_x: Tensor<4>,
    /// The same tables on the host, for the fused kernel (`opt_kernels::rope`).
    host: RopeTables,
}

impl Rope2d {
    /// Tables for a sequence of `(y, x)` positions and a head dimension divisible by 4;
    /// `frequency` is the base (100 in VGGT).
    ///
    /// # Panics
    /// If `head_dim` is not a multiple of 4.
    pub fn new(
        positions: &[(usize, usize)],
        head_dim: usize,
        frequency: f64,
        device: &Device,
    ) -> Self {
        assert!(
            head_dim.is_multiple_of(4),
            "2D RoPE needs a head dimension divisible by 4, got {head_dim}"
        );
        let half = head_dim / 2;
        let inv_freq: Vec<f32> = (0..half)
            .step_by(2)
            .map(|k| 1.0 / (frequency as f32).powf(k as f32 / half as f32))
            .collect();
        let n = positions.len();
        let table = |axis: usize, f: fn(f32) -> f32| {
            let mut data = Vec::with_capacity(n * half);
            for p in positions {
                let p = if axis == 0 { p.0 } else { p.1 } as f32;
                for _ in 0..2 {
                    data.extend(inv_freq.iter().map(|w| f(p * w)));
                }
            }
            Arc::new(data)
        };
        Self::from_host(
            RopeTables {
                n,
                half,
                cos_y: table(0, f32::cos),
                sin_y: table(0, f32::sin),
                cos_x: table(1, f32::cos),
                sin_x: table(1, f32::sin),
            },
            device,
        )
    }

    fn from_host(host: RopeTables, device: &Device) -> Self {
        let t = |v: &Arc<Vec<f32>>| {
            Tensor::<4>::from_data(
                TensorData::new(v.to_vec(), [1, 1, host.n, host.half]),
                device,
            )
        };
        Self {
            cos_y: t(&host.cos_y),
            sin_y: t(&host.sin_y),
            cos_x: t(&host.cos_x),
            sin_x: t(&host.sin_x),
            host,
        }
    }

    fn rotate_1d(t: Tensor<4>, cos: &Tensor<4>, sin: &Tensor<4>) -> Tensor<4> {
        let d = t.dims()[3];
        let rotated = Tensor::cat(
            vec![
                t.clone().narrow(3, d / 2, d / 2).neg(),
                t.clone().narrow(3, 0, d / 2),
            ],
            3,
        );
        t * cos.clone() + rotated * sin.clone()
    }

    /// Rotates queries or keys `[B, heads, N, head_dim]` (N = the table's sequence length).
    pub fn apply(&self, x: Tensor<4>) -> Tensor<4> {
        // One fused op on flex; the same arithmetic from Burn ops elsewhere.
        opt_kernels::rope::rope_2d(x, &self.host, |x| {
            let d = x.dims()[3];
            let vertical = Self::rotate_1d(x.clone().narrow(3, 0, d / 2), &self.cos_y, &self.sin_y);
            let horizontal = Self::rotate_1d(x.narrow(3, d / 2, d / 2), &self.cos_x, &self.sin_x);
            Tensor::cat(vec![vertical, horizontal], 3)
        })
    }

    /// The host tables, as the fused kernels take them.
    pub fn tables(&self) -> &RopeTables {
        &self.host
    }

    /// The same tables repeated `times` along the sequence (global attention over S frames,
    /// whose tokens are concatenated frame after frame).
    pub fn repeat(&self, times: usize) -> Self {
        let r = |t: &Tensor<4>| t.clone().repeat_dim(2, times);
        let h = |v: &Arc<Vec<f32>>| Arc::new(v.repeat(times));
        Self {
            cos_y: r(&self.cos_y),
            sin_y: r(&self.sin_y),
            cos_x: r(&self.cos_x),
            sin_x: r(&self.sin_x),
            host: RopeTables {
                n: self.host.n * times,
                half: self.host.half,
                cos_y: h(&self.host.cos_y),
                sin_y: h(&self.host.sin_y),
                cos_x: h(&self.host.cos_x),
                sin_x: h(&self.host.sin_x),
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;

    fn dot_at(q: &Tensor<4>, k: &Tensor<4>, i: usize, j: usize) -> f32 {
        let qi = q.clone().narrow(2, i, 1);
        let kj = k.clone().narrow(2, j, 1);
        (qi * kj).sum().into_scalar::<f32>()
    }

    #[test]
    fn positions_follow_the_reference_layout() {
        let p = grid_positions(5, 2, 3);
        assert_eq!(p.len(), 11);
        assert!(p[..5].iter().all(|q| *q == (0, 0)));
        assert_eq!(&p[5..], &[(1, 1), (1, 2), (1, 3), (2, 1), (2, 2), (2, 3)]);
    }

    #[test]
    fn position_zero_is_the_identity_and_norms_are_kept() {
        let device = Device::flex();
        let rope = Rope2d::new(&[(0, 0), (3, 7)], 16, 100.0, &device);
        let x = Tensor::<4>::random([1, 2, 2, 16], Distribution::Normal(0.0, 1.0), &device);
        let y = rope.apply(x.clone());
        let d0 = (y.clone().narrow(2, 0, 1) - x.clone().narrow(2, 0, 1))
            .abs()
            .max()
            .into_scalar::<f32>();
        assert!(d0 < 1e-6);
        let n = |t: Tensor<4>| t.narrow(2, 1, 1).square().sum().into_scalar::<f32>();
        assert!((n(y) - n(x)).abs() < 1e-4);
    }

    #[test]
    fn attention_scores_depend_only_on_relative_positions() {
        let device = Device::flex();
        let positions = [(2, 3), (5, 1), (12, 13), (15, 11)]; // pairs 0-1 and 2-3 differ by (3, −2)
        let rope = Rope2d::new(&positions, 8, 100.0, &device);
        let v = Tensor::<4>::random([1, 1, 1, 8], Distribution::Normal(0.0, 1.0), &device);
        let u = Tensor::<4>::random([1, 1, 1, 8], Distribution::Normal(0.0, 1.0), &device);
        let q = rope.apply(Tensor::cat(vec![v.clone(), v.clone(), v.clone(), v], 2));
        let k = rope.apply(Tensor::cat(vec![u.clone(), u.clone(), u.clone(), u], 2));
        let a = dot_at(&q, &k, 0, 1);
        let b = dot_at(&q, &k, 2, 3);
        assert!((a - b).abs() < 1e-4, "{a} vs {b}");
    }

    #[test]
    fn repeat_tiles_the_sequence() {
        let device = Device::flex();
        let rope = Rope2d::new(&grid_positions(1, 2, 2), 8, 100.0, &device);
        let twice = rope.repeat(2);
        let x = Tensor::<4>::random([1, 1, 5, 8], Distribution::Normal(0.0, 1.0), &device);
        let single = rope.apply(x.clone());
        let double = twice.apply(Tensor::cat(vec![x.clone(), x], 2));
        let d = (double.narrow(2, 5, 5) - single)
            .abs()
            .max()
            .into_scalar::<f32>();
        assert!(d < 1e-6);
    }
}
