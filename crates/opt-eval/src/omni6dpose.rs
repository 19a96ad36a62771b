//! The Omni6DPose protocol (docs/evaluation.md; cutoop `eval_utils.DetectMatch.calibrate_rotation` /
//! `criterion` / `metrics`, `rotation.py`, `iou/`): on matched GT–prediction pairs, the predicted
//! rotation is first replaced by the member of the object's symmetry group closest to the GT
//! (continuous symmetries stepped in 100 splits, "any" solved exactly), then per class:
//! mean IoU / degrees / centimetres, accuracies with strict comparisons, AUCs over 1-D grids and
//! VUS over 2-D grids (midpoint rule, NumPy `arange` point counts), and their class means.
//! With detection scores and per-class GT counts (cutoop `detect_scores`, `gt_n_objects`) also
//! the average precisions of IoU and pose (`compute_average_precision`, non-strict thresholds).

use std::collections::BTreeMap;

use nalgebra::{Matrix3, Rotation3, Vector3};
use opt_geometry::SymmetryCodes;

/// One matched pair.
#[derive(Debug, Clone, PartialEq)]
pub struct MatchedPair {
    /// Class label (the reference groups by it).
    pub class: String,
    /// The GT object's symmetry (per-axis codes: 0 none, 1 any, 2 quarter, 3 half).
    pub symmetry: SymmetryCodes,
    /// GT rotation, translation (m) and per-axis size (m).
    pub gt: (Matrix3<f64>, Vector3<f64>, Vector3<f64>),
    /// Predicted rotation, translation and size.
    pub pred: (Matrix3<f64>, Vector3<f64>, Vector3<f64>),
    /// Detection confidence (cutoop `detect_scores`), for the AP figures.
    pub score: Option<f64>,
}

/// Why the detection figures cannot be computed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum OmniError {
    /// GT counts were given but a pair has no detection score.
    #[error("pair {0} has no detection score (needed with gt_n_objects)")]
    MissingScore(usize),
    /// A class of the pairs has no (or a zero) GT count.
    #[error("class '{0}' has pairs but no positive count in gt_n_objects")]
    MissingCount(String),
    /// No matched pair at all: every figure would be NaN.
    #[error("the results hold no matched object: there is nothing to score")]
    NoPairs,
}

/// cutoop's `compute_average_precision`: pairs sorted by score (high first; equal scores with
/// true positives first, the documented tie rule), precision `p_i = TP_i / i` and recall
/// `r_i = TP_i / N_gt` (float32, as cutoop), padded `(r, p) = (0, 0) … (1, 0)`, and
/// `AP = Σ (r_i − r_{i−1}) p_i` over the steps where the recall changes. No suffix maximum:
/// cutoop has it commented out. NaN without pairs.
pub fn average_precision(indicator: &[bool], scores: &[f64], n_gt: usize) -> f64 {
    if indicator.is_empty() {
        return f64::NAN;
    }
    let mut order: Vec<usize> = (0..indicator.len()).collect();
    order.sort_by(|&a, &b| {
        scores[b]
            .total_cmp(&scores[a])
            .then(indicator[b].cmp(&indicator[a]))
    });
    let mut precisions = vec![0.0];
    let mut recalls = vec![0.0f32];
    let mut tp = 0usize;
    for (i, &k) in order.iter().enumerate() {
        tp += usize::from(indicator[k]);
        precisions.push(tp as f64 / (i + 1) as f64);
        recalls.push(tp as f32 / n_gt as f32);
    }
    precisions.push(0.0);
    recalls.push(1.0);
    (1..recalls.len())
        .filter(|&i| recalls[i - 1] != recalls[i])
        .map(|i| f64::from(recalls[i] - recalls[i - 1]) * precisions[i])
        .sum()
}

/// cutoop's symmetry name of a label (`any`, `cube`, `box`, `none`, `x-flip`, `y-cone`, …).
pub fn symmetry_name(codes: &SymmetryCodes) -> String {
    let c = codes.codes();
    let count = |v: i64| c.iter().filter(|&&x| x == v).count();
    let only = |v: i64| -> Option<char> {
        let hits: Vec<usize> = (0..3).filter(|&i| c[i] == v).collect();
        (hits.len() == 1).then(|| ['x', 'y', 'z'][hits[0]])
    };
    let (any, quarter, half) = (count(1), count(2), count(3));
    if any > 1 || (any > 0 && quarter > 0) {
        return "any".into();
    }
    if any == 0 {
        if quarter > 1 {
            "cube".into()
        } else if quarter == 0 {
            if half > 1 {
                "box".into()
            } else {
                only(3).map_or("none".into(), |a| format!("{a}-flip"))
            }
        } else {
            let a = only(2).expect("one quarter axis");
            if half > 0 {
                format!("{a}-square-tube")
            } else {
                format!("{a}-square-pyramid")
            }
        }
    } else {
        let a = only(1).expect("one any axis");
        if half > 0 {
            format!("{a}-cylinder")
        } else {
            format!("{a}-cone")
        }
    }
}

fn axis_vector(a: char) -> Vector3<f64> {
    match a {
        'x' => Vector3::x(),
        'y' => Vector3::y(),
        _ => Vector3::z(),
    }
}

fn rotvec(axis: Vector3<f64>, angle: f64) -> Matrix3<f64> {
    Rotation3::from_scaled_axis(axis * angle).into_inner()
}

/// The rotation group of a symmetry (cutoop `rots_of_sym`; `split` steps for continuous axes).
/// `any` is not enumerated (it is solved exactly).
pub fn symmetry_group(codes: &SymmetryCodes, split: usize) -> Vec<Matrix3<f64>> {
    let name = symmetry_name(codes);
    let snap = 2.0 * std::f64::consts::PI / split as f64;
    let rot90 = |a: char| rotvec(axis_vector(a), std::f64::consts::FRAC_PI_2);
    let rot180 = |a: char| rotvec(axis_vector(a), std::f64::consts::PI);
    let flips = || vec![Matrix3::identity(), rot180('x'), rot180('y'), rot180('z')];
    let quarters = |a: char| {
        vec![
            Matrix3::identity(),
            rot90(a),
            rot180(a),
            rot90(a).transpose(),
        ]
    };
    let first = name.chars().next().unwrap_or('n');
    match name.as_str() {
        "any" => Vec::new(),
        "cube" => {
            let mut g = Vec::new();
            for s in [Matrix3::identity(), rot90('x')] {
                for m in [
                    rot90('x') * rot90('y'),
                    rot90('x') * rot90('z'),
                    Matrix3::identity(),
                ] {
                    for h in flips() {
                        g.push(s * m * h);
                    }
                }
            }
            g
        }
        "box" => flips(),
        "none" => vec![Matrix3::identity()],
        n if n.ends_with("flip") => vec![Matrix3::identity(), rot180(first)],
        n if n.ends_with("square-tube") => {
            let mut g = Vec::new();
            for q in &quarters(first)[..2] {
                for h in flips() {
                    g.push(q * h);
                }
            }
            g
        }
        n if n.ends_with("square-pyramid") => quarters(first),
        n => {
            let v = axis_vector(first);
            let mut g: Vec<Matrix3<f64>> = (0..split).map(|s| rotvec(v, snap * s as f64)).collect();
            if n.ends_with("cylinder") {
                let half = if first == 'y' { 'x' } else { 'y' };
                let flipped: Vec<Matrix3<f64>> = g.iter().map(|r| r * rot180(half)).collect();
                g.extend(flipped);
            }
            g
        }
    }
}

/// Geodesic angle (radians) between two rotations, `arccos(clip((tr(A Bᵀ) − 1)/2))`.
pub fn rotation_angle(a: &Matrix3<f64>, b: &Matrix3<f64>) -> f64 {
    (((a * b.transpose()).trace() - 1.0) / 2.0)
        .clamp(-1.0, 1.0)
        .acos()
}

/// The calibrated prediction `R_pred · g`, g in the symmetry group minimising the angle to
/// `r_gt` (cutoop `rot_canonical_sym`, first minimum on ties); `any` gives `r_gt` itself.
pub fn calibrate_rotation(
    r_gt: &Matrix3<f64>,
    r_pred: &Matrix3<f64>,
    codes: &SymmetryCodes,
    split: usize,
) -> Matrix3<f64> {
    if symmetry_name(codes) == "any" {
        return r_pred * (r_pred.transpose() * r_gt);
    }
    let mut best = (f64::INFINITY, Matrix3::identity());
    for g in symmetry_group(codes, split) {
        let candidate = r_pred * g;
        let theta = rotation_angle(r_gt, &candidate);
        if theta < best.0 {
            best = (theta, candidate);
        }
    }
    best.1
}

/// Exact IoU of two oriented boxes (rotation, centre, per-axis size); 0 when they do not
/// overlap or the intersection is flat (cutoop returns 0 on a degenerate hull).
pub fn oriented_box_iou(
    a: (&Matrix3<f64>, &Vector3<f64>, &Vector3<f64>),
    b: (&Matrix3<f64>, &Vector3<f64>, &Vector3<f64>),
) -> f64 {
    let volume = |s: &Vector3<f64>| s.x * s.y * s.z;
    let mut faces = box_faces(b.0, b.1, b.2);
    for axis in 0..3 {
        let n: Vector3<f64> = a.0.column(axis).into();
        let c = n.dot(a.1);
        let half = a.2[axis] / 2.0;
        faces = clip_polyhedron(faces, &n, c + half);
        faces = clip_polyhedron(faces, &(-n), -c + half);
        if faces.is_empty() {
            return 0.0;
        }
    }
    let inter = polyhedron_volume(&faces);
    if inter <= 1e-15 * volume(a.2).max(volume(b.2)) {
        return 0.0;
    }
    inter / (volume(a.2) + volume(b.2) - inter)
}

type Polygon = Vec<Vector3<f64>>;

fn box_faces(r: &Matrix3<f64>, t: &Vector3<f64>, s: &Vector3<f64>) -> Vec<Polygon> {
    let corner = |i: usize| {
        let sign = |bit: usize| if i >> bit & 1 == 1 { 0.5 } else { -0.5 };
        r * Vector3::new(sign(0) * s.x, sign(1) * s.y, sign(2) * s.z) + t
    };
    // Each face: the corners with one coordinate bit fixed, in cyclic order.
    let mut faces = Vec::new();
    for axis in 0..3 {
        let (u, v) = ((axis + 1) % 3, (axis + 2) % 3);
        for side in 0..2 {
            let base = side << axis;
            faces.push(vec![
                corner(base),
                corner(base | 1 << u),
                corner(base | 1 << u | 1 << v),
                corner(base | 1 << v),
            ]);
        }
    }
    faces
}

/// Keeps the part of a convex polyhedron (faces) with `n·x ≤ d`, closing the cut with a cap.
fn clip_polyhedron(faces: Vec<Polygon>, n: &Vector3<f64>, d: f64) -> Vec<Polygon> {
    const EPS: f64 = 1e-12;
    // Nothing beyond the plane: unchanged (a face lying on it is not cut again).
    if faces.iter().flatten().all(|p| n.dot(p) - d <= EPS) {
        return faces;
    }
    if faces.iter().flatten().all(|p| n.dot(p) - d >= -EPS) {
        return Vec::new();
    }
    let mut out = Vec::new();
    let mut cap: Vec<Vector3<f64>> = Vec::new();
    for face in faces {
        let mut clipped = Vec::new();
        for i in 0..face.len() {
            let (p, q) = (face[(i + face.len() - 1) % face.len()], face[i]);
            let (dp, dq) = (n.dot(&p) - d, n.dot(&q) - d);
            if dq <= EPS {
                if dp > EPS {
                    let x = p + (q - p) * (dp / (dp - dq));
                    clipped.push(x);
                    cap.push(x);
                }
                clipped.push(q);
                if dq.abs() <= EPS {
                    cap.push(q);
                }
            } else if dp < -EPS {
                let x = p + (q - p) * (dp / (dp - dq));
                clipped.push(x);
                cap.push(x);
            }
        }
        if clipped.len() >= 3 {
            out.push(clipped);
        }
    }
    if cap.len() >= 3 {
        let centre = cap.iter().sum::<Vector3<f64>>() / cap.len() as f64;
        let u = (cap
            .iter()
            .map(|p| p - centre)
            .max_by(|a, b| a.norm().total_cmp(&b.norm()))
            .expect("points"))
        .normalize();
        let v = n.normalize().cross(&u);
        let mut ordered: Vec<(f64, Vector3<f64>)> = cap
            .iter()
            .map(|p| {
                let w = p - centre;
                (w.dot(&v).atan2(w.dot(&u)), *p)
            })
            .collect();
        ordered.sort_by(|a, b| a.0.total_cmp(&b.0));
        let mut polygon: Polygon = Vec::new();
        for (_, p) in ordered {
            if polygon
                .last()
                .is_none_or(|q: &Vector3<f64>| (q - p).norm() > 1e-12)
            {
                polygon.push(p);
            }
        }
        if polygon.len() >= 3 {
            out.push(polygon);
        }
    }
    out
}

/// Volume of a convex polyhedron: Σ over faces of area · distance to an interior point / 3.
fn polyhedron_volume(faces: &[Polygon]) -> f64 {
    let points: Vec<&Vector3<f64>> = faces.iter().flatten().collect();
    if points.is_empty() {
        return 0.0;
    }
    let centre = points.iter().copied().sum::<Vector3<f64>>() / points.len() as f64;
    let mut volume = 0.0;
    for face in faces {
        let mut area = Vector3::zeros();
        for i in 1..face.len().saturating_sub(1) {
            area += (face[i] - face[0]).cross(&(face[i + 1] - face[0]));
        }
        let norm = area.norm();
        if norm <= 0.0 {
            continue;
        }
        let height = (area / norm).dot(&(face[0] - centre)).abs();
        volume += norm / 2.0 * height / 3.0;
    }
    volume
}

/// `np.arange(lo, hi, step) + step/2`: the midpoints (NumPy's count `ceil((hi − lo)/step)`).
pub fn midpoints(lo: f64, hi: f64, step: f64) -> Vec<f64> {
    let n = ((hi - lo) / step).ceil().max(0.0) as usize;
    (0..n).map(|i| lo + i as f64 * step + step / 2.0).collect()
}

/// AUC over a 1-D grid: Σ y·step / (hi − lo).
fn auc(ind: impl Fn(f64) -> f64, (lo, hi, step): Grid) -> f64 {
    midpoints(lo, hi, step)
        .into_iter()
        .map(|x| ind(x) * step)
        .sum::<f64>()
        / (hi - lo)
}

/// VUS over a 2-D grid.
fn vus(ind: impl Fn(f64, f64) -> f64, (xl, xh, xs): Grid, (yl, yh, ys): Grid) -> f64 {
    let (gx, gy) = (midpoints(xl, xh, xs), midpoints(yl, yh, ys));
    let mut sum = 0.0;
    for &x in &gx {
        for &y in &gy {
            sum += ind(x, y) * xs * ys;
        }
    }
    sum / (xh - xl) / (yh - yl)
}

/// A 1-D threshold grid `(lo, hi, step)`.
pub type Grid = (f64, f64, f64);

/// IoU accuracy thresholds.
pub const IOU_THRESHOLDS: [f64; 3] = [0.25, 0.5, 0.75];
/// Pose accuracy thresholds (degrees, cm).
pub const POSE_THRESHOLDS: [(f64, f64); 4] = [(5.0, 2.0), (5.0, 5.0), (10.0, 2.0), (10.0, 5.0)];
/// AUC@IoU25/50/75 grids.
pub const IOU_AUC_RANGES: [Grid; 3] = [(0.25, 1.0, 0.075), (0.5, 1.0, 0.005), (0.75, 1.0, 0.0025)];
/// Rotation AUC grid (degrees).
pub const ROT_AUC_RANGE: Grid = (0.0, 5.0, 0.01);
/// Translation AUC grid (cm).
pub const TRANS_AUC_RANGE: Grid = (0.0, 10.0, 0.01);
/// VUS@5°2cm, 5°5cm, 10°2cm, 10°5cm grids.
pub const POSE_VUS_RANGES: [(Grid, Grid); 4] = [
    ((0.0, 5.0, 0.05), (0.0, 2.0, 0.02)),
    ((0.0, 5.0, 0.05), (0.0, 5.0, 0.05)),
    ((0.0, 10.0, 0.1), (0.0, 2.0, 0.02)),
    ((0.0, 10.0, 0.1), (0.0, 5.0, 0.05)),
];

/// (IoU, degrees, cm) of one pair.
pub type Criteria = (f64, f64, f64);

/// The per-pair criteria after calibration: (IoU, degrees, cm).
pub fn criteria(pair: &MatchedPair) -> Criteria {
    let (rg, tg, sg) = &pair.gt;
    let (rp, tp, sp) = &pair.pred;
    let calibrated = calibrate_rotation(rg, rp, &pair.symmetry, 100);
    let iou = oriented_box_iou((rg, tg, sg), (&calibrated, tp, sp));
    let degrees = rotation_angle(rg, &calibrated).to_degrees();
    (iou, degrees, 100.0 * (tg - tp).norm())
}

/// Every figure of one class (or the class mean), fractions in [0, 1].
#[derive(Debug, Clone, PartialEq)]
pub struct ClassFigures {
    /// Mean IoU.
    pub iou_mean: f64,
    /// Accuracy at IoU > 0.25, 0.5, 0.75.
    pub iou_acc: Vec<f64>,
    /// AUC@IoU25/50/75.
    pub iou_auc: Vec<f64>,
    /// Mean rotation error (degrees).
    pub deg_mean: f64,
    /// Mean translation error (cm).
    pub sht_mean: f64,
    /// Accuracy at deg < d and cm < c.
    pub pose_acc: Vec<f64>,
    /// Rotation AUC.
    pub deg_auc: f64,
    /// Translation AUC.
    pub sht_auc: f64,
    /// VUS per pose range.
    pub pose_vus: Vec<f64>,
    /// AP at IoU ≥ 0.25, 0.5, 0.75 (with detection scores).
    pub iou_ap: Option<Vec<f64>>,
    /// AP at deg ≤ d and cm ≤ c (with detection scores).
    pub pose_ap: Option<Vec<f64>>,
}

/// Per-class figures (by class label, sorted) and their class means.
#[derive(Debug, Clone, PartialEq)]
pub struct OmniReport {
    /// Per class.
    pub classes: BTreeMap<String, ClassFigures>,
    /// Mean over the classes present.
    pub mean: ClassFigures,
    /// Pairs evaluated.
    pub pairs: usize,
}

impl OmniReport {
    /// Every figure (%, or degrees / cm for the means) under stable keys, per class as
    /// `<class>/<key>`.
    pub fn figures(&self) -> Vec<(String, f64)> {
        let keys = |f: &ClassFigures| -> Vec<(String, f64)> {
            let mut v = vec![("iou_mean".to_string(), 100.0 * f.iou_mean)];
            for (t, a) in IOU_THRESHOLDS.iter().zip(&f.iou_acc) {
                v.push((format!("iou{}", (t * 100.0).round()), 100.0 * a));
            }
            for (t, a) in IOU_THRESHOLDS.iter().zip(&f.iou_auc) {
                v.push((format!("auc_iou{}", (t * 100.0).round()), 100.0 * a));
            }
            v.push(("deg_mean".into(), f.deg_mean));
            v.push(("cm_mean".into(), f.sht_mean));
            for ((d, c), a) in POSE_THRESHOLDS.iter().zip(&f.pose_acc) {
                v.push((format!("{d}deg{c}cm"), 100.0 * a));
            }
            v.push(("auc_deg5".into(), 100.0 * f.deg_auc));
            v.push(("auc_cm10".into(), 100.0 * f.sht_auc));
            for ((d, c), a) in POSE_THRESHOLDS.iter().zip(&f.pose_vus) {
                v.push((format!("vus_{d}deg{c}cm"), 100.0 * a));
            }
            if let Some(ap) = &f.iou_ap {
                for (t, a) in IOU_THRESHOLDS.iter().zip(ap) {
                    v.push((format!("ap_iou{}", (t * 100.0).round()), 100.0 * a));
                }
            }
            if let Some(ap) = &f.pose_ap {
                for ((d, c), a) in POSE_THRESHOLDS.iter().zip(ap) {
                    v.push((format!("ap_{d}deg{c}cm"), 100.0 * a));
                }
            }
            v
        };
        let mut out = keys(&self.mean);
        for (class, f) in &self.classes {
            out.extend(
                keys(f)
                    .into_iter()
                    .map(|(k, v)| (format!("{class}/{k}"), v)),
            );
        }
        out
    }
}

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len() as f64
}

fn class_figures(c: &[(f64, f64, f64)], detections: Option<(&[f64], usize)>) -> ClassFigures {
    let frac = |f: &dyn Fn(&(f64, f64, f64)) -> bool| {
        c.iter().filter(|x| f(x)).count() as f64 / c.len() as f64
    };
    ClassFigures {
        iou_mean: mean(&c.iter().map(|x| x.0).collect::<Vec<_>>()),
        iou_acc: IOU_THRESHOLDS.iter().map(|&t| frac(&|x| x.0 > t)).collect(),
        iou_auc: IOU_AUC_RANGES
            .iter()
            .map(|&r| auc(|t| frac(&|x| x.0 > t), r))
            .collect(),
        deg_mean: mean(&c.iter().map(|x| x.1).collect::<Vec<_>>()),
        sht_mean: mean(&c.iter().map(|x| x.2).collect::<Vec<_>>()),
        pose_acc: POSE_THRESHOLDS
            .iter()
            .map(|&(d, s)| frac(&|x| x.1 < d && x.2 < s))
            .collect(),
        deg_auc: auc(|t| frac(&|x| x.1 < t), ROT_AUC_RANGE),
        sht_auc: auc(|t| frac(&|x| x.2 < t), TRANS_AUC_RANGE),
        pose_vus: POSE_VUS_RANGES
            .iter()
            .map(|&(xr, yr)| vus(|d, s| frac(&|x| x.1 < d && x.2 < s), xr, yr))
            .collect(),
        iou_ap: detections.map(|(scores, n_gt)| {
            IOU_THRESHOLDS
                .iter()
                .map(|&t| {
                    let ind: Vec<bool> = c.iter().map(|x| x.0 >= t).collect();
                    average_precision(&ind, scores, n_gt)
                })
                .collect()
        }),
        pose_ap: detections.map(|(scores, n_gt)| {
            POSE_THRESHOLDS
                .iter()
                .map(|&(d, s)| {
                    let ind: Vec<bool> = c.iter().map(|x| x.1 <= d && x.2 <= s).collect();
                    average_precision(&ind, scores, n_gt)
                })
                .collect()
        }),
    }
}

/// Runs the protocol on matched pairs (no AP figures).
pub fn evaluate(pairs: &[MatchedPair]) -> Result<OmniReport, OmniError> {
    evaluate_detections(pairs, None)
}

/// Runs the protocol on matched pairs; with the per-class GT counts of the detection setting
/// (cutoop `gt_n_objects`; every pair then needs its `score`) also the AP figures.
pub fn evaluate_detections(
    pairs: &[MatchedPair],
    gt_n_objects: Option<&BTreeMap<String, usize>>,
) -> Result<OmniReport, OmniError> {
    if pairs.is_empty() {
        return Err(OmniError::NoPairs);
    }
    if gt_n_objects.is_some()
        && let Some(i) = pairs.iter().position(|p| p.score.is_none())
    {
        return Err(OmniError::MissingScore(i));
    }
    let mut by_class: BTreeMap<String, (Vec<Criteria>, Vec<f64>)> = BTreeMap::new();
    for p in pairs {
        let entry = by_class.entry(p.class.clone()).or_default();
        entry.0.push(criteria(p));
        entry.1.push(p.score.unwrap_or(0.0));
    }
    let mut classes: BTreeMap<String, ClassFigures> = BTreeMap::new();
    for (k, (c, scores)) in &by_class {
        let detections = match gt_n_objects {
            Some(counts) => match counts.get(k) {
                Some(&n) if n > 0 => Some((scores.as_slice(), n)),
                _ => return Err(OmniError::MissingCount(k.clone())),
            },
            None => None,
        };
        classes.insert(k.clone(), class_figures(c, detections));
    }
    let all: Vec<&ClassFigures> = classes.values().collect();
    let col =
        |f: &dyn Fn(&ClassFigures) -> f64| mean(&all.iter().map(|c| f(c)).collect::<Vec<_>>());
    let cols = |n: usize, f: &dyn Fn(&ClassFigures, usize) -> f64| {
        (0..n).map(|i| col(&|c| f(c, i))).collect::<Vec<_>>()
    };
    let with_ap = gt_n_objects.is_some();
    let mean_figures = ClassFigures {
        iou_mean: col(&|c| c.iou_mean),
        iou_acc: cols(3, &|c, i| c.iou_acc[i]),
        iou_auc: cols(3, &|c, i| c.iou_auc[i]),
        deg_mean: col(&|c| c.deg_mean),
        sht_mean: col(&|c| c.sht_mean),
        pose_acc: cols(4, &|c, i| c.pose_acc[i]),
        deg_auc: col(&|c| c.deg_auc),
        sht_auc: col(&|c| c.sht_auc),
        pose_vus: cols(4, &|c, i| c.pose_vus[i]),
        iou_ap: with_ap.then(|| cols(3, &|c, i| c.iou_ap.as_ref().expect("AP")[i])),
        pose_ap: with_ap.then(|| cols(4, &|c, i| c.pose_ap.as_ref().expect("AP")[i])),
    };
    Ok(OmniReport {
        classes,
        mean: mean_figures,
        pairs: pairs.len(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn average_precision_is_cutoops() {
        // cutoop's doctest: equal scores, true positives first, N_gt = M.
        let ind = [true, false, true, false, true, false, false];
        assert_eq!(average_precision(&ind, &[1.0; 7], 7), 0.4285714328289032);
        // Ordered by score: TP, FP, TP with 4 GT objects → 1·¼ + ⅔·¼, no suffix maximum.
        let ap = average_precision(&[true, true, false], &[0.9, 0.1, 0.5], 4);
        assert!((ap - (0.25 + 0.25 * 2.0 / 3.0)).abs() < 1e-7, "{ap}");
        assert!(average_precision(&[], &[], 3).is_nan());
    }

    fn codes(c: [i64; 3]) -> SymmetryCodes {
        SymmetryCodes::from_codes(c).unwrap()
    }

    #[test]
    fn symmetry_names_follow_cutoop() {
        for (c, name) in [
            ([0, 0, 0], "none"),
            ([1, 1, 0], "any"),
            ([2, 2, 2], "cube"),
            ([3, 3, 3], "box"),
            ([0, 3, 0], "y-flip"),
            ([3, 2, 3], "y-square-tube"),
            ([0, 0, 2], "z-square-pyramid"),
            ([3, 1, 3], "y-cylinder"),
            ([1, 0, 0], "x-cone"),
        ] {
            assert_eq!(symmetry_name(&codes(c)), name, "{c:?}");
        }
        assert_eq!(symmetry_group(&codes([2, 2, 2]), 100).len(), 24);
        assert_eq!(symmetry_group(&codes([3, 1, 3]), 100).len(), 200);
        assert_eq!(symmetry_group(&codes([0, 1, 0]), 100).len(), 100);
        // The 24 cube rotations are distinct.
        let cube = symmetry_group(&codes([2, 2, 2]), 100);
        for i in 0..24 {
            for j in i + 1..24 {
                assert!((cube[i] * cube[j].transpose() - Matrix3::identity()).norm() > 0.1);
            }
        }
    }

    #[test]
    fn calibration_removes_the_symmetric_part_of_the_error() {
        let r_gt = Rotation3::from_euler_angles(0.3, -0.4, 1.1).into_inner();
        // A cone about y: a turn about the object's y axis costs nothing (to the 1.8° grid).
        let turn = rotvec(Vector3::y(), 1.0);
        let calibrated = calibrate_rotation(&r_gt, &(r_gt * turn), &codes([0, 1, 0]), 100);
        assert!(rotation_angle(&r_gt, &calibrated).to_degrees() < 1.8 + 1e-9);
        // A flip about y is exact for y-flip; a 10° tilt about x stays.
        let flip =
            rotvec(Vector3::y(), std::f64::consts::PI) * rotvec(Vector3::x(), 10f64.to_radians());
        let calibrated = calibrate_rotation(&r_gt, &(r_gt * flip), &codes([0, 3, 0]), 100);
        assert!((rotation_angle(&r_gt, &calibrated).to_degrees() - 10.0).abs() < 1e-9);
        // "any": exactly the GT.
        let calibrated = calibrate_rotation(&r_gt, &Matrix3::identity(), &codes([1, 1, 1]), 100);
        assert!(rotation_angle(&r_gt, &calibrated) < 1e-7);
    }

    #[test]
    fn oriented_iou_has_known_values() {
        let id = Matrix3::identity();
        let s = Vector3::new(0.2, 0.2, 0.2);
        let t0 = Vector3::zeros();
        assert!((oriented_box_iou((&id, &t0, &s), (&id, &t0, &s)) - 1.0).abs() < 1e-12);
        let t1 = Vector3::new(0.05, 0.0, 0.0);
        assert!((oriented_box_iou((&id, &t0, &s), (&id, &t1, &s)) - 0.6).abs() < 1e-12);
        // A unit square turned 45° about z inside a larger one: area ratio of the square
        // (side 1) to the 2×2 one, depth equal.
        let turned = rotvec(Vector3::z(), std::f64::consts::FRAC_PI_4);
        let big = Vector3::new(2.0, 2.0, 1.0);
        let small = Vector3::new(1.0, 1.0, 1.0);
        let iou = oriented_box_iou((&id, &t0, &big), (&turned, &t0, &small));
        assert!((iou - 0.25).abs() < 1e-12, "{iou}");
        // Two unit cubes, one turned 45° about z: the intersection is an octagonal prism of
        // area 2(√2 − 1)·… = 8·(√2−1)/... computed in closed form below.
        let a = oriented_box_iou((&id, &t0, &small), (&turned, &t0, &small));
        let octagon = 2.0 * (2f64.sqrt() - 1.0); // area of the regular octagon inside both
        assert!((a - octagon / (2.0 - octagon)).abs() < 1e-12, "{a}");
        // Disjoint and touching boxes.
        let far = Vector3::new(1.0, 0.0, 0.0);
        assert_eq!(oriented_box_iou((&id, &t0, &s), (&id, &far, &s)), 0.0);
        let touching = Vector3::new(0.2, 0.0, 0.0);
        assert_eq!(oriented_box_iou((&id, &t0, &s), (&id, &touching, &s)), 0.0);
    }

    #[test]
    fn grids_have_numpy_point_counts() {
        assert_eq!(midpoints(0.25, 1.0, 0.075).len(), 10);
        assert_eq!(midpoints(0.5, 1.0, 0.005).len(), 100);
        assert_eq!(midpoints(0.75, 1.0, 0.0025).len(), 100);
        assert_eq!(midpoints(0.0, 5.0, 0.05).len(), 100);
        assert_eq!(midpoints(0.0, 2.0, 0.02).len(), 100);
        assert_eq!(midpoints(0.0, 10.0, 0.1).len(), 100);
        assert_eq!(midpoints(0.0, 5.0, 0.01).len(), 500);
        assert_eq!(midpoints(0.0, 10.0, 0.01).len(), 1000);
    }
}
