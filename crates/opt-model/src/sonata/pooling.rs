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
            .max_dim(1)
            .reshape([clusters, c]);
        let out = opt_kernels::gelu(self.norm.forward(reduced.clone()));
        (reduced, out)
    }
}
