use burn::config::Config;
use burn::module::Module;
use burn::nn::{Linear, LinearConfig};
use burn::tensor::{Device, Tensor};

use super::linear;

/// Configuration of an [`Mlp`].
#[derive(Config, Debug)]
pub struct MlpConfig {
    /// Input (and output) channels.
    pub dim: usize,
    /// Hidden channels (VGGT: 4 × dim).
    pub hidden: usize,
    /// Output channels; `None` for `dim` (the camera head's pose branch ends in 9).
    pub out: Option<usize>,
    /// Whether the two linears have biases (VGGT `ffn_bias`, true).
    #[config(default = true)]
    pub bias: bool,
}

/// Two-layer perceptron with exact (erf) GELU: `fc2(gelu(fc1(x)))` (timm/VGGT `Mlp`).
#[derive(Module, Debug)]
pub struct Mlp {
    /// `dim → hidden`.
    pub fc1: Linear,
    /// `hidden → out`.
    pub fc2: Linear,
}

impl MlpConfig {
    /// Builds the module.
    pub fn init(&self, device: &Device) -> Mlp {
        Mlp {
            fc1: LinearConfig::new(self.dim, self.hidden)
                .with_bias(self.bias)
                .init(device),
            fc2: LinearConfig::new(self.hidden, self.out.unwrap_or(self.dim))
                .with_bias(self.bias)
                .init(device),
        }
    }
}

impl Mlp {
    /// `[..., dim] → [..., out]`.
    pub fn forward<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        linear(&self.fc2, opt_kernels::gelu(linear(&self.fc1, x)))
    }
}
