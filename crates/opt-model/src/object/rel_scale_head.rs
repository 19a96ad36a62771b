//! The relative log-scale head of the RGB-only mode (reference: `opt/heads/rel_scale_head.py ::
//! RelScaleHead`): from `z_obj`, global and mask-pooled visual descriptors and crop metadata, a
//! per-frame `log ŝ` (anchor + delta) and a confidence.

use crate::layers::{LayerNorm, LayerNormConfig, dropout};
use burn::config::Config;
use burn::module::Module;
use burn::nn::{Dropout, DropoutConfig, Linear, LinearConfig};
use burn::tensor::activation::sigmoid;
use burn::tensor::{Device, Tensor};
use opt_kernels::gelu;

/// Configuration of a [`RelScaleHead`] (OPT: z 256, visual 256, metadata 7, hidden 256,
/// dropout 0.1).
#[derive(Config, Debug)]
pub struct RelScaleHeadConfig {
    /// Width of `z_obj`.
    pub z_obj_dim: usize,
    /// Width of the visual descriptors.
    pub visual_dim: usize,
    /// Metadata entries `[cx, cy, log w, log h, mask ratio, fov_h, fov_w]`.
    #[config(default = 7)]
    pub meta_dim: usize,
    /// Hidden width.
    #[config(default = 256)]
    pub hidden_dim: usize,
    /// Dropout (active only in training).
    #[config(default = 0.1)]
    pub dropout: f64,
}

/// `LayerNorm → Linear → GELU → Dropout` (reference indices 0, 1).
#[derive(Module, Debug)]
pub struct Projection {
    /// `.0`.
    pub l_0: LayerNorm,
    /// `.1`.
    pub l_1: Linear,
    dropout: Dropout,
}

impl Projection {
    fn new(i: usize, o: usize, p: f64, device: &Device) -> Self {
        Self {
            l_0: LayerNormConfig::new(i).init(device),
            l_1: LinearConfig::new(i, o).init(device),
            dropout: DropoutConfig::new(p).init(),
        }
    }

    /// `[N, i] → [N, o]`.
    pub fn forward(&self, x: Tensor<2>) -> Tensor<2> {
        dropout(&self.dropout, gelu(self.l_1.forward(self.l_0.forward(x))))
    }
}

/// `LayerNorm → Linear → GELU → Dropout → Linear → GELU → Dropout` (indices 0, 1, 4).
#[derive(Module, Debug)]
pub struct DeltaFuse {
    /// `.0`.
    pub l_0: LayerNorm,
    /// `.1`.
    pub l_1: Linear,
    /// `.4`.
    pub l_4: Linear,
    dropout: Dropout,
}

/// Per-frame log scale and confidence.
#[derive(Module, Debug)]
pub struct RelScaleHead {
    /// Global visual descriptor.
    pub visual_proj: Projection,
    /// Mask-pooled descriptor.
    pub roi_proj: Projection,
    /// Object embedding.
    pub z_proj: Projection,
    /// Crop metadata.
    pub meta_proj: Projection,
    /// `[z, meta]` → anchor hidden.
    pub anchor_fuse: Projection,
    /// `[visual, roi, z, meta]` → delta hidden.
    pub delta_fuse: DeltaFuse,
    /// Anchor log scale.
    pub anchor_head: Linear,
    /// Delta log scale.
    pub scale_head: Linear,
    /// Confidence logit.
    pub confidence_head: Linear,
}

impl RelScaleHeadConfig {
    /// Builds the module.
    pub fn init(&self, device: &Device) -> RelScaleHead {
        let (h, p) = (self.hidden_dim, self.dropout);
        let head = || {
            let l = LinearConfig::new(h, 1).init(device);
            Linear {
                // A fresh parameter (a mapped one would not be tracked for gradients).
                bias: Some(burn::module::Param::from_tensor(Tensor::zeros([1], device))),
                weight: l.weight,
            }
        };
        RelScaleHead {
            visual_proj: Projection::new(self.visual_dim, h, p, device),
            roi_proj: Projection::new(self.visual_dim, h, p, device),
            z_proj: Projection::new(self.z_obj_dim, h, p, device),
            meta_proj: Projection::new(self.meta_dim, h, p, device),
            anchor_fuse: Projection::new(2 * h, h, p, device),
            delta_fuse: DeltaFuse {
                l_0: LayerNormConfig::new(4 * h).init(device),
                l_1: LinearConfig::new(4 * h, h).init(device),
                l_4: LinearConfig::new(h, h).init(device),
                dropout: DropoutConfig::new(p).init(),
            },
            anchor_head: head(),
            scale_head: head(),
            confidence_head: head(),
        }
    }
}

impl RelScaleHead {
    /// `z_obj` `[B, S, z]`, `visual` and `roi` `[B, S, visual_dim]`, `meta` `[B, S, meta_dim]`
    /// → (`log ŝ` `[B, S]`, confidence `[B, S]` in (0, 1)).
    pub fn forward(
        &self,
        z_obj: Tensor<3>,
        visual: Tensor<3>,
        roi: Tensor<3>,
        meta: Tensor<3>,
    ) -> (Tensor<2>, Tensor<2>) {
        let [b, s, _] = z_obj.dims();
        let flat = |t: Tensor<3>| {
            let c = t.dims()[2];
            t.reshape([b * s, c])
        };
        let v = self.visual_proj.forward(flat(visual));
        let r = self.roi_proj.forward(flat(roi));
        let z = self.z_proj.forward(flat(z_obj));
        let m = self.meta_proj.forward(flat(meta));
        let anchor = self
            .anchor_fuse
            .forward(Tensor::cat(vec![z.clone(), m.clone()], 1));
        let d = &self.delta_fuse;
        let hidden = gelu(
            d.l_1
                .forward(d.l_0.forward(Tensor::cat(vec![v, r, z, m], 1))),
        );
        let delta = dropout(&d.dropout, gelu(d.l_4.forward(dropout(&d.dropout, hidden))));
        let log_scale = self.anchor_head.forward(anchor) + self.scale_head.forward(delta.clone());
        let confidence = sigmoid(self.confidence_head.forward(delta));
        (log_scale.reshape([b, s]), confidence.reshape([b, s]))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;

    #[test]
    fn shapes_and_confidence_range() {
        let device = Device::flex();
        let head = RelScaleHeadConfig::new(6, 5)
            .with_hidden_dim(8)
            .init(&device);
        let r = |c: usize| Tensor::<3>::random([2, 3, c], Distribution::Normal(0.0, 1.0), &device);
        let (log_s, conf) = head.forward(r(6), r(5), r(5), r(7));
        assert_eq!(log_s.dims(), [2, 3]);
        let c = conf.into_data().try_to_vec::<f32>().unwrap();
        assert!(c.iter().all(|v| *v > 0.0 && *v < 1.0));
    }
}
