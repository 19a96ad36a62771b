//! Object-centric crops with a virtual crop camera (docs/design.md §7): a square window around the
//! object's visible box, enlarged by a padding factor, warped to the model size; the crop's
//! intrinsics are the original camera seen through that window, so back-projecting the cropped
//! depth with them gives the same camera-frame points.

use nalgebra::Vector3;
use opt_geometry::Intrinsics;
use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::formats::{DataError, bbox_of};
use crate::record::{FrameRecord, ObjectRecord};

/// What the model sees outside the object's mask (`data.background`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Background {
    /// OPT's input: the crop's background colour is zeroed and the model replaces those pixels
    /// with its learned mask token, so it sees the object alone.
    #[default]
    Masked,
    /// The crop as rendered or photographed, table and neighbours included, and no mask token:
    /// how VGGT itself is trained (geometry pretraining on context the views share).
    Kept,
}

/// Crop settings.
#[derive(Debug, Clone, PartialEq)]
pub struct CropConfig {
    /// Output side in pixels (VGGT: 518; a multiple of the patch size).
    pub size: usize,
    /// The window side is `max(box h, box w) · (1 + padding)`.
    pub padding: f64,
    /// Whether the pixels outside the object mask are zeroed for the mask token or kept.
    pub background: Background,
}

impl Default for CropConfig {
    fn default() -> Self {
        Self {
            size: 518,
            padding: 0.2,
            background: Background::Masked,
        }
    }
}

/// One object's crop.
#[derive(Debug, Clone, PartialEq)]
pub struct ObjectCrop {
    /// Side in pixels.
    pub size: usize,
    /// RGB in [0, 1], row-major `[size · size · 3]`.
    pub rgb: Vec<f32>,
    /// Object mask (visible pixels of this instance).
    pub mask: Vec<bool>,
    /// Depth (m), 0 = none.
    pub depth: Vec<f32>,
    /// NOCS per pixel, zeros off the object, when the dataset has it.
    pub nocs: Option<Vec<[f32; 3]>>,
    /// The virtual crop camera.
    pub intrinsics: Intrinsics,
    /// The window in the source image: `[x0, y0, side]` (pixels).
    pub window: [f64; 3],
    /// `[cx, cy, log w, log h]` of the window relative to the source image (the relative-scale
    /// head's crop metadata).
    pub crop_box: [f32; 4],
    /// The object's annotation (pose in the camera frame, unchanged by cropping).
    pub object: ObjectRecord,
    /// What `rgb` holds outside the mask.
    pub background: Background,
}

impl ObjectCrop {
    /// Indices of mask pixels with depth.
    pub fn valid_pixels(&self) -> Vec<usize> {
        (0..self.mask.len())
            .filter(|&i| self.mask[i] && self.depth[i] > 0.0)
            .collect()
    }
}

/// Crops `object` out of `frame`. The object must be visible (a non-empty mask).
pub fn crop_object(
    frame: &FrameRecord,
    object: &ObjectRecord,
    config: &CropConfig,
) -> Result<ObjectCrop, DataError> {
    let (w, h) = (frame.width, frame.height);
    let [y1, x1, y2, x2] = bbox_of(&frame.instances, w, object.instance_id).ok_or_else(|| {
        DataError::Inconsistent {
            path: frame.color_path.clone(),
            message: format!("instance {} is not visible in the mask", object.instance_id),
        }
    })?;
    let side = ((y2 - y1).max(x2 - x1) as f64 * (1.0 + config.padding)).max(1.0);
    let (cx, cy) = ((x1 + x2) as f64 / 2.0, (y1 + y2) as f64 / 2.0);
    let (x0, y0) = (cx - side / 2.0, cy - side / 2.0);
    let n = config.size;
    let r = side / n as f64;
    let k = &frame.intrinsics;
    let intrinsics = Intrinsics::new(k.fx / r, k.fy / r, (k.cx - x0) / r, (k.cy - y0) / r)
        .map_err(|e| DataError::Inconsistent {
            path: frame.color_path.clone(),
            message: e.to_string(),
        })?;
    let mut rgb = vec![0f32; n * n * 3];
    let mut mask = vec![false; n * n];
    let mut depth = vec![0f32; n * n];
    let mut nocs = frame.nocs.as_ref().map(|_| vec![[0f32; 3]; n * n]);
    for v in 0..n {
        for u in 0..n {
            // Output pixel (u, v) sees source position (x0 + u·r, y0 + v·r) (integer-pixel rays).
            let (sx, sy) = (x0 + u as f64 * r, y0 + v as f64 * r);
            let o = v * n + u;
            let (nx, ny) = (sx.round(), sy.round());
            if nx >= 0.0 && ny >= 0.0 && (nx as usize) < w && (ny as usize) < h {
                let i = ny as usize * w + nx as usize;
                mask[o] = frame.instances[i] == object.instance_id;
                if let Some(d) = &frame.depth {
                    depth[o] = d[i];
                }
                if let (Some(dst), Some(src)) = (&mut nocs, &frame.nocs)
                    && mask[o]
                {
                    dst[o] = src[i];
                }
            }
            let px = bilinear_rgb(&frame.rgb, w, h, sx, sy);
            if config.background == Background::Kept || mask[o] {
                rgb[o * 3..o * 3 + 3].copy_from_slice(&px);
            }
        }
    }
    let crop_box = [
        (cx / w as f64) as f32,
        (cy / h as f64) as f32,
        (side / w as f64).ln() as f32,
        (side / h as f64).ln() as f32,
    ];
    Ok(ObjectCrop {
        size: n,
        rgb,
        mask,
        depth,
        nocs,
        intrinsics,
        window: [x0, y0, side],
        crop_box,
        object: object.clone(),
        background: config.background,
    })
}

fn bilinear_rgb(rgb: &[u8], w: usize, h: usize, x: f64, y: f64) -> [f32; 3] {
    if x < -0.5 || y < -0.5 || x > w as f64 - 0.5 || y > h as f64 - 0.5 {
        return [0.0; 3];
    }
    let (x, y) = (x.clamp(0.0, (w - 1) as f64), y.clamp(0.0, (h - 1) as f64));
    let (xa, ya) = (x.floor() as usize, y.floor() as usize);
    let (xb, yb) = ((xa + 1).min(w - 1), (ya + 1).min(h - 1));
    let (fx, fy) = ((x - xa as f64) as f32, (y - ya as f64) as f32);
    let at = |xx: usize, yy: usize, c: usize| rgb[(yy * w + xx) * 3 + c] as f32 / 255.0;
    let mut out = [0f32; 3];
    for (c, o) in out.iter_mut().enumerate() {
        let top = at(xa, ya, c) * (1.0 - fx) + at(xb, ya, c) * fx;
        let bottom = at(xa, yb, c) * (1.0 - fx) + at(xb, yb, c) * fx;
        *o = top * (1.0 - fy) + bottom * fy;
    }
    out
}

/// Photometric and depth augmentations of a crop (training only).
#[derive(Debug, Clone, PartialEq)]
pub struct Augmentations {
    /// Brightness factor range `1 ± brightness`.
    pub brightness: f32,
    /// Contrast factor range `1 ± contrast` around the mean.
    pub contrast: f32,
    /// Saturation factor range `1 ± saturation` around the grey value.
    pub saturation: f32,
    /// Standard deviation of additive depth noise (m) on pixels with depth.
    pub depth_noise: f32,
}

impl Default for Augmentations {
    fn default() -> Self {
        Self {
            brightness: 0.2,
            contrast: 0.2,
            saturation: 0.2,
            depth_noise: 0.002,
        }
    }
}

impl Augmentations {
    /// No augmentation.
    pub fn none() -> Self {
        Self {
            brightness: 0.0,
            contrast: 0.0,
            saturation: 0.0,
            depth_noise: 0.0,
        }
    }

    /// Applies colour jitter (to the object pixels) and depth noise in place.
    pub fn apply<R: Rng>(&self, crop: &mut ObjectCrop, rng: &mut R) {
        let jitter = |rng: &mut R, amount: f32| {
            if amount > 0.0 {
                1.0 + rng.random_range(-amount..=amount)
            } else {
                1.0
            }
        };
        let (b, c, s) = (
            jitter(rng, self.brightness),
            jitter(rng, self.contrast),
            jitter(rng, self.saturation),
        );
        let n = crop.mask.len();
        let mean: f32 = if n > 0 {
            crop.rgb.iter().sum::<f32>() / crop.rgb.len() as f32
        } else {
            0.0
        };
        for i in 0..n {
            if !crop.mask[i] {
                continue;
            }
            let px = &mut crop.rgb[i * 3..i * 3 + 3];
            let grey = 0.299 * px[0] + 0.587 * px[1] + 0.114 * px[2];
            for v in px.iter_mut() {
                let sat = grey + (*v - grey) * s;
                *v = ((mean + (sat * b - mean) * c).clamp(0.0, 1.0) * 255.0).round() / 255.0;
            }
        }
        if self.depth_noise > 0.0 {
            for d in crop.depth.iter_mut().filter(|d| **d > 0.0) {
                let u1: f32 = rng.random_range(f32::EPSILON..1.0);
                let u2: f32 = rng.random_range(0.0..1.0);
                let g = (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos();
                *d = (*d + g * self.depth_noise).max(0.0);
            }
        }
    }
}

/// The camera-frame point of crop pixel `i` from its depth.
pub fn crop_point(crop: &ObjectCrop, i: usize) -> Vector3<f64> {
    crop.intrinsics.unproject(
        (i % crop.size) as f64,
        (i / crop.size) as f64,
        crop.depth[i] as f64,
    )
}
