use burn::module::Module;
use burn::tensor::{Device, Tensor};
use opt_geometry::{ImageSize, batched::cameras_from_pose_encoding};

use std::path::Path;

use burn::store::{BurnToPyTorchAdapter, ModuleSnapshot, SafetensorsStore};

use super::{
    Aggregator, CameraHead, DptActivation, DptHead, REFERENCE_KEY_NAMES, VggtConfig,
    reference_renames, to_reference_key,
};
use crate::checkpoint::{CheckpointError, LoadMode, LoadReport, import_checkpoint};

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
        Self {
            aggregator: config.aggregator().init(device),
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
        let tmp = path.with_extension("safetensors.tmp");
        let mut store = SafetensorsStore::from_file(&tmp)
            .with_to_adapter(BurnToPyTorchAdapter)
            .skip_enum_variants(true)
            .overwrite(true);
        for (reference, ours) in REFERENCE_KEY_NAMES {
            store = store.with_key_remapping(ours.replace('.', "\\."), *reference);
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

    /// Every parameter under its reference key with its PyTorch shape (linear weights
    /// `[out, in]`), sorted by key: the state dict this model reads and writes.
    pub fn reference_state_dict_shapes(&self) -> Vec<(String, Vec<usize>)> {
        let mut out: Vec<(String, Vec<usize>)> = self
            .collect(None, Some(Box::new(BurnToPyTorchAdapter)), true)
            .into_iter()
            .map(|t| (to_reference_key(&t.name), t.shape.to_vec()))
            .collect();
        out.sort();
        out
    }

    /// Images `[B, S, 3, H, W]` in [0, 1] (H, W multiples of the patch size) → every output.
    pub fn forward(&self, images: Tensor<5>) -> VggtOutput {
        let [_, _, _, h, w] = images.dims();
        let aggregated_tokens = self.aggregator.forward(images);
        let patch_start_idx = self.aggregator.patch_start_idx();
        let last = aggregated_tokens
            .last()
            .cloned()
            .expect("the aggregator has at least one layer");
        let pose_enc = self.camera_head.forward(last, self.camera_iterations);
        let (depth, depth_conf) =
            self.depth_head
                .forward(&aggregated_tokens, (h, w), patch_start_idx);
        let (world_points, world_points_conf) =
            self.point_head
                .forward(&aggregated_tokens, (h, w), patch_start_idx);
        let final_pose = pose_enc
            .last()
            .cloned()
            .expect("at least one camera iteration");
        let (extrinsics, intrinsics) = cameras_from_pose_encoding(final_pose, ImageSize::new(h, w));
        VggtOutput {
            aggregated_tokens,
            patch_start_idx,
            pose_enc,
            depth,
            depth_conf,
            world_points,
            world_points_conf,
            extrinsics,
            intrinsics,
        }
    }
}
