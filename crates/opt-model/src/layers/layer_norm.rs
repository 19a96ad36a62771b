use burn::config::Config;
use burn::module::{Module, Param};
use burn::tensor::{Device, Tensor};

/// Configuration of a [`LayerNorm`].
#[derive(Config, Debug)]
pub struct LayerNormConfig {
    /// Size of the normalised (last) axis.
    pub d_model: usize,
    /// Added to the variance before the square root (PyTorch's `nn.LayerNorm` default).
    #[config(default = 1e-5)]
    pub epsilon: f64,
}

/// LayerNorm over the last axis with a learned scale and shift (PyTorch `nn.LayerNorm`;
/// parameters `gamma` ← `weight`, `beta` ← `bias`, as Burn's own `LayerNorm`, so records and the
/// PyTorch adapter treat it the same).
///
/// Runs `opt_kernels::layer_norm`: one fused pass with its own backward on flex, Burn's op
/// elsewhere.
#[derive(Module, Debug)]
pub struct LayerNorm {
    /// `[d_model]`, initialised to ones.
    pub gamma: Param<Tensor<1>>,
    /// `[d_model]`, initialised to zeros.
    pub beta: Option<Param<Tensor<1>>>,
    epsilon: f64,
}

impl LayerNormConfig {
    /// Builds the module.
    pub fn init(&self, device: &Device) -> LayerNorm {
        LayerNorm {
            gamma: Param::from_tensor(Tensor::ones([self.d_model], device)),
            beta: Some(Param::from_tensor(Tensor::zeros([self.d_model], device))),
            epsilon: self.epsilon,
        }
    }
}

impl LayerNorm {
    /// The epsilon added to the variance.
    pub fn epsilon(&self) -> f64 {
        self.epsilon
    }

    /// `[..., d_model] → [..., d_model]`.
    pub fn forward<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        opt_kernels::layer_norm(
            x,
            self.gamma.val(),
            self.beta.as_ref().map(|b| b.val()),
            self.epsilon,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;

    #[test]
    fn equals_burns_layer_norm() {
        let device = Device::flex();
        let ours = LayerNormConfig::new(12).with_epsilon(1e-6).init(&device);
        let theirs = burn::nn::LayerNormConfig::new(12)
            .with_epsilon(1e-6)
            .init(&device);
        let x = Tensor::<3>::random([2, 3, 12], Distribution::Normal(2.0, 3.0), &device);
        let d = (ours.forward(x.clone()) - theirs.forward(x))
            .abs()
            .max()
            .into_scalar::<f32>();
        assert!(d < 1e-5, "{d}");
    }
}
