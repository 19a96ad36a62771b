use crate::layers::{LayerNorm, LayerNormConfig, conv2d};
use burn::config::Config;
use burn::module::Module;
use burn::nn::PaddingConfig2d;
use burn::nn::conv::{Conv2d, Conv2dConfig, ConvTranspose2d, ConvTranspose2dConfig};
use burn::tensor::{Device, Tensor, TensorData};
use opt_kernels::relu;
use std::collections::HashMap;
use std::sync::{Arc, Mutex, OnceLock};

/// What the DPT head's output channels mean (VGGT `activate_head`).
#[derive(Config, Debug, Copy, PartialEq, Eq)]
pub enum DptActivation {
    /// Depth: `exp(c₀)`.
    Exp,
    /// Point map: `sign(y)·expm1(|y|)` per coordinate.
    InvLog,
}

/// Configuration of a [`DptHead`].
#[derive(Config, Debug)]
pub struct DptHeadConfig {
    /// Width of the aggregated tokens (2 × embed_dim).
    pub dim_in: usize,
    /// Output channels (depth 2, point map 4); the last is the confidence.
    pub output_dim: usize,
    /// Activation of the prediction channels; the confidence is always `1 + exp(c)`.
    pub activation: DptActivation,
    /// Fusion width.
    #[config(default = 256)]
    pub features: usize,
    /// Projection widths of the four read-out layers.
    #[config(default = "[256, 512, 1024, 1024]")]
    pub out_channels: [usize; 4],
    /// Aggregator layers read out.
    #[config(default = "[4, 11, 17, 23]")]
    pub layer_idx: [usize; 4],
    /// Patch size.
    #[config(default = 14)]
    pub patch_size: usize,
    /// Return the fused features (the object branch's visual extractor) instead of predictions.
    #[config(default = false)]
    pub feature_only: bool,
    /// Add the sinusoidal UV position embedding after every projection and to the output
    /// (VGGT's heads: yes; OPT-Pose's NOCS visual extractor: no, `pos_embed=False`).
    #[config(default = true)]
    pub pos_embed: bool,
}

/// A residual conv unit: `relu(x) + conv2(relu(conv1(relu(x))))` (the reference's in-place ReLU).
#[derive(Module, Debug)]
pub struct ResidualConvUnit {
    /// 3×3.
    pub conv1: Conv2d,
    /// 3×3.
    pub conv2: Conv2d,
}

impl ResidualConvUnit {
    fn new(features: usize, device: &Device) -> Self {
        let conv = || {
            Conv2dConfig::new([features, features], [3, 3])
                .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                .init(device)
        };
        Self {
            conv1: conv(),
            conv2: conv(),
        }
    }

    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        // The reference's `nn.ReLU(inplace=True)` rectifies `x` itself before the skip
        // connection reads it, so the residual adds relu(x), not x.
        let x = relu(x);
        conv2d(&self.conv2, relu(conv2d(&self.conv1, x.clone()))) + x
    }
}

/// RefineNet fusion: `out_conv(up(rcu2(x + rcu1(skip))))`, upsampled bilinearly with aligned
/// corners to the next level's size (or ×2).
#[derive(Module, Debug)]
pub struct FusionBlock {
    /// 1×1 output convolution.
    pub out_conv: Conv2d,
    /// `resConfUnit1`: the unit on the skip input (absent in the deepest block).
    pub res_conf_unit1: Option<ResidualConvUnit>,
    /// `resConfUnit2`: the unit after the sum.
    pub res_conf_unit2: ResidualConvUnit,
}

impl FusionBlock {
    fn new(features: usize, has_residual: bool, device: &Device) -> Self {
        Self {
            out_conv: Conv2dConfig::new([features, features], [1, 1]).init(device),
            res_conf_unit1: has_residual.then(|| ResidualConvUnit::new(features, device)),
            res_conf_unit2: ResidualConvUnit::new(features, device),
        }
    }

    fn forward(
        &self,
        x: Tensor<4>,
        skip: Option<Tensor<4>>,
        size: Option<[usize; 2]>,
    ) -> Tensor<4> {
        let mut out = x;
        if let (Some(unit), Some(skip)) = (&self.res_conf_unit1, skip) {
            out = out + unit.forward(skip);
        }
        out = self.res_conf_unit2.forward(out);
        let [_, _, h, w] = out.dims();
        let size = size.unwrap_or([2 * h, 2 * w]);
        conv2d(&self.out_conv, bilinear_aligned(out, size))
    }
}

fn bilinear_aligned(x: Tensor<4>, size: [usize; 2]) -> Tensor<4> {
    opt_kernels::interpolate::bilinear(x, size, true)
}

/// The reference's `scratch` module.
#[derive(Module, Debug)]
pub struct Scratch {
    /// 3×3, no bias, per read-out layer.
    pub layer1_rn: Conv2d,
    /// See `layer1_rn`.
    pub layer2_rn: Conv2d,
    /// See `layer1_rn`.
    pub layer3_rn: Conv2d,
    /// See `layer1_rn`.
    pub layer4_rn: Conv2d,
    /// Fusion, finest level.
    pub refinenet1: FusionBlock,
    /// Fusion.
    pub refinenet2: FusionBlock,
    /// Fusion.
    pub refinenet3: FusionBlock,
    /// Fusion, coarsest level (no skip input).
    pub refinenet4: FusionBlock,
    /// 3×3 `features → features/2` (or `features` for the feature-only head).
    pub output_conv1: Conv2d,
    /// `output_conv2.0`: 3×3 `features/2 → 32` (absent for the feature-only head).
    pub output_conv2_0: Option<Conv2d>,
    /// `output_conv2.2`: 1×1 `32 → output_dim`.
    pub output_conv2_2: Option<Conv2d>,
}

/// VGGT's DPT head (depth, point map, or the 256-channel feature extractor of the object
/// branch). Parameter names follow the reference; `resize_layers.{0,1,3}`,
/// `resConfUnit{1,2}` and `scratch.output_conv2.{0,2}` are renamed by [`super::REFERENCE_RENAMES`].
#[derive(Module, Debug)]
pub struct DptHead {
    /// LayerNorm of the read-out tokens.
    pub norm: LayerNorm,
    /// 1×1 projections.
    pub projects: Vec<Conv2d>,
    /// `resize_layers.0`: transposed conv ×4.
    pub resize0: ConvTranspose2d,
    /// `resize_layers.1`: transposed conv ×2.
    pub resize1: ConvTranspose2d,
    /// `resize_layers.3`: 3×3 stride-2 conv (×½); layer 2 is the identity.
    pub resize3: Conv2d,
    /// Fusion and output convolutions.
    pub scratch: Scratch,
    #[module(skip)]
    layer_idx: [usize; 4],
    patch_size: usize,
    #[module(skip)]
    activation: DptActivation,
    feature_only: bool,
    pos_embed: bool,
}

impl DptHeadConfig {
    /// Builds the head.
    pub fn init(&self, device: &Device) -> DptHead {
        let oc = self.out_channels;
        let f = self.features;
        let conv3 = |i: usize, o: usize, bias: bool| {
            Conv2dConfig::new([i, o], [3, 3])
                .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                .with_bias(bias)
                .init(device)
        };
        let (output_conv1, output_conv2_0, output_conv2_2) = if self.feature_only {
            (conv3(f, f, true), None, None)
        } else {
            (
                conv3(f, f / 2, true),
                Some(conv3(f / 2, 32, true)),
                Some(Conv2dConfig::new([32, self.output_dim], [1, 1]).init(device)),
            )
        };
        DptHead {
            norm: LayerNormConfig::new(self.dim_in).init(device),
            projects: oc
                .iter()
                .map(|&o| Conv2dConfig::new([self.dim_in, o], [1, 1]).init(device))
                .collect(),
            resize0: ConvTranspose2dConfig::new([oc[0], oc[0]], [4, 4])
                .with_stride([4, 4])
                .init(device),
            resize1: ConvTranspose2dConfig::new([oc[1], oc[1]], [2, 2])
                .with_stride([2, 2])
                .init(device),
            resize3: Conv2dConfig::new([oc[3], oc[3]], [3, 3])
                .with_stride([2, 2])
                .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                .init(device),
            scratch: Scratch {
                layer1_rn: conv3(oc[0], f, false),
                layer2_rn: conv3(oc[1], f, false),
                layer3_rn: conv3(oc[2], f, false),
                layer4_rn: conv3(oc[3], f, false),
                refinenet1: FusionBlock::new(f, true, device),
                refinenet2: FusionBlock::new(f, true, device),
                refinenet3: FusionBlock::new(f, true, device),
                refinenet4: FusionBlock::new(f, false, device),
                output_conv1,
                output_conv2_0,
                output_conv2_2,
            },
            layer_idx: self.layer_idx,
            patch_size: self.patch_size,
            activation: self.activation,
            feature_only: self.feature_only,
            pos_embed: self.pos_embed,
        }
    }
}

/// `torch.linspace` in `f32` (symmetric evaluation from both ends).
fn linspace(start: f32, end: f32, steps: usize) -> Vec<f32> {
    if steps == 1 {
        return vec![start];
    }
    let step = (end - start) / (steps - 1) as f32;
    (0..steps)
        .map(|i| {
            if i < steps / 2 {
                start + step * i as f32
            } else {
                end - step * (steps - 1 - i) as f32
            }
        })
        .collect()
}

/// VGGT's UV position embedding `[C, h, w]` (× 0.1) for a `w × h` grid of an image with aspect
/// ratio `aspect = W/H`: `create_uv_grid` + `position_grid_to_embed` (ω₀ = 100).
fn uv_embedding(h: usize, w: usize, channels: usize, aspect: f64) -> Vec<f32> {
    let diag = (aspect * aspect + 1.0).sqrt();
    let (span_x, span_y) = ((aspect / diag) as f32, (1.0 / diag) as f32);
    let xs = linspace(
        -span_x * (w as f32 - 1.0) / w as f32,
        span_x * (w as f32 - 1.0) / w as f32,
        w,
    );
    let ys = linspace(
        -span_y * (h as f32 - 1.0) / h as f32,
        span_y * (h as f32 - 1.0) / h as f32,
        h,
    );
    let quarter = channels / 4;
    let omega: Vec<f64> = (0..quarter)
        .map(|k| 1.0 / 100f64.powf(k as f64 / quarter as f64))
        .collect();
    let mut out = vec![0.0f32; channels * h * w];
    for (v, y) in ys.iter().enumerate() {
        for (u, x) in xs.iter().enumerate() {
            for (axis, p) in [*x as f64, *y as f64].into_iter().enumerate() {
                for (k, om) in omega.iter().enumerate() {
                    let a = p * om;
                    let base = axis * 2 * quarter;
                    out[((base + k) * h + v) * w + u] = (a.sin() as f32) * 0.1;
                    out[((base + quarter + k) * h + v) * w + u] = (a.cos() as f32) * 0.1;
                }
            }
        }
    }
    out
}

/// [`uv_embedding`], computed once per grid size, channel count and aspect ratio: it is the
/// same for every forward at a given image size, and its sines and cosines are not free.
fn uv_embedding_cached(h: usize, w: usize, channels: usize, aspect: f64) -> Arc<Vec<f32>> {
    type Key = (usize, usize, usize, u64);
    static CACHE: OnceLock<Mutex<HashMap<Key, Arc<Vec<f32>>>>> = OnceLock::new();
    let key = (h, w, channels, aspect.to_bits());
    let cache = CACHE.get_or_init(Default::default);
    if let Some(hit) = cache.lock().unwrap_or_else(|e| e.into_inner()).get(&key) {
        return hit.clone();
    }
    let value = Arc::new(uv_embedding(h, w, channels, aspect));
    let mut map = cache.lock().unwrap_or_else(|e| e.into_inner());
    // A handful of image sizes per run; bound the map anyway.
    if map.len() >= 64 {
        map.clear();
    }
    map.insert(key, value.clone());
    value
}

fn add_pos_embed(x: Tensor<4>, aspect: f64) -> Tensor<4> {
    let [_, c, h, w] = x.dims();
    let pe = Tensor::<4>::from_data(
        TensorData::new(
            uv_embedding_cached(h, w, c, aspect).as_ref().clone(),
            [1, c, h, w],
        ),
        &x.device(),
    );
    x + pe
}

impl DptHead {
    /// The fused, full-resolution feature map `[B·S, C, H, W]` (C = `features` for the
    /// feature-only head, `features/2` otherwise) from the aggregator layers (each
    /// `[B, S, T, dim_in]`), the image size `(H, W)` and the index of the first patch token.
    fn fused(
        &self,
        layers: &[Tensor<4>],
        image_hw: (usize, usize),
        patch_start_idx: usize,
    ) -> Tensor<4> {
        let (h, w) = image_hw;
        let (ph, pw) = (h / self.patch_size, w / self.patch_size);
        let aspect = w as f64 / h as f64;
        let mut features = Vec::with_capacity(4);
        let [b, s, _, _] = layers[self.layer_idx[0]].dims();
        for (i, &li) in self.layer_idx.iter().enumerate() {
            let tokens = layers[li].clone();
            let [_, _, t, c] = tokens.dims();
            let x = self.norm.forward(
                tokens
                    .narrow(2, patch_start_idx, t - patch_start_idx)
                    .reshape([b * s, ph * pw, c]),
            );
            let x = x.swap_dims(1, 2).reshape([b * s, c, ph, pw]);
            let mut x = conv2d(&self.projects[i], x);
            if self.pos_embed {
                x = add_pos_embed(x, aspect);
            }
            features.push(match i {
                0 => self.resize0.forward(x),
                1 => self.resize1.forward(x),
                2 => x,
                _ => conv2d(&self.resize3, x),
            });
        }
        let sc = &self.scratch;
        let l1 = conv2d(&sc.layer1_rn, features[0].clone());
        let l2 = conv2d(&sc.layer2_rn, features[1].clone());
        let l3 = conv2d(&sc.layer3_rn, features[2].clone());
        let l4 = conv2d(&sc.layer4_rn, features[3].clone());
        let size = |t: &Tensor<4>| {
            let d = t.dims();
            [d[2], d[3]]
        };
        let out = sc.refinenet4.forward(l4, None, Some(size(&l3)));
        let out = sc
            .refinenet3
            .forward(out, Some(l3.clone()), Some(size(&l2)));
        let out = sc
            .refinenet2
            .forward(out, Some(l2.clone()), Some(size(&l1)));
        let out = sc.refinenet1.forward(out, Some(l1), None);
        let out = conv2d(&sc.output_conv1, out);
        let out = bilinear_aligned(out, [ph * self.patch_size, pw * self.patch_size]);
        if self.pos_embed {
            add_pos_embed(out, aspect)
        } else {
            out
        }
    }

    /// The visual features `[B, S, features, H, W]` of a feature-only head (the object branch's
    /// extractor).
    ///
    /// # Panics
    /// If the head was built with `feature_only = false`.
    pub fn features(
        &self,
        layers: &[Tensor<4>],
        image_hw: (usize, usize),
        patch_start_idx: usize,
    ) -> Tensor<5> {
        assert!(
            self.feature_only,
            "features() needs a head built with feature_only = true"
        );
        let [b, s, _, _] = layers[self.layer_idx[0]].dims();
        let out = self.fused(layers, image_hw, patch_start_idx);
        let [_, c, h, w] = out.dims();
        out.reshape([b, s, c, h, w])
    }

    /// Predictions `[B, S, H, W, output_dim − 1]` (depth: `exp`, point map: `inv_log`) and
    /// confidence `[B, S, H, W]` (`1 + exp`).
    ///
    /// # Panics
    /// If the head was built with `feature_only = true`.
    pub fn forward(
        &self,
        layers: &[Tensor<4>],
        image_hw: (usize, usize),
        patch_start_idx: usize,
    ) -> (Tensor<5>, Tensor<4>) {
        let sc = &self.scratch;
        let (Some(conv_a), Some(conv_b)) = (&sc.output_conv2_0, &sc.output_conv2_2) else {
            panic!("forward() needs a prediction head; use features() for feature_only heads");
        };
        let [b, s, _, _] = layers[self.layer_idx[0]].dims();
        let fused = self.fused(layers, image_hw, patch_start_idx);
        let out = conv2d(conv_b, relu(conv2d(conv_a, fused)));
        let [_, k, oh, ow] = out.dims();
        let fmap = out.permute([0, 2, 3, 1]); // [BS, H, W, k]
        let raw = fmap.clone().narrow(3, 0, k - 1);
        let values = match self.activation {
            DptActivation::Exp => raw.exp(),
            DptActivation::InvLog => raw.clone().sign() * (raw.abs().exp() - 1.0),
        };
        let confidence = fmap.narrow(3, k - 1, 1).exp() + 1.0;
        (
            values.reshape([b, s, oh, ow, k - 1]),
            confidence.reshape([b, s, oh, ow]),
        )
    }
}
