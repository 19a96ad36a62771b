use std::path::Path;

use burn::module::Module;
use burn::tensor::{Device, Tensor};
use opt_geometry::{ImageSize, batched::cameras_from_pose_encoding};

use super::{
    Aggregator, CameraHead, DptActivation, DptHead, VggtConfig, reference_renames,
    renames_to_reference,
};
use crate::checkpoint::{
    CheckpointError, LoadMode, LoadReport, export_reference, import_checkpoint, reference_shapes,
};

/// Key prefix of the released checkpoint's track head, which this model does not include.
pub const TRACK_HEAD_PREFIX: &str = "track_head.";

/// VGGT: the aggregator and its camera, depth and point-map heads, with the reference's
/// top-level names (`aggregator`, `camera_head`, `depth_head`, `point_head`). The track head of
/// the released checkpoint is not part of the model (its keys are ignored on import).
#[derive(Module, Debug)]
pub struct Vggt {
    /// Alternating-attention aggregator.
    pub aggregator: Aggregator,
    /// Camera head.
    pub camera_head: CameraHead,
    /// Depth head (2 channels: depth, confidence).
    pub depth_head: DptHead,
    /// Point-map head (4 channels: xyz, confidence).
    pub point_head: DptHead,
    camera_iterations: usize,
}

/// Everything [`Vggt::forward`] predicts.
#[derive(Debug, Clone)]
pub struct VggtOutput {
    /// Every aggregator layer, `[B, S, T, 2C]`.
    pub aggregated_tokens: Vec<Tensor<4>>,
    /// Index of the first patch token per frame.
    pub patch_start_idx: usize,
    /// Camera encodings of every refinement iteration, `[B, S, 9]`.
    pub pose_enc: Vec<Tensor<3>>,
    /// The encoding the cameras are decoded from `[B, S, 9]`: the last iteration's, with the
    /// field of view of known intrinsics when they were given.
    pub pose_enc_projection: Tensor<3>,
    /// Depth `[B, S, H, W, 1]` (units of the normalised scene).
    pub depth: Tensor<5>,
    /// Depth confidence `[B, S, H, W]`.
    pub depth_conf: Tensor<4>,
    /// Point map in the first camera's frame `[B, S, H, W, 3]`.
    pub world_points: Tensor<5>,
    /// Point-map confidence `[B, S, H, W]`.
    pub world_points_conf: Tensor<4>,
    /// Camera-from-world extrinsics `[B, S, 3, 4]` decoded from the last pose encoding.
    pub extrinsics: Tensor<4>,
    /// Intrinsics `[B, S, 3, 3]` (principal point at the image centre).
    pub intrinsics: Tensor<4>,
}

impl Vggt {
    /// Builds a randomly initialised model.
    pub fn new(config: &VggtConfig, device: &Device) -> Self {
        Self::build(config, false, device)
    }

    /// As [`Vggt::new`], with OPT's mask token in the aggregator (background pixels replaced
    /// before the patch embedding, [`Vggt::forward_masked`]).
    pub fn with_mask_token(config: &VggtConfig, device: &Device) -> Self {
        Self::build(config, true, device)
    }

    fn build(config: &VggtConfig, use_mask_token: bool, device: &Device) -> Self {
        Self {
            aggregator: config
                .aggregator()
                .with_use_mask_token(use_mask_token)
                .init(device),
            camera_head: config.camera_head().init(device),
            depth_head: config.dpt_head(2, DptActivation::Exp).init(device),
            point_head: config.dpt_head(4, DptActivation::InvLog).init(device),
            camera_iterations: config.camera_iterations,
        }
    }

    /// Loads a reference VGGT checkpoint (`.safetensors` or `.pt`) by its PyTorch key names.
    /// The track head's keys and an OPT-Pose state dict's object branch are ignored (reported in
    /// [`LoadReport::ignored`]); in strict mode any other missing or unexpected key is an error
    /// that lists them all.
    pub fn load_reference(
        &mut self,
        path: &Path,
        mode: LoadMode,
    ) -> Result<LoadReport, CheckpointError> {
        let renames = reference_renames();
        let pairs: Vec<(&str, &str)> = renames
            .iter()
            .map(|(a, b)| (a.as_str(), b.as_str()))
            .collect();
        // An OPT-Pose state dict holds VGGT plus the object branch: the latter is skipped
        // (reported as ignored), so `opt geometry` reads OPT-Pose exports too.
        let mut ignored = vec![TRACK_HEAD_PREFIX];
        ignored.extend_from_slice(crate::object::OBJECT_BRANCH_PREFIXES);
        import_checkpoint(self, path, &pairs, &ignored, mode)
    }

    /// Writes the weights as a `.safetensors` state dict with the reference PyTorch key names and
    /// layouts (loadable by `safetensors.torch.load_file` + `VGGT.load_state_dict`, and by
    /// [`Vggt::load_reference`]). Written to a temporary file first, then renamed.
    pub fn save_reference(&self, path: &Path) -> Result<(), CheckpointError> {
        export_reference(self, path, &renames_to_reference())
    }

    /// Every parameter under its reference key with its PyTorch shape (linear weights
    /// `[out, in]`), sorted by key: the state dict this model reads and writes.
    pub fn reference_state_dict_shapes(&self) -> Vec<(String, Vec<usize>)> {
        reference_shapes(self, &renames_to_reference())
    }

    /// Images `[B, S, 3, H, W]` in [0, 1] (H, W multiples of the patch size) → every output.
    pub fn forward(&self, images: Tensor<5>) -> VggtOutput {
        self.forward_masked(images, None, None)
    }

    /// As [`Vggt::forward`], with object masks `[B, S, H, W]` for the mask token (when the
    /// aggregator has one) and known intrinsics `[B, S, 3, 3]` whose field of view replaces the
    /// predicted one for the decoded cameras (the reference's `use_gt_intrinsics`).
    pub fn forward_masked(
        &self,
        images: Tensor<5>,
        masks: Option<Tensor<4>>,
        known_intrinsics: Option<Tensor<4>>,
    ) -> VggtOutput {
        let [_, _, _, h, w] = images.dims();
        let image = ImageSize::new(h, w);
        let aggregated_tokens = self.aggregator.forward_masked(images, masks);
        let patch_start_idx = self.aggregator.patch_start_idx();
        let last = aggregated_tokens
            .last()
            .cloned()
            .expect("the aggregator has at least one layer");
        let pose_enc = self.camera_head.forward(last, self.camera_iterations);
        let mut projection = pose_enc
            .last()
            .cloned()
            .expect("at least one camera iteration");
        if let Some(k) = known_intrinsics {
            projection = replace_fov(projection, k, image);
        }
        let (extrinsics, intrinsics) = cameras_from_pose_encoding(projection.clone(), image);
        let (depth, depth_conf) =
            self.depth_head
                .forward(&aggregated_tokens, (h, w), patch_start_idx);
        let (world_points, world_points_conf) =
            self.point_head
                .forward(&aggregated_tokens, (h, w), patch_start_idx);
        VggtOutput {
            aggregated_tokens,
            patch_start_idx,
            pose_enc,
            pose_enc_projection: projection,
            depth,
            depth_conf,
            world_points,
            world_points_conf,
            extrinsics,
            intrinsics,
        }
    }
}

/// Replaces the field of view of an encoding `[B, S, 9]` by that of known intrinsics
/// `[B, S, 3, 3]`.
fn replace_fov(enc: Tensor<3>, intrinsics: Tensor<4>, image: ImageSize) -> Tensor<3> {
    let [b, s, _] = enc.dims();
    let k = intrinsics.reshape([b, s, 9]);
    let fx = k.clone().narrow(2, 0, 1);
    let fy = k.narrow(2, 4, 1);
    let fov_h = ((fy * 2.0).recip() * image.height as f64).atan() * 2.0;
    let fov_w = ((fx * 2.0).recip() * image.width as f64).atan() * 2.0;
    Tensor::cat(vec![enc.narrow(2, 0, 7), fov_h, fov_w], 2)
}
