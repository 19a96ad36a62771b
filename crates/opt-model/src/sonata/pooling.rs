//! Grid pooling (`GridPooling`, stride 2 in Sonata): a Linear to the next stage's width, the
//! max over every cluster of merged voxels, then LayerNorm and exact GELU. The clusters
//! themselves (and the mean coordinates and colours) are host work,
//! [`super::StageLayout::pool`].

use burn::config::Config;
use burn::module::Module;
use burn::nn::{Linear, LinearConfig};
use burn::tensor::{Device, Int, Tensor, TensorData};

use super::structure::Pooled;
use crate::layers::{LayerNorm, LayerNormConfig, linear};
use opt_kernels::reduce::Reductions;

/// Configuration of a [`GridPooling`].
#[derive(Config, Debug)]
pub struct GridPoolingConfig {
    /// Channels of the parent stage.
    pub channels_in: usize,
    /// Channels of the pooled stage.
    pub channels_out: usize,
}

/// Grid pooling's learned part (reference `down.proj`, `down.norm.0`).
#[derive(Module, Debug)]
pub struct GridPooling {
    pub proj: Linear,
    pub norm: LayerNorm,
}

impl GridPoolingConfig {
    /// Builds the module.
    pub fn init(&self, device: &Device) -> GridPooling {
        GridPooling {
            proj: LinearConfig::new(self.channels_in, self.channels_out).init(device),
            norm: LayerNormConfig::new(self.channels_out).init(device),
        }
    }
}

impl GridPooling {
    /// Parent features `[N, C_in]` and the clusters → (segment max `[N_c, C_out]`, after the
    /// LayerNorm and GELU `[N_c, C_out]`).
    pub fn forward(&self, x: Tensor<2>, pooled: &Pooled) -> (Tensor<2>, Tensor<2>) {
        let device = x.device();
        let (table, width) = pooled.padded_members();
        let clusters = pooled.members.len();
        let index: Tensor<1, Int> = Tensor::from_data(
            TensorData::new(
                table.iter().map(|&i| i as i64).collect::<Vec<_>>(),
                [table.len()],
            ),
            &device,
        );
        let projected = linear(&self.proj, x);
        let c = projected.dims()[1];
        let reduced = projected
            .select(0, index)
            .reshape([clusters, width, c])
            .max_over(1)
            .reshape([clusters, c]);
        let out = opt_kernels::gelu(self.norm.forward(reduced.clone()));
        (reduced, out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sonata::structure::StageLayout;
    use burn::tensor::Distribution;

    fn pooled() -> Pooled {
        let grid = vec![
            [0, 0, 0],
            [1, 1, 0],
            [1, 0, 1],
            [2, 0, 0],
            [3, 1, 1],
            [0, 2, 0],
        ];
        let n = grid.len();
        StageLayout::for_test(grid, vec![0; n]).pool(2)
    }

    #[test]
    fn reduces_each_cluster_by_its_maximum() {
        let device = Device::flex();
        let p = pooled();
        assert_eq!(p.members.len(), 3);
        let pool = GridPoolingConfig::new(2, 3).init(&device);
        let x = Tensor::<2>::random([6, 2], Distribution::Normal(0.0, 1.0), &device);
        let proj = linear(&pool.proj, x.clone())
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        let (reduced, out) = pool.forward(x, &p);
        assert_eq!(out.dims(), [3, 3]);
        let reduced = reduced.into_data().try_to_vec::<f32>().unwrap();
        for (c, members) in p.members.iter().enumerate() {
            for ch in 0..3 {
                let want = members
                    .iter()
                    .map(|&m| proj[m * 3 + ch])
                    .fold(f32::NEG_INFINITY, f32::max);
                assert_eq!(reduced[c * 3 + ch], want);
            }
        }
    }

    #[test]
    fn gradients_match_finite_differences() {
        let device = Device::flex().autodiff();
        let p = pooled();
        let pool = GridPoolingConfig::new(2, 3).init(&device);
        let x0 = Tensor::<2>::random([6, 2], Distribution::Normal(0.0, 1.0), &device);
        let loss = |x: Tensor<2>| {
            let (_, out) = pool.forward(x, &p);
            (out.clone() * out).sum()
        };
        let x = x0.clone().require_grad();
        let grads = loss(x.clone()).backward();
        let gx = x
            .grad(&grads)
            .unwrap()
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        let xs = x0.into_data().try_to_vec::<f32>().unwrap();
        let eps = 1e-3f32;
        for i in 0..xs.len() {
            let bump = |s: f32| {
                let mut v = xs.clone();
                v[i] += s;
                loss(Tensor::from_data(TensorData::new(v, [6, 2]), &device)).into_scalar::<f32>()
            };
            let fd = (bump(eps) - bump(-eps)) / (2.0 * eps);
            assert!(
                (fd - gx[i]).abs() < 2e-2 * (1.0 + fd.abs()),
                "d/dx[{i}]: {fd} vs {}",
                gx[i]
            );
        }
    }
}
