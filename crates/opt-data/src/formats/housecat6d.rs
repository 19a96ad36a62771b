//! HouseCat6D scene folders, read as AG-Pose's provider does: `rgb/XXXXXX.png`,
//! `depth/XXXXXX.png` (uint16 mm, 0 = none), `instance/XXXXXX.png` (ids, 0 = background; the
//! red channel of colour files), `labels/XXXXXX_label.pkl` (`class_ids`, `instance_ids`,
//! `bboxes`, `rotations`, `translations`, `gt_scales` metric sizes; `s = ‖gt_scales‖`),
//! `meta.txt` (`inst_id class_id classname-objname`) and `intrinsics.txt` (3×3 K).

use std::path::{Path, PathBuf};

use nalgebra::{Matrix3, Vector3};
use opt_geometry::Intrinsics;

use super::FrameSource;
use super::error::{DataError, check_objects, id_u32, id_u32_of_float, inconsistent, io, parse};
use super::image_io::{read_gray16, read_mask8, read_rgb8};
use crate::categories::HOUSECAT6D;
use crate::pickle::{ArrayData, PickleValue, read_pickle};
use crate::record::{FrameRecord, ObjectRecord};

/// One frame: scene folder and frame stem.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct HouseCatFrameId {
    /// Scene folder name.
    pub scene: String,
    /// Six-digit frame stem.
    pub frame: String,
}

/// A HouseCat6D root (a folder of scenes, or one scene folder).
#[derive(Debug, Clone)]
pub struct HouseCat6dDataset {
    scenes: Vec<PathBuf>,
    frames: Vec<HouseCatFrameId>,
}

impl HouseCat6dDataset {
    /// Lists the scenes (folders with an `rgb/` subfolder) and their frames.
    pub fn open(root: &Path) -> Result<Self, DataError> {
        let mut scenes: Vec<PathBuf> = if root.join("rgb").is_dir() {
            vec![root.to_path_buf()]
        } else {
            std::fs::read_dir(root)
                .map_err(|e| io(root, e))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.join("rgb").is_dir())
                .collect()
        };
        scenes.sort();
        let mut frames = Vec::new();
        for scene in &scenes {
            let rgb = scene.join("rgb");
            let mut stems: Vec<String> = std::fs::read_dir(&rgb)
                .map_err(|e| io(&rgb, e))?
                .filter_map(|e| e.ok())
                .filter_map(|e| {
                    e.file_name()
                        .to_str()?
                        .strip_suffix(".png")
                        .map(str::to_string)
                })
                .collect();
            stems.sort();
            let name = scene
                .file_name()
                .and_then(|n| n.to_str())
                .unwrap_or_default()
                .to_string();
            frames.extend(stems.into_iter().map(|frame| HouseCatFrameId {
                scene: name.clone(),
                frame,
            }));
        }
        Ok(Self { scenes, frames })
    }

    /// The frames, sorted by scene then frame.
    pub fn frames(&self) -> &[HouseCatFrameId] {
        &self.frames
    }

    fn scene_dir(&self, scene: &str) -> Option<&PathBuf> {
        self.scenes
            .iter()
            .find(|p| p.file_name().and_then(|n| n.to_str()) == Some(scene))
    }

    /// Loads one frame.
    pub fn load(&self, id: &HouseCatFrameId) -> Result<FrameRecord, DataError> {
        let dir = self
            .scene_dir(&id.scene)
            .ok_or_else(|| io(Path::new(&id.scene), "no such scene"))?;
        let color_path = dir.join("rgb").join(format!("{}.png", id.frame));
        let (width, height, rgb) = read_rgb8(&color_path)?;
        let depth_path = dir.join("depth").join(format!("{}.png", id.frame));
        let (dw, dh, depth) = read_gray16(&depth_path)?;
        let inst_path = dir.join("instance").join(format!("{}.png", id.frame));
        let (iw, ih, inst) = read_mask8(&inst_path)?;
        for (path, w, h) in [(&depth_path, dw, dh), (&inst_path, iw, ih)] {
            if (w, h) != (width, height) {
                return Err(inconsistent(
                    path,
                    format!("{w}×{h} does not match the colour image's {width}×{height}"),
                ));
            }
        }
        let intrinsics = read_intrinsics(&dir.join("intrinsics.txt"))?;
        let meta = read_meta(&dir.join("meta.txt"))?;
        let label = dir.join("labels").join(format!("{}_label.pkl", id.frame));
        let objects = read_label(&label, &meta)?;
        check_objects(&label, &objects)?;
        Ok(FrameRecord {
            dataset: "housecat6d".into(),
            scene: id.scene.clone(),
            frame: id.frame.clone(),
            color_path,
            width,
            height,
            rgb,
            depth: Some(depth.iter().map(|v| *v as f32 / 1000.0).collect()),
            instances: inst.iter().map(|v| *v as u32).collect(),
            nocs: None,
            intrinsics,
            objects,
        })
    }
}

/// `intrinsics.txt`: three rows of three numbers.
pub fn read_intrinsics(path: &Path) -> Result<Intrinsics, DataError> {
    let text = std::fs::read_to_string(path).map_err(|e| io(path, e))?;
    let values: Vec<f64> = text
        .split_whitespace()
        .map(|v| {
            v.parse::<f64>()
                .map_err(|_| parse(path, 1, format!("'{v}' is not a number")))
        })
        .collect::<Result<_, _>>()?;
    if values.len() != 9 {
        return Err(parse(
            path,
            1,
            format!("expected 9 numbers (3×3 K), found {}", values.len()),
        ));
    }
    Intrinsics::new(values[0], values[4], values[2], values[5])
        .map_err(|e| inconsistent(path, e.to_string()))
}

/// `meta.txt` lines: (instance id, class id, `classname-objname`).
pub fn read_meta(path: &Path) -> Result<Vec<(u32, u32, String)>, DataError> {
    let text = std::fs::read_to_string(path).map_err(|e| io(path, e))?;
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let parts: Vec<&str> = line.split_whitespace().collect();
        if parts.is_empty() {
            continue;
        }
        if parts.len() < 3 {
            return Err(parse(
                path,
                i + 1,
                format!("expected 'inst_id class_id name', found '{line}'"),
            ));
        }
        let num = |s: &str| {
            s.parse::<u32>()
                .map_err(|_| parse(path, i + 1, format!("'{s}' is not an integer")))
        };
        out.push((num(parts[0])?, num(parts[1])?, parts[2].to_string()));
    }
    Ok(out)
}

fn field<'a>(dict: &'a PickleValue, key: &str, path: &Path) -> Result<&'a PickleValue, DataError> {
    match dict {
        PickleValue::Dict(pairs) => pairs
            .iter()
            .find(|(k, _)| matches!(k, PickleValue::Str(s) if s == key))
            .map(|(_, v)| v)
            .ok_or_else(|| inconsistent(path, format!("label has no '{key}'"))),
        _ => Err(inconsistent(path, "label is not a dict")),
    }
}

fn numbers(v: &PickleValue, path: &Path, key: &str, n: usize) -> Result<Vec<f64>, DataError> {
    let values = match v {
        PickleValue::Array(a) => a.to_f64(),
        PickleValue::List(items) => items
            .iter()
            .map(|x| match x {
                PickleValue::Int(i) => Some(*i as f64),
                PickleValue::Float(f) => Some(*f),
                _ => None,
            })
            .collect(),
        _ => None,
    }
    .ok_or_else(|| inconsistent(path, format!("'{key}' is not numeric")))?;
    if values.len() != n {
        return Err(inconsistent(
            path,
            format!("'{key}' has {} values, expected {n}", values.len()),
        ));
    }
    Ok(values)
}

fn read_label(path: &Path, meta: &[(u32, u32, String)]) -> Result<Vec<ObjectRecord>, DataError> {
    let dict = read_pickle(path)?;
    let class_ids = match field(&dict, "class_ids", path)? {
        PickleValue::Array(a) => match &a.data {
            ArrayData::Int(v) => v.clone(),
            _ => return Err(inconsistent(path, "'class_ids' is not an integer array")),
        },
        other => {
            numbers(other, path, "class_ids", 0).map(|v| v.iter().map(|x| *x as i64).collect())?
        }
    };
    let n = class_ids.len();
    let inst = numbers(field(&dict, "instance_ids", path)?, path, "instance_ids", n)?;
    let rot = numbers(field(&dict, "rotations", path)?, path, "rotations", 9 * n)?;
    let tra = numbers(
        field(&dict, "translations", path)?,
        path,
        "translations",
        3 * n,
    )?;
    let sizes = numbers(field(&dict, "gt_scales", path)?, path, "gt_scales", 3 * n)?;
    let bboxes = numbers(field(&dict, "bboxes", path)?, path, "bboxes", 4 * n)?;
    (0..n)
        .map(|i| {
            let id = id_u32_of_float(path, "instance_ids", inst[i])?;
            let class_id = id_u32(path, "class_ids", class_ids[i])?;
            let category = HOUSECAT6D.by_id(class_id).ok_or_else(|| {
                inconsistent(path, format!("unknown HouseCat6D class {class_id}"))
            })?;
            let key = meta
                .iter()
                .find(|m| m.0 == id)
                .map(|m| m.2.clone())
                .ok_or_else(|| {
                    inconsistent(path, format!("instance {id} has no line in meta.txt"))
                })?;
            let size = Vector3::new(sizes[3 * i], sizes[3 * i + 1], sizes[3 * i + 2]);
            let b = &bboxes[4 * i..4 * i + 4];
            Ok(ObjectRecord {
                instance_id: id,
                class_id,
                class_name: category.name.to_string(),
                instance_key: key,
                rotation: Matrix3::from_row_slice(&rot[9 * i..9 * i + 9]),
                translation: Vector3::new(tra[3 * i], tra[3 * i + 1], tra[3 * i + 2]),
                size,
                nocs_scale: size.norm(),
                symmetry: category.symmetry.codes(true),
                bbox: Some([
                    id_u32_of_float(path, "bboxes", b[0])?,
                    id_u32_of_float(path, "bboxes", b[1])?,
                    id_u32_of_float(path, "bboxes", b[2])?,
                    id_u32_of_float(path, "bboxes", b[3])?,
                ]),
            })
        })
        .collect()
}

impl FrameSource for HouseCat6dDataset {
    fn name(&self) -> String {
        "housecat6d".into()
    }
    fn len(&self) -> usize {
        self.frames().len()
    }
    fn scene(&self, i: usize) -> String {
        self.frames()[i].scene.clone()
    }
    fn load(&self, i: usize) -> Result<FrameRecord, DataError> {
        HouseCat6dDataset::load(self, &self.frames()[i])
    }
}
