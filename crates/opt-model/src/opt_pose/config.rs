//! The configuration of [`OptPose`]: every width and switch, the paper's, the tiny and the
//! small presets, and the checks that they fit together.

use burn::tensor::Device;
use serde::{Deserialize, Serialize};

use super::OptPose;
use crate::object::{
    AbsoluteScaleHeadConfig, NocsPredictorConfig, PointNet2MsgConfig, PoseHeadConfig,
    ReconstructorConfig, RelScaleHeadConfig,
};
use crate::sonata::{PointLookup, SonataConfig};
use crate::vggt::VggtConfig;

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
    /// Width of the visual extractor's fused features (`nocs_kwargs.features`).
    pub visual_features: usize,
    /// The aggregator layers the visual extractor reads (`nocs_kwargs.intermediate_layer_idx`);
    /// `None`: the depth head's (`vggt.dpt_layer_idx`).
    #[serde(default)]
    pub visual_layer_idx: Option<[usize; 4]>,
    /// The visual extractor's projection widths (`nocs_kwargs.out_channels`); `None`: the depth
    /// head's (`vggt.dpt_out_channels`).
    #[serde(default)]
    pub visual_out_channels: Option<[usize; 4]>,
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
            visual_layer_idx: None,
            visual_out_channels: None,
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
            visual_layer_idx: None,
            visual_out_channels: None,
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
        if let Some(layers) = self.visual_layer_idx {
            check(
                layers.iter().all(|&l| l < self.vggt.depth),
                format!(
                    "visual_layer_idx {layers:?} must be below the aggregator depth {}",
                    self.vggt.depth
                ),
            )?;
        }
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

impl OptPoseConfig {
    /// The feature-only DPT head that is the NOCS head's visual extractor: the depth head's
    /// layout with its own layers, widths and fused features, no position embedding.
    pub fn visual_extractor(&self) -> crate::vggt::DptHeadConfig {
        let v = &self.vggt;
        v.dpt_head(2, crate::vggt::DptActivation::Exp)
            .with_features(self.visual_features)
            .with_out_channels(self.visual_out_channels.unwrap_or(v.dpt_out_channels))
            .with_layer_idx(self.visual_layer_idx.unwrap_or(v.dpt_layer_idx))
            .with_feature_only(true)
            .with_pos_embed(false)
    }

    /// Output channels of the geometric encoder (before `pts_projector`).
    pub fn geometric_channels(&self) -> usize {
        match self.geometric_encoder {
            GeometricEncoderKind::Pointnet2 => *self
                .geometric
                .fp_mlps
                .first()
                .and_then(|l| l.last())
                .expect("geometric encoder widths"),
            GeometricEncoderKind::Sonata => self.sonata.out_channels(),
        }
    }
}
