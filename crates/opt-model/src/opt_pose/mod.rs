//! The full OPT-Pose model (reference: `opt/models/vggt.py :: OPT`), in the paper's order; each
//! stage lives in its own file and returns what it computed ([`io`]):
//!
//! 1. VGGT ([`Vggt::forward_masked`]): masked images → aggregator → camera (9-d encoding per
//!    iteration), depth and point map;
//! 2. [`points`]: K pixels per frame from the object mask; their point-map points, centred on
//!    the mean over all views (`center_pm`), colours and normals (from the predicted depth);
//! 3. [`features`]: visual features — the feature-only DPT `nocs_head.visual_extractor`
//!    gathered at the pixels, projected to D/2 — and geometric features — a point encoder on
//!    (xyz, colour, normal), projected to D/2;
//! 4. [`object`]: keypoint detector → visual–geometric fusion → cross-frame attention → `z_obj`
//!    (pooled over the views) → NOCS (FiLM on `z_obj`) → pose/size head (multi-view: one
//!    canonical → frame-0 pose), reconstructor;
//! 5. [`scale`]: the absolute head on sensor-depth points (RGB-D) and the relative log-scale
//!    head (RGB only).
//!
//! Parameter names follow the reference's top-level attributes (`aggregator.*`, `nocs_head.*`,
//! …; VGGT's modules live in [`OptPose::vggt`] and are renamed on import and export,
//! [`weights`]), so reference checkpoints load with [`OptPose::load_reference`]. The geometric
//! encoder is the paper's Sonata (`sonata_backbone.model.*`, [`crate::sonata`]) or AG-Pose's
//! PointNet++ (`geometric_encoder.*`, no reference counterpart), chosen by
//! [`OptPoseConfig::geometric_encoder`]. The host solvers that turn an output into poses are in
//! [`poses`].

mod augmentation;
mod config;
mod features;
mod io;
mod object;
mod points;
mod poses;
mod scale;
mod weights;

use burn::module::Module;
use burn::nn::conv::{Conv1d, Conv1dConfig};
use burn::tensor::Device;
use opt_kernels::profile::span;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::object::{
    AbsoluteScaleHead, CrossFrameAttention, CrossFrameAttentionConfig, KeypointDetector,
    KeypointDetectorConfig, NocsPredictor, ObjectEmbeddingHead, ObjectEmbeddingHeadConfig,
    PointNet2Msg, PoseHead, Reconstructor, RelScaleHead, VisualGeoFusion, VisualGeoFusionConfig,
};
use crate::vggt::{DptHead, Vggt, VggtOutput};

pub use augmentation::generate_augmentation;
pub use config::{
    GEOMETRIC_INPUT_CHANNELS, GeometricEncoderKind, OptPoseConfig, POINTNET_RADII, PointSource,
};
pub use features::SonataBackbone;
pub use io::{
    AbsoluteScale, BranchPoints, ForwardMode, ObjectPrediction, OptPoseInput, OptPoseOutput,
    PointFeatures, Reconstruction, RelativeScale,
};
pub use weights::{
    DEFAULT_FROZEN, FREEZABLE, NEST_VGGT_KEYS, SONATA_PREFIX, reference_module_path,
};

/// The reference's `NOCSHead`: the visual extractor and the NOCS predictor.
#[derive(Module, Debug)]
pub struct NocsHead {
    /// Feature-only DPT head.
    pub visual_extractor: DptHead,
    /// Keypoint NOCS.
    pub nocs_predictor: NocsPredictor,
}

/// OPT-Pose. The fields are in the reference's order, which is also the order in which the
/// trainer draws the initial parameters (`opt_kernels::host::place`).
#[derive(Module, Debug)]
pub struct OptPose {
    /// VGGT: aggregator (with the OPT mask token), camera, depth and point-map heads.
    pub vggt: Vggt,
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
    num_keypoints: usize,
    cross_frame_z_obj: bool,
    point_clamp: f64,
    #[module(skip)]
    point_source: PointSource,
    keypoint_augmentation: bool,
}

impl OptPose {
    fn new(config: &OptPoseConfig, device: &Device) -> Self {
        let d = config.feature_dim;
        let kind = config.geometric_encoder;
        Self {
            vggt: Vggt::with_mask_token(&config.vggt, device),
            nocs_head: NocsHead {
                visual_extractor: config.visual_extractor().init(device),
                nocs_predictor: config.nocs.init(device),
            },
            visual_projector_0: Conv1dConfig::new(config.visual_features, d / 2, 1).init(device),
            geometric_encoder: (kind == GeometricEncoderKind::Pointnet2)
                .then(|| config.geometric.init(device)),
            sonata_backbone: (kind == GeometricEncoderKind::Sonata)
                .then(|| SonataBackbone::new(config, device)),
            pts_projector: Conv1dConfig::new(config.geometric_channels(), d / 2, 1).init(device),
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

    /// Keypoint feature width D.
    fn feature_width(&self) -> usize {
        self.obj_encoder.obj_init_token.dims()[2]
    }

    /// VGGT alone — aggregator, camera head, depth and point-map heads — on `input`'s images
    /// (with its masks' OPT mask token unless `mask_background` is off, and its known
    /// intrinsics' field of view, when given): what the geometry pretraining stage trains. The
    /// object branch does not run.
    pub fn forward_geometry(&self, input: &OptPoseInput) -> VggtOutput {
        self.vggt.forward_masked(
            input.images.clone(),
            input.masks.clone().filter(|_| input.mask_background),
            input.intrinsics.clone(),
        )
    }

    /// Runs the model, stage by stage.
    ///
    /// # Panics
    /// If the input shapes disagree (masks, indices, depth must match the images).
    pub fn forward(&self, input: OptPoseInput, mode: ForwardMode) -> OptPoseOutput {
        let seed = mode.seed();
        // One stream for the training augmentations, drawn in stage order; none at evaluation.
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5EED_0F0B_7EC7);
        let training = mode.is_training();

        // The parts of `opt bench train-step`'s breakdown (opt_kernels::profile; off: no cost).
        let device = input.images.device();
        let geometry = span("forward: backbone (VGGT)", &device, || {
            self.forward_geometry(&input)
        });
        let points = span("forward: sampled pixels and points", &device, || {
            self.branch_points(&input, &geometry, seed)
        });
        let features = span("forward: point encoder and fusion", &device, || {
            self.point_features(&input, &geometry, &points, seed)
        });
        let (object, absolute_scale, relative_scale) =
            span("forward: object heads", &device, || {
                let object = self.object_prediction(
                    &input,
                    &points,
                    &features,
                    (training && self.keypoint_augmentation).then_some(&mut rng),
                );
                let absolute_scale = self.absolute_scale(
                    &input,
                    &geometry,
                    &points,
                    &features,
                    &object,
                    training.then_some(&mut rng),
                );
                let relative_scale = self.relative_scale(&input, &geometry, &features, &object);
                (object, absolute_scale, relative_scale)
            });
        OptPoseOutput {
            geometry,
            points,
            features,
            object,
            absolute_scale,
            relative_scale,
        }
    }
}
