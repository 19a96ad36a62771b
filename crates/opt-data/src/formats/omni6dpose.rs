//! Omni6DPose ROPE (real) and SOPE (synthetic) frames, read as cutoop does:
//! `XXXX_color.png`; `XXXX_depth.exr` in metres (ROPE: one float channel `Y`; SOPE: `R,G,B`
//! halves, values above 1e3 — Blender's "nothing hit" — become 0 as GenPose2 does);
//! `XXXX_mask.exr` ids as `id/255` in any channel layout (the red channel is used, then
//! `uint8(value·255)` like cutoop's `load_mask`); `XXXX_coord.png` (SOPE) NOCS;
//! `XXXX_meta.json` (objects keyed `<mask_id>_<oid>` with `meta{oid, class_name, class_label, scale, bbox_side_len}`,
//! `quaternion_wxyz`, `translation`, `is_valid`; camera intrinsics); object metadata
//! (`dimensions`, symmetry tags) from `Meta/obj_meta.json` / `Meta/real_obj_meta.json`.
//!
//! The pose maps the canonical frame to the camera without scale; the metric size is
//! `scale · dimensions`; NOCS = X_obj / ‖size‖.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use nalgebra::{Matrix3, UnitQuaternion, Vector3};
use opt_geometry::{AxisSymmetry, Intrinsics, SymmetryCodes};
use serde_json::Value;

use super::FrameSource;
use super::error::{DataError, check_objects, id_u32, inconsistent, io, parse};
use super::image_io::{decode_coord, read_rgb8};
use crate::record::{FrameRecord, ObjectRecord};
use opt_geometry::ROTATION_TOLERANCE;

/// Object metadata of one instance (`Meta/*obj_meta.json` `instance_dict` entry).
#[derive(Debug, Clone, PartialEq)]
pub struct ObjectMeta {
    /// Canonical dimensions (multiplied by the per-image `scale` gives metres).
    pub dimensions: Vector3<f64>,
    /// Symmetry from the tags.
    pub symmetry: SymmetryCodes,
    /// Class label.
    pub class_label: u32,
    /// Class name.
    pub class_name: String,
}

/// The symmetry codes of an Omni6DPose tag `{any, x, y, z}` (`"none"`, `"any"`, `"half"`,
/// `"quarter"`): `any = true` is symmetric about every axis.
pub fn symmetry_from_tag(tag: &Value) -> SymmetryCodes {
    if tag["any"].as_bool() == Some(true) {
        return SymmetryCodes([AxisSymmetry::Continuous; 3]);
    }
    let axis = |k: &str| match tag[k].as_str().unwrap_or("none") {
        "any" => AxisSymmetry::Continuous,
        "quarter" => AxisSymmetry::FourFold,
        "half" => AxisSymmetry::TwoFold,
        _ => AxisSymmetry::None,
    };
    SymmetryCodes([axis("x"), axis("y"), axis("z")])
}

/// Reads an object-metadata file.
pub fn read_object_meta(path: &Path) -> Result<HashMap<String, ObjectMeta>, DataError> {
    let v = read_json(path)?;
    let dict = v["instance_dict"]
        .as_object()
        .ok_or_else(|| inconsistent(path, "no 'instance_dict'"))?;
    dict.iter()
        .map(|(oid, o)| {
            let d = o["dimensions"]
                .as_array()
                .filter(|d| d.len() == 3)
                .ok_or_else(|| {
                    inconsistent(path, format!("{oid}: 'dimensions' is not 3 numbers"))
                })?;
            let f = |i: usize| {
                d[i].as_f64()
                    .ok_or_else(|| inconsistent(path, format!("{oid}: bad dimension")))
            };
            Ok((
                oid.clone(),
                ObjectMeta {
                    dimensions: Vector3::new(f(0)?, f(1)?, f(2)?),
                    symmetry: symmetry_from_tag(&o["tag"]["symmetry"]),
                    class_label: o["class_label"].as_u64().unwrap_or(0) as u32,
                    class_name: o["class_name"].as_str().unwrap_or_default().to_string(),
                },
            ))
        })
        .collect()
}

fn read_json(path: &Path) -> Result<Value, DataError> {
    let text = std::fs::read_to_string(path).map_err(|e| io(path, e))?;
    serde_json::from_str(&text).map_err(|e| parse(path, e.line(), e.to_string()))
}

/// One float channel of an EXR file: (width, height, values). `channel` names are tried in
/// order (the first present is used).
pub fn read_exr_channel(
    path: &Path,
    channels: &[&str],
) -> Result<(usize, usize, Vec<f32>), DataError> {
    use exr::prelude::*;
    if !path.is_file() {
        return Err(io(path, "no such file"));
    }
    let image = read()
        .no_deep_data()
        .largest_resolution_level()
        .all_channels()
        .first_valid_layer()
        .all_attributes()
        .from_file(path)
        .map_err(|e| DataError::Image {
            path: path.to_path_buf(),
            message: format!("cannot decode EXR: {e}"),
        })?;
    let layer = &image.layer_data;
    let size = layer.size;
    let names: Vec<String> = layer
        .channel_data
        .list
        .iter()
        .map(|c| c.name.to_string())
        .collect();
    let channel = channels
        .iter()
        .find_map(|want| {
            layer
                .channel_data
                .list
                .iter()
                .find(|c| c.name.to_string() == *want)
        })
        .or_else(|| (layer.channel_data.list.len() == 1).then(|| &layer.channel_data.list[0]))
        .ok_or_else(|| DataError::Image {
            path: path.to_path_buf(),
            message: format!("none of the channels {channels:?} (found {names:?})"),
        })?;
    Ok((
        size.0,
        size.1,
        channel.sample_data.values_as_f32().collect(),
    ))
}

/// Which Omni6DPose subset.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OmniSubset {
    /// Real captures (ROPE).
    Rope,
    /// Synthetic renders (SOPE).
    Sope,
}

/// A list of Omni6DPose frames.
#[derive(Debug, Clone)]
pub struct Omni6dPoseDataset {
    subset: OmniSubset,
    objects: HashMap<String, ObjectMeta>,
    meta_path: PathBuf,
    frames: Vec<PathBuf>,
}

impl Omni6dPoseDataset {
    /// Every frame (`*_meta.json`) under `root` (searched recursively), with the object
    /// metadata file `object_meta`.
    pub fn open(root: &Path, subset: OmniSubset, object_meta: &Path) -> Result<Self, DataError> {
        let objects = read_object_meta(object_meta)?;
        let mut frames = Vec::new();
        let mut stack = vec![root.to_path_buf()];
        while let Some(dir) = stack.pop() {
            for e in std::fs::read_dir(&dir).map_err(|e| io(&dir, e))? {
                let p = e.map_err(|e| io(&dir, e))?.path();
                if p.is_dir() {
                    stack.push(p);
                } else if p
                    .file_name()
                    .and_then(|n| n.to_str())
                    .is_some_and(|n| n.ends_with("_meta.json"))
                {
                    frames.push(p);
                }
            }
        }
        frames.sort();
        Ok(Self {
            subset,
            objects,
            meta_path: object_meta.to_path_buf(),
            frames,
        })
    }

    /// The frames' meta files.
    pub fn frames(&self) -> &[PathBuf] {
        &self.frames
    }

    /// Loads the frame of a `*_meta.json`.
    pub fn load(&self, meta_path: &Path) -> Result<FrameRecord, DataError> {
        let stem = meta_path
            .file_name()
            .and_then(|n| n.to_str())
            .and_then(|n| n.strip_suffix("_meta.json"))
            .ok_or_else(|| io(meta_path, "not a *_meta.json file"))?;
        let dir = meta_path.parent().unwrap_or(Path::new("."));
        let meta = read_json(meta_path)?;
        let images = self.read_images(dir, stem)?;
        let k = &meta["camera"]["intrinsics"];
        let num = |v: &Value, what: &str| number(meta_path, v, what);
        let intrinsics = Intrinsics::new(
            num(&k["fx"], "fx")?,
            num(&k["fy"], "fy")?,
            num(&k["cx"], "cx")?,
            num(&k["cy"], "cy")?,
        )
        .map_err(|e| inconsistent(meta_path, e.to_string()))?;
        let entries = meta["objects"]
            .as_object()
            .ok_or_else(|| inconsistent(meta_path, "no 'objects'"))?;
        let mut objects = Vec::new();
        for (key, o) in entries {
            if o["is_valid"].as_bool() == Some(false)
                || o["meta"]["is_background"].as_bool() == Some(true)
            {
                continue;
            }
            objects.push(self.object(meta_path, key, o, &images)?);
        }
        objects.sort_by_key(|o| o.instance_id);
        check_objects(meta_path, &objects)?;
        Ok(FrameRecord {
            dataset: match self.subset {
                OmniSubset::Rope => "omni6dpose_rope",
                OmniSubset::Sope => "omni6dpose_sope",
            }
            .into(),
            scene: dir.display().to_string(),
            frame: stem.to_string(),
            color_path: images.color_path,
            width: images.width,
            height: images.height,
            rgb: images.rgb,
            depth: Some(images.depth),
            instances: images.instances,
            nocs: images.nocs,
            intrinsics,
            objects,
        })
    }

    /// The colour, depth, mask and (when present) coord images of frame `stem` in `dir`, each
    /// checked against the colour image's size.
    fn read_images(&self, dir: &Path, stem: &str) -> Result<FrameImages, DataError> {
        let file = |s: &str| dir.join(format!("{stem}_{s}"));
        let color_path = file("color.png");
        let (width, height, rgb) = read_rgb8(&color_path)?;
        let check = |path: &Path, w: usize, h: usize| {
            if (w, h) == (width, height) {
                Ok(())
            } else {
                Err(inconsistent(
                    path,
                    format!("{w}×{h} does not match the colour image's {width}×{height}"),
                ))
            }
        };
        let depth_path = file("depth.exr");
        let (dw, dh, mut depth) = read_exr_channel(&depth_path, &["Y", "R", "B", "G"])?;
        check(&depth_path, dw, dh)?;
        if self.subset == OmniSubset::Sope {
            depth
                .iter_mut()
                .filter(|d| **d > 1e3)
                .for_each(|d| *d = 0.0);
        }
        let mask_path = file("mask.exr");
        let (mw, mh, mask) = read_exr_channel(&mask_path, &["R", "Y", "G", "B"])?;
        check(&mask_path, mw, mh)?;
        let instances: Vec<u32> = mask
            .iter()
            .map(|v| (v * 255.0).clamp(0.0, 255.0) as u8 as u32)
            .collect();
        let coord_path = file("coord.png");
        let nocs = if coord_path.is_file() {
            let (cw, ch, c) = read_rgb8(&coord_path)?;
            check(&coord_path, cw, ch)?;
            Some(decode_coord(&c, &instances))
        } else {
            None
        };
        Ok(FrameImages {
            color_path,
            width,
            height,
            rgb,
            depth,
            instances,
            nocs,
        })
    }

    /// The object under `key` (`"<mask_id>_<oid>"`) of a frame's meta file.
    fn object(
        &self,
        meta_path: &Path,
        key: &str,
        o: &Value,
        images: &FrameImages,
    ) -> Result<ObjectRecord, DataError> {
        // The mask id is the key's prefix; `id` is a running index.
        let id = key
            .split('_')
            .next()
            .and_then(|p| p.parse::<u32>().ok())
            .ok_or_else(|| {
                inconsistent(
                    meta_path,
                    format!("object key '{key}' does not start with a mask id"),
                )
            })?;
        let oid = o["meta"]["oid"]
            .as_str()
            .ok_or_else(|| inconsistent(meta_path, format!("{key}: no 'meta.oid'")))?;
        let info = self.objects.get(oid).ok_or_else(|| {
            inconsistent(
                &self.meta_path,
                format!(
                    "object '{oid}' (used by {}) is not in the object metadata",
                    meta_path.display()
                ),
            )
        })?;
        let arr = |v: &Value, n: usize, what: &str| -> Result<Vec<f64>, DataError> {
            let a = v.as_array().filter(|a| a.len() == n).ok_or_else(|| {
                inconsistent(meta_path, format!("{key}: '{what}' is not {n} numbers"))
            })?;
            a.iter().map(|x| number(meta_path, x, what)).collect()
        };
        let q = arr(&o["quaternion_wxyz"], 4, "quaternion_wxyz")?;
        let t = arr(&o["translation"], 3, "translation")?;
        let scale = arr(&o["meta"]["scale"], 3, "scale")?;
        let q_norm = q.iter().map(|v| v * v).sum::<f64>().sqrt();
        if !(q_norm.is_finite() && (q_norm - 1.0).abs() <= ROTATION_TOLERANCE) {
            return Err(inconsistent(
                meta_path,
                format!("{key}: 'quaternion_wxyz' {q:?} is not a unit quaternion"),
            ));
        }
        let rotation: Matrix3<f64> =
            UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q[0], q[1], q[2], q[3]))
                .to_rotation_matrix()
                .into_inner();
        let size = Vector3::new(
            scale[0] * info.dimensions.x,
            scale[1] * info.dimensions.y,
            scale[2] * info.dimensions.z,
        );
        Ok(ObjectRecord {
            instance_id: id,
            class_id: o["meta"]["class_label"]
                .as_u64()
                .map(|v| id_u32(meta_path, "class_label", v as i64))
                .transpose()?
                .unwrap_or(info.class_label),
            class_name: o["meta"]["class_name"]
                .as_str()
                .map(str::to_string)
                .unwrap_or_else(|| info.class_name.clone()),
            instance_key: oid.to_string(),
            rotation,
            translation: Vector3::new(t[0], t[1], t[2]),
            size,
            nocs_scale: size.norm(),
            symmetry: info.symmetry,
            bbox: bbox_of(&images.instances, images.width, id),
        })
    }
}

/// The images of one Omni6DPose frame, all `width × height`.
struct FrameImages {
    color_path: PathBuf,
    width: usize,
    height: usize,
    rgb: Vec<u8>,
    /// Metres, 0 = none.
    depth: Vec<f32>,
    /// The mask's instance ids.
    instances: Vec<u32>,
    nocs: Option<Vec<[f32; 3]>>,
}

/// A JSON number of `path`'s field `what`.
fn number(path: &Path, v: &Value, what: &str) -> Result<f64, DataError> {
    v.as_f64()
        .ok_or_else(|| inconsistent(path, format!("'{what}' is not a number")))
}

/// The visible-mask box `[y1, x1, y2, x2]` (exclusive end) of instance `id`, NOCS's
/// `extract_bboxes`; `None` when it is not visible.
pub fn bbox_of(instances: &[u32], width: usize, id: u32) -> Option<[u32; 4]> {
    let mut b: Option<[u32; 4]> = None;
    for (i, v) in instances.iter().enumerate() {
        if *v != id {
            continue;
        }
        let (y, x) = ((i / width) as u32, (i % width) as u32);
        b = Some(match b {
            None => [y, x, y + 1, x + 1],
            Some([y1, x1, y2, x2]) => [y1.min(y), x1.min(x), y2.max(y + 1), x2.max(x + 1)],
        });
    }
    b
}

impl FrameSource for Omni6dPoseDataset {
    fn name(&self) -> String {
        "omni6dpose".into()
    }
    fn len(&self) -> usize {
        self.frames().len()
    }
    fn scene(&self, i: usize) -> String {
        self.frames()[i]
            .parent()
            .map(|p| p.display().to_string())
            .unwrap_or_default()
    }
    fn load(&self, i: usize) -> Result<FrameRecord, DataError> {
        Omni6dPoseDataset::load(self, &self.frames()[i].clone())
    }
}
