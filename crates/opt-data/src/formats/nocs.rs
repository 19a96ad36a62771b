//! NOCS CAMERA25 / REAL275 (and the synthetic scenes written in the REAL layout), read as the
//! reference loaders do (NOCS `dataset.py`, SPD `annotate_*`, DPDN/AG-Pose readers):
//!
//! - `XXXX_color.png` RGB; `XXXX_depth.png` uint16 mm (REAL) or the 3-channel CAMERA encoding
//!   (`G·256 + R`), `XXXX_composed.png` (CAMERA composed depth) preferred when present;
//! - `XXXX_mask.png` instance ids, 255 = background (the file's red channel for colour files);
//! - `XXXX_coord.png` NOCS: `x = R/255 − ½`, `y = G/255 − ½`, `z = ½ − B/255`;
//! - `XXXX_meta.txt` `inst_id class_id model` (REAL/synthetic) or `inst_id class_id synset
//!   model_id` (CAMERA); class 0 = distractor (skipped);
//! - ground truth from the SPD `XXXX_label.pkl`, else the synthetic `XXXX_gt.json`, else the
//!   NOCS results pickle `gts/<split>/results_<…>.pkl`.

use std::path::{Path, PathBuf};

use nalgebra::{Matrix3, Vector3};
use opt_geometry::Intrinsics;

use super::FrameSource;
use super::error::{DataError, check_objects, id_u32, inconsistent, io, parse};
use super::image_io::{decode_coord, read_mask8, read_rgb8};
use super::pickle_fields::{floats, ints, ints_exactly, split_srt};
use crate::categories::NOCS;
use crate::pickle::read_pickle;
use crate::record::{FrameRecord, ObjectRecord};

/// REAL275 intrinsics (hard-coded in the reference code).
pub const REAL_INTRINSICS: [f64; 4] = [591.0125, 590.16775, 322.525, 244.11084];
/// CAMERA25 intrinsics.
pub const CAMERA_INTRINSICS: [f64; 4] = [577.5, 577.5, 319.5, 239.5];

/// Which NOCS source a folder holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NocsSource {
    /// REAL275 (`Real/<split>/scene_*`).
    Real,
    /// CAMERA25 (`CAMERA/<split>/<5 digits>`).
    Camera,
    /// Synthetic scenes of `opt synth` (`<split>/scene_*`, `_gt.json`).
    Synthetic,
}

/// One frame of a NOCS dataset.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct NocsFrameId {
    /// Scene folder name.
    pub scene: String,
    /// Four-digit frame prefix.
    pub frame: String,
}

/// A split of a NOCS-format dataset.
#[derive(Debug, Clone)]
pub struct NocsDataset {
    source: NocsSource,
    split: String,
    split_dir: PathBuf,
    models_dir: PathBuf,
    gts_dir: PathBuf,
    frames: Vec<NocsFrameId>,
    /// Some frame of the split has a `_coord.png`: every frame must (a missing one is an error,
    /// not a frame without NOCS).
    has_coord: bool,
}

/// The files of a NOCS frame, by suffix: a frame is listed if any of them exists, so one whose
/// colour image is missing fails naming it instead of vanishing from the split.
const FRAME_FILES: [&str; 6] = [
    "_color.png",
    "_coord.png",
    "_depth.png",
    "_composed.png",
    "_mask.png",
    "_meta.txt",
];

impl NocsDataset {
    /// Opens a split under the dataset root (`root/Real/<split>`, `root/CAMERA/<split>` or, for
    /// synthetic scenes, `root/<split>`) and lists its frames (those with any of a frame's
    /// files: one that lacks its colour image or mask fails to load, naming the file).
    pub fn open(root: &Path, source: NocsSource, split: &str) -> Result<Self, DataError> {
        let split_dir = match source {
            NocsSource::Real => root.join("Real").join(split),
            NocsSource::Camera => root.join("CAMERA").join(split),
            NocsSource::Synthetic => root.join(split),
        };
        let (models_dir, gts_dir) = match source {
            NocsSource::Real => (
                root.join("obj_models").join(format!("real_{split}")),
                root.join("gts").join(format!("real_{split}")),
            ),
            NocsSource::Camera | NocsSource::Synthetic => (
                root.join("obj_models").join(split),
                root.join("gts").join(split),
            ),
        };
        let mut scenes: Vec<PathBuf> = std::fs::read_dir(&split_dir)
            .map_err(|e| io(&split_dir, e))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.is_dir())
            .collect();
        scenes.sort();
        let mut frames = Vec::new();
        let mut has_coord = false;
        for scene in scenes {
            let name = scene
                .file_name()
                .and_then(|n| n.to_str())
                .unwrap_or_default()
                .to_string();
            let files: Vec<String> = std::fs::read_dir(&scene)
                .map_err(|e| io(&scene, e))?
                .filter_map(|e| e.ok()?.file_name().to_str().map(str::to_string))
                .collect();
            has_coord |= files.iter().any(|f| f.ends_with("_coord.png"));
            let mut ids: Vec<String> = files
                .iter()
                .filter_map(|f| {
                    FRAME_FILES
                        .iter()
                        .find_map(|suffix| f.strip_suffix(suffix))
                        .map(str::to_string)
                })
                .collect();
            ids.sort();
            ids.dedup();
            frames.extend(ids.into_iter().map(|frame| NocsFrameId {
                scene: name.clone(),
                frame,
            }));
        }
        Ok(Self {
            source,
            split: split.to_string(),
            split_dir,
            models_dir,
            gts_dir,
            frames,
            has_coord,
        })
    }

    /// Opens a split as [`NocsDataset::open`] but takes the frames from a NOCS/SPD list file
    /// (`test_list.txt`, `train_list_all.txt`, …): one frame per line, `<split>/<scene>/<frame>`
    /// (optionally prefixed by `Real/` or `CAMERA/`). A line naming a frame without a colour
    /// image is an error naming the list and the line.
    pub fn open_list(
        root: &Path,
        source: NocsSource,
        split: &str,
        list: &Path,
    ) -> Result<Self, DataError> {
        let mut ds = Self::open(root, source, split)?;
        let text = std::fs::read_to_string(list).map_err(|e| io(list, e))?;
        let mut frames = Vec::new();
        for (i, line) in text.lines().enumerate() {
            let line = line.trim();
            if line.is_empty() {
                continue;
            }
            let parts: Vec<&str> = line.split('/').filter(|p| !p.is_empty()).collect();
            if parts.len() < 2 {
                return Err(parse(
                    list,
                    i + 1,
                    format!("expected '<split>/<scene>/<frame>', found '{line}'"),
                ));
            }
            let id = NocsFrameId {
                scene: parts[parts.len() - 2].to_string(),
                frame: parts[parts.len() - 1].to_string(),
            };
            if !ds
                .split_dir
                .join(&id.scene)
                .join(format!("{}_color.png", id.frame))
                .is_file()
            {
                return Err(parse(
                    list,
                    i + 1,
                    format!(
                        "frame '{line}' has no colour image in {}",
                        ds.split_dir.display()
                    ),
                ));
            }
            frames.push(id);
        }
        ds.frames = frames;
        Ok(ds)
    }

    /// The frames, sorted by scene then frame.
    pub fn frames(&self) -> &[NocsFrameId] {
        &self.frames
    }

    /// The annotated instances of a frame from its meta file alone: `(model, instance id)`.
    pub fn meta_instances(&self, id: &NocsFrameId) -> Result<Vec<(String, u32)>, DataError> {
        let path = self
            .split_dir
            .join(&id.scene)
            .join(format!("{}_meta.txt", id.frame));
        Ok(read_meta(&path, self.source)?
            .into_iter()
            .filter(|m| m.class_id != 0)
            .map(|m| (m.model, m.instance_id))
            .collect())
    }

    fn dataset_name(&self) -> &'static str {
        match self.source {
            NocsSource::Real => "nocs_real",
            NocsSource::Camera => "nocs_camera",
            NocsSource::Synthetic => "synthetic",
        }
    }

    /// Loads one frame.
    pub fn load(&self, id: &NocsFrameId) -> Result<FrameRecord, DataError> {
        let base = self.split_dir.join(&id.scene);
        let file = |suffix: &str| base.join(format!("{}_{suffix}", id.frame));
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
        let depth = self.read_depth(&base, &id.frame)?;
        if let Some((path, w, h, _)) = &depth {
            check(path, *w, *h)?;
        }
        let mask_path = file("mask.png");
        let (mw, mh, mask) = read_mask8(&mask_path)?;
        check(&mask_path, mw, mh)?;
        let instances: Vec<u32> = mask
            .iter()
            .map(|v| if *v == 255 { 0 } else { *v as u32 })
            .collect();
        let coord_path = file("coord.png");
        let nocs = if coord_path.is_file() {
            let (cw, ch, c) = read_rgb8(&coord_path)?;
            check(&coord_path, cw, ch)?;
            Some(decode_coord(&c, &instances))
        } else if self.has_coord {
            return Err(io(
                &coord_path,
                "no such file, though the split's other frames have their NOCS maps",
            ));
        } else {
            None
        };
        let meta_path = file("meta.txt");
        let meta = read_meta(&meta_path, self.source)?;
        let (objects, intrinsics) = self.ground_truth(&base, id, &meta)?;
        for o in &objects {
            if !meta.iter().any(|m| m.instance_id == o.instance_id) {
                return Err(inconsistent(
                    &meta_path,
                    format!("no line for annotated instance {}", o.instance_id),
                ));
            }
        }
        Ok(FrameRecord {
            dataset: self.dataset_name().to_string(),
            scene: id.scene.clone(),
            frame: id.frame.clone(),
            color_path,
            width,
            height,
            rgb,
            depth: depth.map(|(_, _, _, d)| d),
            instances,
            nocs,
            intrinsics,
            objects,
        })
    }

    fn read_depth(&self, base: &Path, frame: &str) -> Result<Option<DepthFile>, DataError> {
        let composed = base.join(format!("{frame}_composed.png"));
        let plain = base.join(format!("{frame}_depth.png"));
        let path = if composed.is_file() { composed } else { plain };
        if !path.is_file() {
            return Err(io(&path, "no such file"));
        }
        let img = image::ImageReader::open(&path)
            .map_err(|e| io(&path, e))?
            .decode()
            .map_err(|e| DataError::Image {
                path: path.clone(),
                message: format!("cannot decode: {e}"),
            })?;
        let (w, h) = (img.width() as usize, img.height() as usize);
        let mm: Vec<u16> = match img {
            image::DynamicImage::ImageLuma16(g) => g.into_raw(),
            image::DynamicImage::ImageRgb8(c) => c
                .pixels()
                .map(|p| p.0[1] as u16 * 256 + p.0[0] as u16)
                .collect(),
            image::DynamicImage::ImageRgba8(c) => c
                .pixels()
                .map(|p| p.0[1] as u16 * 256 + p.0[0] as u16)
                .collect(),
            other => {
                return Err(DataError::Image {
                    path,
                    message: format!(
                        "depth must be 16-bit grey or 8-bit 3-channel, found {:?}",
                        other.color()
                    ),
                });
            }
        };
        Ok(Some((
            path,
            w,
            h,
            mm.iter().map(|v| *v as f32 / 1000.0).collect(),
        )))
    }

    fn ground_truth(
        &self,
        base: &Path,
        id: &NocsFrameId,
        meta: &[MetaLine],
    ) -> Result<(Vec<ObjectRecord>, Intrinsics), DataError> {
        let fixed = |k: [f64; 4]| Intrinsics::new(k[0], k[1], k[2], k[3]).expect("valid constants");
        let default_k = match self.source {
            NocsSource::Camera => fixed(CAMERA_INTRINSICS),
            _ => fixed(REAL_INTRINSICS),
        };
        let label = base.join(format!("{}_label.pkl", id.frame));
        if label.is_file() {
            let objects = Self::objects_from_label(&label, meta)?;
            check_objects(&label, &objects)?;
            return Ok((objects, default_k));
        }
        let gt_json = base.join(format!("{}_gt.json", id.frame));
        if gt_json.is_file() {
            let (objects, k) = from_gt_json(&gt_json, meta)?;
            check_objects(&gt_json, &objects)?;
            return Ok((objects, k));
        }
        let prefix = match self.source {
            NocsSource::Real => format!("real_{}", self.split),
            _ => self.split.clone(),
        };
        let gts = self
            .gts_dir
            .join(format!("results_{prefix}_{}_{}.pkl", id.scene, id.frame));
        if gts.is_file() {
            let objects = objects_from_results(&gts, meta)?;
            check_objects(&gts, &objects)?;
            return Ok((objects, default_k));
        }
        Err(io(
            &label,
            format!(
                "no ground truth: neither this label nor {} nor {}",
                gt_json.display(),
                gts.display()
            ),
        ))
    }

    fn objects_from_label(path: &Path, meta: &[MetaLine]) -> Result<Vec<ObjectRecord>, DataError> {
        let dict = read_pickle(path)?;
        let field = |name: &str| {
            dict.get(name)
                .ok_or_else(|| inconsistent(path, format!("label has no '{name}'")))
        };
        let class_ids = ints(field("class_ids")?, path, "class_ids")?;
        let instance_ids = ints(field("instance_ids")?, path, "instance_ids")?;
        let n = class_ids.len();
        let rotations = floats(field("rotations")?, path, "rotations", n * 9)?;
        let translations = floats(field("translations")?, path, "translations", n * 3)?;
        let scales = floats(field("scales")?, path, "scales", n)?;
        let size = floats(field("size")?, path, "size", n * 3)?;
        let bboxes = dict
            .get("bboxes")
            .map(|b| ints_exactly(b, path, "bboxes", n * 4))
            .transpose()?;
        let handles = dict
            .get("handle_visibility")
            .map(|h| ints_exactly(h, path, "handle_visibility", n))
            .transpose()?;
        (0..n)
            .map(|i| {
                let inst = instance_ids
                    .get(i)
                    .copied()
                    .ok_or_else(|| inconsistent(path, "fewer instance_ids than class_ids"))?;
                let inst = id_u32(path, "instance_ids", inst)?;
                let unit = Vector3::new(size[i * 3], size[i * 3 + 1], size[i * 3 + 2]);
                let model = meta
                    .iter()
                    .find(|m| m.instance_id == inst)
                    .map(|m| m.model.clone())
                    .unwrap_or_default();
                Ok(NocsObject {
                    instance_id: inst,
                    class_id: nocs_class_id(path, "class_ids", class_ids[i])?,
                    model,
                    rotation: Matrix3::from_row_slice(&rotations[i * 9..i * 9 + 9]),
                    translation: Vector3::new(
                        translations[i * 3],
                        translations[i * 3 + 1],
                        translations[i * 3 + 2],
                    ),
                    size: unit * scales[i],
                    nocs_scale: scales[i],
                    handle_visible: handles.as_ref().is_none_or(|h| h[i] != 0),
                    bbox: bboxes
                        .as_ref()
                        .map(|b| bbox_in(path, &b[i * 4..i * 4 + 4]))
                        .transpose()?,
                }
                .record())
            })
            .collect()
    }

    /// The mesh file of a model in NOCS coordinates, when the dataset ships it: REAL and
    /// synthetic `obj_models/<split>/<model>.obj`, CAMERA `obj_models/<split>/<synset>/<model_id>/
    /// model.obj` (ShapeNet; the model name is `synset/model_id`).
    pub fn model_mesh_path(&self, model: &str) -> Option<PathBuf> {
        let path = match self.source {
            NocsSource::Camera => self.models_dir.join(model).join("model.obj"),
            _ => self.models_dir.join(format!("{model}.obj")),
        };
        path.is_file().then_some(path)
    }

    /// Metric extents of a model from `obj_models` (REAL/synthetic: metric `.txt`; CAMERA:
    /// `bbox.txt` of the unit-diagonal box, returned as unit extents).
    pub fn model_extent(&self, model: &str) -> Result<Vector3<f64>, DataError> {
        let path = match self.source {
            NocsSource::Camera => self.models_dir.join(model).join("bbox.txt"),
            _ => self.models_dir.join(format!("{model}.txt")),
        };
        let text = std::fs::read_to_string(&path).map_err(|e| io(&path, e))?;
        let rows: Vec<Vec<f64>> = text
            .lines()
            .filter(|l| !l.trim().is_empty())
            .enumerate()
            .map(|(i, l)| {
                l.split_whitespace()
                    .map(|v| {
                        v.parse::<f64>()
                            .map_err(|_| parse(&path, i + 1, format!("'{v}' is not a number")))
                    })
                    .collect()
            })
            .collect::<Result<_, _>>()?;
        match (self.source, rows.as_slice()) {
            (NocsSource::Camera, [max, min, ..]) if max.len() == 3 && min.len() == 3 => Ok(
                Vector3::new(max[0] - min[0], max[1] - min[1], max[2] - min[2]),
            ),
            (_, [e, ..]) if e.len() == 3 => Ok(Vector3::new(e[0], e[1], e[2])),
            _ => Err(parse(&path, 1, "expected three extents")),
        }
    }
}

/// A decoded depth file: its path, width, height and metres.
type DepthFile = (PathBuf, usize, usize, Vec<f32>);

/// One line of a NOCS meta file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct MetaLine {
    /// Mask value.
    pub instance_id: u32,
    /// Class id (0 = distractor).
    pub class_id: u32,
    /// Model name (CAMERA: `synset/model_id`).
    pub model: String,
}

/// Reads a meta file; a line that does not fit the layout is an error naming it.
pub fn read_meta(path: &Path, source: NocsSource) -> Result<Vec<MetaLine>, DataError> {
    let text = std::fs::read_to_string(path).map_err(|e| io(path, e))?;
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let parts: Vec<&str> = line.split_whitespace().collect();
        if parts.is_empty() {
            continue;
        }
        let expected = if source == NocsSource::Camera { 4 } else { 3 };
        if parts.len() < expected {
            return Err(parse(
                path,
                i + 1,
                format!(
                    "expected {expected} fields, found {}: '{line}'",
                    parts.len()
                ),
            ));
        }
        let num = |s: &str, what: &str| {
            s.parse::<u32>()
                .map_err(|_| parse(path, i + 1, format!("{what} '{s}' is not an integer")))
        };
        let model = if source == NocsSource::Camera {
            format!("{}/{}", parts[2], parts[3])
        } else {
            parts[2].to_string()
        };
        out.push(MetaLine {
            instance_id: num(parts[0], "instance id")?,
            class_id: num(parts[1], "class id")?,
            model,
        });
    }
    Ok(out)
}

/// A NOCS class id (1–6, `categories::NOCS`) of a ground-truth file's `what` field: any other
/// value is an error naming the file, not a class of its own.
fn nocs_class_id(path: &Path, what: &str, v: i64) -> Result<u32, DataError> {
    let id = id_u32(path, what, v)?;
    match NOCS.by_id(id) {
        Some(_) => Ok(id),
        None => Err(inconsistent(
            path,
            format!(
                "'{what}' value {id} is not a NOCS category ({})",
                NOCS.categories
                    .iter()
                    .map(|c| format!("{} {}", c.id, c.name))
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        )),
    }
}

/// One object as a NOCS ground-truth file gives it (`class_id` checked by [`nocs_class_id`]);
/// [`NocsObject::record`] adds the class's name and symmetry.
struct NocsObject {
    instance_id: u32,
    class_id: u32,
    model: String,
    rotation: Matrix3<f64>,
    translation: Vector3<f64>,
    size: Vector3<f64>,
    nocs_scale: f64,
    handle_visible: bool,
    bbox: Option<[u32; 4]>,
}

impl NocsObject {
    fn record(self) -> ObjectRecord {
        let category = NOCS.by_id(self.class_id);
        ObjectRecord {
            instance_id: self.instance_id,
            class_id: self.class_id,
            class_name: category
                .map(|c| c.name.to_string())
                .unwrap_or_else(|| format!("class_{}", self.class_id)),
            instance_key: self.model,
            rotation: self.rotation,
            translation: self.translation,
            size: self.size,
            nocs_scale: self.nocs_scale,
            symmetry: category
                .map(|c| c.symmetry.codes(self.handle_visible))
                .unwrap_or(opt_geometry::SymmetryCodes::NONE),
            bbox: self.bbox,
        }
    }
}

/// A `[y1, x1, y2, x2]` box of non-negative pixel coordinates.
fn bbox_in(path: &Path, v: &[i64]) -> Result<[u32; 4], DataError> {
    let c = |i: usize| id_u32(path, "bboxes", v[i]);
    Ok([c(0)?, c(1)?, c(2)?, c(3)?])
}

fn objects_from_results(path: &Path, meta: &[MetaLine]) -> Result<Vec<ObjectRecord>, DataError> {
    let dict = read_pickle(path)?;
    let field = |name: &str| {
        dict.get(name)
            .ok_or_else(|| inconsistent(path, format!("results have no '{name}'")))
    };
    let class_ids = ints(field("gt_class_ids")?, path, "gt_class_ids")?;
    let n = class_ids.len();
    let rts = floats(field("gt_RTs")?, path, "gt_RTs", n * 16)?;
    let scales = floats(field("gt_scales")?, path, "gt_scales", n * 3)?;
    let bboxes = ints(field("gt_bboxes")?, path, "gt_bboxes")?;
    let handles = dict
        .get("gt_handle_visibility")
        .map(|h| ints_exactly(h, path, "gt_handle_visibility", n))
        .transpose()?;
    let annotated: Vec<&MetaLine> = meta.iter().filter(|m| m.class_id != 0).collect();
    if annotated.len() != n {
        return Err(inconsistent(
            path,
            format!(
                "{n} objects but the meta file lists {} annotated instances",
                annotated.len()
            ),
        ));
    }
    (0..n)
        .map(|i| {
            let (r, t, s) = split_srt(&rts[i * 16..i * 16 + 16]);
            let unit = Vector3::new(scales[i * 3], scales[i * 3 + 1], scales[i * 3 + 2]);
            Ok(NocsObject {
                instance_id: annotated[i].instance_id,
                class_id: nocs_class_id(path, "gt_class_ids", class_ids[i])?,
                model: annotated[i].model.clone(),
                rotation: r,
                translation: t,
                size: unit * s,
                nocs_scale: s,
                handle_visible: handles.as_ref().is_none_or(|h| h[i] != 0),
                // The reference's results pickles keep fewer boxes than objects in some
                // frames; a missing box is no box.
                bbox: bboxes
                    .get(i * 4..i * 4 + 4)
                    .map(|b| bbox_in(path, b))
                    .transpose()?,
            }
            .record())
        })
        .collect()
}

fn from_gt_json(
    path: &Path,
    meta: &[MetaLine],
) -> Result<(Vec<ObjectRecord>, Intrinsics), DataError> {
    let text = std::fs::read_to_string(path).map_err(|e| io(path, e))?;
    let v: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| parse(path, e.line(), e.to_string()))?;
    let num = |x: &serde_json::Value, what: &str| {
        x.as_f64()
            .ok_or_else(|| inconsistent(path, format!("'{what}' is not a number")))
    };
    let k = &v["intrinsics"];
    let intrinsics = Intrinsics::new(
        num(&k["fx"], "fx")?,
        num(&k["fy"], "fy")?,
        num(&k["cx"], "cx")?,
        num(&k["cy"], "cy")?,
    )
    .map_err(|e| inconsistent(path, e.to_string()))?;
    let vec3 = |x: &serde_json::Value, what: &str| -> Result<Vector3<f64>, DataError> {
        let a = x
            .as_array()
            .filter(|a| a.len() == 3)
            .ok_or_else(|| inconsistent(path, format!("'{what}' is not 3 numbers")))?;
        Ok(Vector3::new(
            num(&a[0], what)?,
            num(&a[1], what)?,
            num(&a[2], what)?,
        ))
    };
    let mut objects = Vec::new();
    for o in v["objects"]
        .as_array()
        .ok_or_else(|| inconsistent(path, "no 'objects' list"))?
    {
        let class_id = o["class_id"]
            .as_u64()
            .and_then(|v| u32::try_from(v).ok())
            .ok_or_else(|| inconsistent(path, "object without a class_id in 0..2³²"))?;
        if class_id == 0 {
            continue;
        }
        let class_id = nocs_class_id(path, "class_id", class_id.into())?;
        let inst = o["instance_id"]
            .as_u64()
            .and_then(|v| u32::try_from(v).ok())
            .ok_or_else(|| inconsistent(path, "object without an instance_id in 0..2³²"))?;
        let rows = o["rotation"]
            .as_array()
            .filter(|r| r.len() == 3)
            .ok_or_else(|| inconsistent(path, "'rotation' is not 3×3"))?;
        let mut r = Matrix3::zeros();
        for (i, row) in rows.iter().enumerate() {
            let row = vec3(row, "rotation")?;
            for j in 0..3 {
                r[(i, j)] = row[j];
            }
        }
        let bbox = o["bbox_y1x1y2x2"]
            .as_array()
            .map(|b| {
                let g = |i: usize| {
                    b.get(i)
                        .and_then(|x| x.as_u64())
                        .and_then(|v| u32::try_from(v).ok())
                        .ok_or_else(|| {
                            inconsistent(path, "'bbox_y1x1y2x2' is not 4 pixel coordinates")
                        })
                };
                Ok::<_, DataError>([g(0)?, g(1)?, g(2)?, g(3)?])
            })
            .transpose()?;
        let model = o["model_name"]
            .as_str()
            .map(str::to_string)
            .or_else(|| {
                meta.iter()
                    .find(|m| m.instance_id == inst)
                    .map(|m| m.model.clone())
            })
            .unwrap_or_default();
        let handle = o["handle_visibility"].as_u64().unwrap_or(1) != 0;
        objects.push(
            NocsObject {
                instance_id: inst,
                class_id,
                model,
                rotation: r,
                translation: vec3(&o["translation"], "translation")?,
                size: vec3(&o["metric_size"], "metric_size")?,
                nocs_scale: num(&o["scale"], "scale")?,
                handle_visible: handle,
                bbox,
            }
            .record(),
        );
    }
    Ok((objects, intrinsics))
}

impl FrameSource for NocsDataset {
    fn name(&self) -> String {
        "nocs".into()
    }
    fn len(&self) -> usize {
        self.frames().len()
    }
    fn scene(&self, i: usize) -> String {
        self.frames()[i].scene.clone()
    }
    fn load(&self, i: usize) -> Result<FrameRecord, DataError> {
        NocsDataset::load(self, &self.frames()[i])
    }
    fn frame_key(&self, i: usize) -> Result<(String, String), DataError> {
        let f = &self.frames()[i];
        Ok((f.scene.clone(), f.frame.clone()))
    }
    /// The model's NOCS-space mesh (`obj_models`) times the object's NOCS scale, in mm;
    /// continuous symmetry about y for the classes symmetric about it (not the mug: the model
    /// has its handle).
    fn object_model(
        &self,
        i: usize,
        key: &str,
    ) -> Result<Option<crate::formats::ObjectModel>, DataError> {
        let Some(path) = self.model_mesh_path(key) else {
            return Ok(None);
        };
        let frame = FrameSource::load(self, i)?;
        let Some(object) = frame.objects.iter().find(|o| o.instance_key == key) else {
            return Ok(None);
        };
        let mesh = crate::formats::read_obj(&path)?;
        let mm = object.nocs_scale * 1000.0;
        let vertices: Vec<_> = mesh.vertices.iter().map(|p| p * mm).collect();
        let mut info = crate::formats::ModelInfo::of_vertices(&vertices);
        if crate::categories::NOCS
            .by_name(&object.class_name)
            .is_some_and(|c| c.symmetry == crate::categories::Symmetry::ContinuousY)
        {
            info.symmetries_continuous
                .push((nalgebra::Vector3::y(), nalgebra::Vector3::zeros()));
        }
        Ok(Some(crate::formats::ObjectModel {
            vertices,
            faces: mesh.faces,
            info,
        }))
    }
    fn instances(&self, i: usize) -> Result<Vec<(String, u32)>, DataError> {
        self.meta_instances(&self.frames()[i])
    }
}
