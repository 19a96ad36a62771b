//! The Sonata encoder (Point Transformer V3, `enc_mode`) as OPT-Pose runs it, top to bottom:
//! transform → embedding → serialization → stages (grid pooling, then blocks) → the feature
//! up-cast to the input points.

use std::path::Path;

use burn::config::Config;
use burn::module::Module;
use burn::tensor::{Device, Int, Tensor, TensorData};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::SonataError;
use super::attention::AttentionWindows;
use super::block::{Block, BlockConfig, BlockTrace};
use super::embedding::{Embedding, EmbeddingConfig};
use super::grid_sample::{
    FrameCloud, GRID_SIZE, GridSampled, INPUT_CHANNELS, VoxelPick, grid_sample,
};
use super::pooling::{GridPooling, GridPoolingConfig};
use super::serialization::SerializationOrder;
use super::sparse_conv::NeighbourTable;
use super::structure::StageLayout;
use crate::checkpoint::{CheckpointError, LoadMode, LoadReport, import_checkpoint};

/// Sonata's hyper-parameters, with the reference's names (`PointTransformerV3(**config)`;
/// decoder-free `enc_mode`, pre-norm, no RPE, no layer scale).
#[derive(Config, Debug)]
pub struct SonataConfig {
    /// Input channels (9: coord, colour, normal).
    #[config(default = 9)]
    pub in_channels: usize,
    /// The serialization orders (Sonata: z, z-trans, hilbert, hilbert-trans).
    pub order: Vec<SerializationOrder>,
    /// Grid pooling strides between stages (`stages − 1` entries).
    pub stride: Vec<usize>,
    /// Blocks per stage.
    pub enc_depths: Vec<usize>,
    /// Channels per stage.
    pub enc_channels: Vec<usize>,
    /// Attention heads per stage.
    pub enc_num_head: Vec<usize>,
    /// Largest attention window per stage.
    pub enc_patch_size: Vec<usize>,
    /// MLP hidden width ÷ channels.
    #[config(default = 4.0)]
    pub mlp_ratio: f64,
    /// Whether the attention's `qkv` has a bias.
    #[config(default = true)]
    pub qkv_bias: bool,
    /// Whether the embedding holds the pretraining mask token.
    #[config(default = true)]
    pub mask_token: bool,
    /// GridSample voxel size, metres (OPT-Pose: 0.004).
    #[config(default = "GRID_SIZE")]
    pub grid_size: f64,
    /// Levels of the up-cast that concatenate the parent's features (OPT-Pose: 2; the rest
    /// only index).
    #[config(default = 2)]
    pub upcast_levels: usize,
}

impl SonataConfig {
    /// Sonata base (Pointcept `pretrain-sonata-v1m1-0-base`, the encoder of the paper):
    /// 5 stages, 108.46 M parameters, 1088-channel point features.
    pub fn base() -> Self {
        Self::new(
            SerializationOrder::ALL.to_vec(),
            vec![2, 2, 2, 2],
            vec![3, 3, 3, 12, 3],
            vec![48, 96, 192, 384, 512],
            vec![3, 6, 12, 24, 32],
            vec![1024; 5],
        )
    }

    /// A small Sonata (3 stages, 16/24/32 channels) for tests and CPU training.
    pub fn tiny() -> Self {
        Self::new(
            SerializationOrder::ALL.to_vec(),
            vec![2, 2],
            vec![1, 1, 1],
            vec![16, 24, 32],
            vec![2, 2, 4],
            vec![64; 3],
        )
    }

    /// The tiny encoder at twice its widths (the `small` OPT-Pose preset): 144-channel features.
    pub fn small() -> Self {
        Self::new(
            SerializationOrder::ALL.to_vec(),
            vec![2, 2],
            vec![1, 1, 1],
            vec![32, 48, 64],
            vec![2, 2, 4],
            vec![64; 3],
        )
    }

    /// Number of stages.
    pub fn stages(&self) -> usize {
        self.enc_depths.len()
    }

    /// Channels of the up-cast point features: the last `upcast_levels + 1` stages' widths.
    pub fn out_channels(&self) -> usize {
        let n = self.stages();
        let first = n.saturating_sub(self.upcast_levels + 1);
        self.enc_channels[first..].iter().sum()
    }

    /// Checks that the lists fit together, naming the field that does not.
    pub fn validate(&self) -> Result<(), String> {
        let n = self.stages();
        if n == 0 {
            return Err("sonata.enc_depths is empty".into());
        }
        for (name, len) in [
            ("enc_channels", self.enc_channels.len()),
            ("enc_num_head", self.enc_num_head.len()),
            ("enc_patch_size", self.enc_patch_size.len()),
        ] {
            if len != n {
                return Err(format!("sonata.{name} has {len} entries, enc_depths {n}"));
            }
        }
        if self.stride.len() + 1 != n {
            return Err(format!(
                "sonata.stride has {} entries, expected {} (one per stage after the first)",
                self.stride.len(),
                n - 1
            ));
        }
        if self.order.is_empty() {
            return Err("sonata.order is empty".into());
        }
        if self.in_channels != INPUT_CHANNELS {
            return Err(format!(
                "sonata.in_channels must be {INPUT_CHANNELS} (coord, colour, normal)"
            ));
        }
        for s in 0..n {
            let (c, h) = (self.enc_channels[s], self.enc_num_head[s]);
            if h == 0 || !c.is_multiple_of(h) {
                return Err(format!(
                    "sonata stage {s}: {c} channels do not split into {h} heads"
                ));
            }
            if self.enc_patch_size[s] == 0 {
                return Err(format!("sonata stage {s}: enc_patch_size is 0"));
            }
        }
        if self.stride.iter().any(|&s| s < 2) {
            return Err("sonata.stride entries must be ≥ 2".into());
        }
        if !(self.grid_size.is_finite() && self.grid_size > 0.0) {
            return Err(format!(
                "sonata.grid_size {} must be positive",
                self.grid_size
            ));
        }
        Ok(())
    }

    /// Builds the encoder with random weights.
    ///
    /// # Panics
    /// If [`SonataConfig::validate`] fails.
    pub fn init(&self, device: &Device) -> Sonata {
        if let Err(e) = self.validate() {
            panic!("invalid Sonata config: {e}");
        }
        let enc = (0..self.stages())
            .map(|s| EncoderStage {
                down: (s > 0).then(|| {
                    GridPoolingConfig::new(self.enc_channels[s - 1], self.enc_channels[s])
                        .init(device)
                }),
                blocks: (0..self.enc_depths[s])
                    .map(|_| {
                        BlockConfig::new(self.enc_channels[s], self.enc_num_head[s])
                            .with_mlp_ratio(self.mlp_ratio)
                            .with_qkv_bias(self.qkv_bias)
                            .init(device)
                    })
                    .collect(),
                patch_size: self.enc_patch_size[s],
                stride: if s > 0 { self.stride[s - 1] } else { 1 },
            })
            .collect();
        Sonata {
            embedding: EmbeddingConfig::new(self.in_channels, self.enc_channels[0])
                .with_mask_token(self.mask_token)
                .init(device),
            enc,
            order: self.order.clone(),
            grid_size: self.grid_size,
            upcast_levels: self.upcast_levels,
        }
    }
}

/// One encoder stage (reference `enc.enc{s}`): grid pooling from the previous stage (none at
/// stage 0), then the blocks.
#[derive(Module, Debug)]
pub struct EncoderStage {
    /// `down`.
    pub down: Option<GridPooling>,
    /// `block{i}`.
    pub blocks: Vec<Block>,
    patch_size: usize,
    stride: usize,
}

/// The Sonata encoder.
#[derive(Module, Debug)]
pub struct Sonata {
    pub embedding: Embedding,
    /// `enc.enc{s}`.
    pub enc: Vec<EncoderStage>,
    #[module(skip)]
    order: Vec<SerializationOrder>,
    grid_size: f64,
    upcast_levels: usize,
}

/// Where the permutation of the serialization orders of each stage comes from (the reference
/// draws `torch.randperm` after the embedding and in every pooling, in eval mode too).
#[derive(Debug, Clone, Copy)]
pub enum OrderShuffle<'a> {
    /// From a RNG seeded with this value.
    Seeded(u64),
    /// Given, one permutation per stage (how a fixture pins the reference's draw).
    Given(&'a [Vec<usize>]),
    /// No shuffle: the configured order at every stage.
    Identity,
}

/// How the up-cast voxel features reach the input points.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PointLookup {
    /// OPT-Pose's arithmetic: the per-frame GridSample inverse concatenated without voxel
    /// offsets, so every point of a frame ≥ 1 reads a voxel of the first frames (what the
    /// official checkpoints were trained with).
    Reference,
    /// Each point reads its own frame's voxel.
    #[default]
    PerFrame,
}

/// What the encoder computed at one stage.
#[derive(Debug, Clone)]
pub struct StageOutput {
    /// The stage's voxels, serialization and windows.
    pub layout: StageLayout,
    /// (Recorded only) grid pooling's segment max and its output after LayerNorm and GELU.
    pub pooled: Option<(Tensor<2>, Tensor<2>)>,
    /// (Recorded only) every block's intermediates.
    pub blocks: Vec<BlockTrace>,
    /// Stage output `[N_s, C_s]`.
    pub out: Tensor<2>,
}

/// Everything [`Sonata::forward`] computed.
#[derive(Debug, Clone)]
pub struct SonataOutput {
    /// The transform's bookkeeping and the collated input.
    pub sampled: GridSampled,
    /// Embedding output `[Nv, C₀]`.
    pub embedding: Tensor<2>,
    /// Every stage.
    pub stages: Vec<StageOutput>,
    /// The up-cast features at the stage-0 voxels `[Nv, C_up]`.
    pub voxel_features: Tensor<2>,
}

impl SonataOutput {
    /// The features at the input points `[ΣK, C_up]` (frames concatenated).
    pub fn point_features(&self, lookup: PointLookup) -> Tensor<2> {
        let inverse = match lookup {
            PointLookup::Reference => &self.sampled.inverse_local,
            PointLookup::PerFrame => &self.sampled.inverse_global,
        };
        let device = self.voxel_features.device();
        self.voxel_features
            .clone()
            .select(0, int_tensor(inverse, &device))
    }
}

fn int_tensor(v: &[usize], device: &Device) -> Tensor<1, Int> {
    Tensor::from_data(
        TensorData::new(v.iter().map(|&i| i as i64).collect::<Vec<_>>(), [v.len()]),
        device,
    )
}

/// Sonata's random choices given instead of drawn (a reference run's, to reproduce it): the
/// GridSample pick of every voxel (frame-local point index, frames concatenated, voxels in
/// ascending hash order) and the order permutation of every stage.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SonataChoices {
    /// [`VoxelPick::Given`]'s picks.
    pub picks: Vec<usize>,
    /// [`OrderShuffle::Given`]'s permutations.
    pub order_perms: Vec<Vec<usize>>,
}

impl SonataChoices {
    /// The choices as the encoder's pick and shuffle.
    pub fn as_given(&self) -> (VoxelPick<'_>, OrderShuffle<'_>) {
        (
            VoxelPick::Given(&self.picks),
            OrderShuffle::Given(&self.order_perms),
        )
    }
}

impl Sonata {
    /// Number of stages.
    pub fn stages(&self) -> usize {
        self.enc.len()
    }

    /// The serialization orders.
    pub fn orders(&self) -> &[SerializationOrder] {
        &self.order
    }

    /// Runs the transform and the encoder on raw frames. `record` keeps every block's and
    /// pooling's intermediates in the output.
    pub fn forward(
        &self,
        frames: &[FrameCloud],
        pick: VoxelPick<'_>,
        shuffle: OrderShuffle<'_>,
        record: bool,
    ) -> Result<SonataOutput, SonataError> {
        let sampled = grid_sample(frames, self.grid_size, pick)?;
        self.forward_sampled(sampled, shuffle, record)
    }

    /// Runs the encoder on an already transformed batch.
    pub fn forward_sampled(
        &self,
        sampled: GridSampled,
        shuffle: OrderShuffle<'_>,
        record: bool,
    ) -> Result<SonataOutput, SonataError> {
        let device = self.embedding.stem.linear.weight.device();
        let n_orders = self.order.len();
        let mut rng = match shuffle {
            OrderShuffle::Seeded(seed) => Some(ChaCha8Rng::seed_from_u64(seed)),
            _ => None,
        };
        let mut perm_of = |s: usize| -> Result<Vec<usize>, SonataError> {
            match (shuffle, &mut rng) {
                (OrderShuffle::Given(perms), _) => {
                    perms.get(s).cloned().ok_or(SonataError::PermutationCount {
                        given: perms.len(),
                        stages: self.stages(),
                    })
                }
                (_, Some(rng)) => {
                    let mut p: Vec<usize> = (0..n_orders).collect();
                    p.shuffle(rng);
                    Ok(p)
                }
                _ => Ok((0..n_orders).collect()),
            }
        };
        let nv = sampled.num_voxels();
        let feat = Tensor::<2>::from_data(
            TensorData::new(sampled.features(), [nv, INPUT_CHANNELS]),
            &device,
        );
        let embedding = self.embedding.forward(feat);
        let mut x = embedding.clone();
        let mut stages: Vec<StageOutput> = Vec::with_capacity(self.stages());
        for (s, stage) in self.enc.iter().enumerate() {
            let perm = perm_of(s)?;
            let (layout, pooled) = match (&stage.down, stages.last()) {
                (Some(down), Some(parent)) => {
                    let p = parent.layout.pool(stage.stride);
                    let (reduced, out) = down.forward(x.clone(), &p);
                    x = out.clone();
                    let mut layout = StageLayout::new(
                        p.grid_coord.clone(),
                        p.batch.clone(),
                        p.coord.clone(),
                        p.color.clone(),
                        &self.order,
                        &perm,
                        stage.patch_size,
                    )?;
                    layout.pooling_inverse = Some(p.inverse);
                    (layout, record.then_some((reduced, out)))
                }
                _ => (
                    StageLayout::new(
                        sampled.grid_coord.clone(),
                        sampled.batch.clone(),
                        sampled.coord.clone(),
                        sampled.color.clone(),
                        &self.order,
                        &perm,
                        stage.patch_size,
                    )?,
                    None,
                ),
            };
            let (out, traces) = self.stage_blocks(stage, &layout, x, record, &device);
            x = out;
            stages.push(StageOutput {
                layout,
                pooled,
                blocks: traces,
                out: x.clone(),
            });
        }
        let voxel_features = self.upcast(&stages, &device);
        Ok(SonataOutput {
            sampled,
            embedding,
            stages,
            voxel_features,
        })
    }

    /// A stage's blocks over `x` `[N_s, C_s]` on `layout`, each attending in the windows of its
    /// serialization order; with `record`, every block's trace.
    fn stage_blocks(
        &self,
        stage: &EncoderStage,
        layout: &StageLayout,
        mut x: Tensor<2>,
        record: bool,
        device: &Device,
    ) -> (Tensor<2>, Vec<BlockTrace>) {
        let n_orders = self.order.len();
        let neighbours = NeighbourTable::new(&layout.neighbours(), layout.len(), device);
        let rows = stage.blocks.len().min(n_orders);
        let windows: Vec<AttentionWindows> = (0..rows)
            .map(|row| {
                let (gather, scatter) = layout.attention_indices(row);
                AttentionWindows::new(&gather, &scatter, layout.patch_size, device)
            })
            .collect();
        let mut traces = Vec::new();
        for (i, block) in stage.blocks.iter().enumerate() {
            let w = &windows[i % n_orders];
            if record {
                let t = block.forward_traced(x, &neighbours, w);
                x = t.out.clone();
                traces.push(t);
            } else {
                x = block.forward(x, &neighbours, w);
            }
        }
        (x, traces)
    }

    /// OPT-Pose's `_upcast_point_features`: from the deepest stage, `upcast_levels` levels of
    /// `[parent, child[pooling_inverse]]`, then index-only down to stage 0.
    fn upcast(&self, stages: &[StageOutput], device: &Device) -> Tensor<2> {
        let mut s = stages.len() - 1;
        let mut feat = stages[s].out.clone();
        let mut level = 0;
        while s > 0 {
            let inverse = stages[s]
                .layout
                .pooling_inverse
                .as_ref()
                .expect("a pooled stage records its pooling inverse");
            let up = feat.select(0, int_tensor(inverse, device));
            feat = if level < self.upcast_levels {
                Tensor::cat(vec![stages[s - 1].out.clone(), up], 1)
            } else {
                up
            };
            level += 1;
            s -= 1;
        }
        feat
    }

    /// Imports a Sonata state dict with the reference names (no prefix: `embedding.…`,
    /// `enc.enc0.block0.…`), as `sonata.model.PointTransformerV3.state_dict()` writes it.
    pub fn load_reference(
        &mut self,
        path: &Path,
        mode: LoadMode,
    ) -> Result<LoadReport, CheckpointError> {
        let renames = sonata_renames("");
        let pairs: Vec<(&str, &str)> = renames
            .iter()
            .map(|(a, b)| (a.as_str(), b.as_str()))
            .collect();
        import_checkpoint(self, path, &pairs, &[], mode)
    }

    /// Every parameter under its reference name and PyTorch shape, sorted.
    pub fn reference_state_dict_shapes(&self) -> Vec<(String, Vec<usize>)> {
        use burn::store::{BurnToPyTorchAdapter, ModuleSnapshot};
        let renames = compiled(&sonata_renames_to_reference(""));
        let mut out: Vec<(String, Vec<usize>)> = self
            .collect(None, Some(Box::new(BurnToPyTorchAdapter)), true)
            .into_iter()
            .map(|t| (apply(&renames, &t.name), t.shape.to_vec()))
            .collect();
        out.sort();
        out
    }
}

/// Our path fragment ↔ the reference's, inside one block or stage.
const KEY_NAMES: &[(&str, &str)] = &[
    ("cpe.0.", "cpe.conv."),
    ("cpe.1.", "cpe.linear."),
    ("cpe.2.", "cpe.norm."),
    ("norm1.0.", "norm1."),
    ("norm2.0.", "norm2."),
    ("mlp.0.", "mlp."),
    ("down.norm.0.", "down.norm."),
];

/// The `(regex, replacement)` renames from reference Sonata keys under `prefix` (e.g.
/// `"sonata_backbone.model."`, or `""`) to this module's paths under the same prefix.
pub fn sonata_renames(prefix: &str) -> Vec<(String, String)> {
    let p = prefix.replace('.', r"\.");
    let mut out = vec![
        (format!(r"^({p}enc\.)enc(\d+)\."), "${1}${2}.".to_string()),
        (
            format!(r"^({p}enc\.\d+\.)block(\d+)\."),
            "${1}blocks.${2}.".to_string(),
        ),
    ];
    for (reference, ours) in KEY_NAMES {
        out.push((
            format!(
                r"^({p}enc\.\d+\.(?:blocks\.\d+\.)?){}",
                reference.replace('.', r"\.")
            ),
            format!("${{1}}{ours}"),
        ));
    }
    out
}

/// The inverse renames (this module's paths under `prefix` → reference keys), for export.
pub fn sonata_renames_to_reference(prefix: &str) -> Vec<(String, String)> {
    let p = prefix.replace('.', r"\.");
    let mut out = Vec::new();
    for (reference, ours) in KEY_NAMES {
        out.push((
            format!(
                r"^({p}enc\.\d+\.(?:blocks\.\d+\.)?){}",
                ours.replace('.', r"\.")
            ),
            format!("${{1}}{reference}"),
        ));
    }
    out.push((
        format!(r"^({p}enc\.\d+\.)blocks\.(\d+)\."),
        "${1}block${2}.".to_string(),
    ));
    out.push((format!(r"^({p}enc\.)(\d+)\."), "${1}enc${2}.".to_string()));
    out
}

fn compiled(renames: &[(String, String)]) -> Vec<(regex::Regex, String)> {
    renames
        .iter()
        .map(|(from, to)| {
            (
                regex::Regex::new(from).expect("a valid rename pattern"),
                to.clone(),
            )
        })
        .collect()
}

fn apply(renames: &[(regex::Regex, String)], path: &str) -> String {
    renames.iter().fold(path.to_string(), |k, (re, to)| {
        re.replace(&k, to.as_str()).into_owned()
    })
}

/// One of this module's parameter paths (under `prefix`) → the reference key.
pub fn to_reference_key(path: &str, prefix: &str) -> String {
    apply(&compiled(&sonata_renames_to_reference(prefix)), path)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn renames_go_both_ways() {
        let reference = [
            "embedding.stem.linear.weight",
            "enc.enc0.block0.cpe.0.weight",
            "enc.enc0.block11.cpe.2.bias",
            "enc.enc3.block2.norm1.0.weight",
            "enc.enc1.block0.mlp.0.fc1.weight",
            "enc.enc4.down.norm.0.bias",
            "enc.enc4.down.proj.weight",
        ];
        let ours = [
            "embedding.stem.linear.weight",
            "enc.0.blocks.0.cpe.conv.weight",
            "enc.0.blocks.11.cpe.norm.bias",
            "enc.3.blocks.2.norm1.weight",
            "enc.1.blocks.0.mlp.fc1.weight",
            "enc.4.down.norm.bias",
            "enc.4.down.proj.weight",
        ];
        for prefix in ["", "sonata_backbone.model."] {
            for (r, o) in reference.iter().zip(ours) {
                let forward = apply(&compiled(&sonata_renames(prefix)), &format!("{prefix}{r}"));
                assert_eq!(forward, format!("{prefix}{o}"));
                assert_eq!(to_reference_key(&forward, prefix), format!("{prefix}{r}"));
            }
        }
    }

    #[test]
    fn tiny_runs_and_gives_the_upcast_width() {
        let device = Device::flex();
        let config = SonataConfig::tiny();
        let model = config.init(&device);
        let frame = |dx: f32| FrameCloud {
            coord: (0..200)
                .map(|i| {
                    let t = i as f32 * 0.37;
                    [dx + 0.03 * t.cos(), 0.03 * t.sin(), 0.5 + 0.0002 * i as f32]
                })
                .collect(),
            color: vec![[0.5; 3]; 200],
            normal: vec![[0.0, 0.0, 1.0]; 200],
        };
        let out = model
            .forward(
                &[frame(0.0), frame(0.1)],
                VoxelPick::Seeded(0),
                OrderShuffle::Seeded(1),
                false,
            )
            .unwrap();
        assert_eq!(out.stages.len(), 3);
        let pts = out.point_features(PointLookup::PerFrame);
        assert_eq!(pts.dims(), [400, config.out_channels()]);
        assert!(pts.abs().sum().into_scalar::<f32>().is_finite());
    }
}
