use burn::config::Config;
use burn::module::{Module, Param};
use burn::tensor::{Device, Distribution, Tensor};

use super::dinov2::{DinoV2, DinoV2Config};
use crate::layers::{Block, BlockConfig, Rope2d, grid_positions};

/// ImageNet normalisation of the aggregator (VGGT's `_RESNET_MEAN` / `_RESNET_STD`).
pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
/// See [`IMAGENET_MEAN`].
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// Configuration of the [`Aggregator`].
#[derive(Config, Debug)]
pub struct AggregatorConfig {
    /// Width.
    pub embed_dim: usize,
    /// Frame blocks (= global blocks).
    pub depth: usize,
    /// Heads of the frame/global blocks.
    pub num_heads: usize,
    /// DINOv2 blocks.
    pub dino_depth: usize,
    /// DINOv2 heads.
    pub dino_num_heads: usize,
    /// Image size the DINOv2 position embedding was learnt for.
    #[config(default = 518)]
    pub img_size: usize,
    /// Patch size.
    #[config(default = 14)]
    pub patch_size: usize,
    /// Register tokens (of DINOv2 and of the aggregator).
    #[config(default = 4)]
    pub num_register_tokens: usize,
    /// RoPE base frequency.
    #[config(default = 100.0)]
    pub rope_frequency: f64,
    /// LayerScale initial value of the frame/global blocks.
    #[config(default = 0.01)]
    pub init_values: f64,
    /// OPT's mask token: a learned colour (3 values, after ImageNet normalisation) that
    /// replaces background pixels before the patch embedding. VGGT checkpoints have none.
    #[config(default = false)]
    pub use_mask_token: bool,
}

/// VGGT's alternating-attention aggregator: DINOv2 patch tokens of every frame, a camera token and
/// register tokens per frame, then `depth` × (frame attention, global attention) with q/k norm and
/// 2D RoPE. Parameter names follow the reference (`patch_embed.*`, `frame_blocks.{i}`,
/// `global_blocks.{i}`, `camera_token`, `register_token`).
#[derive(Module, Debug)]
pub struct Aggregator {
    /// DINOv2 patch embedding.
    pub patch_embed: DinoV2,
    /// Attention within each frame.
    pub frame_blocks: Vec<Block>,
    /// Attention across all frames.
    pub global_blocks: Vec<Block>,
    /// `[1, 2, 1, C]`: the first frame's camera token, then the other frames'.
    pub camera_token: Param<Tensor<4>>,
    /// `[1, 2, R, C]`: likewise for the register tokens.
    pub register_token: Param<Tensor<4>>,
    /// `[1, 1, 3]`: OPT's background colour token (`aggregator.mask_token`), if enabled.
    pub mask_token: Option<Param<Tensor<3>>>,
    patch_size: usize,
    rope_frequency: f64,
}

impl AggregatorConfig {
    /// Builds the aggregator with random tokens and fresh blocks.
    pub fn init(&self, device: &Device) -> Aggregator {
        let c = self.embed_dim;
        let block = BlockConfig::new(c, self.num_heads)
            .with_qk_norm(true)
            .with_init_values(Some(self.init_values));
        let random = |shape: [usize; 4]| {
            Param::from_tensor(Tensor::random(
                shape,
                Distribution::Normal(0.0, 1.0),
                device,
            ))
        };
        Aggregator {
            patch_embed: DinoV2Config::new(c, self.dino_depth, self.dino_num_heads)
                .with_patch_size(self.patch_size)
                .with_img_size(self.img_size)
                .with_num_register_tokens(self.num_register_tokens)
                .init(device),
            frame_blocks: (0..self.depth).map(|_| block.init(device)).collect(),
            global_blocks: (0..self.depth).map(|_| block.init(device)).collect(),
            camera_token: random([1, 2, 1, c]),
            register_token: random([1, 2, self.num_register_tokens, c]),
            mask_token: self.use_mask_token.then(|| {
                Param::from_tensor(Tensor::random(
                    [1, 1, 3],
                    Distribution::Normal(0.0, 1e-6),
                    device,
                ))
            }),
            patch_size: self.patch_size,
            rope_frequency: self.rope_frequency,
        }
    }
}

/// `[1, 2, T, C]` → `[B·S, T, C]`: frame 0 of every sample takes slot 0, the others slot 1
/// (the reference's `slice_expand_and_flatten`).
fn per_frame_tokens(tokens: Tensor<4>, b: usize, s: usize) -> Tensor<3> {
    let [_, _, t, c] = tokens.dims();
    let first = tokens.clone().narrow(1, 0, 1).expand([b, 1, t, c]);
    let frames = if s > 1 {
        Tensor::cat(
            vec![first, tokens.narrow(1, 1, 1).expand([b, s - 1, t, c])],
            1,
        )
    } else {
        first
    };
    frames.reshape([b * s, t, c])
}

impl Aggregator {
    /// Index of the first patch token in every frame's token list (camera + registers).
    pub fn patch_start_idx(&self) -> usize {
        1 + self.register_token.dims()[2]
    }

    /// Images `[B, S, 3, H, W]` in [0, 1] (H, W multiples of the patch size) → one
    /// `[B, S, T, 2C]` tensor per layer, `concat(frame output, global output)`, with
    /// `T = patch_start_idx + (H/p)(W/p)` tokens per frame.
    pub fn forward(&self, images: Tensor<5>) -> Vec<Tensor<4>> {
        self.forward_masked(images, None)
    }

    /// As [`Aggregator::forward`], with object masks `[B, S, H, W]` (> 0.5 = object): where the
    /// mask is background, the normalised pixel is replaced by the mask token (OPT). Without a
    /// mask token, or without masks, the images are used as they are.
    pub fn forward_masked(&self, images: Tensor<5>, masks: Option<Tensor<4>>) -> Vec<Tensor<4>> {
        let [b, s, _, h, w] = images.dims();
        let device = images.device();
        let mean = Tensor::<1>::from_floats(IMAGENET_MEAN, &device).reshape([1, 1, 3, 1, 1]);
        let std = Tensor::<1>::from_floats(IMAGENET_STD, &device).reshape([1, 1, 3, 1, 1]);
        let mut images = (images - mean) / std;
        if let (Some(token), Some(masks)) = (&self.mask_token, masks) {
            assert_eq!(
                masks.dims(),
                [b, s, h, w],
                "masks must be [B, S, H, W] like the images"
            );
            let background = masks
                .lower_equal_elem(0.5)
                .unsqueeze_dim::<5>(2)
                .repeat_dim(2, 3);
            let colour = token.val().reshape([1, 1, 3, 1, 1]).expand([b, s, 3, h, w]);
            images = images.mask_where(background, colour);
        }
        let images = images.reshape([b * s, 3, h, w]);
        let patches = self.patch_embed.forward(images);
        let [_, p, c] = patches.dims();
        let tokens = Tensor::cat(
            vec![
                per_frame_tokens(self.camera_token.val(), b, s),
                per_frame_tokens(self.register_token.val(), b, s),
                patches,
            ],
            1,
        );
        let t = self.patch_start_idx() + p;
        let head_dim = c / self
            .frame_blocks
            .first()
            .map_or(1, |blk| blk.attn.num_heads());
        let positions = grid_positions(
            self.patch_start_idx(),
            h / self.patch_size,
            w / self.patch_size,
        );
        let frame_rope = Rope2d::new(&positions, head_dim, self.rope_frequency, &device);
        let global_rope = frame_rope.repeat(s);

        let mut outputs = Vec::with_capacity(self.frame_blocks.len());
        let mut x = tokens; // [B·S, T, C]
        for (frame_block, global_block) in self.frame_blocks.iter().zip(&self.global_blocks) {
            x = frame_block.forward_with_rope(x, Some(&frame_rope));
            let frame_out = x.clone().reshape([b, s, t, c]);
            let g = global_block.forward_with_rope(x.reshape([b, s * t, c]), Some(&global_rope));
            let global_out = g.clone().reshape([b, s, t, c]);
            outputs.push(Tensor::cat(vec![frame_out, global_out], 3));
            x = g.reshape([b * s, t, c]);
        }
        outputs
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny(mask: bool) -> AggregatorConfig {
        AggregatorConfig::new(32, 1, 2, 1, 2).with_use_mask_token(mask)
    }

    #[test]
    fn background_pixels_do_not_matter_under_the_mask_token() {
        let device = Device::flex();
        let agg = tiny(true).init(&device);
        let a = Tensor::<5>::random([1, 2, 3, 28, 42], Distribution::Uniform(0.0, 1.0), &device);
        let noise =
            Tensor::<5>::random([1, 2, 3, 28, 42], Distribution::Uniform(0.0, 1.0), &device);
        // Object in the left half of every frame; the right half differs between the inputs.
        let mask_data: Vec<f32> = (0..2 * 28 * 42)
            .map(|i| if i % 42 < 21 { 1.0 } else { 0.0 })
            .collect();
        let mask = Tensor::<4>::from_data(
            burn::tensor::TensorData::new(mask_data, [1, 2, 28, 42]),
            &device,
        );
        let keep = mask.clone().unsqueeze_dim::<5>(2).repeat_dim(2, 3);
        let b = a.clone() * keep.clone() + noise * (keep.neg() + 1.0);
        let ya = agg.forward_masked(a.clone(), Some(mask.clone()));
        let yb = agg.forward_masked(b.clone(), Some(mask));
        let d = (ya[0].clone() - yb[0].clone())
            .abs()
            .max()
            .into_scalar::<f32>();
        assert!(d < 1e-5, "background changed the tokens by {d}");
        let unmasked = (agg.forward(a)[0].clone() - agg.forward(b)[0].clone())
            .abs()
            .max()
            .into_scalar::<f32>();
        assert!(unmasked > 1e-3, "without masks the images must differ");
    }

    #[test]
    fn masks_are_ignored_without_a_mask_token() {
        let device = Device::flex();
        let agg = tiny(false).init(&device);
        assert!(agg.mask_token.is_none());
        let x = Tensor::<5>::random([1, 1, 3, 14, 14], Distribution::Uniform(0.0, 1.0), &device);
        let m = Tensor::<4>::zeros([1, 1, 14, 14], &device);
        let d = (agg.forward_masked(x.clone(), Some(m))[0].clone() - agg.forward(x)[0].clone())
            .abs()
            .max()
            .into_scalar::<f32>();
        assert_eq!(d, 0.0);
    }
}
