//! OPT-Pose's weights by name: import and export under the reference's PyTorch keys, and the
//! top-level modules that fine-tuning freezes or re-initialises, from one name table.

use std::path::Path;

use burn::module::{Module, ParamGroup};

use super::OptPose;
use crate::checkpoint::{
    CheckpointError, LoadMode, LoadReport, export_reference, import_checkpoint, reference_shapes,
};
use crate::object::object_renames;
use crate::sonata::{OPT_POSE_PREFIX, sonata_renames, sonata_renames_to_reference};
use crate::vggt::{TRACK_HEAD_PREFIX, reference_renames};

/// The modules [`OptPose::freeze`] accepts, each with its path in the model (the reference's
/// attribute; VGGT's modules live in `vggt`).
pub const FREEZABLE: &[(&str, &str)] = &[
    ("aggregator", "vggt.aggregator"),
    ("camera_head", "vggt.camera_head"),
    ("depth_head", "vggt.depth_head"),
    ("point_head", "vggt.point_head"),
    ("nocs_head", "nocs_head"),
    ("visual_extractor", "nocs_head.visual_extractor"),
    ("visual_projector", "visual_projector_0"),
    ("geometric_encoder", "geometric_encoder"),
    ("sonata_backbone", "sonata_backbone"),
    ("pts_projector", "pts_projector"),
    ("keypoint_detector", "keypoint_detector"),
    ("visual_geo_fusion", "visual_geo_fusion"),
    ("obj_encoder", "obj_encoder"),
    ("cross_frame_attn", "cross_frame_attn"),
    ("pose_head", "pose_head"),
    ("reconstructor", "reconstructor"),
    ("absolute_scale_head", "absolute_scale_head"),
    ("rel_scale_head", "rel_scale_head"),
];

/// What the paper freezes by default: the backbone, its geometry heads and Sonata (the
/// reference's frozen list has `*sonata_backbone*`; a no-op for a PointNet++ model).
pub const DEFAULT_FROZEN: &[&str] = &["aggregator", "depth_head", "point_head", "sonata_backbone"];

/// Key prefix of the paper's Sonata point encoder in an OPT-Pose state dict.
pub const SONATA_PREFIX: &str = "sonata_backbone.";

/// `(regex, replacement)` from top-level VGGT keys — the reference's, and those of a
/// `model.bpk` written before VGGT's modules moved under [`OptPose::vggt`] — to this model's
/// paths; matches nothing in a newer `model.bpk`.
pub const NEST_VGGT_KEYS: (&str, &str) = (
    r"^(aggregator|camera_head|depth_head|point_head)\.",
    "vggt.${1}.",
);

/// The inverse of [`NEST_VGGT_KEYS`], for export.
const UNNEST_VGGT_KEYS: (&str, &str) = (
    r"^vggt\.(aggregator|camera_head|depth_head|point_head)\.",
    "${1}.",
);

/// A parameter's module path as the reference names it: VGGT's modules without the `vggt.`
/// prefix (`vggt.aggregator.x` → `aggregator.x`), every other path as it is. What the
/// configuration's module patterns (optimizer groups, per-module clipping) and the clipping
/// groups' names refer to, as in the reference's `module_name in name`.
pub fn reference_module_path(path: &str) -> &str {
    match path.strip_prefix("vggt.") {
        Some(rest)
            if ["aggregator.", "camera_head.", "depth_head.", "point_head."]
                .iter()
                .any(|m| rest.starts_with(m)) =>
        {
            rest
        }
        _ => path,
    }
}

impl OptPose {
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
        renames.push((NEST_VGGT_KEYS.0.into(), NEST_VGGT_KEYS.1.into()));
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
        renames.extend(crate::vggt::renames_to_reference());
        renames.push((UNNEST_VGGT_KEYS.0.into(), UNNEST_VGGT_KEYS.1.into()));
        renames.push((
            r"^visual_projector_0\.".into(),
            "visual_projector.0.".into(),
        ));
        renames
    }

    /// Every tensor [`OptPose::save_reference`] writes, under its reference name and PyTorch
    /// shape, sorted.
    pub fn reference_state_dict_shapes(&self) -> Vec<(String, Vec<usize>)> {
        reference_shapes(self, &Self::renames_to_reference())
    }

    /// Writes the weights as a `.safetensors` state dict under the reference key names and
    /// PyTorch layouts (linear weights `[out, in]`; `Sequential` indices restored), readable by
    /// [`OptPose::load_reference`] and by Python's `safetensors`. Parameters the reference
    /// stores 0-d (`obj_encoder.z_obj_mix_logit`) are written 0-d. `geometric_encoder.*` (our
    /// PointNet++) has no reference counterpart.
    pub fn save_reference(&self, path: &Path) -> Result<(), CheckpointError> {
        export_reference(self, path, &Self::renames_to_reference())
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
                "camera_head" => self.vggt.camera_head = fresh.vggt.camera_head.clone(),
                other => {
                    return Err(format!(
                        "cannot re-initialise '{other}': not a head of OPT-Pose"
                    ));
                }
            }
        }
        Ok(self)
    }

    /// Freezes the named top-level modules (`aggregator`, `camera_head`, `depth_head`,
    /// `point_head`, `nocs_head`, `keypoint_detector`, …, [`FREEZABLE`]): their parameters get
    /// no gradient and so no optimizer update. Unknown names are an error listing the valid
    /// ones.
    pub fn freeze(mut self, names: &[&str]) -> Result<Self, String> {
        for name in names {
            let Some((_, path)) = FREEZABLE.iter().find(|(n, _)| n == name) else {
                let known: Vec<&str> = FREEZABLE.iter().map(|(n, _)| *n).collect();
                return Err(format!(
                    "cannot freeze '{name}': not a module of OPT-Pose (one of {})",
                    known.join(", ")
                ));
            };
            let pattern = format!(r"^{}(\.|$)", regex::escape(path));
            let group = ParamGroup::from_regex(&pattern)
                .map_err(|e| format!("cannot freeze '{name}': {e:?}"))?;
            self = self.set_require_grad_group(group, false);
        }
        Ok(self)
    }
}
