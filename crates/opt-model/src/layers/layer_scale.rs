use burn::config::Config;
use burn::module::{Module, Param};
use burn::tensor::{Device, Tensor};

/// Configuration of a [`LayerScale`].
#[derive(Config, Debug)]
pub struct LayerScaleConfig {
    /// Channel count.
    pub dim: usize,
    /// Initial value of every scale (VGGT: 0.01 in the aggregator, DINOv2: 1.0).
    #[config(default = 1e-5)]
    pub init_value: f64,
}

/// Per-channel learned scaling of a residual branch: `x · γ` (DINOv2/VGGT `LayerScale`,
/// parameter `gamma`).
#[derive(Module, Debug)]
pub struct LayerScale {
    /// `[dim]`.
    pub gamma: Param<Tensor<1>>,
}

impl LayerScaleConfig {
    /// Builds the module with every scale at `init_value`.
    pub fn init(&self, device: &Device) -> LayerScale {
        LayerScale {
            gamma: Param::from_tensor(Tensor::full([self.dim], self.init_value, device)),
        }
    }
}

impl LayerScale {
    /// `[..., dim] → [..., dim]`.
    pub fn forward<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        let dim = self.gamma.dims()[0];
        let mut shape = [1usize; D];
        shape[D - 1] = dim;
        x * self.gamma.val().reshape(shape)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scales_the_last_axis() {
        let device = Device::flex();
        let ls = LayerScaleConfig::new(3).with_init_value(0.5).init(&device);
        let x = Tensor::<2>::from_floats([[2.0, 4.0, 6.0]], &device);
        let y = ls.forward(x).into_data().try_to_vec::<f32>().unwrap();
        assert_eq!(y, vec![1.0, 2.0, 3.0]);
    }
}
