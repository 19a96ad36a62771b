//! The relative-pose protocol (docs/evaluation.md; Oryon `scripts/data/make_*_test.py`,
//! `utils/evaluator.py`): anchor/query pairs of one object instance, their pair lists, the
//! ground-truth overlap test that admits a pair, and the per-pair scores and their means.
//!
//! A pair is scored on the query: the predicted query pose is `pred_rel · gt_anchor`, compared
//! with `gt_query` by the BOP metrics of [`crate::bop`] (poses cast to float16 first, as Oryon
//! does), ADD(-S)-0.1d, the rotation/translation errors and Oryon's three pose recalls.

use std::path::{Path, PathBuf};

use nalgebra::{Matrix3, Vector3};

use crate::bop::{KdTree, ObjectModel, PairRecalls, Pose, RelativePair, score_pair};

/// Errors of pair lists.
#[derive(Debug, thiserror::Error)]
pub enum RelativeError {
    /// The file cannot be read or written.
    #[error("{path}: {message}")]
    Io { path: PathBuf, message: String },
    /// A line is not a pair.
    #[error("{path}:{line}: {message}")]
    Parse {
        path: PathBuf,
        line: usize,
        message: String,
    },
}

/// A frame as a pair list names it: scene and image ids (Oryon writes them as integers).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FrameRef {
    /// Scene id (`1` for BOP `000001` or NOCS `scene_1`).
    pub scene: String,
    /// Image id (`50` for `000050`, `0` for NOCS `0000`).
    pub image: String,
}

impl FrameRef {
    /// Whether this names the frame a dataset calls `(scene, frame)`: equal as integers (the
    /// trailing digits, so `scene_1` is scene 1) or else as strings.
    pub fn names(&self, scene: &str, frame: &str) -> bool {
        same_id(&self.scene, scene) && same_id(&self.image, frame)
    }
}

/// The object of a pair.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ObjectRef {
    /// A BOP object id (Toyota-Light lists: `…, 8`).
    Id(u32),
    /// A class id and an instance (model) name (NOCS lists: `…, 1 bottle_red_stanford_norm`).
    Named { class_id: u32, name: String },
}

impl ObjectRef {
    /// The instance key of the dataset records (`obj_000008`, or the model name).
    pub fn instance_key(&self) -> String {
        match self {
            ObjectRef::Id(id) => format!("obj_{id:06}"),
            ObjectRef::Named { name, .. } => name.clone(),
        }
    }
}

/// One anchor/query pair of a pair list.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PairSpec {
    /// The split the frames come from (`real_test`, `test`).
    pub split: String,
    /// Anchor frame.
    pub anchor: FrameRef,
    /// Query frame.
    pub query: FrameRef,
    /// The object seen in both.
    pub object: ObjectRef,
}

fn trailing_number(s: &str) -> Option<u64> {
    let digits: String = s
        .chars()
        .rev()
        .take_while(char::is_ascii_digit)
        .collect::<Vec<_>>()
        .into_iter()
        .rev()
        .collect();
    digits.parse().ok()
}

/// The comma-separated, trimmed fields of every non-blank line of a text file, with its
/// 1-based line number.
fn comma_lines(path: &Path) -> Result<Vec<(usize, Vec<String>)>, RelativeError> {
    let text = std::fs::read_to_string(path).map_err(|e| RelativeError::Io {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    Ok(text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(n, l)| (n + 1, l.split(',').map(|f| f.trim().to_string()).collect()))
        .collect())
}

/// Ids equal as integers (their trailing digits) when both have some, else as strings.
pub fn same_id(a: &str, b: &str) -> bool {
    match (trailing_number(a), trailing_number(b)) {
        (Some(x), Some(y)) => x == y,
        _ => a == b,
    }
}

/// Reads an Oryon pair list (`fixed_split/<name>/instance_list.txt`): one pair per line,
/// `split, scene_a image_a, scene_q image_q, object` where the object is a BOP id or
/// `class_id name`. Blank lines are skipped; anything else names the file and the line.
pub fn read_pair_list(path: &Path) -> Result<Vec<PairSpec>, RelativeError> {
    let mut pairs = Vec::new();
    for (n, fields) in comma_lines(path)? {
        let fields: Vec<&str> = fields.iter().map(String::as_str).collect();
        let err = |message: String| RelativeError::Parse {
            path: path.to_path_buf(),
            line: n,
            message,
        };
        if fields.len() != 4 {
            return Err(err(format!(
                "expected 'split, scene image, scene image, object', got {} comma-separated fields",
                fields.len()
            )));
        }
        let frame = |f: &str, what: &str| -> Result<FrameRef, RelativeError> {
            let parts: Vec<&str> = f.split_whitespace().collect();
            match parts.as_slice() {
                [scene, image] => Ok(FrameRef {
                    scene: scene.to_string(),
                    image: image.to_string(),
                }),
                _ => Err(err(format!("{what} '{f}' is not 'scene image'"))),
            }
        };
        let parts: Vec<&str> = fields[3].split_whitespace().collect();
        let object = match parts.as_slice() {
            [id] => ObjectRef::Id(
                id.parse()
                    .map_err(|_| err(format!("object id '{id}' is not an integer")))?,
            ),
            [class, name] => ObjectRef::Named {
                class_id: class
                    .parse()
                    .map_err(|_| err(format!("class id '{class}' is not an integer")))?,
                name: name.to_string(),
            },
            _ => {
                return Err(err(format!(
                    "object '{}' is not 'id' or 'class name'",
                    fields[3]
                )));
            }
        };
        pairs.push(PairSpec {
            split: fields[0].to_string(),
            anchor: frame(fields[1], "anchor")?,
            query: frame(fields[2], "query")?,
            object,
        });
    }
    Ok(pairs)
}

/// Writes pairs in the format [`read_pair_list`] reads (ids as integers where they are numbers,
/// as Oryon prints them).
pub fn format_pair_list(pairs: &[PairSpec]) -> String {
    let id = |s: &str| trailing_number(s).map_or(s.to_string(), |n| n.to_string());
    pairs
        .iter()
        .map(|p| {
            let object = match &p.object {
                ObjectRef::Id(i) => i.to_string(),
                ObjectRef::Named { class_id, name } => format!("{class_id} {name}"),
            };
            format!(
                "{}, {} {}, {} {}, {}\n",
                p.split,
                id(&p.anchor.scene),
                id(&p.anchor.image),
                id(&p.query.scene),
                id(&p.query.image),
                object
            )
        })
        .collect()
}

/// The key of a predicted pair: anchor scene/image, query scene/image, object — ids as
/// integers where they are numbers (so `000001` = `1`), the object as its instance key.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord)]
pub struct PairKey {
    pub anchor: (String, String),
    pub query: (String, String),
    pub object: String,
}

impl PairKey {
    fn id(s: &str) -> String {
        trailing_number(s).map_or(s.to_string(), |n| n.to_string())
    }

    /// The key of a pair named by the dataset's ids and the instance key.
    pub fn new(anchor: (&str, &str), query: (&str, &str), instance_key: &str) -> Self {
        Self {
            anchor: (Self::id(anchor.0), Self::id(anchor.1)),
            query: (Self::id(query.0), Self::id(query.1)),
            object: instance_key.to_string(),
        }
    }
}

/// Predicted relative poses (rotation, translation in metres) by pair.
pub type Predictions = std::collections::BTreeMap<PairKey, (Matrix3<f64>, Vector3<f64>)>;

/// Reads an Oryon prediction file (`compute_metrics.py`'s `dict_from_preds`): one pair per
/// line, `scene_a image_a object, scene_q image_q object, r11 r12 r13 t1 r21 … t3` (the
/// predicted relative pose anchor → query camera as a row-major 3×4, metres), optionally
/// followed by `, iou_a, iou_q` (ignored). The object is a BOP id or a model name. Errors name
/// the file and line.
pub fn read_oryon_predictions(path: &Path) -> Result<Predictions, RelativeError> {
    let mut out = std::collections::BTreeMap::new();
    for (n, fields) in comma_lines(path)? {
        let fields: Vec<&str> = fields.iter().map(String::as_str).collect();
        let err = |message: String| RelativeError::Parse {
            path: path.to_path_buf(),
            line: n,
            message,
        };
        if fields.len() != 3 && fields.len() != 5 {
            return Err(err(format!(
                "expected 'anchor, query, pose' (and optionally ', iou_a, iou_q'), got {} fields",
                fields.len()
            )));
        }
        let id = |f: &str, what: &str| -> Result<(String, String, String), RelativeError> {
            match f.split_whitespace().collect::<Vec<_>>().as_slice() {
                [scene, image, object] => {
                    Ok((scene.to_string(), image.to_string(), object.to_string()))
                }
                _ => Err(err(format!("{what} '{f}' is not 'scene image object'"))),
            }
        };
        let (sa, ia, object) = id(fields[0], "anchor")?;
        let (sq, iq, _) = id(fields[1], "query")?;
        let numbers: Vec<f64> = fields[2]
            .split_whitespace()
            .map(|v| {
                v.parse::<f64>()
                    .ok()
                    .filter(|x| x.is_finite())
                    .ok_or_else(|| err(format!("pose entry '{v}' is not a finite number")))
            })
            .collect::<Result<_, _>>()?;
        if numbers.len() != 12 {
            return Err(err(format!(
                "a 3×4 pose has 12 numbers, got {}",
                numbers.len()
            )));
        }
        let r = Matrix3::from_fn(|i, j| numbers[i * 4 + j]);
        let t = Vector3::new(numbers[3], numbers[7], numbers[11]);
        let key = match object.parse::<u32>() {
            Ok(id) => ObjectRef::Id(id).instance_key(),
            Err(_) => object,
        };
        out.insert(PairKey::new((&sa, &ia), (&sq, &iq), &key), (r, t));
    }
    Ok(out)
}

/// How anchor and query are drawn for one instance.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PairRule {
    /// NOCS real_test: the two frames come from different scenes.
    AcrossScenes,
    /// Toyota-Light: the same scene, the query's image id at least `min_gap` above the anchor's
    /// (Oryon's `abs(int(image_q) - int(image_a) < 10)` skips every other pair).
    SameScene { min_gap: u64 },
}

/// One appearance of an instance: a frame of the source and its ids.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Appearance {
    /// Frame index in the source.
    pub frame: usize,
    /// Scene id as the dataset names it.
    pub scene: String,
    /// Image id as the dataset names it.
    pub image: String,
    /// Instance key.
    pub key: String,
}

/// Every ordered `(anchor, query)` pair of appearances of one instance that `rule` admits, as
/// indices into `appearances`, in lexicographic order.
pub fn candidate_pairs(appearances: &[Appearance], rule: PairRule) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    for (i, a) in appearances.iter().enumerate() {
        for (j, q) in appearances.iter().enumerate() {
            if i == j || a.key != q.key {
                continue;
            }
            let admitted = match rule {
                PairRule::AcrossScenes => !same_id(&a.scene, &q.scene),
                PairRule::SameScene { min_gap } => {
                    same_id(&a.scene, &q.scene)
                        && match (trailing_number(&a.image), trailing_number(&q.image)) {
                            (Some(x), Some(y)) => y >= x + min_gap,
                            _ => q.frame > a.frame && min_gap == 0,
                        }
                }
            };
            if admitted {
                out.push((i, j));
            }
        }
    }
    out
}

/// Ground-truth correspondences of a pair (Oryon's admission test): the anchor's object points
/// moved by the GT relative pose that have a query object point within `threshold` (same unit;
/// Oryon: 2 mm, at least 100 such points).
pub fn gt_correspondences(
    anchor_points: &[Vector3<f64>],
    query_points: &[Vector3<f64>],
    relative: &Pose,
    threshold: f64,
) -> usize {
    if query_points.is_empty() {
        return 0;
    }
    let tree = KdTree::new(query_points);
    anchor_points
        .iter()
        .filter(|p| tree.nearest(&(relative.0 * **p + relative.1)) <= threshold)
        .count()
}

/// `x` rounded to the nearest IEEE half-precision number (ties to even; ±∞ beyond the range).
pub fn round_to_f16(x: f64) -> f64 {
    if !x.is_finite() || x == 0.0 {
        return x;
    }
    let a = x.abs();
    if a >= 65520.0 {
        return f64::INFINITY.copysign(x);
    }
    let exponent = (((a.to_bits() >> 52) & 0x7ff) as i32 - 1023).max(-14);
    let spacing = 2f64.powi(exponent - 10);
    ((a / spacing).round_ties_even() * spacing).copysign(x)
}

/// A pose (mm) as Oryon scores it: `pose.astype(np.float16)` on the metre-unit matrix, then
/// the translation times 1000 in float16.
pub fn oryon_half_precision(pose: &Pose) -> Pose {
    let r = pose.0.map(round_to_f16);
    let t = (pose.1 / 1000.0).map(|v| round_to_f16(round_to_f16(v) * 1000.0));
    (r, t)
}

/// Oryon's pose recalls: rotation (°) and translation (cm) thresholds, both `≤`.
pub const POSE_RECALL_THRESHOLDS: [(f64, f64); 3] = [(5.0, 10.0), (10.0, 20.0), (15.0, 30.0)];

/// Oryon's `compute_RT_distances` of two poses (translations in metres): the angle of
/// `R₁R₂ᵀ` (°, argument clipped to ±(1 − 1e-12)) and the translation distance (cm).
pub fn rt_distances(
    a: &(Matrix3<f64>, Vector3<f64>),
    b: &(Matrix3<f64>, Vector3<f64>),
) -> (f64, f64) {
    let r = a.0 * b.0.transpose();
    let arg = ((r.trace() - 1.0) / 2.0).clamp(-1.0 + 1e-12, 1.0 - 1e-12);
    let theta = arg.acos().to_degrees();
    let theta = if theta.is_nan() { 180.0 } else { theta };
    (theta, (a.1 - b.1).norm() * 100.0)
}

/// The scores of one pair.
#[derive(Debug, Clone, PartialEq)]
pub struct PairScore {
    /// Instance key of the object.
    pub key: String,
    /// `None` when the method gave no pose (Oryon's registered failure: every figure 0).
    pub recalls: Option<PairRecalls>,
    /// Rotation error of the query pose (°).
    pub rotation_error_deg: f64,
    /// Translation error of the query pose (cm).
    pub translation_error_cm: f64,
}

/// Everything needed to score one pair with a predicted relative pose.
#[derive(Debug, Clone)]
pub struct PairInput<'a> {
    /// Instance key.
    pub key: String,
    /// Predicted relative pose anchor → query camera (metres), `None` when none was found.
    pub predicted_relative: Option<(Matrix3<f64>, Vector3<f64>)>,
    /// GT anchor and query poses (object → camera, metres).
    pub gt_anchor: (Matrix3<f64>, Vector3<f64>),
    /// GT query pose.
    pub gt_query: (Matrix3<f64>, Vector3<f64>),
    /// Query camera.
    pub intrinsics: opt_geometry::Intrinsics,
    /// Query image size (w, h).
    pub image_size: (usize, usize),
    /// Query depth (mm), for VSD.
    pub depth: Option<Vec<f64>>,
    /// The object's model.
    pub model: &'a ObjectModel,
}

/// Scores one pair as Oryon's evaluator does: the query estimate `pred_rel · gt_a`, the errors
/// and ADD(-S) on the full-precision poses, MSSD/MSPD/VSD on the float16-cast ones with the
/// continuous symmetries discretised at Oryon's step.
pub fn score(input: &PairInput) -> PairScore {
    let Some((rr, tr)) = &input.predicted_relative else {
        return PairScore {
            key: input.key.clone(),
            recalls: None,
            rotation_error_deg: 0.0,
            translation_error_cm: 0.0,
        };
    };
    let est = (rr * input.gt_anchor.0, rr * input.gt_anchor.1 + tr);
    let (rotation_error_deg, translation_error_cm) = rt_distances(&est, &input.gt_query);
    let mm = |p: &(Matrix3<f64>, Vector3<f64>)| (p.0, p.1 * 1000.0);
    let pair = RelativePair {
        obj_id: 0,
        est: oryon_half_precision(&mm(&est)),
        gt: oryon_half_precision(&mm(&input.gt_query)),
        intrinsics: input.intrinsics,
        image_size: input.image_size,
        depth: input.depth.clone(),
    };
    let mut recalls = score_pair(&pair, input.model, crate::bop::ORYON_SYM_STEP);
    // ADD(-S) on the full-precision poses (Oryon computes it before the cast).
    recalls.add_s = crate::bop::add_s_within(&mm(&est), &mm(&input.gt_query), input.model);
    PairScore {
        key: input.key.clone(),
        recalls: Some(recalls),
        rotation_error_deg,
        translation_error_cm,
    }
}

/// Means over pairs (percent for recalls; Oryon averages over pairs, not objects): `ar`, `vsd`,
/// `mssd`, `mspd`, `add_s_0.1d`, `recall_5deg10cm`, `recall_10deg20cm`, `recall_15deg30cm`,
/// `rotation_error_deg`, `translation_error_cm`, and `pairs`, `failed`. A failed pair counts
/// 0 everywhere (its errors too, as Oryon registers them). VSD and AR are `None` without depth.
pub fn summarise(scores: &[&PairScore]) -> Vec<(String, Option<f64>)> {
    let n = scores.len();
    let mean = |f: &dyn Fn(&PairScore) -> Option<f64>| -> Option<f64> {
        if n == 0 {
            return None;
        }
        let v: Option<Vec<f64>> = scores.iter().map(|s| f(s)).collect();
        v.map(|v| v.iter().sum::<f64>() / n as f64)
    };
    let recall = |f: &dyn Fn(&PairRecalls) -> Option<f64>| {
        mean(&|s: &PairScore| s.recalls.as_ref().map_or(Some(0.0), f)).map(|m| 100.0 * m)
    };
    let mut out = vec![
        ("ar".to_string(), recall(&|r| r.ar())),
        ("vsd".to_string(), recall(&|r| r.vsd)),
        ("mssd".to_string(), recall(&|r| Some(r.mssd))),
        ("mspd".to_string(), recall(&|r| Some(r.mspd))),
        (
            "add_s_0.1d".to_string(),
            recall(&|r| Some(f64::from(u8::from(r.add_s)))),
        ),
    ];
    for (deg, cm) in POSE_RECALL_THRESHOLDS {
        out.push((
            format!("recall_{deg}deg{cm}cm"),
            mean(&|s| {
                Some(f64::from(u8::from(
                    s.recalls.is_some()
                        && s.rotation_error_deg <= deg
                        && s.translation_error_cm <= cm,
                )))
            })
            .map(|m| 100.0 * m),
        ));
    }
    out.push((
        "rotation_error_deg".into(),
        mean(&|s| Some(s.rotation_error_deg)),
    ));
    out.push((
        "translation_error_cm".into(),
        mean(&|s| Some(s.translation_error_cm)),
    ));
    out.push(("pairs".into(), Some(n as f64)));
    out.push((
        "failed".into(),
        Some(scores.iter().filter(|s| s.recalls.is_none()).count() as f64),
    ));
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Rotation3;

    #[test]
    fn pair_lists_round_trip_in_both_oryon_forms() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("instance_list.txt");
        std::fs::write(
            &path,
            "real_test, 1 0, 3 120, 1 bottle_red_stanford_norm\ntest, 1 50, 1 62, 8\n\n",
        )
        .unwrap();
        let pairs = read_pair_list(&path).unwrap();
        assert_eq!(pairs.len(), 2);
        assert_eq!(
            pairs[0].object,
            ObjectRef::Named {
                class_id: 1,
                name: "bottle_red_stanford_norm".into()
            }
        );
        assert_eq!(pairs[1].object.instance_key(), "obj_000008");
        assert!(pairs[0].anchor.names("scene_1", "0000"));
        assert!(pairs[1].query.names("000001", "000062"));
        assert!(!pairs[1].query.names("000001", "000063"));
        std::fs::write(&path, format_pair_list(&pairs)).unwrap();
        assert_eq!(read_pair_list(&path).unwrap(), pairs);
    }

    #[test]
    fn oryon_prediction_files_are_read_with_and_without_ious() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("preds.txt");
        std::fs::write(
            &path,
            "1 0 8, 1 12 8, 1 0 0 0.01 0 1 0 0.02 0 0 1 0.03\n\
             2 5 mug_brown, 3 7 mug_brown, 0 -1 0 0 1 0 0 0 0 0 1 0.5, 0.8, 0.7\n",
        )
        .unwrap();
        let preds = read_oryon_predictions(&path).unwrap();
        let (r, t) =
            &preds[&PairKey::new(("000001", "000000"), ("000001", "000012"), "obj_000008")];
        assert_eq!(*r, Matrix3::identity());
        assert_eq!(*t, Vector3::new(0.01, 0.02, 0.03));
        let (r, _) = &preds[&PairKey::new(("scene_2", "0005"), ("scene_3", "0007"), "mug_brown")];
        assert_eq!(r[(0, 1)], -1.0);
        std::fs::write(&path, "1 0 8, 1 12 8, 1 0 0\n").unwrap();
        let e = read_oryon_predictions(&path).unwrap_err().to_string();
        assert!(e.contains("preds.txt:1") && e.contains("12 numbers"), "{e}");
    }

    #[test]
    fn a_bad_pair_line_names_the_file_and_line() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("pairs.txt");
        std::fs::write(&path, "test, 1 50, 1 62, 8\ntest, 1 50, 1\n").unwrap();
        let e = read_pair_list(&path).unwrap_err().to_string();
        assert!(
            e.contains("pairs.txt:2") && e.contains("3 comma-separated"),
            "{e}"
        );
        std::fs::write(&path, "test, 1 50, 1 62, eight\n").unwrap();
        let e = read_pair_list(&path).unwrap_err().to_string();
        assert!(e.contains("pairs.txt:1") && e.contains("'eight'"), "{e}");
    }

    fn appearance(frame: usize, scene: &str, image: &str, key: &str) -> Appearance {
        Appearance {
            frame,
            scene: scene.into(),
            image: image.into(),
            key: key.into(),
        }
    }

    #[test]
    fn pair_rules_follow_oryon() {
        let a = [
            appearance(0, "000001", "000000", "obj_000001"),
            appearance(1, "000001", "000009", "obj_000001"),
            appearance(2, "000001", "000010", "obj_000001"),
            appearance(3, "000002", "000000", "obj_000001"),
            appearance(4, "000001", "000010", "obj_000002"),
        ];
        // Same scene, query id ≥ anchor id + 10: only 0 → 10 of object 1.
        assert_eq!(
            candidate_pairs(&a, PairRule::SameScene { min_gap: 10 }),
            vec![(0, 2)]
        );
        // Across scenes, both orders.
        assert_eq!(
            candidate_pairs(&a, PairRule::AcrossScenes),
            vec![(0, 3), (1, 3), (2, 3), (3, 0), (3, 1), (3, 2)]
        );
    }

    #[test]
    fn correspondences_count_points_the_gt_motion_brings_within_the_threshold() {
        let anchor: Vec<Vector3<f64>> = (0..200)
            .map(|i| Vector3::new(i as f64 * 1e-3, 0.0, 0.5))
            .collect();
        let rel = (
            Rotation3::from_axis_angle(&Vector3::y_axis(), 0.3).into_inner(),
            Vector3::new(0.01, 0.0, 0.02),
        );
        let query: Vec<Vector3<f64>> = anchor.iter().map(|p| rel.0 * p + rel.1).collect();
        assert_eq!(gt_correspondences(&anchor, &query, &rel, 0.002), 200);
        // Only half the query surface is seen: half the anchor points correspond.
        assert_eq!(
            gt_correspondences(&anchor, &query[..100], &rel, 0.0005),
            100
        );
        let wrong = (rel.0, rel.1 + Vector3::new(0.0, 0.01, 0.0));
        assert_eq!(gt_correspondences(&anchor, &query, &wrong, 0.002), 0);
    }

    #[test]
    fn half_precision_rounding_is_ieee() {
        assert_eq!(round_to_f16(1.0), 1.0);
        // 1 + 2⁻¹¹ is a tie between 1 and 1 + 2⁻¹⁰: to even (1).
        assert_eq!(round_to_f16(1.0 + 2f64.powi(-11)), 1.0);
        assert_eq!(
            round_to_f16(1.0 + 3.0 * 2f64.powi(-11)),
            1.0 + 2.0 * 2f64.powi(-10)
        );
        assert_eq!(round_to_f16(0.1), 0.0999755859375);
        assert_eq!(round_to_f16(-734.3), -734.5);
        assert_eq!(round_to_f16(65519.0), 65504.0);
        assert_eq!(round_to_f16(70000.0), f64::INFINITY);
        // Subnormals: spacing 2⁻²⁴.
        assert_eq!(round_to_f16(3.0 * 2f64.powi(-26)), 2f64.powi(-24));
        let pose = (Matrix3::identity(), Vector3::new(12.3, -45.6, 734.3));
        let (r, t) = oryon_half_precision(&pose);
        assert_eq!(r, Matrix3::identity());
        // 0.7343 m in f16 = 0.734375 → × 1000 = 734.375 → f16 spacing 0.5 → 734.5.
        assert_eq!(t.z, 734.5);
    }

    fn cube() -> ObjectModel {
        let mesh = opt_data::synth::Mesh::cuboid(Vector3::repeat(100.0));
        let info = opt_data::formats::ModelInfo::of_vertices(&mesh.positions);
        ObjectModel {
            vertices: mesh.positions,
            faces: mesh.triangles,
            info,
        }
    }

    fn input(model: &ObjectModel, rel: Option<(Matrix3<f64>, Vector3<f64>)>) -> PairInput<'_> {
        let gt_anchor = (Matrix3::identity(), Vector3::new(0.0, 0.0, 0.6));
        let turn = Rotation3::from_axis_angle(&Vector3::x_axis(), 0.4).into_inner();
        let true_rel = (turn, Vector3::new(0.05, 0.0, 0.1));
        PairInput {
            key: "obj_000001".into(),
            predicted_relative: rel,
            gt_anchor,
            gt_query: (
                true_rel.0 * gt_anchor.0,
                true_rel.0 * gt_anchor.1 + true_rel.1,
            ),
            intrinsics: opt_geometry::Intrinsics::new(600.0, 600.0, 320.0, 240.0).unwrap(),
            image_size: (640, 480),
            depth: None,
            model,
        }
    }

    #[test]
    fn the_true_relative_pose_scores_full_marks_and_a_failure_zero() {
        let model = cube();
        let turn = Rotation3::from_axis_angle(&Vector3::x_axis(), 0.4).into_inner();
        let right = score(&input(&model, Some((turn, Vector3::new(0.05, 0.0, 0.1)))));
        let r = right.recalls.unwrap();
        assert_eq!((r.mssd, r.mspd, r.add_s), (1.0, 1.0, true));
        assert!(right.rotation_error_deg < 1e-3 && right.translation_error_cm < 1e-9);
        // 3 cm off along x: MSSD 30 mm < 0.05·d only from 0.2·d = 34.6 mm up.
        let off = score(&input(&model, Some((turn, Vector3::new(0.08, 0.0, 0.1)))));
        assert!((off.translation_error_cm - 3.0).abs() < 1e-9);
        let failed = score(&input(&model, None));
        let all = summarise(&[&right, &off, &failed]);
        let get = |k: &str| all.iter().find(|(n, _)| n == k).unwrap().1;
        assert_eq!(get("pairs"), Some(3.0));
        assert_eq!(get("failed"), Some(1.0));
        assert_eq!(get("vsd"), None, "no depth, no VSD");
        assert!((get("recall_5deg10cm").unwrap() - 200.0 / 3.0).abs() < 1e-9);
        let d = model.info.diameter;
        let off_mssd = (1..=10).filter(|i| 30.0 < 0.05 * *i as f64 * d).count() as f64 / 10.0;
        assert!((get("mssd").unwrap() - 100.0 * (1.0 + off_mssd) / 3.0).abs() < 1e-9);
    }
}
