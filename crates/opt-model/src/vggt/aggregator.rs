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
        let [b, s, _, h, w] = images.dims();
        let device = images.device();
        let mean = Tensor::<1>::from_floats(IMAGENET_MEAN, &device).reshape([1, 1, 3, 1, 1]);
        let std = Tensor::<1>::from_floats(IMAGENET_STD, &device).reshape([1, 1, 3, 1, 1]);
        let images = ((images - mean) / std).reshape([b * s, 3, h, w]);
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
