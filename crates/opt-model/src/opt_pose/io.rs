//! What [`OptPose::forward`](super::OptPose::forward) reads and what each of its stages
//! returns. N = B·S frames, K sampled pixels per frame, M keypoints, D the keypoint feature
//! width; normalised units are VGGT's (frame 0's camera, scaled by the mean point distance).

use burn::tensor::{Bool, Int, Tensor};

use crate::object::{Keypoints, ObjectPose};
use crate::sonata::{SonataChoices, SonataOutput};
use crate::vggt::VggtOutput;

/// What the model reads. Only `images` is required.
#[derive(Debug, Clone)]
pub struct OptPoseInput {
    /// Images `[B, S, 3, H, W]` in [0, 1] (H, W multiples of the patch size).
    pub images: Tensor<5>,
    /// Object masks `[B, S, H, W]` (> 0.5 = object): background goes to the mask token (see
    /// `mask_background`) and the pixels are sampled from the object.
    pub masks: Option<Tensor<4>>,
    /// Whether the background (outside `masks`) is replaced by the mask token before the patch
    /// embedding — OPT's input, the default. `false`: the aggregator sees the whole image (a
    /// geometry pretraining on crops that keep their background).
    pub mask_background: bool,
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
    /// Sonata's random choices given (a reference run's, to reproduce it); drawn from the
    /// forward's seed when absent.
    pub sonata_choices: Option<SonataChoices>,
}

impl OptPoseInput {
    /// Images only, K = 1024 pixels per frame.
    pub fn new(images: Tensor<5>) -> Self {
        Self {
            images,
            masks: None,
            mask_background: true,
            choose: None,
            num_points: 1024,
            sensor_depth: None,
            intrinsics: None,
            nocs_map: None,
            crop_boxes: None,
            sonata_choices: None,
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
    /// The seed of the forward's random choices.
    pub fn seed(self) -> u64 {
        match self {
            ForwardMode::Train { seed } | ForwardMode::Eval { seed } => seed,
        }
    }

    /// Whether the training augmentations run.
    pub fn is_training(self) -> bool {
        matches!(self, ForwardMode::Train { .. })
    }
}

/// Everything [`OptPose::forward`](super::OptPose::forward) predicts, stage by stage.
#[derive(Debug, Clone)]
pub struct OptPoseOutput {
    /// Stage 1: VGGT's cameras, depth and point map (and the aggregator's tokens).
    pub geometry: VggtOutput,
    /// Stage 2: the sampled pixels and their points.
    pub points: BranchPoints,
    /// Stage 3: visual and geometric features at the pixels.
    pub features: PointFeatures,
    /// Stage 4: keypoints, NOCS, pose and reconstruction.
    pub object: ObjectPrediction,
    /// Stage 5, RGB-D: the absolute-scale head's metric translation and size (when the model
    /// has the head and the input has sensor depth).
    pub absolute_scale: Option<AbsoluteScale>,
    /// Stage 5, RGB: the relative-scale head's log-scale (when the model has the head).
    pub relative_scale: Option<RelativeScale>,
}

/// Stage 2: the pixels the object branch reads and their points.
#[derive(Debug, Clone)]
pub struct BranchPoints {
    /// Sampled pixels `[B, S, K]` (row-major indices into the H×W crop).
    pub choose: Tensor<3, Int>,
    /// The predicted depth back-projected, every pixel, each view's camera frame
    /// `[B, S, H, W, 3]`.
    pub camera_points_dense: Tensor<5>,
    /// Normals of those points `[B, S, H, W, 3]`.
    pub normals_dense: Tensor<5>,
    /// Point-map points at the pixels `[B, S, K, 3]` (`pts_3d_pm`).
    pub points_pm: Tensor<4>,
    /// Depth points at the pixels, each view's camera frame `[B, S, K, 3]` (`pts_3d_cam`).
    pub points_cam: Tensor<4>,
    /// Colours `[B, S, K, 3]` in [0, 1].
    pub colors: Tensor<4>,
    /// Normals `[B, S, K, 3]`.
    pub normals: Tensor<4>,
    /// The object-branch points at the pixels `[B, S, K, 3]` (`points_pm`, or the sensor
    /// points).
    pub branch_points: Tensor<4>,
    /// Their centre `[B, S, 1, 3]`: the point-map mean over all views and pixels
    /// (`center_pm`), or each view's sensor-point mean.
    pub center_pm: Tensor<4>,
    /// The branch points centred, detached and clamped `[N, K, 3]`: what the encoders, the
    /// keypoint detector and the fusion read.
    pub centred: Tensor<3>,
}

/// Stage 3: features at the pixels.
#[derive(Debug, Clone)]
pub struct PointFeatures {
    /// The visual extractor's dense features `[B, S, C, H, W]`.
    pub visual_feats: Tensor<5>,
    /// Visual features at the pixels, projected `[N, D/2, K]` (`rgb_local`).
    pub rgb_local: Tensor<3>,
    /// The geometric encoder's point features `[N, C_geo, K]`.
    pub geometric: Tensor<3>,
    /// Sonata's whole output (Sonata models).
    pub sonata: Option<SonataOutput>,
    /// Geometric features, projected `[N, D/2, K]` (`pts_local`).
    pub pts_local: Tensor<3>,
}

/// Stage 4: the object branch.
#[derive(Debug, Clone)]
pub struct ObjectPrediction {
    /// The keypoint detector's outputs (`[N, …]`: refined queries, heat maps, positions,
    /// features, the attended point features).
    pub detected: Keypoints,
    /// Every fusion block's output `[N, M, D]`.
    pub fusion_blocks: Vec<Tensor<3>>,
    /// The object embedding of every frame before pooling `[N, D]`.
    pub z_obj_per_frame: Tensor<2>,
    /// Object embeddings `[B, S, D]` (pooled over the views when configured): what NOCS, the
    /// pose head and the scale heads are conditioned on.
    pub z_obj: Tensor<3>,
    /// Heat maps `[B, S, M, K]`.
    pub heat_map: Tensor<4>,
    /// Keypoints in frame 0's camera frame `[B, S, M, 3]` (`pred_kpt_3d`).
    pub keypoints: Tensor<4>,
    /// Keypoints relative to `center_pm` `[B, S, M, 3]`.
    pub keypoints_centred: Tensor<4>,
    /// Keypoint features after the fusion and the cross-frame attention `[B, S, M, D]`.
    pub keypoint_features: Tensor<4>,
    /// NOCS logits `[N, 3·bins, M]`.
    pub nocs_logits: Tensor<3>,
    /// Keypoint NOCS `[B, S, M, 3]`.
    pub nocs: Tensor<4>,
    /// Keypoint NOCS target from the input's dense map, when given `[B, S, M, 3]`.
    pub kpt_nocs_gt: Option<Tensor<4>>,
    /// The pose head's pose (canonical → frame 0 with multi-view aggregation), normalised units.
    pub pose: ObjectPose,
    /// The reconstructor's point cloud.
    pub reconstruction: Reconstruction,
}

/// The reconstructor's inputs and outputs.
#[derive(Debug, Clone)]
pub struct Reconstruction {
    /// Keypoint positions it reads `[N, 3, M]` (centred; augmented in training).
    pub keypoints_in: Tensor<3>,
    /// Keypoint features it reads `[N, D, M]`.
    pub features_in: Tensor<3>,
    /// Its points before the augmentation is undone and the centre added `[N, 3, M·P]`.
    pub centred: Tensor<3>,
    /// The reconstruction in frame 0's camera frame `[B, S, 3, M·P]`.
    pub model: Tensor<4>,
    /// Its offsets from the keypoints `[B, S, M·P, 3]`.
    pub delta: Tensor<4>,
}

/// Stage 5, RGB-D: the absolute-scale head on the sensor-depth points.
#[derive(Debug, Clone)]
pub struct AbsoluteScale {
    /// Sensor points at the pixels, camera frame, metres `[B, S, K, 3]` (non-finite where the
    /// sensor has no depth).
    pub sensor_points: Tensor<4>,
    /// The head's points, centred per frame `[N, K, 3]` (NaN in frames without a valid point).
    pub centred: Tensor<3>,
    /// The head's visual features `[N, K, D/2]` (detached `rgb_local`).
    pub visual: Tensor<3>,
    /// The head's embedding `[N, D]` (detached `z_obj`).
    pub z_obj: Tensor<2>,
    /// The head's translation offset from the centre `[N, 3]` (NaN in invalid frames).
    pub head_translation: Tensor<2>,
    /// The head's size `[N, 3]` (NaN in invalid frames).
    pub head_size: Tensor<2>,
    /// Metric translation `[B, S, 3]` (at evaluation NaN in invalid frames).
    pub translation: Tensor<3>,
    /// Metric size `[B, S, 3]` (at evaluation NaN in invalid frames).
    pub size: Tensor<3>,
    /// Which frames have a finite sensor point (`abs_valid_mask`) `[B, S]`.
    pub valid: Tensor<2, Bool>,
    /// Metric scale derived from the absolute against the normalised prediction `[B, S]`; at
    /// evaluation the mean over a sample's valid frames (1 where none is).
    pub derived_scale: Tensor<2>,
}

/// Stage 5, RGB: the relative-scale head.
#[derive(Debug, Clone)]
pub struct RelativeScale {
    /// The head's embedding `[B, S, D]` (detached `z_obj`).
    pub z_obj: Tensor<3>,
    /// Global visual descriptors `[B, S, C]` (the mean of the dense features).
    pub visual_global: Tensor<3>,
    /// Object visual descriptors `[B, S, C]` (the mean inside the mask).
    pub visual_roi: Tensor<3>,
    /// `[cx, cy, log w, log h, mask ratio, fov_h, fov_w]` per frame `[B, S, 7]`.
    pub metadata: Tensor<3>,
    /// `log ŝ` per frame `[B, S]`.
    pub log_scale: Tensor<2>,
    /// Its confidence `[B, S]`.
    pub confidence: Tensor<2>,
}
