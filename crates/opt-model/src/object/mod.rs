//! The object branch of OPT-Pose (docs/design.md §4): everything between the VGGT backbone and the
//! poses — keypoint detection on the sampled points, visual–geometric fusion, cross-frame
//! attention, the object embedding, NOCS, pose/size, reconstruction and scale heads — with the
//! reference PyTorch parameter names (`opt/models/vggt.py`, `opt/heads/*`).

mod absolute_scale_head;
mod cross_frame_attention;
mod keypoint_detector;
mod mha;
mod nocs_head;
mod object_embedding;
mod pointnet2;
mod pose_head;
mod reconstructor;
mod rel_scale_head;
mod sampling;
mod visual_geo_fusion;

pub use absolute_scale_head::{
    AbsoluteScaleHead, AbsoluteScaleHeadConfig, PointMlp, scale_from_absolute,
};
pub use cross_frame_attention::{
    CrossFrameAttention, CrossFrameAttentionConfig, EncoderLayer, frame_encoding,
};
pub use keypoint_detector::{KeypointDetector, KeypointDetectorConfig, Keypoints};
pub use mha::{MultiheadAttention, MultiheadAttentionConfig};
pub use nocs_head::{
    NocsPredictor, NocsPredictorConfig, SelfAttnBlock, SelfAttnLayer, bin_centres,
};
pub use object_embedding::{
    ObjectEmbeddingHead, ObjectEmbeddingHeadConfig, l2_normalize, pool_over_views,
};
pub use pointnet2::{
    ConvBnRelu, FeaturePropagation, GeometricEncoder, PointNet2Msg, PointNet2MsgConfig,
    PointNet2Selections, SetAbstractionMsg, SharedMlp, ball_query, furthest_point_sample,
    interpolation_weights, three_nn,
};
pub use pose_head::{ConvPair, Estimator, LinearPair, ObjectPose, PoseHead, PoseHeadConfig};
pub use reconstructor::{Reconstructor, ReconstructorConfig};
pub use rel_scale_head::{RelScaleHead, RelScaleHeadConfig};
pub use sampling::{gather_pixels, sample_indices, sample_mask_pixels};
pub use visual_geo_fusion::{
    VisualGeoFusion, VisualGeoFusionBlock, VisualGeoFusionConfig, gather_points, knn_indices,
};

/// Reference key prefixes of the object branch (every OPT-Pose module outside VGGT, plus the
/// aggregator's background token): what a VGGT-only load of an OPT-Pose state dict skips.
pub const OBJECT_BRANCH_PREFIXES: &[&str] = &[
    "keypoint_detector.",
    "visual_geo_fusion.",
    "cross_frame_attn.",
    "obj_encoder.",
    "nocs_head.",
    "pose_head.",
    "reconstructor.",
    "rel_scale_head.",
    "absolute_scale_head.",
    "geometric_encoder.",
    "visual_projector.",
    "pts_projector.",
    "sonata_backbone.",
    "aggregator.mask_token",
];

/// Reference `nn.Sequential`s whose layers are fields of the parent module here: reference
/// `<name>.<i>.` is this crate's `<name>_<i>.`.
pub const INLINE_SEQUENTIALS: &[&str] = &[
    "ffn",
    "fc_in",
    "fc_delta_1",
    "fuse_mlp",
    "out_mlp",
    "obj_attn_proj",
    "z_mlp",
    "nocs_mlp",
    "mlp",
];

/// Reference `nn.Sequential`s that are their own struct here: reference `<name>.<i>.` is this
/// crate's `<name>.l_<i>.`.
pub const STRUCT_SEQUENTIALS: &[&str] = &[
    "fc_delta",
    "fc_delta_l",
    "fc_delta_abs",
    "pts_mlp1",
    "pts_mlp2",
    "pose_mlp1",
    "pose_mlp2",
    "film_kpt",
    "film_global",
    "rotation_estimator",
    "translation_estimator",
    "size_estimator",
    "pos_enc",
    "shape_decoder",
    "visual_proj",
    "roi_proj",
    "z_proj",
    "meta_proj",
    "anchor_fuse",
    "delta_fuse",
    "t_mlp",
    "s_mlp",
];

/// Reference names Rust cannot spell as fields, `(reference, crate)`.
pub const OBJECT_KEY_NAMES: &[(&str, &str)] = &[
    ("SA_modules.", "sa_modules."),
    ("FP_modules.", "fp_modules."),
];

/// The `(regex, replacement)` renames that turn reference keys of the object branch into this
/// crate's parameter paths (for [`crate::checkpoint::import_checkpoint`]).
pub fn object_renames() -> Vec<(String, String)> {
    let mut out = Vec::new();
    // PointNet++ shared MLPs: `mlp.{3k}` is the k-th convolution, `mlp.{3k+1}` its BatchNorm.
    for k in 0..SHARED_MLP_MAX_LAYERS {
        for (offset, part) in [(0, "conv"), (1, "bn")] {
            out.push((
                format!(
                    r"((?:SA_modules\.\d+\.mlps\.\d+|FP_modules\.\d+\.mlp)\.)mlp\.{}\.",
                    3 * k + offset
                ),
                format!("${{1}}layers.{k}.{part}."),
            ));
        }
    }
    for name in INLINE_SEQUENTIALS {
        out.push((
            format!(r"(^|\.){name}\.(\d+)\."),
            format!("${{1}}{name}_${{2}}."),
        ));
    }
    for name in STRUCT_SEQUENTIALS {
        out.push((
            format!(r"(^|\.){name}\.(\d+)\."),
            format!("${{1}}{name}.l_${{2}}."),
        ));
    }
    for (reference, ours) in OBJECT_KEY_NAMES {
        out.push((
            format!(r"(^|\.){}", reference.replace('.', r"\.")),
            format!("${{1}}{ours}"),
        ));
    }
    out
}

/// Most layers of a PointNet++ shared MLP that the key renames cover.
pub const SHARED_MLP_MAX_LAYERS: usize = 8;

/// The inverse renames (crate path → reference key), for export.
pub fn object_renames_to_reference() -> Vec<(String, String)> {
    let mut out = Vec::new();
    for k in 0..SHARED_MLP_MAX_LAYERS {
        for (offset, part) in [(0, "conv"), (1, "bn")] {
            out.push((
                format!(r"\.layers\.{k}\.{part}\."),
                format!(".mlp.{}.", 3 * k + offset),
            ));
        }
    }
    // Longer names first, so `fc_delta_1_0.` is not read as `fc_delta` + `_1`.
    let mut inline: Vec<&str> = INLINE_SEQUENTIALS.to_vec();
    inline.sort_by_key(|n| std::cmp::Reverse(n.len()));
    for name in inline {
        out.push((
            format!(r"(^|\.){name}_(\d+)\."),
            format!("${{1}}{name}.${{2}}."),
        ));
    }
    for name in STRUCT_SEQUENTIALS {
        out.push((
            format!(r"(^|\.){name}\.l_(\d+)\."),
            format!("${{1}}{name}.${{2}}."),
        ));
    }
    for (reference, ours) in OBJECT_KEY_NAMES {
        out.push((
            format!(r"(^|\.){}", ours.replace('.', r"\.")),
            format!("${{1}}{reference}"),
        ));
    }
    out
}
