//! Result files of any method, in the reference formats: NOCS result pickles (`gt_*` / `pred_*`
//! keys, one per image, as NOCS, SPD, DualPoseNet, AG-Pose and HouseCat6D's evaluation write
//! them).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use nalgebra::{Matrix4, Vector3};
use opt_data::pickle::{PickleValue, read_pickle};

use crate::nocs::ImageResult;

pub use crate::error::ResultsError;

/// Values and shape of a numeric field (an array, a list of numbers or of arrays).
fn numbers(v: &PickleValue) -> Option<(Vec<f64>, Vec<usize>)> {
    match v {
        PickleValue::Array(a) => Some((a.to_f64()?, a.shape.clone())),
        PickleValue::List(items) | PickleValue::Tuple(items) => {
            let mut data = Vec::new();
            let mut inner: Option<Vec<usize>> = None;
            for item in items {
                let (d, s) = match item {
                    PickleValue::Int(i) => (vec![*i as f64], vec![]),
                    PickleValue::Float(f) => (vec![*f], vec![]),
                    PickleValue::Bool(b) => (vec![f64::from(u8::from(*b))], vec![]),
                    PickleValue::Scalar(_, d) => (d.to_f64()?, vec![]),
                    other => numbers(other)?,
                };
                if inner.as_ref().is_some_and(|s0| *s0 != s) {
                    return None;
                }
                inner = Some(s);
                data.extend(d);
            }
            let mut shape = vec![items.len()];
            shape.extend(inner.unwrap_or_default());
            Some((data, shape))
        }
        PickleValue::Int(i) => Some((vec![*i as f64], vec![])),
        PickleValue::Float(f) => Some((vec![*f], vec![])),
        PickleValue::Scalar(_, d) => Some((d.to_f64()?, vec![])),
        _ => None,
    }
}

/// Reads one NOCS result pickle.
pub fn read_nocs_result(path: &Path) -> Result<ImageResult, ResultsError> {
    let value = read_pickle(path).map_err(|e| ResultsError::Read {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    let fields = ResultFields {
        path,
        value: &value,
    };
    let image_path = match value.get("image_path") {
        Some(PickleValue::Str(s)) => s.clone(),
        _ => path.display().to_string(),
    };
    let result = ImageResult {
        image_path,
        gt_class_ids: fields.ids("gt_class_ids")?,
        gt_rts: fields.matrices("gt_RTs")?,
        gt_scales: fields.vectors("gt_scales")?,
        gt_handle_visibility: match value.get("gt_handle_visibility") {
            Some(_) => fields
                .rows("gt_handle_visibility", 1)?
                .into_iter()
                .map(|r| r[0] != 0.0)
                .collect(),
            None => Vec::new(),
        },
        pred_class_ids: fields.ids("pred_class_ids")?,
        pred_scores: fields
            .rows("pred_scores", 1)?
            .into_iter()
            .map(|r| r[0])
            .collect(),
        pred_rts: fields.matrices("pred_RTs")?,
        pred_scales: fields.vectors("pred_scales")?,
    };
    fields.check_counts(&result)?;
    Ok(result)
}

/// The fields of one NOCS result pickle, read with errors naming the file and the field.
struct ResultFields<'a> {
    path: &'a Path,
    value: &'a PickleValue,
}

impl ResultFields<'_> {
    fn error(&self, field: &str, message: String) -> ResultsError {
        ResultsError::Field {
            path: self.path.to_path_buf(),
            field: field.to_string(),
            message,
        }
    }

    /// A field as rows of `per_row` numbers; an empty array of any shape is no rows.
    fn rows(&self, field: &str, per_row: usize) -> Result<Vec<Vec<f64>>, ResultsError> {
        let v = self
            .value
            .get(field)
            .ok_or_else(|| self.error(field, "missing".into()))?;
        let (data, shape) =
            numbers(v).ok_or_else(|| self.error(field, "not a numeric array".into()))?;
        if data.is_empty() {
            return Ok(Vec::new());
        }
        let row: usize = shape.iter().skip(1).product();
        if row != per_row || shape.is_empty() {
            return Err(self.error(
                field,
                format!("shape {shape:?}, expected [N, …] with {per_row} values per row"),
            ));
        }
        Ok(data.chunks(per_row).map(<[f64]>::to_vec).collect())
    }

    /// Class ids: non-negative integers.
    fn ids(&self, field: &str) -> Result<Vec<u32>, ResultsError> {
        self.rows(field, 1)?
            .into_iter()
            .map(|r| {
                let v = r[0];
                if v >= 0.0 && v.fract() == 0.0 {
                    Ok(v as u32)
                } else {
                    Err(self.error(field, format!("class id {v} is not a non-negative integer")))
                }
            })
            .collect()
    }

    fn matrices(&self, field: &str) -> Result<Vec<Matrix4<f64>>, ResultsError> {
        Ok(self
            .rows(field, 16)?
            .into_iter()
            .map(|r| Matrix4::from_row_slice(&r))
            .collect())
    }

    fn vectors(&self, field: &str) -> Result<Vec<Vector3<f64>>, ResultsError> {
        Ok(self
            .rows(field, 3)?
            .into_iter()
            .map(|r| Vector3::new(r[0], r[1], r[2]))
            .collect())
    }

    /// Every per-object field has one entry per object, and no score is NaN.
    fn check_counts(&self, result: &ImageResult) -> Result<(), ResultsError> {
        let check = |field: &str, n: usize, want: usize| {
            if n == want {
                Ok(())
            } else {
                Err(self.error(field, format!("{n} entries for {want} objects")))
            }
        };
        let n_gt = result.gt_class_ids.len();
        check("gt_RTs", result.gt_rts.len(), n_gt)?;
        check("gt_scales", result.gt_scales.len(), n_gt)?;
        if !result.gt_handle_visibility.is_empty() {
            check(
                "gt_handle_visibility",
                result.gt_handle_visibility.len(),
                n_gt,
            )?;
        }
        let n_pred = result.pred_class_ids.len();
        check("pred_scores", result.pred_scores.len(), n_pred)?;
        check("pred_RTs", result.pred_rts.len(), n_pred)?;
        check("pred_scales", result.pred_scales.len(), n_pred)?;
        match result.pred_scores.iter().position(|s| s.is_nan()) {
            Some(i) => Err(self.error("pred_scores", format!("entry {i} is NaN"))),
            None => Ok(()),
        }
    }
}

/// Reads every `*.pkl` under `path` (a folder, searched recursively, in name order) or the one
/// file `path`.
pub fn read_nocs_results(path: &Path) -> Result<Vec<ImageResult>, ResultsError> {
    if path.is_file() {
        return Ok(vec![read_nocs_result(path)?]);
    }
    let mut files = Vec::new();
    let mut stack = vec![path.to_path_buf()];
    while let Some(dir) = stack.pop() {
        let entries = std::fs::read_dir(&dir).map_err(|e| ResultsError::Read {
            path: dir.clone(),
            message: e.to_string(),
        })?;
        for entry in entries.flatten() {
            let p = entry.path();
            if p.is_dir() {
                stack.push(p);
            } else if p.extension().and_then(|e| e.to_str()) == Some("pkl") {
                files.push(p);
            }
        }
    }
    files.sort();
    if files.is_empty() {
        return Err(ResultsError::Read {
            path: path.to_path_buf(),
            message: "no .pkl result files".into(),
        });
    }
    files.iter().map(|f| read_nocs_result(f)).collect()
}

/// cutoop's standard symmetry names as per-axis codes (0 none, 1 any, 2 quarter, 3 half).
pub fn symmetry_codes_of_name(name: &str) -> Option<[i64; 3]> {
    Some(match name {
        "any" => [1, 1, 1],
        "cube" => [2, 2, 2],
        "box" => [3, 3, 3],
        "none" => [0, 0, 0],
        "x-flip" => [3, 0, 0],
        "y-flip" => [0, 3, 0],
        "z-flip" => [0, 0, 3],
        "x-square-tube" => [2, 3, 3],
        "y-square-tube" => [3, 2, 3],
        "z-square-tube" => [3, 3, 2],
        "x-square-pyramid" => [2, 0, 0],
        "y-square-pyramid" => [0, 2, 0],
        "z-square-pyramid" => [0, 0, 2],
        "x-cylinder" => [1, 3, 3],
        "y-cylinder" => [3, 1, 3],
        "z-cylinder" => [3, 3, 1],
        "x-cone" => [1, 0, 0],
        "y-cone" => [0, 1, 0],
        "z-cone" => [0, 0, 1],
        _ => return None,
    })
}

/// The numbers of a JSON list or list of lists (a matrix, row-major), `None` unless every entry
/// is a finite number.
fn json_numbers(v: &serde_json::Value) -> Option<Vec<f64>> {
    let entries: Vec<&serde_json::Value> = match v {
        serde_json::Value::Array(rows) if rows.iter().all(|r| r.is_array()) => rows
            .iter()
            .flat_map(|r| r.as_array().into_iter().flatten())
            .collect(),
        serde_json::Value::Array(xs) => xs.iter().collect(),
        _ => return None,
    };
    entries
        .into_iter()
        .map(|x| x.as_f64().filter(|x| x.is_finite()))
        .collect()
}

/// Matched Omni6DPose pairs and, in the detection setting, the GT objects per class.
#[derive(Debug, Clone, PartialEq)]
pub struct OmniResults {
    /// The matched pairs, files in name order.
    pub pairs: Vec<crate::omni6dpose::MatchedPair>,
    /// Per-class GT counts summed over the files (cutoop `gt_n_objects`), when given.
    pub gt_n_objects: Option<BTreeMap<String, usize>>,
}

/// Reads matched Omni6DPose pairs from a JSON file, or every `*.json` in a folder:
/// `{"objects": [{"class": "mug", "symmetry": "y-cone" | [x, y, z],
///   "gt": {"rotation": [[…]×3], "translation": [x, y, z], "size": [w, h, l]},
///   "pred": {…}, "score": 0.9 (optional)}], "gt_n_objects": {"mug": 3, …} (optional)}`
/// (metres; rotation object → camera). With `gt_n_objects` (detections: every object has a
/// `score`) the AP figures are computed too.
pub fn read_omni6dpose_results(path: &Path) -> Result<OmniResults, ResultsError> {
    let files: Vec<PathBuf> = if path.is_dir() {
        let mut f: Vec<PathBuf> = std::fs::read_dir(path)
            .map_err(|e| ResultsError::Read {
                path: path.to_path_buf(),
                message: e.to_string(),
            })?
            .flatten()
            .map(|e| e.path())
            .filter(|p| p.extension().and_then(|e| e.to_str()) == Some("json"))
            .collect();
        f.sort();
        f
    } else {
        vec![path.to_path_buf()]
    };
    let mut pairs = Vec::new();
    let mut counts: Option<BTreeMap<String, usize>> = None;
    for file in files {
        let text = std::fs::read_to_string(&file).map_err(|e| ResultsError::Read {
            path: file.clone(),
            message: e.to_string(),
        })?;
        let value: serde_json::Value =
            serde_json::from_str(&text).map_err(|e| ResultsError::Read {
                path: file.clone(),
                message: format!("not JSON: {e}"),
            })?;
        if let Some(n) = value.get("gt_n_objects") {
            add_gt_counts(&file, n, counts.get_or_insert_with(BTreeMap::new))?;
        }
        let objects = value["objects"]
            .as_array()
            .ok_or_else(|| ResultsError::Field {
                path: file.clone(),
                field: "objects".into(),
                message: "missing or not a list".into(),
            })?;
        for (i, o) in objects.iter().enumerate() {
            pairs.push(matched_pair(&file, i, o)?);
        }
    }
    Ok(OmniResults {
        pairs,
        gt_n_objects: counts,
    })
}

/// Adds a results file's `gt_n_objects` (class → count) to `total`.
fn add_gt_counts(
    file: &Path,
    n: &serde_json::Value,
    total: &mut BTreeMap<String, usize>,
) -> Result<(), ResultsError> {
    let map = n.as_object().ok_or_else(|| ResultsError::Field {
        path: file.to_path_buf(),
        field: "gt_n_objects".into(),
        message: "not an object of class → count".into(),
    })?;
    for (class, c) in map {
        let c = c.as_u64().ok_or_else(|| ResultsError::Field {
            path: file.to_path_buf(),
            field: format!("gt_n_objects.{class}"),
            message: "not a non-negative integer".into(),
        })?;
        *total.entry(class.clone()).or_default() += c as usize;
    }
    Ok(())
}

/// The `i`-th entry `o` of a results file's `objects`.
fn matched_pair(
    file: &Path,
    i: usize,
    o: &serde_json::Value,
) -> Result<crate::omni6dpose::MatchedPair, ResultsError> {
    let field = |name: &str, message: String| ResultsError::Field {
        path: file.to_path_buf(),
        field: format!("objects[{i}].{name}"),
        message,
    };
    let numbers = |v: &serde_json::Value, name: &str, n: usize| -> Result<Vec<f64>, ResultsError> {
        json_numbers(v)
            .filter(|flat| flat.len() == n)
            .ok_or_else(|| field(name, format!("expected {n} finite numbers")))
    };
    let pose = |key: &str| -> Result<_, ResultsError> {
        let p = &o[key];
        let r = numbers(&p["rotation"], &format!("{key}.rotation"), 9)?;
        let t = numbers(&p["translation"], &format!("{key}.translation"), 3)?;
        let s = numbers(&p["size"], &format!("{key}.size"), 3)?;
        let rotation = nalgebra::Matrix3::from_row_slice(&r);
        if let Some(defect) = opt_geometry::rotation_defect(&rotation) {
            return Err(field(&format!("{key}.rotation"), defect));
        }
        if s.iter().any(|v| *v < 0.0) || (key == "gt" && s.iter().any(|v| *v <= 0.0)) {
            return Err(field(
                &format!("{key}.size"),
                format!("{s:?}: sizes must be positive"),
            ));
        }
        Ok((
            rotation,
            Vector3::new(t[0], t[1], t[2]),
            Vector3::new(s[0], s[1], s[2]),
        ))
    };
    let codes = match &o["symmetry"] {
        serde_json::Value::String(name) => symmetry_codes_of_name(name)
            .ok_or_else(|| field("symmetry", format!("unknown symmetry '{name}'")))?,
        v => {
            let c = numbers(v, "symmetry", 3)?;
            [c[0] as i64, c[1] as i64, c[2] as i64]
        }
    };
    let symmetry = opt_geometry::SymmetryCodes::from_codes(codes)
        .map_err(|e| field("symmetry", e.to_string()))?;
    Ok(crate::omni6dpose::MatchedPair {
        class: o["class"]
            .as_str()
            .map(str::to_string)
            .or_else(|| o["class"].as_i64().map(|c| c.to_string()))
            .ok_or_else(|| field("class", "missing".into()))?,
        symmetry,
        gt: pose("gt")?,
        pred: pose("pred")?,
        score: match o.get("score") {
            None | Some(serde_json::Value::Null) => None,
            Some(v) => Some(
                v.as_f64()
                    .filter(|x| x.is_finite())
                    .ok_or_else(|| field("score", "not a finite number".into()))?,
            ),
        },
    })
}

/// The `i`-th entry `p` of a pairs file's `pairs` (of object `obj_id`); its depth file, when
/// named, is relative to the pairs file `path`.
fn bop_pair(
    path: &Path,
    i: usize,
    p: &serde_json::Value,
    obj_id: u32,
) -> Result<crate::bop::RelativePair, ResultsError> {
    let read_err = |p: &Path, message: String| ResultsError::Read {
        path: p.to_path_buf(),
        message,
    };
    let field = |name: &str, message: &str| ResultsError::Field {
        path: path.to_path_buf(),
        field: format!("pairs[{i}].{name}"),
        message: message.to_string(),
    };
    let pose = |key: &str| -> Result<crate::bop::Pose, ResultsError> {
        let r = json_numbers(&p[key]["rotation"])
            .filter(|v| v.len() == 9)
            .ok_or_else(|| field(&format!("{key}.rotation"), "expected 3×3 numbers"))?;
        let t = json_numbers(&p[key]["translation"])
            .filter(|v| v.len() == 3)
            .ok_or_else(|| field(&format!("{key}.translation"), "expected 3 numbers"))?;
        let rotation = nalgebra::Matrix3::from_row_slice(&r);
        if let Some(defect) = opt_geometry::rotation_defect(&rotation) {
            return Err(field(&format!("{key}.rotation"), &defect));
        }
        Ok((rotation, Vector3::new(t[0], t[1], t[2])))
    };
    let k = json_numbers(&p["intrinsics"])
        .filter(|v| v.len() == 4)
        .ok_or_else(|| field("intrinsics", "expected [fx, fy, cx, cy]"))?;
    let intrinsics = opt_geometry::Intrinsics::new(k[0], k[1], k[2], k[3])
        .map_err(|e| field("intrinsics", &e.to_string()))?;
    let size = json_numbers(&p["image_size"])
        .filter(|v| v.len() == 2 && v.iter().all(|x| *x >= 1.0))
        .ok_or_else(|| field("image_size", "expected [width, height]"))?;
    let image_size = (size[0] as usize, size[1] as usize);
    let depth = match p["depth"].as_str() {
        Some(file) => {
            let file = path.parent().unwrap_or(Path::new(".")).join(file);
            let (w, h, d) = opt_data::formats::read_gray16(&file)
                .map_err(|e| read_err(&file, e.to_string()))?;
            if (w, h) != image_size {
                return Err(read_err(
                    &file,
                    format!("{w}×{h}, but image_size is {image_size:?}"),
                ));
            }
            let scale = match &p["depth_scale"] {
                serde_json::Value::Null => 1.0,
                v => v
                    .as_f64()
                    .filter(|s| s.is_finite() && *s > 0.0)
                    .ok_or_else(|| field("depth_scale", "expected a finite positive number"))?,
            };
            Some(d.iter().map(|&v| v as f64 * scale).collect())
        }
        None => None,
    };
    Ok(crate::bop::RelativePair {
        obj_id,
        est: pose("est")?,
        gt: pose("gt")?,
        intrinsics,
        image_size,
        depth,
    })
}

/// Reads relative-pose pairs from JSON, with the models they name:
/// `{"models": "DIR" (models_info.json + obj_XXXXXX.ply or .obj, mm), "pairs": [{"obj_id": 1,
///   "est": {"rotation": [[…]×3], "translation": [mm]}, "gt": {…},
///   "intrinsics": [fx, fy, cx, cy], "image_size": [w, h],
///   "depth": "query_depth.png" (optional, for VSD), "depth_scale": 1.0 (mm per unit)}]}`;
/// relative paths are relative to the JSON file.
pub fn read_bop_pairs(
    path: &Path,
) -> Result<
    (
        Vec<crate::bop::RelativePair>,
        std::collections::BTreeMap<u32, crate::bop::ObjectModel>,
    ),
    ResultsError,
> {
    let read_err = |p: &Path, message: String| ResultsError::Read {
        path: p.to_path_buf(),
        message,
    };
    let text = std::fs::read_to_string(path).map_err(|e| read_err(path, e.to_string()))?;
    let value: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| read_err(path, format!("not JSON: {e}")))?;
    let base = path.parent().unwrap_or(Path::new("."));
    let field = |name: String, message: &str| ResultsError::Field {
        path: path.to_path_buf(),
        field: name,
        message: message.to_string(),
    };
    let models_dir = base.join(
        value["models"]
            .as_str()
            .ok_or_else(|| field("models".into(), "missing (the BOP models folder)"))?,
    );
    let infos = opt_data::formats::read_models_info(&models_dir.join("models_info.json"))
        .map_err(|e| read_err(&models_dir, e.to_string()))?;
    let mut models = std::collections::BTreeMap::new();
    let mut pairs = Vec::new();
    let list = value["pairs"]
        .as_array()
        .ok_or_else(|| field("pairs".into(), "missing or not a list"))?;
    for (i, p) in list.iter().enumerate() {
        let at = |name: &str| format!("pairs[{i}].{name}");
        let obj_id = p["obj_id"]
            .as_u64()
            .and_then(|v| u32::try_from(v).ok())
            .ok_or_else(|| field(at("obj_id"), "missing or not an id in 0..2³²"))?;
        let info = infos
            .get(&obj_id)
            .ok_or_else(|| field(at("obj_id"), "not in models_info.json"))?;
        if let std::collections::btree_map::Entry::Vacant(slot) = models.entry(obj_id) {
            let file = opt_data::formats::model_file(&models_dir, &format!("obj_{obj_id:06}"));
            let mesh =
                opt_data::formats::read_mesh(&file).map_err(|e| read_err(&file, e.to_string()))?;
            slot.insert(opt_data::formats::ObjectModel {
                vertices: mesh.vertices,
                faces: mesh.faces,
                info: info.clone(),
            });
        }
        pairs.push(bop_pair(path, i, p, obj_id)?);
    }
    Ok((pairs, models))
}
