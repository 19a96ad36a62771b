//! BOP scenes (Toyota-Light and the other BOP datasets): `scene_gt.json` (`cam_R_m2c`,
//! `cam_t_m2c` in mm, `obj_id`), `scene_camera.json` (`cam_K`, `depth_scale`: depth·scale =
//! mm), `scene_gt_info.json` (`bbox_visib` `[x, y, w, h]`, `w = x_max − x_min`),
//! `rgb/`, `depth/`, `mask_visib/{im}_{gt}.png`, and `models/models_info.json` (diameter,
//! extents, symmetries) with the PLY models.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use nalgebra::{Matrix3, Matrix4, Vector3};
use opt_geometry::{AxisSymmetry, Intrinsics, SymmetryCodes};
use serde_json::Value;

use super::FrameSource;
use super::error::{DataError, check_objects, inconsistent, io, parse};
use super::image_io::{read_gray16, read_mask8, read_rgb8};
use crate::record::{FrameRecord, ObjectRecord};

/// One model's `models_info.json` entry (millimetres).
#[derive(Debug, Clone, PartialEq)]
pub struct ModelInfo {
    /// Largest distance between two vertices (mm).
    pub diameter: f64,
    /// Minimum corner (mm).
    pub min: Vector3<f64>,
    /// Extent (mm).
    pub size: Vector3<f64>,
    /// Discrete symmetries as 4×4 transforms (translation in mm).
    pub symmetries_discrete: Vec<Matrix4<f64>>,
    /// Continuous symmetries: axis and offset (mm).
    pub symmetries_continuous: Vec<(Vector3<f64>, Vector3<f64>)>,
}

impl ModelInfo {
    /// Per-axis symmetry codes where the symmetries are rotations about a principal axis
    /// (90° → four-fold, 180° → two-fold, continuous → continuous); other symmetries (kept in
    /// the raw lists for the BOP metrics) are not representable as codes.
    pub fn symmetry_codes(&self) -> SymmetryCodes {
        let mut axes = [AxisSymmetry::None; 3];
        for (axis, _) in &self.symmetries_continuous {
            if let Some(a) = principal_axis(axis) {
                axes[a] = AxisSymmetry::Continuous;
            }
        }
        for m in &self.symmetries_discrete {
            let r = m.fixed_view::<3, 3>(0, 0).into_owned();
            for a in 0..3 {
                if (r[(a, a)] - 1.0).abs() > 1e-6 || axes[a] == AxisSymmetry::Continuous {
                    continue;
                }
                let (i, j) = ((a + 1) % 3, (a + 2) % 3);
                let (c, s) = (r[(i, i)], r[(j, i)]);
                let code = if (c + 1.0).abs() < 1e-6 && s.abs() < 1e-6 {
                    AxisSymmetry::TwoFold
                } else if c.abs() < 1e-6 && (s.abs() - 1.0).abs() < 1e-6 {
                    AxisSymmetry::FourFold
                } else {
                    continue;
                };
                if axes[a] != AxisSymmetry::FourFold {
                    axes[a] = code;
                }
            }
        }
        SymmetryCodes(axes)
    }
}

impl ModelInfo {
    /// The entry BOP would write for a model without symmetries: the largest distance between
    /// two vertices and the tight box (the mesh's unit). Quadratic in the vertex count.
    pub fn of_vertices(vertices: &[Vector3<f64>]) -> Self {
        let mut min = Vector3::repeat(f64::INFINITY);
        let mut max = Vector3::repeat(f64::NEG_INFINITY);
        for v in vertices {
            min = min.inf(v);
            max = max.sup(v);
        }
        let mut diameter: f64 = 0.0;
        for (i, a) in vertices.iter().enumerate() {
            for b in &vertices[i + 1..] {
                diameter = diameter.max((a - b).norm_squared());
            }
        }
        if vertices.is_empty() {
            min = Vector3::zeros();
            max = Vector3::zeros();
        }
        Self {
            diameter: diameter.sqrt(),
            min,
            size: max - min,
            symmetries_discrete: Vec::new(),
            symmetries_continuous: Vec::new(),
        }
    }
}

/// A 3-D object model for the pose-error metrics: vertices and triangles in millimetres, with
/// its `models_info.json` entry.
#[derive(Debug, Clone)]
pub struct ObjectModel {
    /// Vertices in the object frame (mm).
    pub vertices: Vec<Vector3<f64>>,
    /// Triangles as vertex indices.
    pub faces: Vec<[u32; 3]>,
    /// Diameter, box and symmetries (mm).
    pub info: ModelInfo,
}

fn principal_axis(v: &Vector3<f64>) -> Option<usize> {
    let n = v.norm();
    (0..3).find(|&a| n > 0.0 && (v[a].abs() / n - 1.0).abs() < 1e-6)
}

fn read_json(path: &Path) -> Result<Value, DataError> {
    let text = std::fs::read_to_string(path).map_err(|e| io(path, e))?;
    serde_json::from_str(&text).map_err(|e| parse(path, e.line(), e.to_string()))
}

fn numbers(v: &Value, n: usize, path: &Path, what: &str) -> Result<Vec<f64>, DataError> {
    let a = v
        .as_array()
        .filter(|a| a.len() == n)
        .ok_or_else(|| inconsistent(path, format!("'{what}' is not {n} numbers")))?;
    a.iter()
        .map(|x| {
            x.as_f64()
                .ok_or_else(|| inconsistent(path, format!("'{what}' holds a non-number")))
        })
        .collect()
}

/// Reads `models_info.json`: object id → info.
pub fn read_models_info(path: &Path) -> Result<BTreeMap<u32, ModelInfo>, DataError> {
    let v = read_json(path)?;
    let obj = v
        .as_object()
        .ok_or_else(|| inconsistent(path, "not an object"))?;
    obj.iter()
        .map(|(id, m)| {
            let oid: u32 = id
                .parse()
                .map_err(|_| inconsistent(path, format!("object id '{id}' is not an integer")))?;
            let num = |k: &str| {
                m[k].as_f64()
                    .ok_or_else(|| inconsistent(path, format!("object {id}: no '{k}'")))
            };
            let discrete = match m.get("symmetries_discrete") {
                Some(list) => list
                    .as_array()
                    .ok_or_else(|| inconsistent(path, "'symmetries_discrete' is not a list"))?
                    .iter()
                    .map(|t| {
                        numbers(t, 16, path, "symmetries_discrete")
                            .map(|v| Matrix4::from_row_slice(&v))
                    })
                    .collect::<Result<_, _>>()?,
                None => Vec::new(),
            };
            let continuous = match m.get("symmetries_continuous") {
                Some(list) => list
                    .as_array()
                    .ok_or_else(|| inconsistent(path, "'symmetries_continuous' is not a list"))?
                    .iter()
                    .map(|s| {
                        let a = numbers(&s["axis"], 3, path, "axis")?;
                        let o = numbers(&s["offset"], 3, path, "offset")?;
                        let norm = (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt();
                        // A zero axis defines no rotation: the BOP metrics would sample the
                        // identity only and score every error as perfect.
                        if !(norm.is_finite() && norm > 1e-9) {
                            return Err(inconsistent(
                                path,
                                format!("object {oid}: continuous symmetry axis {a:?} is not a direction"),
                            ));
                        }
                        Ok((
                            Vector3::new(a[0], a[1], a[2]),
                            Vector3::new(o[0], o[1], o[2]),
                        ))
                    })
                    .collect::<Result<_, DataError>>()?,
                None => Vec::new(),
            };
            Ok((
                oid,
                ModelInfo {
                    diameter: num("diameter")?,
                    min: Vector3::new(num("min_x")?, num("min_y")?, num("min_z")?),
                    size: Vector3::new(num("size_x")?, num("size_y")?, num("size_z")?),
                    symmetries_discrete: discrete,
                    symmetries_continuous: continuous,
                },
            ))
        })
        .collect()
}

/// One BOP scene folder.
#[derive(Debug, Clone)]
pub struct BopScene {
    dir: PathBuf,
    models_dir: PathBuf,
    models: BTreeMap<u32, ModelInfo>,
    gt: Value,
    camera: Value,
    gt_info: Option<Value>,
    frames: Vec<u32>,
}

impl BopScene {
    /// Opens `scene_dir` with the models of `models_dir` (`models_info.json`).
    pub fn open(scene_dir: &Path, models_dir: &Path) -> Result<Self, DataError> {
        let models = read_models_info(&models_dir.join("models_info.json"))?;
        let gt_path = scene_dir.join("scene_gt.json");
        let gt = read_json(&gt_path)?;
        let camera = read_json(&scene_dir.join("scene_camera.json"))?;
        let info_path = scene_dir.join("scene_gt_info.json");
        let gt_info = info_path
            .is_file()
            .then(|| read_json(&info_path))
            .transpose()?;
        let mut frames: Vec<u32> = gt
            .as_object()
            .ok_or_else(|| inconsistent(&gt_path, "not an object"))?
            .keys()
            .map(|k| {
                k.parse().map_err(|_| {
                    inconsistent(&gt_path, format!("image id '{k}' is not an integer"))
                })
            })
            .collect::<Result<_, _>>()?;
        frames.sort_unstable();
        Ok(Self {
            dir: scene_dir.to_path_buf(),
            models_dir: models_dir.to_path_buf(),
            models,
            gt,
            camera,
            gt_info,
            frames,
        })
    }

    /// Image ids, ascending.
    pub fn frames(&self) -> &[u32] {
        &self.frames
    }

    /// The models' info.
    pub fn models(&self) -> &BTreeMap<u32, ModelInfo> {
        &self.models
    }

    /// The scene's id: its folder name (`000001`).
    pub fn scene_id(&self) -> String {
        self.dir
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default()
    }

    /// Object `obj_id`'s model: `models/obj_XXXXXX.ply` (or `.obj`) with its `models_info.json`
    /// entry.
    pub fn object_model(&self, obj_id: u32) -> Result<ObjectModel, DataError> {
        let info_path = self.models_dir.join("models_info.json");
        let info = self.models.get(&obj_id).cloned().ok_or_else(|| {
            inconsistent(
                &info_path,
                format!("object {obj_id} is not in models_info.json"),
            )
        })?;
        let mesh = super::read_mesh(&super::model_file(
            &self.models_dir,
            &format!("obj_{obj_id:06}"),
        ))?;
        Ok(ObjectModel {
            vertices: mesh.vertices,
            faces: mesh.faces,
            info,
        })
    }

    /// Loads image `im`; object `k` of `scene_gt` has instance id `k + 1` in the record (0 stays
    /// background).
    pub fn load(&self, im: u32) -> Result<FrameRecord, DataError> {
        let key = im.to_string();
        let rgb_png = self.dir.join("rgb").join(format!("{im:06}.png"));
        let color_path = if rgb_png.is_file() {
            rgb_png
        } else {
            self.dir.join("rgb").join(format!("{im:06}.jpg"))
        };
        let (width, height, rgb) = read_rgb8(&color_path)?;
        let cam_path = self.dir.join("scene_camera.json");
        let cam = &self.camera[&key];
        let k = numbers(&cam["cam_K"], 9, &cam_path, "cam_K")?;
        let intrinsics = Intrinsics::new(k[0], k[4], k[2], k[5])
            .map_err(|e| inconsistent(&cam_path, e.to_string()))?;
        let depth_scale = cam["depth_scale"].as_f64().unwrap_or(1.0);
        let depth = self.read_depth(im, depth_scale, (width, height))?;
        let gt_path = self.dir.join("scene_gt.json");
        let entries = self.gt[&key]
            .as_array()
            .ok_or_else(|| inconsistent(&gt_path, format!("no entry for image {im}")))?;
        let mut instances = vec![0u32; width * height];
        let mut objects = Vec::new();
        for (g, e) in entries.iter().enumerate() {
            objects.push(self.object(im, g, e, (width, height), &mut instances)?);
        }
        check_objects(&gt_path, &objects)?;
        Ok(FrameRecord {
            dataset: "bop".into(),
            scene: self
                .dir
                .file_name()
                .and_then(|n| n.to_str())
                .unwrap_or_default()
                .to_string(),
            frame: format!("{im:06}"),
            color_path,
            width,
            height,
            rgb,
            depth,
            instances,
            nocs: None,
            intrinsics,
            objects,
        })
    }

    /// Image `im`'s depth (metres; `depth_scale` mm per unit), when the scene has it.
    fn read_depth(
        &self,
        im: u32,
        depth_scale: f64,
        (width, height): (usize, usize),
    ) -> Result<Option<Vec<f32>>, DataError> {
        let depth_path = self.dir.join("depth").join(format!("{im:06}.png"));
        if !depth_path.is_file() {
            return Ok(None);
        }
        let (w, h, d) = read_gray16(&depth_path)?;
        if (w, h) != (width, height) {
            return Err(inconsistent(
                &depth_path,
                format!("{w}×{h} does not match the colour image"),
            ));
        }
        Ok(Some(
            d.iter()
                .map(|v| (*v as f64 * depth_scale / 1000.0) as f32)
                .collect(),
        ))
    }

    /// GT entry `g` (`e`) of image `im`: its object, with its visible mask drawn into
    /// `instances` as instance `g + 1`.
    fn object(
        &self,
        im: u32,
        g: usize,
        e: &Value,
        (width, height): (usize, usize),
        instances: &mut [u32],
    ) -> Result<ObjectRecord, DataError> {
        let key = im.to_string();
        let gt_path = self.dir.join("scene_gt.json");
        let obj_id = e["obj_id"]
            .as_u64()
            .and_then(|v| u32::try_from(v).ok())
            .ok_or_else(|| {
                inconsistent(&gt_path, format!("image {im} GT {g}: no obj_id in 0..2³²"))
            })?;
        let r = numbers(&e["cam_R_m2c"], 9, &gt_path, "cam_R_m2c")?;
        let t = numbers(&e["cam_t_m2c"], 3, &gt_path, "cam_t_m2c")?;
        let info = self.models.get(&obj_id).ok_or_else(|| {
            inconsistent(
                &gt_path,
                format!("object {obj_id} is not in models_info.json"),
            )
        })?;
        let mask_path = self
            .dir
            .join("mask_visib")
            .join(format!("{im:06}_{g:06}.png"));
        if mask_path.is_file() {
            let (w, h, m) = read_mask8(&mask_path)?;
            if (w, h) != (width, height) {
                return Err(inconsistent(
                    &mask_path,
                    format!("{w}×{h} does not match the colour image"),
                ));
            }
            for (dst, v) in instances.iter_mut().zip(&m) {
                if *v > 127 {
                    *dst = g as u32 + 1;
                }
            }
        }
        let bbox = match self.gt_info.as_ref().and_then(|i| i[&key].get(g)) {
            Some(entry) => visible_box(
                &self.dir.join("scene_gt_info.json"),
                &format!("{key}[{g}].bbox_visib"),
                &entry["bbox_visib"],
                (width, height),
            )?,
            None => None,
        };
        let size = info.size / 1000.0;
        Ok(ObjectRecord {
            instance_id: g as u32 + 1,
            class_id: obj_id,
            class_name: format!("obj_{obj_id:06}"),
            instance_key: format!("obj_{obj_id:06}"),
            rotation: Matrix3::from_row_slice(&r),
            translation: Vector3::new(t[0], t[1], t[2]) / 1000.0,
            size,
            nocs_scale: size.norm(),
            symmetry: info.symmetry_codes(),
            bbox,
        })
    }
}

/// Several BOP scenes as one source.
#[derive(Debug, Clone)]
pub struct BopScenes(pub Vec<BopScene>);

impl BopScenes {
    fn locate(&self, mut i: usize) -> (usize, u32) {
        for (s, scene) in self.0.iter().enumerate() {
            if i < scene.frames().len() {
                return (s, scene.frames()[i]);
            }
            i -= scene.frames().len();
        }
        panic!("frame index out of range")
    }
}

impl FrameSource for BopScenes {
    fn name(&self) -> String {
        "bop".into()
    }
    fn len(&self) -> usize {
        self.0.iter().map(|s| s.frames().len()).sum()
    }
    fn scene(&self, i: usize) -> String {
        self.locate(i).0.to_string()
    }
    fn load(&self, i: usize) -> Result<FrameRecord, DataError> {
        let (s, im) = self.locate(i);
        self.0[s].load(im)
    }
    fn frame_key(&self, i: usize) -> Result<(String, String), DataError> {
        let (s, im) = self.locate(i);
        Ok((self.0[s].scene_id(), im.to_string()))
    }
    fn object_model(
        &self,
        i: usize,
        key: &str,
    ) -> Result<Option<crate::formats::ObjectModel>, DataError> {
        let (s, _) = self.locate(i);
        match key.strip_prefix("obj_").and_then(|id| id.parse().ok()) {
            Some(id) => self.0[s].object_model(id).map(Some),
            None => Ok(None),
        }
    }
}

/// A `bbox_visib` `[x, y, w, h]` of a `width × height` image as `[y1, x1, y2, x2]`; `None`
/// when absent or `[-1, -1, -1, -1]` (BOP's box of an invisible object). Anything else that is
/// not four whole numbers inside the image is an error naming the file and the entry.
fn visible_box(
    path: &Path,
    what: &str,
    value: &Value,
    (width, height): (usize, usize),
) -> Result<Option<[u32; 4]>, DataError> {
    if value.is_null() {
        return Ok(None);
    }
    let v: Option<Vec<i64>> = value
        .as_array()
        .map(|a| a.iter().map(Value::as_i64).collect::<Option<Vec<i64>>>())
        .unwrap_or(None);
    let Some(v) = v.filter(|v| v.len() == 4) else {
        return Err(inconsistent(
            path,
            format!("{what} is {value}, not four whole numbers [x, y, w, h]"),
        ));
    };
    if v == [-1, -1, -1, -1] {
        return Ok(None);
    }
    let (x, y, w, h) = (v[0], v[1], v[2], v[3]);
    let inside =
        x >= 0 && y >= 0 && w >= 0 && h >= 0 && x + w <= width as i64 && y + h <= height as i64;
    if !inside {
        return Err(inconsistent(
            path,
            format!("{what} {value} does not lie inside the {width}×{height} image"),
        ));
    }
    // Inside a u32-sized image: the casts are exact.
    Ok(Some([
        y as u32,
        x as u32,
        (y + h + 1) as u32,
        (x + w + 1) as u32,
    ]))
}
