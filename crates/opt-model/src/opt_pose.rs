//! The full OPT-Pose model (reference: `opt/models/vggt.py :: OPT`), readable top to bottom:
//!
//! 1. VGGT: masked images → aggregator → camera (9-d encoding per iteration), depth and point
//!    map;
//! 2. K pixels per frame from the object mask; their point-map points, centred on the mean over
//!    all views (`center_pm`), colours and normals (from the predicted depth);
//! 3. visual features: the feature-only DPT `nocs_head.visual_extractor` gathered at the pixels,
//!    projected to D/2; geometric features: a point encoder on (xyz, colour, normal), projected
//!    to D/2;
//! 4. keypoint detector → keypoints and features → visual–geometric fusion → cross-frame
//!    attention → `z_obj` (pooled over the views) → NOCS (FiLM on `z_obj`) → pose/size head
//!    (multi-view: one canonical → frame-0 pose), reconstructor;
//! 5. scale: the absolute head on sensor-depth points (RGB-D) and the relative log-scale head
//!    (RGB only).
//!
//! Parameter names follow the reference's top-level attributes, so reference checkpoints load
//! with [`OptPose::load_reference`]. The geometric encoder is the paper's Sonata
//! (`sonata_backbone.model.*`, [`crate::sonata`]) or AG-Pose's PointNet++
//! (`geometric_encoder.*`, no reference counterpart), chosen by
//! [`OptPoseConfig::geometric_encoder`].

use std::path::Path;

use burn::module::Module;
use burn::nn::conv::{Conv1d, Conv1dConfig};
use burn::tensor::{Bool, Device, Int, Tensor, TensorData};
use nalgebra::{Matrix3, Vector3};
use opt_geometry::batched::{
    cameras_from_pose_encoding, depth_to_camera_points, normals_from_camera_points,
};
use opt_geometry::{
    ImageSize, RelativePose, RelativeRansac, Sa3, ViewCorrespondences, two_step_relative_pose,
    two_step_relative_pose_ransac,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::checkpoint::{CheckpointError, LoadMode, LoadReport, import_checkpoint};
use crate::object::{
    AbsoluteScaleHead, AbsoluteScaleHeadConfig, CrossFrameAttention, CrossFrameAttentionConfig,
    GeometricEncoder, KeypointDetector, KeypointDetectorConfig, NocsPredictor, NocsPredictorConfig,
    ObjectEmbeddingHead, ObjectEmbeddingHeadConfig, ObjectPose, PointNet2Msg, PointNet2MsgConfig,
    PoseHead, PoseHeadConfig, Reconstructor, ReconstructorConfig, RelScaleHead, RelScaleHeadConfig,
    VisualGeoFusion, VisualGeoFusionConfig, gather_pixels, object_renames, pool_over_views,
    sample_indices, scale_from_absolute,
};
use crate::sonata::{
    FrameCloud, OPT_POSE_PREFIX, OrderShuffle, PointLookup, Sonata, SonataConfig, SonataOutput,
    VoxelPick, sonata_renames, sonata_renames_to_reference,
};
use crate::vggt::{
    Aggregator, CameraHead, DptActivation, DptHead, TRACK_HEAD_PREFIX, VggtConfig,
    reference_renames,
};
use opt_kernels::reduce::Reductions;

/// Everything that sizes an [`OptPose`]. The defaults of the sub-configs are the reference's
/// widths; [`OptPoseConfig::paper`] is the paper's model, [`OptPoseConfig::tiny`] a small one for
/// tests and the quickstart.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct OptPoseConfig {
    /// The VGGT backbone and heads.
    pub vggt: VggtConfig,
    /// Keypoints M.
    pub num_keypoints: usize,
    /// Keypoint feature width D (visual and geometric halves of D/2 each).
    pub feature_dim: usize,
    /// Width of the visual extractor's fused features.
    pub visual_features: usize,
    /// Which geometric point encoder the object branch runs.
    #[serde(default)]
    pub geometric_encoder: GeometricEncoderKind,
    /// The PointNet++ encoder on (xyz, colour, normal) (`geometric_encoder = pointnet2`); its
    /// `dim_in` is 6.
    pub geometric: PointNet2MsgConfig,
    /// The Sonata encoder (`geometric_encoder = sonata`).
    #[serde(default = "SonataConfig::tiny")]
    pub sonata: SonataConfig,
    /// How Sonata's voxel features reach the points of frames ≥ 1.
    #[serde(default)]
    pub sonata_point_lookup: PointLookup,
    /// Neighbour counts of the fusion blocks.
    pub fusion_k: Vec<usize>,
    /// Attention heads of the object branch (a literal 4 in the reference).
    pub num_heads: usize,
    /// Cross-frame attention between the views' keypoints.
    pub cross_frame_attention: bool,
    /// Share one `z_obj` (the mean over the views).
    pub cross_frame_z_obj: bool,
    /// NOCS predictor.
    pub nocs: NocsPredictorConfig,
    /// Pose/size head.
    pub pose: PoseHeadConfig,
    /// Reconstructor.
    pub reconstructor: ReconstructorConfig,
    /// Absolute-scale head (RGB-D); `None` disables it.
    pub absolute_scale: Option<AbsoluteScaleHeadConfig>,
    /// Relative-scale head (RGB); `None` disables it.
    pub relative_scale: Option<RelScaleHeadConfig>,
    /// The object-branch points are clamped to ±this (normalised units), as the reference does
    /// before its point encoder.
    pub point_clamp: f64,
    /// Where the object branch takes its points from.
    #[serde(default)]
    pub point_source: PointSource,
    /// In training, the pose head reads its keypoint positions under a random rigid-and-scale
    /// perturbation (±20° per axis, ±2 cm, ×[0.8, 1.2]; the reference's `generate_augmentation`)
    /// and the predicted pose is mapped back; `false` switches it off.
    #[serde(default = "default_true")]
    pub keypoint_augmentation: bool,
}

fn default_true() -> bool {
    true
}

/// The geometric point encoder of the object branch.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GeometricEncoderKind {
    /// AG-Pose's PointNet++ MSG (`geometric_encoder.*`): fast, trained from scratch.
    #[default]
    Pointnet2,
    /// The paper's Sonata (Point Transformer V3, `sonata_backbone.model.*`).
    Sonata,
}

/// The points the object branch (keypoints, NOCS, pose) works on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PointSource {
    /// The paper: the predicted point map (frame 0's camera, VGGT's normalised units), centred
    /// on the mean over all views.
    #[default]
    PointMap,
    /// AG-Pose's choice: the sensor depth back-projected with the known intrinsics (metres,
    /// each view's camera frame), centred per view; poses come out per frame and metric, so
    /// multi-view pose aggregation must be off.
    SensorDepth,
}

/// Reference radii of the geometric encoders (AG-Pose), metres.
pub const POINTNET_RADII: [[f64; 2]; 4] = [[0.01, 0.02], [0.02, 0.04], [0.04, 0.08], [0.08, 0.16]];

/// Channels the geometric encoder reads besides xyz: colour (3) and normal (3).
pub const GEOMETRIC_INPUT_CHANNELS: usize = 6;

/// The two-level PointNet++ of the tiny and small presets (input `dim_in` channels).
fn tiny_pointnet(dim_in: usize) -> PointNet2MsgConfig {
    PointNet2MsgConfig::new(vec![vec![0.1, 0.2], vec![0.2, 0.4]], dim_in)
        .with_npoints(vec![16, 8])
        .with_nsamples(vec![4, 8])
        .with_sa_mlps(vec![vec![8, 16], vec![16, 32]])
        .with_fp_mlps(vec![vec![32], vec![32]])
}

impl OptPoseConfig {
    /// The paper's model as its evaluation script builds it: [`OptPoseConfig::paper`] plus the
    /// relative-scale head (RGB-only metric scale), 2,490 tensors.
    pub fn paper_with_rel_scale() -> Self {
        let paper = Self::paper();
        Self {
            relative_scale: Some(RelScaleHeadConfig::new(
                paper.feature_dim,
                paper.visual_features,
            )),
            ..paper
        }
    }

    /// The paper's model as its HouseCat6D training config builds it (the official
    /// `abs_pose_housecat.pt`): VGGT-1B, Sonata base with the reference's point lookup, M = 128,
    /// D = 256, the reference heads with the absolute-scale head and without the relative-scale
    /// head — 2,458 tensors.
    pub fn paper() -> Self {
        let vggt = VggtConfig::vggt_1b();
        let d = 256;
        let radii: Vec<Vec<f64>> = POINTNET_RADII.iter().map(|r| r.to_vec()).collect();
        Self {
            num_keypoints: 128,
            feature_dim: d,
            visual_features: 256,
            geometric_encoder: GeometricEncoderKind::Sonata,
            geometric: PointNet2MsgConfig::new(radii.clone(), GEOMETRIC_INPUT_CHANNELS),
            sonata: SonataConfig::base(),
            sonata_point_lookup: PointLookup::Reference,
            fusion_k: vec![8, 16, 32],
            num_heads: 4,
            cross_frame_attention: true,
            cross_frame_z_obj: true,
            nocs: NocsPredictorConfig::new(d, d),
            pose: PoseHeadConfig::new(d, d),
            reconstructor: ReconstructorConfig::new(d),
            absolute_scale: Some(AbsoluteScaleHeadConfig::new(
                d,
                d / 2,
                PointNet2MsgConfig::new(radii, 3 + d / 2),
            )),
            relative_scale: None,
            point_clamp: 5.0,
            keypoint_augmentation: true,
            point_source: PointSource::PointMap,
            vggt,
        }
    }

    /// A small model (tiny VGGT, M = 8, D = 32, narrow heads) for tests.
    pub fn tiny() -> Self {
        let d = 32;
        Self {
            vggt: VggtConfig::tiny(),
            num_keypoints: 8,
            feature_dim: d,
            visual_features: 32,
            geometric_encoder: GeometricEncoderKind::Pointnet2,
            geometric: tiny_pointnet(GEOMETRIC_INPUT_CHANNELS),
            sonata: SonataConfig::tiny(),
            sonata_point_lookup: PointLookup::PerFrame,
            fusion_k: vec![4, 8],
            num_heads: 4,
            cross_frame_attention: true,
            cross_frame_z_obj: true,
            nocs: NocsPredictorConfig::new(d, d)
                .with_hidden(32)
                .with_attn_blocks(1),
            pose: PoseHeadConfig::new(d, d)
                .with_pts_hidden(8)
                .with_pts_out(16)
                .with_pose_hidden(32)
                .with_pose_local(32)
                .with_pose_global(32)
                .with_film_hidden(16)
                .with_est_hidden(vec![32, 16]),
            reconstructor: ReconstructorConfig::new(d)
                .with_pts_per_kpt(4)
                .with_pos_enc_hidden(vec![16, 16])
                .with_decoder_hidden(32),
            absolute_scale: Some(
                AbsoluteScaleHeadConfig::new(d, d / 2, tiny_pointnet(3 + d / 2))
                    .with_z_proj_dim(32)
                    .with_mlp_hidden(vec![32, 16]),
            ),
            relative_scale: Some(RelScaleHeadConfig::new(d, 32).with_hidden_dim(32)),
            point_clamp: 5.0,
            keypoint_augmentation: true,
            point_source: PointSource::PointMap,
        }
    }

    /// The tiny VGGT with an object branch wide enough to learn poses in a CPU session: M = 32
    /// keypoints, D = 128, a two-block NOCS head and pose/size MLPs a quarter to half of the
    /// reference's widths, Sonata at twice the tiny widths. The backbone (most of a step's time)
    /// stays tiny; the object branch's capacity is what the tiny preset's M = 8, D = 32 lacks
    /// (docs/training.md).
    pub fn small() -> Self {
        let d = 128;
        let tiny = Self::tiny();
        Self {
            num_keypoints: 32,
            feature_dim: d,
            visual_features: 64,
            sonata: SonataConfig::small(),
            fusion_k: vec![8, 16],
            nocs: NocsPredictorConfig::new(d, d)
                .with_hidden(128)
                .with_attn_blocks(2),
            pose: PoseHeadConfig::new(d, d)
                .with_pts_hidden(32)
                .with_pts_out(64)
                .with_pose_hidden(256)
                .with_pose_local(128)
                .with_pose_global(256)
                .with_film_hidden(64)
                .with_est_hidden(vec![128, 64]),
            reconstructor: ReconstructorConfig::new(d)
                .with_pts_per_kpt(4)
                .with_pos_enc_hidden(vec![32, 32])
                .with_decoder_hidden(64),
            absolute_scale: Some(
                AbsoluteScaleHeadConfig::new(d, d / 2, tiny_pointnet(3 + d / 2))
                    .with_z_proj_dim(64)
                    .with_mlp_hidden(vec![64, 32]),
            ),
            relative_scale: Some(RelScaleHeadConfig::new(d, 64).with_hidden_dim(64)),
            ..tiny
        }
    }

    /// Checks that the widths fit together, naming the field that does not.
    pub fn validate(&self) -> Result<(), String> {
        self.vggt.validate()?;
        let d = self.feature_dim;
        let check = |ok: bool, what: String| if ok { Ok(()) } else { Err(what) };
        check(
            d.is_multiple_of(2) && d > 0,
            format!("feature_dim {d} must be even"),
        )?;
        check(
            d.is_multiple_of(self.num_heads),
            format!(
                "feature_dim {d} must be divisible by num_heads {}",
                self.num_heads
            ),
        )?;
        check(
            self.num_keypoints > 0,
            "num_keypoints must be positive".into(),
        )?;
        check(
            self.geometric.dim_in == GEOMETRIC_INPUT_CHANNELS,
            format!("geometric.dim_in must be {GEOMETRIC_INPUT_CHANNELS} (colour + normal)"),
        )?;
        if self.geometric_encoder == GeometricEncoderKind::Sonata {
            self.sonata.validate()?;
        }
        check(
            self.nocs.features == d,
            format!("nocs.features must equal feature_dim {d}"),
        )?;
        check(
            self.nocs.d_obj == d,
            format!("nocs.d_obj must equal feature_dim {d}"),
        )?;
        check(
            self.pose.features == d,
            format!("pose.features must equal feature_dim {d}"),
        )?;
        check(
            self.pose.d_obj == d,
            format!("pose.d_obj must equal feature_dim {d}"),
        )?;
        check(
            self.reconstructor.ndim == d,
            format!("reconstructor.ndim must equal feature_dim {d}"),
        )?;
        check(
            !(self.point_source == PointSource::SensorDepth && self.pose.multi_view_aggregation),
            "point_source = sensor_depth gives per-frame points: set pose.multi_view_aggregation = false".into(),
        )?;
        if let Some(a) = &self.absolute_scale {
            check(
                a.z_obj_dim == d,
                format!("absolute_scale.z_obj_dim must equal feature_dim {d}"),
            )?;
            check(
                a.rgb_feature_dim == d / 2,
                format!("absolute_scale.rgb_feature_dim must be {}", d / 2),
            )?;
        }
        if let Some(r) = &self.relative_scale {
            check(
                r.z_obj_dim == d,
                format!("relative_scale.z_obj_dim must equal feature_dim {d}"),
            )?;
            check(
                r.visual_dim == self.visual_features,
                format!(
                    "relative_scale.visual_dim must equal visual_features {}",
                    self.visual_features
                ),
            )?;
        }
        Ok(())
    }

    /// Builds the model with random weights.
    ///
    /// # Panics
    /// If [`OptPoseConfig::validate`] fails.
    pub fn init(&self, device: &Device) -> OptPose {
        if let Err(e) = self.validate() {
            panic!("invalid OPT-Pose config: {e}");
        }
        OptPose::new(self, device)
    }
}

/// The reference's `NOCSHead`: the visual extractor and the NOCS predictor.
#[derive(Module, Debug)]
pub struct NocsHead {
    /// Feature-only DPT head.
    pub visual_extractor: DptHead,
    /// Keypoint NOCS.
    pub nocs_predictor: NocsPredictor,
}

/// OPT-Pose.
#[derive(Module, Debug)]
pub struct OptPose {
    /// VGGT aggregator (with the OPT mask token).
    pub aggregator: Aggregator,
    /// Camera head.
    pub camera_head: CameraHead,
    /// Depth head.
    pub depth_head: DptHead,
    /// Point-map head.
    pub point_head: DptHead,
    /// Visual extractor and NOCS predictor.
    pub nocs_head: NocsHead,
    /// `visual_projector.0`: visual features → D/2.
    pub visual_projector_0: Conv1d,
    /// Geometric point encoder when it is PointNet++ (ours, no reference counterpart).
    pub geometric_encoder: Option<PointNet2Msg>,
    /// Geometric point encoder when it is the paper's Sonata (`sonata_backbone.model.*`).
    pub sonata_backbone: Option<SonataBackbone>,
    /// Geometric features → D/2.
    pub pts_projector: Conv1d,
    /// Keypoint detector.
    pub keypoint_detector: KeypointDetector,
    /// Visual–geometric fusion.
    pub visual_geo_fusion: VisualGeoFusion,
    /// Object embedding.
    pub obj_encoder: ObjectEmbeddingHead,
    /// Cross-frame attention.
    pub cross_frame_attn: Option<CrossFrameAttention>,
    /// Pose/size head.
    pub pose_head: PoseHead,
    /// Reconstructor.
    pub reconstructor: Reconstructor,
    /// Absolute-scale head (RGB-D).
    pub absolute_scale_head: Option<AbsoluteScaleHead>,
    /// Relative-scale head (RGB).
    pub rel_scale_head: Option<RelScaleHead>,
    camera_iterations: usize,
    num_keypoints: usize,
    cross_frame_z_obj: bool,
    point_clamp: f64,
    #[module(skip)]
    point_source: PointSource,
    keypoint_augmentation: bool,
}

/// OPT-Pose's `SonataBackbone`: the encoder (`model`) and how its features reach the points.
#[derive(Module, Debug)]
pub struct SonataBackbone {
    /// `sonata_backbone.model`.
    pub model: Sonata,
    #[module(skip)]
    point_lookup: PointLookup,
}

impl SonataBackbone {
    /// Per-frame points `[F, K, 3]` (metres, the object branch's centred points), colours in
    /// [0, 1] and normals `[F, K, 3]` → point features `[F, C, K]`, and the encoder's whole
    /// output (with every block's intermediates when `record`). Host transform (no gradient
    /// reaches the inputs, as in the reference's NumPy transform), then the encoder.
    ///
    /// # Panics
    /// If a point is not finite or the cloud exceeds the serialization's range (a diverged point
    /// map); the message names the frame and point.
    pub fn encode(
        &self,
        points: Tensor<3>,
        colors: Tensor<3>,
        normals: Tensor<3>,
        pins: Option<&SonataPins>,
        seed: u64,
        record: bool,
    ) -> (Tensor<3>, SonataOutput) {
        let [f, k, _] = points.dims();
        let host = |t: Tensor<3>| -> Vec<[f32; 3]> {
            t.into_data()
                .convert::<f32>()
                .try_to_vec::<f32>()
                .expect("float data")
                .chunks_exact(3)
                .map(|c| [c[0], c[1], c[2]])
                .collect()
        };
        let (p, c, n) = (host(points), host(colors), host(normals));
        let frames: Vec<FrameCloud> = (0..f)
            .map(|i| FrameCloud {
                coord: p[i * k..(i + 1) * k].to_vec(),
                color: c[i * k..(i + 1) * k].to_vec(),
                normal: n[i * k..(i + 1) * k].to_vec(),
            })
            .collect();
        let (pick, shuffle) = match pins {
            Some(pins) => (
                VoxelPick::Given(&pins.picks),
                OrderShuffle::Given(&pins.order_perms),
            ),
            None => (
                VoxelPick::Seeded(seed ^ 0x50_4E_41_54_41),
                OrderShuffle::Seeded(seed ^ 0x0_5E_41_A1),
            ),
        };
        let out = self
            .model
            .forward(&frames, pick, shuffle, record)
            .unwrap_or_else(|e| panic!("{e}"));
        let c_out = out.voxel_features.dims()[1];
        let features = out
            .point_features(self.point_lookup)
            .reshape([f, k, c_out])
            .swap_dims(1, 2);
        (features, out)
    }
}

/// Pinned random choices of Sonata for one forward (a fixture's): the GridSample pick of every
/// voxel (frame-local point index, frames concatenated, voxels in ascending hash order) and the
/// order permutation of every stage.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SonataPins {
    pub picks: Vec<usize>,
    pub order_perms: Vec<Vec<usize>>,
}

/// The intermediates of one forward (kept when [`OptPoseInput::record`] is set), named after
/// the reference's variables. N = B·S frames, K points, M keypoints, D = feature width.
#[derive(Debug, Clone)]
pub struct ForwardTrace {
    /// Every aggregator output `[B, S, tokens, 2E]`.
    pub tokens: Vec<Tensor<4>>,
    /// Predicted-depth camera points, every pixel `[B, S, H, W, 3]`.
    pub cam_pts_dense: Tensor<5>,
    /// Normals of those points `[B, S, H, W, 3]`.
    pub normals_dense: Tensor<5>,
    /// The object-branch points (centred, clamped) `[N, K, 3]`.
    pub branch_points: Tensor<3>,
    /// Projected visual features at the points `[N, D/2, K]`.
    pub rgb_local: Tensor<3>,
    /// The geometric encoder's point features `[N, C_geo, K]`.
    pub geometric: Tensor<3>,
    /// Sonata's whole output (Sonata models).
    pub sonata: Option<SonataOutput>,
    /// Projected geometric features `[N, D/2, K]`.
    pub pts_local: Tensor<3>,
    /// The keypoint detector's refined queries, point features, positions, features.
    pub keypoints: crate::object::Keypoints,
    /// Every fusion block's output `[N, M, D]`.
    pub fusion_blocks: Vec<Tensor<3>>,
    /// After cross-frame attention `[N, M, D]` (the features NOCS, pose and reconstruction read).
    pub feature_xframe: Tensor<3>,
    /// The object embedding of every frame before pooling `[N, D]`.
    pub z_obj_per_frame: Tensor<2>,
    /// The embedding NOCS is conditioned on `[N, D]`.
    pub z_obj: Tensor<2>,
    /// NOCS logits `[N, 3·bins, M]`.
    pub nocs_logits: Tensor<3>,
    /// Reconstructor inputs `[N, 3, M]`, `[N, D, M]` and its model before the centre `[N, 3, M·P]`.
    pub recon_inputs: (Tensor<3>, Tensor<3>),
    pub recon_before_center: Tensor<3>,
    /// Absolute-scale head: sensor points `[B, S, K, 3]`, centred `[N, K, 3]`, visual features
    /// `[N, K, D/2]`, `z_obj` `[N, D]`, translation offset and size `[N, 3]`.
    pub abs_head: Option<AbsHeadTrace>,
    /// Relative-scale head inputs: `z_obj`, global and ROI visual descriptors, metadata.
    pub rel_head: Option<(Tensor<3>, Tensor<3>, Tensor<3>, Tensor<3>)>,
}

/// The absolute-scale head's inputs and raw outputs.
#[derive(Debug, Clone)]
pub struct AbsHeadTrace {
    pub sensor_points: Tensor<4>,
    pub centred: Tensor<3>,
    pub rgb: Tensor<3>,
    pub z_obj: Tensor<2>,
    pub head_t: Tensor<2>,
    pub head_s: Tensor<2>,
}

/// What the model reads. Only `images` is required.
#[derive(Debug, Clone)]
pub struct OptPoseInput {
    /// Images `[B, S, 3, H, W]` in [0, 1] (H, W multiples of the patch size).
    pub images: Tensor<5>,
    /// Object masks `[B, S, H, W]` (> 0.5 = object): background goes to the mask token and the
    /// pixels are sampled from the object.
    pub masks: Option<Tensor<4>>,
    /// Sampled pixel indices `[B, S, K]`; drawn from the masks (or the whole image) when absent.
    pub choose: Option<Tensor<3, Int>>,
    /// Pixels per frame K when `choose` is absent.
    pub num_points: usize,
    /// Sensor depth `[B, S, H, W]` (metres): enables the absolute-scale head.
    pub sensor_depth: Option<Tensor<4>>,
    /// Known intrinsics `[B, S, 3, 3]`: replace the predicted field of view for every geometric
    /// projection (the reference's `use_gt_intrinsics`).
    pub intrinsics: Option<Tensor<4>>,
    /// Dense ground-truth NOCS `[B, S, H, W, 3]`: the keypoint NOCS target is formed from it.
    pub nocs_map: Option<Tensor<5>>,
    /// Crop boxes `[B, S, 4]` (`cx, cy, log w, log h`, normalised) for the relative-scale head.
    pub crop_boxes: Option<Tensor<3>>,
    /// Sonata's random choices, pinned (drawn from the forward's seed when absent).
    pub sonata_pins: Option<SonataPins>,
    /// Keep the intermediates of the forward in [`OptPoseOutput::trace`].
    pub record: bool,
}

impl OptPoseInput {
    /// Images only, K = 1024 pixels per frame.
    pub fn new(images: Tensor<5>) -> Self {
        Self {
            images,
            masks: None,
            choose: None,
            num_points: 1024,
            sensor_depth: None,
            intrinsics: None,
            nocs_map: None,
            crop_boxes: None,
            sonata_pins: None,
            record: false,
        }
    }
}

/// Training (random keypoint pose augmentation from `seed`, as the reference's
/// `generate_augmentation`) or evaluation.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ForwardMode {
    /// Augmentation on; `seed` also draws the pixels when none are given.
    Train { seed: u64 },
    /// Deterministic inference; `seed` draws the pixels when none are given.
    Eval { seed: u64 },
}

impl ForwardMode {
    fn seed(self) -> u64 {
        match self {
            ForwardMode::Train { seed } | ForwardMode::Eval { seed } => seed,
        }
    }
}

/// What VGGT predicts ([`OptPose::forward_geometry`]; the same fields of [`OptPoseOutput`]).
#[derive(Debug, Clone)]
pub struct GeometryOutput {
    /// Camera encodings of every iteration `[B, S, 9]`.
    pub pose_enc: Vec<Tensor<3>>,
    /// The encoding used for projections `[B, S, 9]` (known FoV substituted when given).
    pub pose_enc_projection: Tensor<3>,
    /// Camera-from-frame-0 extrinsics `[B, S, 3, 4]`.
    pub extrinsics: Tensor<4>,
    /// Intrinsics `[B, S, 3, 3]`.
    pub intrinsics: Tensor<4>,
    /// Depth `[B, S, H, W, 1]`.
    pub depth: Tensor<5>,
    /// Depth confidence `[B, S, H, W]`.
    pub depth_conf: Tensor<4>,
    /// Point map in frame 0's camera frame `[B, S, H, W, 3]`.
    pub world_points: Tensor<5>,
    /// Point-map confidence `[B, S, H, W]`.
    pub world_points_conf: Tensor<4>,
}

/// Everything [`OptPose::forward`] predicts (normalised units are VGGT's: frame 0's camera,
/// scaled by the mean point distance).
#[derive(Debug, Clone)]
pub struct OptPoseOutput {
    /// The forward's intermediates, when [`OptPoseInput::record`] was set.
    pub trace: Option<ForwardTrace>,
    /// Camera encodings of every iteration `[B, S, 9]`.
    pub pose_enc: Vec<Tensor<3>>,
    /// The encoding used for projections `[B, S, 9]` (known FoV substituted when given).
    pub pose_enc_projection: Tensor<3>,
    /// Camera-from-frame-0 extrinsics `[B, S, 3, 4]`.
    pub extrinsics: Tensor<4>,
    /// Intrinsics `[B, S, 3, 3]`.
    pub intrinsics: Tensor<4>,
    /// Depth `[B, S, H, W, 1]` and confidence `[B, S, H, W]`.
    pub depth: Tensor<5>,
    /// Depth confidence.
    pub depth_conf: Tensor<4>,
    /// Point map in frame 0's camera frame `[B, S, H, W, 3]`.
    pub world_points: Tensor<5>,
    /// Point-map confidence `[B, S, H, W]`.
    pub world_points_conf: Tensor<4>,
    /// Sampled pixels `[B, S, K]`.
    pub choose: Tensor<3, Int>,
    /// Point-map points at the pixels `[B, S, K, 3]` (`pts_3d_pm`).
    pub points_pm: Tensor<4>,
    /// The centre of the object-branch points `[B, S, 1, 3]`: the point-map mean over all views
    /// and pixels (`center_pm`), or each view's sensor-point mean.
    pub center_pm: Tensor<4>,
    /// The object-branch points at the pixels `[B, S, K, 3]` (`points_pm`, or the sensor points).
    pub branch_points: Tensor<4>,
    /// Depth points at the pixels, each view's camera frame `[B, S, K, 3]` (`pts_3d_cam`).
    pub points_cam: Tensor<4>,
    /// Colours `[B, S, K, 3]`.
    pub colors: Tensor<4>,
    /// Normals `[B, S, K, 3]`.
    pub normals: Tensor<4>,
    /// Dense visual features `[B, S, C, H, W]`.
    pub visual_feats: Tensor<5>,
    /// Heat maps `[B, S, M, K]`.
    pub heat_map: Tensor<4>,
    /// Keypoints in frame 0's camera frame `[B, S, M, 3]` (`pred_kpt_3d`).
    pub keypoints: Tensor<4>,
    /// Keypoints relative to `center_pm` `[B, S, M, 3]`.
    pub keypoints_centred: Tensor<4>,
    /// Keypoint features `[B, S, M, D]`.
    pub keypoint_features: Tensor<4>,
    /// Keypoint NOCS `[B, S, M, 3]`.
    pub nocs: Tensor<4>,
    /// Keypoint NOCS target from the dense map, when given `[B, S, M, 3]`.
    pub kpt_nocs_gt: Option<Tensor<4>>,
    /// Object embeddings `[B, S, D]` (pooled over the views when configured).
    pub z_obj: Tensor<3>,
    /// The pose head's pose (canonical → frame 0 with multi-view aggregation), normalised units.
    pub pose: ObjectPose,
    /// Reconstruction `[B, S, 3, M·P]` (frame 0's camera frame) and offsets `[B, S, M·P, 3]`.
    pub recon_model: Tensor<4>,
    /// Reconstruction offsets.
    pub recon_delta: Tensor<4>,
    /// Metric translation and size from sensor depth `[B, S, 3]` (RGB-D).
    pub abs_translation: Option<Tensor<3>>,
    /// Metric size from sensor depth.
    pub abs_size: Option<Tensor<3>>,
    /// Which frames have a finite sensor point (`abs_valid_mask`) `[B, S]`; at evaluation the
    /// absolute translation and size of the others are NaN.
    pub abs_valid: Option<Tensor<2, Bool>>,
    /// Metric scale derived from absolute vs normalised predictions `[B, S]` (RGB-D); at
    /// evaluation the mean over a sample's valid frames (1 where none is).
    pub derived_scale: Option<Tensor<2>>,
    /// Relative-scale head: `log ŝ` per frame `[B, S]` and its confidence (RGB).
    pub log_scale_rgb: Option<Tensor<2>>,
    /// Confidence of `log_scale_rgb`.
    pub scale_confidence: Option<Tensor<2>>,
}

/// The reference's `generate_augmentation` for `n` samples: rotation `Rz·Ry·Rx` with angles in
/// ±20°, translation in ±2 cm, scale in [0.8, 1.2]. Returns row-major rotations `[n·9]`,
/// translations `[n·3]`, scales `[n]`.
pub fn generate_augmentation(n: usize, rng: &mut impl Rng) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let (mut rot, mut trans, mut scale) = (Vec::new(), Vec::new(), Vec::new());
    for _ in 0..n {
        for _ in 0..3 {
            trans.push(rng.random::<f32>() * 0.04 - 0.02);
        }
        let a: Vec<f64> = (0..3)
            .map(|_| ((rng.random::<f32>() * 40.0 - 20.0) as f64).to_radians())
            .collect();
        let rx = Matrix3::new(
            1.0,
            0.0,
            0.0,
            0.0,
            a[0].cos(),
            -a[0].sin(),
            0.0,
            a[0].sin(),
            a[0].cos(),
        );
        let ry = Matrix3::new(
            a[1].cos(),
            0.0,
            a[1].sin(),
            0.0,
            1.0,
            0.0,
            -a[1].sin(),
            0.0,
            a[1].cos(),
        );
        let rz = Matrix3::new(
            a[2].cos(),
            -a[2].sin(),
            0.0,
            a[2].sin(),
            a[2].cos(),
            0.0,
            0.0,
            0.0,
            1.0,
        );
        let r = rz * ry * rx;
        for i in 0..3 {
            for j in 0..3 {
                rot.push(r[(i, j)] as f32);
            }
        }
        scale.push(rng.random::<f32>() * 0.4 + 0.8);
    }
    (rot, trans, scale)
}

/// A keypoint pose augmentation of `[B, S]` frames as tensors: rotation `[B, S, 3, 3]`,
/// translation `[B, S, 1, 3]`, scale `[B, S, 1]`.
struct Augmentation {
    rotation: Tensor<4>,
    translation: Tensor<4>,
    scale: Tensor<3>,
}

impl Augmentation {
    /// Shared over the views (multi-view aggregation) or per frame.
    fn draw(b: usize, s: usize, shared: bool, rng: &mut impl Rng, device: &Device) -> Self {
        let n = if shared { b } else { b * s };
        let (r, t, k) = generate_augmentation(n, rng);
        let rotation = Tensor::<3>::from_data(TensorData::new(r, [n, 3, 3]), device);
        let translation = Tensor::<2>::from_data(TensorData::new(t, [n, 3]), device);
        let scale = Tensor::<1>::from_data(TensorData::new(k, [n]), device);
        let frames = if shared { 1 } else { s };
        Self {
            rotation: rotation.reshape([b, frames, 3, 3]).expand([b, s, 3, 3]),
            translation: translation.reshape([b, frames, 1, 3]).expand([b, s, 1, 3]),
            scale: scale.reshape([b, frames, 1]).expand([b, s, 1]),
        }
    }

    /// `(p − t) / s · R` for row vectors `[B, S, N, 3]`.
    fn apply(&self, p: Tensor<4>) -> Tensor<4> {
        let [b, s, n, _] = p.dims();
        let t = self.translation.clone().expand([b, s, n, 3]);
        let k = self
            .scale
            .clone()
            .unsqueeze_dim::<4>(3)
            .expand([b, s, n, 3]);
        ((p - t) / k).matmul(self.rotation.clone())
    }
}

impl OptPose {
    fn new(config: &OptPoseConfig, device: &Device) -> Self {
        let v = &config.vggt;
        let d = config.feature_dim;
        let visual_extractor = v
            .dpt_head(2, DptActivation::Exp)
            .with_features(config.visual_features)
            .with_feature_only(true)
            .with_pos_embed(false)
            .init(device);
        let kind = config.geometric_encoder;
        let geo_out = match kind {
            GeometricEncoderKind::Pointnet2 => *config
                .geometric
                .fp_mlps
                .first()
                .and_then(|l| l.last())
                .expect("geometric encoder widths"),
            GeometricEncoderKind::Sonata => config.sonata.out_channels(),
        };
        // The modules are initialised in field order (the device's RNG draws in sequence), so
        // the geometric encoder comes between the visual projector and `pts_projector`.
        Self {
            aggregator: v.aggregator().with_use_mask_token(true).init(device),
            camera_head: v.camera_head().init(device),
            depth_head: v.dpt_head(2, DptActivation::Exp).init(device),
            point_head: v.dpt_head(4, DptActivation::InvLog).init(device),
            nocs_head: NocsHead {
                visual_extractor,
                nocs_predictor: config.nocs.init(device),
            },
            visual_projector_0: Conv1dConfig::new(config.visual_features, d / 2, 1).init(device),
            geometric_encoder: (kind == GeometricEncoderKind::Pointnet2)
                .then(|| config.geometric.init(device)),
            sonata_backbone: (kind == GeometricEncoderKind::Sonata).then(|| SonataBackbone {
                model: config.sonata.init(device),
                point_lookup: config.sonata_point_lookup,
            }),
            pts_projector: Conv1dConfig::new(geo_out, d / 2, 1).init(device),
            keypoint_detector: KeypointDetectorConfig::new(config.num_keypoints, d)
                .with_num_heads(config.num_heads)
                .init(device),
            visual_geo_fusion: VisualGeoFusionConfig::new(config.fusion_k.clone(), d).init(device),
            obj_encoder: ObjectEmbeddingHeadConfig::new(d)
                .with_num_heads(config.num_heads)
                .init(device),
            cross_frame_attn: config.cross_frame_attention.then(|| {
                CrossFrameAttentionConfig::new(d)
                    .with_num_heads(config.num_heads)
                    .init(device)
            }),
            pose_head: config.pose.init(device),
            reconstructor: config.reconstructor.init(device),
            absolute_scale_head: config.absolute_scale.as_ref().map(|c| c.init(device)),
            rel_scale_head: config.relative_scale.as_ref().map(|c| c.init(device)),
            camera_iterations: v.camera_iterations,
            num_keypoints: config.num_keypoints,
            cross_frame_z_obj: config.cross_frame_z_obj,
            point_clamp: config.point_clamp,
            keypoint_augmentation: config.keypoint_augmentation,
            point_source: config.point_source,
        }
    }

    /// Number of keypoints M.
    pub fn num_keypoints(&self) -> usize {
        self.num_keypoints
    }

    /// Imports a reference OPT-Pose checkpoint (`.safetensors` or `.pt` with the reference key
    /// names). VGGT-only checkpoints load their part; the track head is ignored (reported), and
    /// so is the Sonata backbone when this model's geometric encoder is PointNet++.
    pub fn load_reference(
        &mut self,
        path: &Path,
        mode: LoadMode,
    ) -> Result<LoadReport, CheckpointError> {
        // Sonata's renames first: they are anchored at its prefix, and after them no Sonata key
        // matches the object branch's `Sequential` patterns.
        let mut renames = sonata_renames(OPT_POSE_PREFIX);
        renames.extend(object_renames());
        renames.extend(reference_renames());
        renames.push((
            r"^visual_projector\.0\.".into(),
            "visual_projector_0.".into(),
        ));
        let pairs: Vec<(&str, &str)> = renames
            .iter()
            .map(|(a, b)| (a.as_str(), b.as_str()))
            .collect();
        let mut ignored = vec![TRACK_HEAD_PREFIX];
        if self.sonata_backbone.is_none() {
            ignored.push(SONATA_PREFIX);
        }
        import_checkpoint(self, path, &pairs, &ignored, mode)
    }

    /// Our parameter paths → reference keys (`(regex, replacement)`, applied in order).
    fn renames_to_reference() -> Vec<(String, String)> {
        let mut renames = sonata_renames_to_reference(OPT_POSE_PREFIX);
        renames.extend(crate::object::object_renames_to_reference());
        for (reference, ours) in crate::vggt::REFERENCE_KEY_NAMES {
            renames.push((ours.replace('.', "\\."), reference.to_string()));
        }
        renames.push((
            r"^visual_projector_0\.".into(),
            "visual_projector.0.".into(),
        ));
        renames
    }

    /// Every tensor [`OptPose::save_reference`] writes, under its reference name and PyTorch
    /// shape, sorted.
    pub fn reference_state_dict_shapes(&self) -> Vec<(String, Vec<usize>)> {
        use burn::store::{BurnToPyTorchAdapter, ModuleAdapter, ModuleSnapshot};
        let renames: Vec<(regex::Regex, String)> = Self::renames_to_reference()
            .into_iter()
            .map(|(from, to)| (regex::Regex::new(&from).expect("a valid pattern"), to))
            .collect();
        let mut out: Vec<(String, Vec<usize>)> = self
            .collect(
                None,
                Some(Box::new(
                    BurnToPyTorchAdapter.chain(crate::checkpoint::VectorAsScalarAdapter),
                )),
                true,
            )
            .into_iter()
            .map(|t| {
                let name = renames.iter().fold(t.name.clone(), |k, (re, to)| {
                    re.replace_all(&k, to.as_str()).into_owned()
                });
                (name, t.shape.to_vec())
            })
            .collect();
        out.sort();
        out
    }

    /// Writes the weights as a `.safetensors` state dict under the reference key names and
    /// PyTorch layouts (linear weights `[out, in]`; `Sequential` indices restored), readable by
    /// [`OptPose::load_reference`] and by Python's `safetensors`. Written to a temporary file,
    /// then renamed. Parameters the reference stores 0-d (`obj_encoder.z_obj_mix_logit`) are
    /// written 0-d. `geometric_encoder.*` (our PointNet++) has no reference counterpart.
    pub fn save_reference(&self, path: &Path) -> Result<(), CheckpointError> {
        use burn::store::{BurnToPyTorchAdapter, ModuleAdapter, ModuleSnapshot, SafetensorsStore};
        let tmp = path.with_extension("safetensors.tmp");
        let mut store = SafetensorsStore::from_file(&tmp)
            .with_to_adapter(BurnToPyTorchAdapter.chain(crate::checkpoint::VectorAsScalarAdapter))
            .skip_enum_variants(true)
            .overwrite(true);
        for (from, to) in &Self::renames_to_reference() {
            store = store.with_key_remapping(from.as_str(), to.as_str());
        }
        self.save_into(&mut store)
            .map_err(|e| CheckpointError::Read {
                path: tmp.clone(),
                message: format!("cannot write: {e}"),
            })?;
        std::fs::rename(&tmp, path).map_err(|e| CheckpointError::Read {
            path: path.to_path_buf(),
            message: format!("cannot move {} into place: {e}", tmp.display()),
        })
    }

    /// Replaces the named top-level modules by those of `fresh` (a newly initialised model of
    /// the same config): re-initialised heads for fine-tuning. Unknown names are an error.
    pub fn reinit(mut self, names: &[&str], fresh: OptPose) -> Result<Self, String> {
        for name in names {
            match *name {
                "nocs_head" => self.nocs_head = fresh.nocs_head.clone(),
                "pose_head" => self.pose_head = fresh.pose_head.clone(),
                "reconstructor" => self.reconstructor = fresh.reconstructor.clone(),
                "keypoint_detector" => self.keypoint_detector = fresh.keypoint_detector.clone(),
                "visual_geo_fusion" => self.visual_geo_fusion = fresh.visual_geo_fusion.clone(),
                "obj_encoder" => self.obj_encoder = fresh.obj_encoder.clone(),
                "cross_frame_attn" => self.cross_frame_attn = fresh.cross_frame_attn.clone(),
                "absolute_scale_head" => {
                    self.absolute_scale_head = fresh.absolute_scale_head.clone()
                }
                "rel_scale_head" => self.rel_scale_head = fresh.rel_scale_head.clone(),
                "geometric_encoder" => self.geometric_encoder = fresh.geometric_encoder.clone(),
                "sonata_backbone" => self.sonata_backbone = fresh.sonata_backbone.clone(),
                "camera_head" => self.camera_head = fresh.camera_head.clone(),
                other => {
                    return Err(format!(
                        "cannot re-initialise '{other}': not a head of OPT-Pose"
                    ));
                }
            }
        }
        Ok(self)
    }

    /// VGGT alone — aggregator, camera head, depth and point-map heads — on `input`'s images
    /// (with its masks' OPT mask token and its known intrinsics' field of view, when given):
    /// what the geometry pretraining stage trains. The object branch does not run.
    pub fn forward_geometry(&self, input: &OptPoseInput) -> GeometryOutput {
        self.geometry(input).1
    }

    /// The aggregator's tokens of every layer and the geometry heads' outputs.
    fn geometry(&self, input: &OptPoseInput) -> (Vec<Tensor<4>>, GeometryOutput) {
        let [_, _, _, h, w] = input.images.dims();
        let image = ImageSize::new(h, w);
        let tokens = self
            .aggregator
            .forward_masked(input.images.clone(), input.masks.clone());
        let patch_start = self.aggregator.patch_start_idx();
        let last = tokens.last().cloned().expect("the aggregator has layers");
        let pose_enc = self.camera_head.forward(last, self.camera_iterations);
        let mut projection = pose_enc.last().cloned().expect("camera iterations");
        if let Some(k) = &input.intrinsics {
            projection = replace_fov(projection, k.clone(), image);
        }
        let (extrinsics, intrinsics) = cameras_from_pose_encoding(projection.clone(), image);
        let (depth, depth_conf) = self.depth_head.forward(&tokens, (h, w), patch_start);
        let (world_points, world_points_conf) =
            self.point_head.forward(&tokens, (h, w), patch_start);
        let out = GeometryOutput {
            pose_enc,
            pose_enc_projection: projection,
            extrinsics,
            intrinsics,
            depth,
            depth_conf,
            world_points,
            world_points_conf,
        };
        (tokens, out)
    }

    /// Runs the model.
    ///
    /// # Panics
    /// If the input shapes disagree (masks, indices, depth must match the images).
    pub fn forward(&self, input: OptPoseInput, mode: ForwardMode) -> OptPoseOutput {
        let [b, s, _, h, w] = input.images.dims();
        let device = input.images.device();
        let training = matches!(mode, ForwardMode::Train { .. });
        let record = input.record;
        let mut rng = ChaCha8Rng::seed_from_u64(mode.seed() ^ 0x5EED_0F0B_7EC7);

        // 1. VGGT.
        let (tokens, geometry) = self.geometry(&input);
        let patch_start = self.aggregator.patch_start_idx();
        let GeometryOutput {
            pose_enc,
            pose_enc_projection: projection,
            extrinsics,
            intrinsics,
            depth,
            depth_conf,
            world_points,
            world_points_conf,
        } = geometry;

        // 2. Pixels and their points.
        let choose = match &input.choose {
            Some(c) => c.clone(),
            None => match &input.masks {
                Some(m) => sample_indices(m.clone(), input.num_points, mode.seed()),
                None => sample_indices(
                    Tensor::ones([b, s, h, w], &device),
                    input.num_points,
                    mode.seed(),
                ),
            },
        };
        let k = choose.dims()[2];
        let cam_dense =
            depth_to_camera_points(depth.clone().reshape([b, s, h, w]), intrinsics.clone());
        let normals_dense = normals_from_camera_points(cam_dense.clone());
        let normals = gather_pixels(normals_dense.clone(), choose.clone());
        let dense = record.then(|| (cam_dense.clone(), normals_dense));
        let points_cam = gather_pixels(cam_dense, choose.clone());
        let colors = gather_pixels(
            input.images.clone().permute([0, 1, 3, 4, 2]),
            choose.clone(),
        );
        let points_pm = gather_pixels(world_points.clone(), choose.clone());
        let branch_points = match self.point_source {
            PointSource::PointMap => points_pm.clone(),
            PointSource::SensorDepth => {
                let sensor = input
                    .sensor_depth
                    .clone()
                    .expect("point_source = sensor_depth needs sensor depth in the input");
                let k_known = input
                    .intrinsics
                    .clone()
                    .expect("point_source = sensor_depth needs the intrinsics in the input");
                gather_pixels(depth_to_camera_points(sensor, k_known), choose.clone())
            }
        };
        let center_pm = match self.point_source {
            PointSource::PointMap => branch_points
                .clone()
                .mean_over(2)
                .mean_over(1)
                .expand([b, s, 1, 3]),
            PointSource::SensorDepth => branch_points.clone().mean_over(2),
        };
        let bs = b * s;
        let pts = (branch_points.clone() - center_pm.clone().expand([b, s, k, 3]))
            .detach()
            .clamp(-self.point_clamp, self.point_clamp);
        let pts_flat = pts.reshape([bs, k, 3]);
        let pts_flat_kept = record.then(|| pts_flat.clone());

        // 3. Visual and geometric features at the pixels.
        let visual_feats = self
            .nocs_head
            .visual_extractor
            .features(&tokens, (h, w), patch_start);
        let c_vis = visual_feats.dims()[2];
        let vis_flat = visual_feats.clone().reshape([bs, c_vis, h * w]);
        let idx = choose
            .clone()
            .clamp(0, (h * w - 1) as i64)
            .reshape([bs, 1, k])
            .expand([bs, c_vis, k]);
        let rgb_local = self.visual_projector_0.forward(vis_flat.gather(2, idx));
        let geo_in = Tensor::cat(
            vec![
                colors.clone().reshape([bs, k, 3]),
                normals.clone().reshape([bs, k, 3]),
            ],
            2,
        )
        .swap_dims(1, 2);
        let (geometric, sonata_out) = match (&self.geometric_encoder, &self.sonata_backbone) {
            (Some(pointnet), _) => (pointnet.encode(pts_flat.clone(), geo_in), None),
            (None, Some(sonata)) => {
                let (f, out) = sonata.encode(
                    pts_flat.clone(),
                    colors.clone().reshape([bs, k, 3]),
                    normals.clone().reshape([bs, k, 3]),
                    input.sonata_pins.as_ref(),
                    mode.seed(),
                    record,
                );
                (f, record.then_some(out))
            }
            (None, None) => unreachable!("OptPose is built with one geometric encoder"),
        };
        let pts_local = self.pts_projector.forward(geometric.clone());
        let pts_local_kept = record.then(|| pts_local.clone());

        // 4. Keypoints → NOCS → pose.
        let kp = self
            .keypoint_detector
            .forward(rgb_local.clone(), pts_local, pts_flat.clone());
        let m = self.num_keypoints;
        let fusion_blocks = self.visual_geo_fusion.forward_blocks(
            kp.features.clone(),
            kp.positions.clone().detach(),
            kp.fused.clone(),
            pts_flat.clone(),
        );
        let mut kfeat = fusion_blocks.last().cloned().expect("the fusion's output");
        if let Some(attn) = &self.cross_frame_attn {
            kfeat = attn.forward(kfeat, b, s, false);
        }
        let z_per_frame = self.obj_encoder.forward(kfeat.clone());
        let mut z = z_per_frame.clone();
        if self.cross_frame_z_obj {
            z = pool_over_views(z, b, s, false);
        }
        let nocs_logits = record.then(|| {
            self.nocs_head
                .nocs_predictor
                .logits(kfeat.clone(), Some(z.clone()))
        });
        let feature_xframe = kfeat.clone();
        let nocs = self
            .nocs_head
            .nocs_predictor
            .forward(kfeat.clone(), Some(z.clone()))
            .reshape([b, s, m, 3]);
        let dz = z.dims()[1];
        let z3 = z.clone().reshape([b, s, dz]);
        let kpt = kp.positions.clone().reshape([b, s, m, 3]);
        let kfeat4 = kfeat.reshape([b, s, m, self.feature_width()]);
        let heat_map = kp.heatmap.clone().reshape([b, s, m, k]);

        let aug = (training && self.keypoint_augmentation)
            .then(|| Augmentation::draw(b, s, self.pose_head.multi_view(), &mut rng, &device));
        let (kpt_in, center_in) = match &aug {
            Some(a) => (a.apply(kpt.clone()), a.apply(center_pm.clone())),
            None => (kpt.clone(), center_pm.clone()),
        };
        let mut pose = self.pose_head.forward(
            nocs.clone(),
            kpt_in.clone(),
            kfeat4.clone(),
            Some(center_in),
            Some(z3.clone()),
        );
        if let Some(a) = &aug {
            pose = undo_augmentation(pose, a);
        }

        let mut recon_trace = None;
        let p_total = {
            let recon_in = (
                kpt_in.reshape([bs, m, 3]).swap_dims(1, 2),
                kfeat4
                    .clone()
                    .reshape([bs, m, self.feature_width()])
                    .swap_dims(1, 2),
            );
            let (recon, delta) = self
                .reconstructor
                .forward(recon_in.0.clone(), recon_in.1.clone());
            if record {
                recon_trace = Some((recon_in, recon.clone()));
            }
            let n = recon.dims()[2];
            let mut pts_r = recon.swap_dims(1, 2); // [BS, n, 3]
            if let Some(a) = &aug {
                let r_t = a.rotation.clone().reshape([bs, 3, 3]).swap_dims(1, 2);
                let sc = a.scale.clone().reshape([bs, 1, 1]).expand([bs, n, 3]);
                let tr = a.translation.clone().reshape([bs, 1, 3]).expand([bs, n, 3]);
                pts_r = pts_r.matmul(r_t) * sc + tr;
            }
            let pts_r = pts_r + center_pm.clone().reshape([bs, 1, 3]).expand([bs, n, 3]);
            (
                pts_r.swap_dims(1, 2).reshape([b, s, 3, n]),
                delta.reshape([b, s, n, 3]),
            )
        };
        let (recon_model, recon_delta) = p_total;

        let kpt_nocs_gt = input.nocs_map.as_ref().map(|map| {
            let dense = gather_pixels(map.clone(), choose.clone()).reshape([bs, k, 3]);
            heat_map
                .clone()
                .detach()
                .reshape([bs, m, k])
                .matmul(dense)
                .reshape([b, s, m, 3])
        });

        // 5. Scale.
        let (mut abs_translation, mut abs_size, mut derived_scale) = (None, None, None);
        let mut abs_valid = None;
        let mut abs_trace = None;
        if let (Some(head), Some(sensor)) = (&self.absolute_scale_head, &input.sensor_depth) {
            let sensor_pts = gather_pixels(
                depth_to_camera_points(sensor.clone(), intrinsics.clone()),
                choose.clone(),
            );
            // A frame is valid when one of its sampled sensor points is finite (the reference's
            // `abs_valid_mask`). The points of an invalid frame are zeroed so that its
            // (discarded) computation stays finite.
            let valid = sensor_pts
                .clone()
                .is_finite()
                .int()
                .sum_dim(3)
                .equal_elem(3)
                .any_dim(2)
                .reshape([b, s]);
            let invalid = valid.clone().bool_not();
            let raw_sensor_pts = record.then(|| sensor_pts.clone());
            let sensor_pts = sensor_pts.mask_fill(
                invalid.clone().reshape([b, s, 1, 1]).expand([b, s, k, 3]),
                0.0,
            );
            let centre = sensor_pts.clone().mean_over(2); // [B, S, 1, 3]
            let centred =
                (sensor_pts.clone() - centre.clone().expand([b, s, k, 3])).reshape([bs, k, 3]);
            let rgb = rgb_local.clone().detach().swap_dims(1, 2);
            let z_det = z.clone().detach();
            let (t_off, size) = match training {
                true => {
                    let a = Augmentation::draw(bs, 1, true, &mut rng, &device);
                    let p_aug = a
                        .apply(centred.clone().reshape([bs, 1, k, 3]))
                        .reshape([bs, k, 3]);
                    let (t, sz) = head.forward(p_aug, rgb.clone(), z_det.clone());
                    let sc = a.scale.clone().reshape([bs, 1]);
                    let t = (t.reshape([bs, 1, 3])
                        * sc.clone().reshape([bs, 1, 1]).expand([bs, 1, 3]))
                    .matmul(a.rotation.clone().reshape([bs, 3, 3]).swap_dims(1, 2))
                    .reshape([bs, 3])
                        + a.translation.clone().reshape([bs, 3]);
                    (t, sz * sc.expand([bs, 3]))
                }
                false => head.forward(centred.clone(), rgb.clone(), z_det.clone()),
            };
            if record {
                // An invalid frame's values are NaN, as the reference computes them from its
                // non-finite points (here they were zeroed for the computation).
                let nan = |x: Tensor<2>| {
                    x.mask_fill(invalid.clone().reshape([bs, 1]).expand([bs, 3]), f32::NAN)
                };
                abs_trace = Some(AbsHeadTrace {
                    sensor_points: raw_sensor_pts.expect("recorded"),
                    centred: centred.mask_fill(
                        invalid.clone().reshape([bs, 1, 1]).expand([bs, k, 3]),
                        f32::NAN,
                    ),
                    rgb,
                    z_obj: z_det,
                    head_t: nan(t_off.clone()),
                    head_s: nan(size.clone()),
                });
            }
            let t = t_off + centre.reshape([bs, 3]);
            let (mut t, mut size) = (t.reshape([b, s, 3]), size.reshape([b, s, 3]));
            if !training {
                let nan = invalid.clone().reshape([b, s, 1]).expand([b, s, 3]);
                t = t.mask_fill(nan.clone(), f32::NAN);
                size = size.mask_fill(nan, f32::NAN);
            }
            let mv = self.pose_head.multi_view() && s > 1;
            let pick = |x: Tensor<3>| if mv { x.narrow(1, 0, 1) } else { x };
            let derived = scale_from_absolute(
                pick(t.clone()),
                pick(size.clone()),
                pick(pose.translation.clone()),
                pick(pose.size.clone()),
            );
            let mut derived = if mv { derived.expand([b, s]) } else { derived };
            if !training {
                // Evaluation: the mean over the sample's valid frames with a finite scale,
                // broadcast to its frames; 1 where there is none.
                let usable = valid.clone().bool_and(derived.clone().is_finite());
                let weight = usable.clone().float();
                let sum = derived.mask_fill(usable.bool_not(), 0.0).sum_over(1);
                let count = weight.sum_over(1);
                let mean =
                    (sum / count.clone().clamp_min(1.0)).mask_fill(count.equal_elem(0.0), 1.0);
                derived = mean.expand([b, s]);
            }
            derived_scale = Some(derived);
            abs_translation = Some(t);
            abs_size = Some(size);
            abs_valid = Some(valid);
        }
        let (mut log_scale_rgb, mut scale_confidence) = (None, None);
        let mut rel_trace = None;
        if let Some(head) = &self.rel_scale_head {
            let vis = visual_feats.clone().detach();
            let global = vis.clone().mean_over(4).mean_over(3).reshape([b, s, c_vis]);
            let roi = match &input.masks {
                Some(masks) => masked_average_pool(vis, masks.clone()),
                None => global.clone(),
            };
            let meta = rel_scale_metadata(
                input.crop_boxes.clone(),
                input.masks.clone(),
                projection.clone(),
                b,
                s,
            );
            if record {
                rel_trace = Some((
                    z3.clone().detach(),
                    global.clone(),
                    roi.clone(),
                    meta.clone(),
                ));
            }
            let (log_s, conf) = head.forward(z3.clone().detach(), global, roi, meta);
            log_scale_rgb = Some(log_s);
            scale_confidence = Some(conf);
        }

        let trace = match (dense, recon_trace, nocs_logits, pts_local_kept) {
            (
                Some((cam_pts_dense, normals_dense)),
                Some((recon_inputs, recon_before_center)),
                Some(nocs_logits),
                Some(pts_local),
            ) => Some(ForwardTrace {
                tokens: tokens.clone(),
                cam_pts_dense,
                normals_dense,
                branch_points: pts_flat_kept.clone().expect("recorded"),
                rgb_local: rgb_local.clone(),
                geometric,
                sonata: sonata_out,
                pts_local,
                keypoints: kp.clone(),
                fusion_blocks,
                feature_xframe,
                z_obj_per_frame: z_per_frame,
                z_obj: z.clone(),
                nocs_logits,
                recon_inputs,
                recon_before_center,
                abs_head: abs_trace,
                rel_head: rel_trace,
            }),
            _ => None,
        };
        OptPoseOutput {
            trace,
            keypoints: kpt.clone() + center_pm.clone().expand([b, s, m, 3]),
            keypoints_centred: kpt,
            pose_enc,
            pose_enc_projection: projection,
            extrinsics,
            intrinsics,
            depth,
            depth_conf,
            world_points,
            world_points_conf,
            choose,
            points_pm,
            center_pm,
            branch_points,
            points_cam,
            colors,
            normals,
            visual_feats,
            heat_map,
            keypoint_features: kfeat4,
            nocs,
            kpt_nocs_gt,
            z_obj: z3,
            pose,
            recon_model,
            recon_delta,
            abs_translation,
            abs_size,
            abs_valid,
            derived_scale,
            log_scale_rgb,
            scale_confidence,
        }
    }

    fn feature_width(&self) -> usize {
        self.obj_encoder.obj_init_token.dims()[2]
    }

    /// Freezes the named top-level modules (`aggregator`, `camera_head`, `depth_head`,
    /// `point_head`, `nocs_head`, `keypoint_detector`, …): their parameters get no gradient and
    /// so no optimizer update. Unknown names are an error listing the valid ones.
    pub fn freeze(mut self, names: &[&str]) -> Result<Self, String> {
        for name in names {
            self = match *name {
                "aggregator" => Self {
                    aggregator: self.aggregator.no_grad(),
                    ..self
                },
                "camera_head" => Self {
                    camera_head: self.camera_head.no_grad(),
                    ..self
                },
                "depth_head" => Self {
                    depth_head: self.depth_head.no_grad(),
                    ..self
                },
                "point_head" => Self {
                    point_head: self.point_head.no_grad(),
                    ..self
                },
                "nocs_head" => Self {
                    nocs_head: self.nocs_head.no_grad(),
                    ..self
                },
                "visual_extractor" => {
                    let mut nocs_head = self.nocs_head;
                    nocs_head.visual_extractor = nocs_head.visual_extractor.no_grad();
                    Self { nocs_head, ..self }
                }
                "visual_projector" => Self {
                    visual_projector_0: self.visual_projector_0.no_grad(),
                    ..self
                },
                "geometric_encoder" => Self {
                    geometric_encoder: self.geometric_encoder.map(|m| m.no_grad()),
                    ..self
                },
                "sonata_backbone" => Self {
                    sonata_backbone: self.sonata_backbone.map(|m| m.no_grad()),
                    ..self
                },
                "pts_projector" => Self {
                    pts_projector: self.pts_projector.no_grad(),
                    ..self
                },
                "keypoint_detector" => Self {
                    keypoint_detector: self.keypoint_detector.no_grad(),
                    ..self
                },
                "visual_geo_fusion" => Self {
                    visual_geo_fusion: self.visual_geo_fusion.no_grad(),
                    ..self
                },
                "obj_encoder" => Self {
                    obj_encoder: self.obj_encoder.no_grad(),
                    ..self
                },
                "cross_frame_attn" => Self {
                    cross_frame_attn: self.cross_frame_attn.map(|m| m.no_grad()),
                    ..self
                },
                "pose_head" => Self {
                    pose_head: self.pose_head.no_grad(),
                    ..self
                },
                "reconstructor" => Self {
                    reconstructor: self.reconstructor.no_grad(),
                    ..self
                },
                "absolute_scale_head" => Self {
                    absolute_scale_head: self.absolute_scale_head.map(|m| m.no_grad()),
                    ..self
                },
                "rel_scale_head" => Self {
                    rel_scale_head: self.rel_scale_head.map(|m| m.no_grad()),
                    ..self
                },
                other => {
                    return Err(format!(
                        "cannot freeze '{other}': not a module of OPT-Pose (one of {})",
                        FREEZABLE.join(", ")
                    ));
                }
            };
        }
        Ok(self)
    }
}

/// Modules [`OptPose::freeze`] accepts.
pub const FREEZABLE: &[&str] = &[
    "aggregator",
    "camera_head",
    "depth_head",
    "point_head",
    "nocs_head",
    "visual_extractor",
    "visual_projector",
    "geometric_encoder",
    "sonata_backbone",
    "pts_projector",
    "keypoint_detector",
    "visual_geo_fusion",
    "obj_encoder",
    "cross_frame_attn",
    "pose_head",
    "reconstructor",
    "absolute_scale_head",
    "rel_scale_head",
];

/// What the paper freezes by default: the backbone, its geometry heads and Sonata (the
/// reference's frozen list has `*sonata_backbone*`; a no-op for a PointNet++ model).
pub const DEFAULT_FROZEN: &[&str] = &["aggregator", "depth_head", "point_head", "sonata_backbone"];

/// Key prefix of the paper's Sonata point encoder in an OPT-Pose state dict.
pub const SONATA_PREFIX: &str = "sonata_backbone.";

/// Replaces the field of view of an encoding `[B, S, 9]` by that of known intrinsics.
fn replace_fov(enc: Tensor<3>, intrinsics: Tensor<4>, image: ImageSize) -> Tensor<3> {
    let [b, s, _] = enc.dims();
    let k = intrinsics.reshape([b, s, 9]);
    let fx = k.clone().narrow(2, 0, 1);
    let fy = k.narrow(2, 4, 1);
    let fov_h = ((fy * 2.0).recip() * image.height as f64).atan() * 2.0;
    let fov_w = ((fx * 2.0).recip() * image.width as f64).atan() * 2.0;
    Tensor::cat(vec![enc.narrow(2, 0, 7), fov_h, fov_w], 2)
}

/// Maps an augmented-frame pose back: `R ← δR·R`, `t ← δt + δs·δR·t`, size and scale × δs.
fn undo_augmentation(pose: ObjectPose, a: &Augmentation) -> ObjectPose {
    let [b, s, _, _] = pose.rotation.dims();
    let rotation = a.rotation.clone().matmul(pose.rotation);
    let t = a
        .rotation
        .clone()
        .matmul(pose.translation.unsqueeze_dim::<4>(3))
        .reshape([b, s, 3]);
    let translation =
        a.translation.clone().reshape([b, s, 3]) + t * a.scale.clone().expand([b, s, 3]);
    let size = pose.size * a.scale.clone().expand([b, s, 3]);
    let scale = pose.scale * a.scale.clone();
    let device = rotation.device();
    let top = Tensor::cat(
        vec![
            rotation.clone() * scale.clone().unsqueeze_dim::<4>(3).expand([b, s, 3, 3]),
            translation.clone().unsqueeze_dim::<4>(3),
        ],
        3,
    );
    let bottom = Tensor::<4>::from_data(
        TensorData::new(vec![0f32, 0., 0., 1.], [1, 1, 1, 4]),
        &device,
    )
    .expand([b, s, 1, 4]);
    ObjectPose {
        transform: Tensor::cat(vec![top, bottom], 2),
        rotation,
        translation,
        size,
        scale,
        r6: pose.r6,
    }
}

/// Mean of features `[B, S, C, H, W]` inside masks `[B, S, H', W']` (bilinearly resized to the
/// feature size when they differ); the plain mean where a mask is empty.
fn masked_average_pool(features: Tensor<5>, masks: Tensor<4>) -> Tensor<3> {
    let [b, s, c, h, w] = features.dims();
    let [_, _, mh, mw] = masks.dims();
    let mask = if (mh, mw) == (h, w) {
        masks
    } else {
        burn::tensor::module::interpolate(
            masks.reshape([b * s, 1, mh, mw]),
            burn::tensor::ops::InterpolateOptions::new(
                burn::tensor::ops::InterpolateMode::Bilinear,
            )
            .with_align_corners(false)
            .with_output_size([h, w]),
        )
        .reshape([b, s, h, w])
    }
    .clamp(0.0, 1.0)
    .unsqueeze_dim::<5>(2);
    let sum = (features.clone() * mask.clone().expand([b, s, c, h, w]))
        .sum_over(4)
        .sum_over(3)
        .reshape([b, s, c]);
    let count = mask.sum_over(4).sum_over(3).reshape([b, s, 1]);
    let pooled = sum / count.clone().clamp_min(1e-6).expand([b, s, c]);
    let global = features.mean_over(4).mean_over(3).reshape([b, s, c]);
    let has = count.greater_elem(1e-6).expand([b, s, c]);
    global.mask_where(has, pooled)
}

/// `[cx, cy, log w, log h, mask ratio, fov_h, fov_w]` per frame `[B, S, 7]` (zeros where
/// unknown), the reference's `_build_rel_scale_metadata`.
fn rel_scale_metadata(
    crop_boxes: Option<Tensor<3>>,
    masks: Option<Tensor<4>>,
    pose_enc: Tensor<3>,
    b: usize,
    s: usize,
) -> Tensor<3> {
    let device = pose_enc.device();
    let crop = crop_boxes.unwrap_or_else(|| Tensor::zeros([b, s, 4], &device));
    let ratio = match masks {
        Some(m) => m.mean_over(3).mean_over(2).reshape([b, s, 1]),
        None => Tensor::zeros([b, s, 1], &device),
    };
    Tensor::cat(vec![crop, ratio, pose_enc.narrow(2, 7, 2)], 2)
}

/// A tensor's values on the host, as `f64`.
fn host_f64<const D: usize>(t: Tensor<D>) -> Vec<f64> {
    t.into_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .expect("f32 tensor data")
        .into_iter()
        .map(f64::from)
        .collect()
}

/// The two-step relative pose frame 0 → s of every sample from the point map `pm` and the
/// camera-frame depth points `cam` (`[B, S, N, 3]`) of the same pixels, weighted by `conf`
/// (`[B, S, N]`), on the pixels `keep` marks (`[B·S·N]`, all when `None`); each tensor is read
/// to the host once.
fn two_step_per_frame(
    pm: Tensor<4>,
    cam: Tensor<4>,
    conf: Tensor<3>,
    keep: Option<&[bool]>,
    solve: impl Fn(
        ViewCorrespondences<'_>,
        ViewCorrespondences<'_>,
    ) -> Result<RelativePose, opt_geometry::GeometryError>,
) -> Vec<Vec<Result<RelativePose, opt_geometry::GeometryError>>> {
    let [b, s, n, _] = pm.dims();
    let (pm, cam, conf) = (host_f64(pm), host_f64(cam), host_f64(conf));
    let view = |i: usize, f: usize| {
        let base = (i * s + f) * n;
        let point = |v: &[f64], p: usize| Vector3::new(v[p * 3], v[p * 3 + 1], v[p * 3 + 2]);
        let pixels: Vec<usize> = (base..base + n)
            .filter(|&p| keep.is_none_or(|k| k[p]))
            .collect();
        (
            pixels.iter().map(|&p| point(&pm, p)).collect::<Vec<_>>(),
            pixels.iter().map(|&p| point(&cam, p)).collect::<Vec<_>>(),
            pixels.iter().map(|&p| conf[p]).collect::<Vec<_>>(),
        )
    };
    (0..b)
        .map(|i| {
            let (pm0, d0, w0) = view(i, 0);
            (1..s)
                .map(|f| {
                    let (pmq, dq, wq) = view(i, f);
                    solve(
                        ViewCorrespondences {
                            point_map: &pm0,
                            depth_points: &d0,
                            weights: Some(&w0),
                        },
                        ViewCorrespondences {
                            point_map: &pmq,
                            depth_points: &dq,
                            weights: Some(&wq),
                        },
                    )
                })
                .collect()
        })
        .collect()
}

impl OptPoseOutput {
    /// VGGT's part of the output (tensor handles, no copy).
    pub fn geometry(&self) -> GeometryOutput {
        GeometryOutput {
            pose_enc: self.pose_enc.clone(),
            pose_enc_projection: self.pose_enc_projection.clone(),
            extrinsics: self.extrinsics.clone(),
            intrinsics: self.intrinsics.clone(),
            depth: self.depth.clone(),
            depth_conf: self.depth_conf.clone(),
            world_points: self.world_points.clone(),
            world_points_conf: self.world_points_conf.clone(),
        }
    }

    /// The HouseCat6D evaluation script's final pose of every frame (`test_abs_housecat6d.py`):
    /// the pose head's rotation with the absolute-scale head's translation and size —
    /// `pred_RTs` = `[[R·‖size‖, t], [0 0 0 1]]` `[B, S, 4, 4]` and `pred_scales` =
    /// `size / ‖size‖` `[B, S, 3]`. `None` without the absolute-scale head's output.
    pub fn test_script_poses(&self) -> Option<(Tensor<4>, Tensor<3>)> {
        let (t, size) = (self.abs_translation.clone()?, self.abs_size.clone()?);
        let [b, s, _] = t.dims();
        let norm = size.clone().square().sum_over(2).sqrt(); // [B, S, 1]
        let rs =
            self.pose.rotation.clone() * norm.clone().reshape([b, s, 1, 1]).expand([b, s, 3, 3]);
        let top = Tensor::cat(vec![rs, t.reshape([b, s, 3, 1])], 3);
        let device = size.device();
        let bottom = Tensor::<1>::from_floats([0.0, 0.0, 0.0, 1.0], &device)
            .reshape([1, 1, 1, 4])
            .expand([b, s, 1, 4]);
        let rts = Tensor::cat(vec![top, bottom], 2);
        Some((rts, size / norm.expand([b, s, 3])))
    }

    /// The metric scale per sample: the derived scale (RGB-D) or `exp(log ŝ)` of frame 0 (RGB),
    /// `None` without either head's output.
    pub fn metric_scale(&self) -> Option<Vec<f64>> {
        let t = self
            .derived_scale
            .clone()
            .or_else(|| self.log_scale_rgb.clone().map(|l| l.exp()))?;
        let [b, s] = t.dims();
        let v = t.into_data().convert::<f32>().try_into_vec::<f32>().ok()?;
        Some((0..b).map(|i| v[i * s] as f64).collect())
    }

    /// The absolute SA(3) pose of the object in every frame's camera, `[B][S]`: the pose head's
    /// pose (frame 0) carried to frame s by the predicted camera, `T_s = E_s · T_0`. In metres
    /// when `scale` (per sample, e.g. [`Self::metric_scale`]) is given, otherwise in the
    /// normalised units.
    pub fn absolute_poses(&self, scale: Option<&[f64]>) -> Vec<Vec<Sa3>> {
        let [b, s, _, _] = self.pose.rotation.dims();
        let rot = host_f64(self.pose.rotation.clone());
        let tr = host_f64(self.pose.translation.clone());
        let sz = host_f64(self.pose.size.clone());
        let ext = host_f64(self.extrinsics.clone());
        let mv = self.pose_frame_zero();
        (0..b)
            .map(|i| {
                let k = scale.map(|v| v[i]).unwrap_or(1.0);
                (0..s)
                    .map(|f| {
                        let src = if mv { i * s } else { i * s + f };
                        let r0 = Matrix3::from_fn(|r, c| rot[src * 9 + r * 3 + c]);
                        let t0 = Vector3::from_fn(|r, _| tr[src * 3 + r]);
                        let size = Vector3::from_fn(|r, _| sz[src * 3 + r] * k);
                        let e = &ext[(i * s + f) * 12..(i * s + f + 1) * 12];
                        let er = Matrix3::from_fn(|r, c| e[r * 4 + c]);
                        let et = Vector3::new(e[3], e[7], e[11]);
                        let (rotation, translation) = if mv {
                            (er * r0, (er * t0 + et) * k)
                        } else {
                            (r0, t0 * k)
                        };
                        Sa3 {
                            rotation,
                            translation,
                            size,
                        }
                    })
                    .collect()
            })
            .collect()
    }

    /// Whether the pose is one canonical → frame-0 pose repeated over the views.
    fn pose_frame_zero(&self) -> bool {
        let [_, s, _, _] = self.pose.rotation.dims();
        if s < 2 {
            return false;
        }
        let r = self.pose.rotation.clone();
        let d = (r.clone().narrow(1, 0, 1) - r.narrow(1, 1, 1))
            .abs()
            .max()
            .into_scalar::<f32>();
        let t = self.pose.translation.clone();
        let dt = (t.clone().narrow(1, 0, 1) - t.narrow(1, 1, 1))
            .abs()
            .max()
            .into_scalar::<f32>();
        d == 0.0 && dt == 0.0
    }

    /// The relative SE(3) pose of the object from frame 0 to every other frame as the reference
    /// evaluates RGB-D pairs (`test_rel_pose_*.py`): over every object pixel with sensor depth,
    /// the point map → the back-projected **sensor** depth of frame 0 as Sim(3), then the
    /// calibrated point map of frame s → frame s's sensor depth points as SE(3), both with the
    /// reference's RANSAC ([`RelativeRansac`]) and the point-map confidence as weights. Metric
    /// (the sensor's metres). `sensor_depth` and `masks` `[B, S, H, W]`, `intrinsics`
    /// `[B, S, 3, 3]` of the crops. `[B][S − 1]`; an error names the degenerate frame.
    pub fn relative_poses_rgbd(
        &self,
        sensor_depth: Tensor<4>,
        intrinsics: Tensor<4>,
        masks: Tensor<4>,
        ransac: &RelativeRansac,
    ) -> Vec<Vec<Result<RelativePose, opt_geometry::GeometryError>>> {
        let [b, s, h, w, _] = self.world_points.dims();
        let n = h * w;
        let keep: Vec<bool> = host_f64(
            sensor_depth
                .clone()
                .greater_elem(0.0)
                .bool_and(masks.greater_elem(0.5))
                .float(),
        )
        .into_iter()
        .map(|v| v > 0.5)
        .collect();
        two_step_per_frame(
            self.world_points.clone().reshape([b, s, n, 3]),
            depth_to_camera_points(sensor_depth, intrinsics).reshape([b, s, n, 3]),
            self.world_points_conf.clone().reshape([b, s, n]),
            Some(&keep),
            |a, q| two_step_relative_pose_ransac(a, q, ransac),
        )
    }

    /// The relative SE(3) pose of the object from frame 0 to every other frame by the paper's
    /// two-step weighted Umeyama (point map → frame-0 depth as Sim(3), then the calibrated
    /// query points → the query's depth as SE(3)), weighted by the point-map confidence, on the
    /// sampled pixels. `[B][S − 1]`; an error names the degenerate frame.
    pub fn relative_poses(&self) -> Vec<Vec<Result<RelativePose, opt_geometry::GeometryError>>> {
        let conf = gather_pixels(
            self.world_points_conf.clone().unsqueeze_dim::<5>(4),
            self.choose.clone(),
        );
        let [b, s, k, _] = conf.dims();
        two_step_per_frame(
            self.points_pm.clone(),
            self.points_cam.clone(),
            conf.reshape([b, s, k]),
            None,
            two_step_relative_pose,
        )
    }
}
