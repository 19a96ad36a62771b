use crate::layers::{LayerNorm, LayerNormConfig};
use burn::config::Config;
use burn::module::{Module, Param};
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::tensor::{Device, Distribution, Tensor};

use crate::layers::{Block, BlockConfig, resize_bicubic_aa};

/// Configuration of [`DinoV2`], the aggregator's patch embedding.
#[derive(Config, Debug)]
pub struct DinoV2Config {
    /// Width.
    pub embed_dim: usize,
    /// Transformer blocks.
    pub depth: usize,
    /// Attention heads.
    pub num_heads: usize,
    /// Patch size in pixels.
    #[config(default = 14)]
    pub patch_size: usize,
    /// Image size the position embedding was learnt for (its grid is `img_size / patch_size`).
    #[config(default = 518)]
    pub img_size: usize,
    /// Register tokens.
    #[config(default = 4)]
    pub num_register_tokens: usize,
    /// LayerScale initial value (1.0 in VGGT's DINOv2).
    #[config(default = 1.0)]
    pub init_values: f64,
}

/// The convolutional patchifier (`patch_embed.proj`).
#[derive(Module, Debug)]
pub struct PatchEmbed {
    /// `3 → embed_dim`, kernel = stride = patch size.
    pub proj: Conv2d,
}

/// DINOv2 ViT with register tokens (VGGT's `dinov2_vitl14_reg`), returning the normalised patch
/// tokens. Parameter names follow the reference: `patch_embed.proj`, `cls_token`, `pos_embed`,
/// `register_tokens`, `mask_token` (kept for checkpoint compatibility; unused at inference),
/// `blocks.{i}`, `norm`.
#[derive(Module, Debug)]
pub struct DinoV2 {
    /// Patchifier.
    pub patch_embed: PatchEmbed,
    /// `[1, 1, C]`.
    pub cls_token: Param<Tensor<3>>,
    /// `[1, 1 + G², C]` for the training grid `G = img_size / patch_size`.
    pub pos_embed: Param<Tensor<3>>,
    /// `[1, R, C]`.
    pub register_tokens: Param<Tensor<3>>,
    /// `[1, C]`: DINOv2's masked-image-modelling token.
    pub mask_token: Param<Tensor<2>>,
    /// Blocks (LayerNorm eps 1e-6, LayerScale, no q/k norm).
    pub blocks: Vec<Block>,
    /// Final LayerNorm.
    pub norm: LayerNorm,
    patch_size: usize,
}

impl DinoV2Config {
    /// Builds the ViT with random tokens (std 0.02) and fresh blocks.
    pub fn init(&self, device: &Device) -> DinoV2 {
        let c = self.embed_dim;
        let grid = self.img_size / self.patch_size;
        let random = |shape: [usize; 3]| {
            Param::from_tensor(Tensor::random(
                shape,
                Distribution::Normal(0.0, 0.02),
                device,
            ))
        };
        let block = BlockConfig::new(c, self.num_heads)
            .with_init_values(Some(self.init_values))
            .with_norm_eps(1e-6);
        DinoV2 {
            patch_embed: PatchEmbed {
                proj: Conv2dConfig::new([3, c], [self.patch_size, self.patch_size])
                    .with_stride([self.patch_size, self.patch_size])
                    .init(device),
            },
            cls_token: random([1, 1, c]),
            pos_embed: random([1, 1 + grid * grid, c]),
            register_tokens: random([1, self.num_register_tokens, c]),
            mask_token: Param::from_tensor(Tensor::zeros([1, c], device)),
            blocks: (0..self.depth).map(|_| block.init(device)).collect(),
            norm: LayerNormConfig::new(c).with_epsilon(1e-6).init(device),
            patch_size: self.patch_size,
        }
    }
}

impl DinoV2 {
    /// Position embedding for an `h × w` patch grid `[1, 1 + h·w, C]`: the learnt one when the
    /// grid is the training grid and square, else its patch part resampled with antialiased
    /// bicubic interpolation (DINOv2's `interpolate_pos_encoding`, offset 0).
    pub fn interpolate_pos_encoding(&self, h: usize, w: usize) -> Tensor<3> {
        let pos = self.pos_embed.val();
        let [_, n, c] = pos.dims();
        let grid = ((n - 1) as f64).sqrt().round() as usize;
        if h * w == n - 1 && h == w {
            return pos;
        }
        let cls = pos.clone().narrow(1, 0, 1);
        let patches = pos.narrow(1, 1, n - 1).reshape([grid, grid, c]);
        let resized =
            resize_bicubic_aa(patches, h, w, &self.cls_token.device()).reshape([1, h * w, c]);
        Tensor::cat(vec![cls, resized], 1)
    }

    /// Normalised patch tokens (`x_norm_patchtokens`): images `[N, 3, H, W]` (already
    /// ImageNet-normalised; H, W multiples of the patch size) → `[N, (H/p)·(W/p), C]`.
    pub fn forward(&self, images: Tensor<4>) -> Tensor<3> {
        let [n, _, h, w] = images.dims();
        let (gh, gw) = (h / self.patch_size, w / self.patch_size);
        let x = crate::layers::conv2d(&self.patch_embed.proj, images); // [N, C, gh, gw]
        let c = x.dims()[1];
        let x = x.reshape([n, c, gh * gw]).swap_dims(1, 2);
        let cls = self.cls_token.val().expand([n, 1, c]);
        let x = Tensor::cat(vec![cls, x], 1) + self.interpolate_pos_encoding(gh, gw);
        let registers = self.register_tokens.val();
        let r = registers.dims()[1];
        let x = Tensor::cat(
            vec![
                x.clone().narrow(1, 0, 1),
                registers.expand([n, r, c]),
                x.narrow(1, 1, gh * gw),
            ],
            1,
        );
        let x = self.blocks.iter().fold(x, |x, b| b.forward(x));
        self.norm.forward(x).narrow(1, 1 + r, gh * gw)
    }
}
