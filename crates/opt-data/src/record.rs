//! The common record every dataset loader produces: one frame's images, camera and objects
//! (docs/design.md §7), in one set of units and conventions (metres; `X_cam = R·X_obj + t`; NOCS =
//! `X_obj / nocs_scale`).

use std::path::PathBuf;

use nalgebra::{Matrix3, Vector3};
use opt_geometry::{Intrinsics, SymmetryCodes};

/// One annotated object in one frame.
#[derive(Debug, Clone, PartialEq)]
pub struct ObjectRecord {
    /// Value of the object in the frame's instance mask.
    pub instance_id: u32,
    /// Class id in the dataset's numbering (see [`crate::categories`]); 0 only for datasets
    /// without classes.
    pub class_id: u32,
    /// Class name.
    pub class_name: String,
    /// Instance key, stable across frames and scenes (the model name): groups views of the same
    /// physical object.
    pub instance_key: String,
    /// Rotation object → camera.
    pub rotation: Matrix3<f64>,
    /// Translation object → camera (m).
    pub translation: Vector3<f64>,
    /// Metric size of the tight box per axis (m).
    pub size: Vector3<f64>,
    /// NOCS scale `s` (m): NOCS = X_obj / s, `X_cam = s·R·nocs + t`. The box diagonal for
    /// NOCS-style datasets.
    pub nocs_scale: f64,
    /// Per-axis symmetry of the canonical frame.
    pub symmetry: SymmetryCodes,
    /// Visible-mask box `[y1, x1, y2, x2]`, exclusive end, when the dataset gives one.
    pub bbox: Option<[u32; 4]>,
}

/// Largest distance from the camera (m) an annotated object may have: anything farther is a
/// corrupted annotation, not a scene.
pub const MAX_OBJECT_DISTANCE_M: f64 = 1.0e3;

impl ObjectRecord {
    /// Checks that the pose and the size are usable numbers: a finite proper rotation (within
    /// [`opt_geometry::ROTATION_TOLERANCE`]), a finite translation within [`MAX_OBJECT_DISTANCE_M`], finite
    /// positive sizes and NOCS scale. Returns what is wrong.
    pub fn check(&self) -> Result<(), String> {
        if let Some(defect) = opt_geometry::rotation_defect(&self.rotation) {
            return Err(format!("rotation: {defect}"));
        }
        let t = &self.translation;
        if t.iter().any(|v| !v.is_finite()) || t.norm() > MAX_OBJECT_DISTANCE_M {
            return Err(format!(
                "translation [{}, {}, {}] is not finite or farther than {MAX_OBJECT_DISTANCE_M} m",
                t.x, t.y, t.z
            ));
        }
        if self.size.iter().any(|v| !v.is_finite() || *v <= 0.0) {
            return Err(format!(
                "size [{}, {}, {}] must be finite and positive",
                self.size.x, self.size.y, self.size.z
            ));
        }
        if !self.nocs_scale.is_finite() || self.nocs_scale <= 0.0 {
            return Err(format!(
                "NOCS scale {} must be finite and positive",
                self.nocs_scale
            ));
        }
        Ok(())
    }
}

/// One frame of any dataset.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameRecord {
    /// Dataset name (`nocs_real`, `nocs_camera`, `housecat6d`, `omni6dpose_rope`, …).
    pub dataset: String,
    /// Scene identifier.
    pub scene: String,
    /// Frame identifier within the scene.
    pub frame: String,
    /// The colour image's file.
    pub color_path: PathBuf,
    /// Image width.
    pub width: usize,
    /// Image height.
    pub height: usize,
    /// 8-bit RGB, row-major.
    pub rgb: Vec<u8>,
    /// Depth in metres, 0 = no depth; `None` when the dataset has none.
    pub depth: Option<Vec<f32>>,
    /// Instance ids per pixel, 0 = background.
    pub instances: Vec<u32>,
    /// NOCS per pixel (zeros off the objects) when the dataset provides it.
    pub nocs: Option<Vec<[f32; 3]>>,
    /// Pinhole intrinsics.
    pub intrinsics: Intrinsics,
    /// The annotated objects (distractors excluded).
    pub objects: Vec<ObjectRecord>,
}

impl FrameRecord {
    /// The object mask of instance `id` (row-major).
    pub fn mask_of(&self, id: u32) -> Vec<bool> {
        self.instances.iter().map(|v| *v == id).collect()
    }

    /// Pixels of instance `id` that also have depth.
    pub fn valid_pixels(&self, id: u32) -> Vec<usize> {
        (0..self.instances.len())
            .filter(|&i| self.instances[i] == id && self.depth.as_ref().is_none_or(|d| d[i] > 0.0))
            .collect()
    }
}
