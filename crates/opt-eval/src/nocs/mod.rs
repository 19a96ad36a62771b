//! The NOCS / CAMERA25 / REAL275 mAP protocol and its HouseCat6D variant (docs/evaluation.md; NOCS
//! `utils.py` `compute_mAP`, `compute_3d_matches`, `compute_RT_overlaps`,
//! `compute_match_from_degree_cm`), reproduced with its quirks: the legacy IoU's per-corner
//! min/max, strict IoU matching after a `<` early stop, pose matching restricted to the IoU-0.1
//! matches and walked by `deg + cm`, the GT class deciding the rotation symmetry, and the VOC
//! all-point AP.

use nalgebra::{Matrix3, Matrix4, Vector3};
use opt_data::categories::{Category, CategoryTable, Symmetry};

mod boxes;

pub use boxes::{ClassBox, IouVariant, box_iou, rt_errors, symmetric_box_iou};

use crate::average_precision::voc_average_precision;
use crate::error::ResultsError;

/// The ground truth and predictions of one image, as a NOCS result pickle holds them.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ImageResult {
    /// Where it came from (reports name it).
    pub image_path: String,
    /// GT class ids (1-based).
    pub gt_class_ids: Vec<u32>,
    /// GT sRT, NOCS → camera (metres).
    pub gt_rts: Vec<Matrix4<f64>>,
    /// GT box sizes in NOCS units.
    pub gt_scales: Vec<Vector3<f64>>,
    /// GT handle visibility (mugs; 1 = visible).
    pub gt_handle_visibility: Vec<bool>,
    /// Predicted class ids.
    pub pred_class_ids: Vec<u32>,
    /// Prediction scores.
    pub pred_scores: Vec<f64>,
    /// Predicted sRT.
    pub pred_rts: Vec<Matrix4<f64>>,
    /// Predicted box sizes.
    pub pred_scales: Vec<Vector3<f64>>,
}

/// A protocol: its categories and thresholds.
#[derive(Debug, Clone, PartialEq)]
pub struct Protocol {
    /// Name in reports (`nocs`, `housecat6d`).
    pub name: &'static str,
    /// Categories (symmetries included).
    pub categories: CategoryTable,
    /// IoU thresholds reported.
    pub iou_thresholds: Vec<f64>,
    /// (degrees, centimetres) thresholds reported.
    pub pose_thresholds: Vec<(f64, f64)>,
    /// IoU whose matches pose matching is restricted to (NOCS: 0.1).
    pub iou_pose_threshold: f64,
    /// Whether the pose matching keeps every GT of the class (LaPose's CASS-derived code filters
    /// only the predictions to the IoU matches) instead of only the IoU-matched GTs (NOCS), so
    /// unmatched GTs count in the recall.
    pub pose_over_all_gts: bool,
    /// Report keys of the IoU thresholds (`iou25`, …).
    pub iou_keys: Vec<String>,
    /// Report keys of the pose thresholds (`5deg2cm`, …).
    pub pose_keys: Vec<String>,
}

fn iou_keys(prefix: &str, t: &[f64]) -> Vec<String> {
    t.iter()
        .map(|t| format!("{prefix}{}", (t * 100.0).round() as i64))
        .collect()
}

fn pose_keys(t: &[(f64, f64)]) -> Vec<String> {
    t.iter().map(|(d, c)| format!("{d}deg{c}cm")).collect()
}

impl Protocol {
    /// NOCS CAMERA25 / REAL275: IoU25/50/75, 5°2cm, 5°5cm, 10°2cm, 10°5cm.
    pub fn nocs() -> Self {
        let iou = vec![0.25, 0.5, 0.75];
        let pose = vec![(5.0, 2.0), (5.0, 5.0), (10.0, 2.0), (10.0, 5.0)];
        Self {
            name: "nocs",
            categories: opt_data::categories::NOCS,
            iou_keys: iou_keys("iou", &iou),
            pose_keys: pose_keys(&pose),
            iou_thresholds: iou,
            pose_thresholds: pose,
            iou_pose_threshold: 0.1,
            pose_over_all_gts: false,
        }
    }

    /// HouseCat6D: IoU 10/25/50/75, degrees {5, 10} × shifts {2, 5, 10} cm.
    pub fn housecat6d() -> Self {
        let mut pose = Vec::new();
        for d in [5.0, 10.0] {
            for c in [2.0, 5.0, 10.0] {
                pose.push((d, c));
            }
        }
        let iou = vec![0.10, 0.25, 0.50, 0.75];
        Self {
            name: "housecat6d",
            categories: opt_data::categories::HOUSECAT6D,
            iou_keys: iou_keys("iou", &iou),
            pose_keys: pose_keys(&pose),
            iou_thresholds: iou,
            pose_thresholds: pose,
            iou_pose_threshold: 0.1,
            pose_over_all_gts: false,
        }
    }

    /// REAL275 scale-agnostic (LaPose `evaluate.py` with its CASS-derived `eval_utils_cass.py`,
    /// docs/evaluation.md): on [`normalise_scale`]d results, NIoU25/50/75 and 5°0.2d, 5°0.5d, 10°0.2d,
    /// 10°0.5d, 0.2d, 0.5d, 5°, 10° — shifts in units of the object diagonal (20 ≙ 0.2·d),
    /// one-sided thresholds as 360° or an unbounded shift (LaPose appends 360° and 100000); the
    /// pose recall counts every GT of the class (`pose_over_all_gts`).
    pub fn real275_scale_agnostic() -> Self {
        let pose = vec![
            (5.0, 20.0),
            (5.0, 50.0),
            (10.0, 20.0),
            (10.0, 50.0),
            (360.0, 20.0),
            (360.0, 50.0),
            (5.0, f64::INFINITY),
            (10.0, f64::INFINITY),
        ];
        let names = [
            "5deg0.2d",
            "5deg0.5d",
            "10deg0.2d",
            "10deg0.5d",
            "0.2d",
            "0.5d",
            "5deg",
            "10deg",
        ];
        Self {
            name: "real275-scale-agnostic",
            categories: opt_data::categories::NOCS,
            iou_thresholds: vec![0.25, 0.5, 0.75],
            iou_keys: vec!["niou25".into(), "niou50".into(), "niou75".into()],
            pose_thresholds: pose,
            pose_keys: names.iter().map(|s| s.to_string()).collect(),
            iou_pose_threshold: 0.1,
            pose_over_all_gts: true,
        }
    }
}

/// The scale-agnostic form of results (LaPose `evaluate.py`, docs/evaluation.md): each whole sRT divided by
/// its own s = ∛det(sR) (so R and t/s remain), and the predicted box sizes L2-normalised (LaPose's
/// inference does it); the GT sizes stay as given — NOCS's are unit-diagonal already, and
/// LaPose's evaluation does not touch them.
pub fn normalise_scale(results: &[ImageResult]) -> Vec<ImageResult> {
    let rt = |m: &Matrix4<f64>| {
        let sr: Matrix3<f64> = m.fixed_view::<3, 3>(0, 0).into();
        let s = sr.determinant().cbrt();
        let mut out = m / s;
        out[(3, 3)] = 1.0;
        out
    };
    let unit = |v: &Vector3<f64>| v / v.norm();
    results
        .iter()
        .map(|r| ImageResult {
            gt_rts: r.gt_rts.iter().map(rt).collect(),
            pred_rts: r.pred_rts.iter().map(rt).collect(),
            pred_scales: r.pred_scales.iter().map(unit).collect(),
            ..r.clone()
        })
        .collect()
}

/// Indices sorting `v` descending as NumPy's `argsort(v)[::-1]` (stable ascending, reversed).
fn argsort_descending(v: &[f64]) -> Vec<usize> {
    let mut order: Vec<usize> = (0..v.len()).collect();
    order.sort_by(|&a, &b| v[a].total_cmp(&v[b]));
    order.reverse();
    order
}

/// Per-class accumulation: for every threshold, the match flag and score of each prediction
/// and the number of GT instances.
#[derive(Debug, Clone, Default)]
struct ClassMatches {
    iou: Vec<(Vec<bool>, Vec<f64>, usize)>,
    pose: Vec<(Vec<bool>, Vec<f64>, usize)>,
}

/// The mAP tables.
#[derive(Debug, Clone, PartialEq)]
pub struct MapReport {
    /// Protocol name.
    pub protocol: &'static str,
    /// IoU variant used.
    pub iou_variant: IouVariant,
    /// Class names, in id order.
    pub classes: Vec<&'static str>,
    /// IoU thresholds.
    pub iou_thresholds: Vec<f64>,
    /// Pose thresholds.
    pub pose_thresholds: Vec<(f64, f64)>,
    /// Report keys of the IoU thresholds.
    pub iou_keys: Vec<String>,
    /// Report keys of the pose thresholds.
    pub pose_keys: Vec<String>,
    /// AP per class (rows, id order) and IoU threshold; NaN for a class without GT.
    pub iou_ap: Vec<Vec<f64>>,
    /// AP per class and pose threshold.
    pub pose_ap: Vec<Vec<f64>>,
    /// Images evaluated.
    pub images: usize,
}

impl MapReport {
    /// Mean over the classes of one IoU threshold column (the reference's `np.mean`: NaN if a
    /// class is NaN).
    pub fn mean_iou_ap(&self, t: usize) -> f64 {
        mean(self.iou_ap.iter().map(|r| r[t]))
    }

    /// Mean over the classes of one pose threshold column.
    pub fn mean_pose_ap(&self, t: usize) -> f64 {
        mean(self.pose_ap.iter().map(|r| r[t]))
    }

    /// Every figure under a stable key (`iou25`, `5deg2cm`, …; per class as `<class>/<key>`),
    /// in percent.
    pub fn figures(&self) -> Vec<(String, f64)> {
        let (iou_keys, pose_keys) = (&self.iou_keys, &self.pose_keys);
        let mut out = Vec::new();
        for (t, k) in iou_keys.iter().enumerate() {
            out.push((k.clone(), 100.0 * self.mean_iou_ap(t)));
        }
        for (t, k) in pose_keys.iter().enumerate() {
            out.push((k.clone(), 100.0 * self.mean_pose_ap(t)));
        }
        for (c, name) in self.classes.iter().enumerate() {
            for (t, k) in iou_keys.iter().enumerate() {
                out.push((format!("{name}/{k}"), 100.0 * self.iou_ap[c][t]));
            }
            for (t, k) in pose_keys.iter().enumerate() {
                out.push((format!("{name}/{k}"), 100.0 * self.pose_ap[c][t]));
            }
        }
        out
    }
}

fn mean(v: impl Iterator<Item = f64>) -> f64 {
    let v: Vec<f64> = v.collect();
    v.iter().sum::<f64>() / v.len() as f64
}

/// Checks that `results` can be scored by `protocol`: every class id is one of its categories
/// (0, the reference's background, is skipped as it skips it), and some image holds a
/// ground-truth object — a mAP over nothing is an error, not a table of zeros.
pub fn check_results(results: &[ImageResult], protocol: &Protocol) -> Result<(), ResultsError> {
    let known = protocol.categories.categories.len() as u32;
    for r in results {
        for (field, ids) in [
            ("gt_class_ids", &r.gt_class_ids),
            ("pred_class_ids", &r.pred_class_ids),
        ] {
            if let Some((i, id)) = ids.iter().enumerate().find(|&(_, &id)| id > known) {
                return Err(ResultsError::Field {
                    path: r.image_path.clone().into(),
                    field: field.into(),
                    message: format!(
                        "entry {i} is class {id}, but the {} protocol has classes 1–{known}",
                        protocol.name
                    ),
                });
            }
        }
    }
    if results.iter().all(|r| r.gt_class_ids.is_empty()) {
        return Err(ResultsError::Read {
            path: results
                .first()
                .map_or_else(Default::default, |r| r.image_path.clone().into()),
            message: format!(
                "none of the {} result images holds a ground-truth object: there is nothing \
                 to score",
                results.len()
            ),
        });
    }
    Ok(())
}

/// Runs the protocol over every image (after [`check_results`]).
pub fn evaluate(
    results: &[ImageResult],
    protocol: &Protocol,
    variant: IouVariant,
) -> Result<MapReport, ResultsError> {
    check_results(results, protocol)?;
    let categories = &protocol.categories;
    let mut iou_list = protocol.iou_thresholds.clone();
    let pose_iou_index = match iou_list
        .iter()
        .position(|&t| (t - protocol.iou_pose_threshold).abs() < 1e-12)
    {
        Some(i) => i,
        None => {
            iou_list.push(protocol.iou_pose_threshold);
            iou_list.len() - 1
        }
    };
    let mut acc: Vec<ClassMatches> = (0..categories.categories.len())
        .map(|_| ClassMatches {
            iou: vec![(Vec::new(), Vec::new(), 0); iou_list.len()],
            pose: vec![(Vec::new(), Vec::new(), 0); protocol.pose_thresholds.len()],
        })
        .collect();
    let mut images = 0;
    for r in results {
        if r.gt_class_ids.is_empty() && r.pred_class_ids.is_empty() {
            continue;
        }
        images += 1;
        for (ci, category) in categories.categories.iter().enumerate() {
            let matching = ClassMatching {
                protocol,
                variant,
                iou_list: &iou_list,
                pose_iou_index,
            };
            matching.accumulate(r, category, &mut acc[ci]);
        }
    }
    Ok(MapReport {
        protocol: protocol.name,
        iou_variant: variant,
        classes: categories.categories.iter().map(|c| c.name).collect(),
        iou_thresholds: protocol.iou_thresholds.clone(),
        pose_thresholds: protocol.pose_thresholds.clone(),
        iou_keys: protocol.iou_keys.clone(),
        pose_keys: protocol.pose_keys.clone(),
        iou_ap: acc
            .iter()
            .map(|a| {
                a.iou[..protocol.iou_thresholds.len()]
                    .iter()
                    .map(class_ap)
                    .collect()
            })
            .collect(),
        pose_ap: acc
            .iter()
            .map(|a| a.pose.iter().map(class_ap).collect())
            .collect(),
        images,
    })
}

/// A class's AP from its matches, scores and GT count. No GT: the reference divides by zero —
/// NaN with predictions, but AP 0 for a class with neither GT nor predictions (its padded
/// precision/recall arrays give Σ = 0).
fn class_ap((matched, scores, n_gt): &(Vec<bool>, Vec<f64>, usize)) -> f64 {
    if *n_gt == 0 && matched.is_empty() {
        0.0
    } else {
        voc_average_precision(matched, scores, *n_gt).unwrap_or(f64::NAN)
    }
}

/// How one image's objects of one class are matched: the protocol, the IoU variant, the IoU
/// thresholds (the protocol's plus the pose-matching one) and which of them the pose matching
/// keeps.
struct ClassMatching<'a> {
    protocol: &'a Protocol,
    variant: IouVariant,
    iou_list: &'a [f64],
    pose_iou_index: usize,
}

impl ClassMatching<'_> {
    /// Adds image `r`'s matches of `category` at every IoU and pose threshold to `acc`.
    fn accumulate(&self, r: &ImageResult, category: &Category, acc: &mut ClassMatches) {
        let categories = &self.protocol.categories;
        let cls = category.id;
        let gts: Vec<usize> = (0..r.gt_class_ids.len())
            .filter(|&j| r.gt_class_ids[j] == cls)
            .collect();
        let preds: Vec<usize> = (0..r.pred_class_ids.len())
            .filter(|&i| r.pred_class_ids[i] == cls)
            .collect();
        // Non-mug-like classes use handle visibility 1, as the reference sets it.
        let handle = |j: usize| {
            if category.symmetry == Symmetry::ContinuousYUnlessHandleVisible {
                r.gt_handle_visibility.get(j).copied().unwrap_or(true)
            } else {
                true
            }
        };
        // Predictions by score, descending.
        let scores: Vec<f64> = preds.iter().map(|&i| r.pred_scores[i]).collect();
        let preds: Vec<usize> = argsort_descending(&scores)
            .into_iter()
            .map(|k| preds[k])
            .collect();
        let same_class = |p: usize, g: usize| r.pred_class_ids[preds[p]] == r.gt_class_ids[gts[g]];
        let overlaps: Vec<Vec<f64>> = preds
            .iter()
            .map(|&i| {
                gts.iter()
                    .map(|&j| {
                        let pred = ClassBox {
                            rt: &r.pred_rts[i],
                            size: &r.pred_scales[i],
                            class: r.pred_class_ids[i],
                        };
                        let gt = ClassBox {
                            rt: &r.gt_rts[j],
                            size: &r.gt_scales[j],
                            class: r.gt_class_ids[j],
                        };
                        symmetric_box_iou(pred, gt, handle(j), categories, self.variant)
                    })
                    .collect()
            })
            .collect();
        let mut pose_candidates = None;
        for (t, &thres) in self.iou_list.iter().enumerate() {
            let (pred_match, gt_match) = match_by_iou(&overlaps, gts.len(), thres, same_class);
            let entry = &mut acc.iou[t];
            entry.0.extend(pred_match.iter().map(Option::is_some));
            entry.1.extend(preds.iter().map(|&i| r.pred_scores[i]));
            entry.2 += gts.len();
            if t == self.pose_iou_index {
                pose_candidates = Some((pred_match, gt_match));
            }
        }
        // Pose matching among the IoU-0.1 matches.
        let (iou_preds, iou_gts) = pose_candidates.expect("the pose IoU threshold is listed");
        let kept_preds: Vec<usize> = (0..preds.len())
            .filter(|&p| iou_preds[p].is_some())
            .collect();
        let kept_gts: Vec<usize> = (0..gts.len())
            .filter(|&g| self.protocol.pose_over_all_gts || iou_gts[g].is_some())
            .collect();
        let errors: Vec<Vec<(f64, f64)>> = kept_preds
            .iter()
            .map(|&p| {
                kept_gts
                    .iter()
                    .map(|&g| {
                        let (i, j) = (preds[p], gts[g]);
                        rt_errors(
                            &r.pred_rts[i],
                            &r.gt_rts[j],
                            r.gt_class_ids[j],
                            handle(j),
                            categories,
                        )
                    })
                    .collect()
            })
            .collect();
        for (t, &(deg, cm)) in self.protocol.pose_thresholds.iter().enumerate() {
            let pred_matched = match_by_pose(&errors, deg, cm, |p, g| {
                same_class(kept_preds[p], kept_gts[g])
            });
            let entry = &mut acc.pose[t];
            entry.0.extend(pred_matched.iter().copied());
            entry
                .1
                .extend(kept_preds.iter().map(|&p| r.pred_scores[preds[p]]));
            entry.2 += kept_gts.len();
        }
    }
}

/// NOCS's IoU matching at one threshold: predictions in score order walk the GTs by IoU
/// descending, skip matched ones, stop below the threshold, skip a class mismatch, and match
/// only above it (strict). `overlaps` is predictions × `gts`. Returns each prediction's GT and
/// each GT's prediction.
fn match_by_iou(
    overlaps: &[Vec<f64>],
    gts: usize,
    thres: f64,
    same_class: impl Fn(usize, usize) -> bool,
) -> (Vec<Option<usize>>, Vec<Option<usize>>) {
    let mut gt_match: Vec<Option<usize>> = vec![None; gts];
    let mut pred_match: Vec<Option<usize>> = vec![None; overlaps.len()];
    for p in 0..overlaps.len() {
        for g in argsort_descending(&overlaps[p]) {
            if gt_match[g].is_some() {
                continue;
            }
            let iou = overlaps[p][g];
            if iou < thres {
                break;
            }
            if !same_class(p, g) {
                continue;
            }
            if iou > thres {
                gt_match[g] = Some(p);
                pred_match[p] = Some(g);
                break;
            }
        }
    }
    (pred_match, gt_match)
}

/// NOCS's pose matching at one (degree, cm) threshold: each prediction walks the unmatched GTs
/// of its class by degree + cm ascending and takes the first within both (inclusive). Returns
/// which predictions matched.
fn match_by_pose(
    errors: &[Vec<(f64, f64)>],
    deg: f64,
    cm: f64,
    same_class: impl Fn(usize, usize) -> bool,
) -> Vec<bool> {
    let gts = errors.first().map_or(0, Vec::len);
    let mut gt_matched = vec![false; gts];
    let mut pred_matched = vec![false; errors.len()];
    for p in 0..errors.len() {
        let sums: Vec<f64> = errors[p].iter().map(|(d, c)| d + c).collect();
        let mut order: Vec<usize> = (0..sums.len()).collect();
        order.sort_by(|&a, &b| sums[a].total_cmp(&sums[b]));
        for g in order {
            if gt_matched[g] || !same_class(p, g) {
                continue;
            }
            let (d, c) = errors[p][g];
            if d > deg || c > cm {
                continue;
            }
            gt_matched[g] = true;
            pred_matched[p] = true;
            break;
        }
    }
    pred_matched
}

#[cfg(test)]
mod tests {
    use super::boxes::tests::srt;
    use super::*;
    use nalgebra::Rotation3;

    /// One image with one object of every NOCS class, predicted exactly.
    fn perfect_image() -> ImageResult {
        let mut r = ImageResult::default();
        for class in 1..=6u32 {
            let rt = srt(
                Rotation3::from_euler_angles(0.2 * class as f64, 0.1, -0.3).into(),
                0.2,
                [0.3 * class as f64, 0.0, 1.5],
            );
            let size = Vector3::new(0.5, 0.8, 0.4);
            r.gt_class_ids.push(class);
            r.gt_rts.push(rt);
            r.gt_scales.push(size);
            r.gt_handle_visibility.push(true);
            r.pred_class_ids.push(class);
            r.pred_scores.push(0.5 + 0.05 * class as f64);
            r.pred_rts.push(rt);
            r.pred_scales.push(size);
        }
        r
    }

    #[test]
    fn exact_predictions_give_full_map_and_shifts_cost_what_they_should() {
        let protocol = Protocol::nocs();
        let report = evaluate(&[perfect_image()], &protocol, IouVariant::Legacy).unwrap();
        for (k, v) in report.figures().iter().filter(|(k, _)| !k.contains('/')) {
            assert!((v - 100.0).abs() < 1e-9, "{k} = {v}");
        }
        // Move the laptop prediction 3 cm: it fails 2 cm but passes 5 cm.
        let mut r = perfect_image();
        r.pred_rts[4][(0, 3)] += 0.03;
        let report = evaluate(&[r], &protocol, IouVariant::Corrected).unwrap();
        let figures: std::collections::HashMap<String, f64> =
            report.figures().into_iter().collect();
        assert!((figures["5deg2cm"] - 500.0 / 6.0).abs() < 1e-9);
        assert!((figures["5deg5cm"] - 100.0).abs() < 1e-9);
        assert!((figures["laptop/10deg2cm"]).abs() < 1e-9);
        assert!((figures["laptop/iou25"] - 100.0).abs() < 1e-9);
    }

    #[test]
    fn a_ranked_false_positive_gives_the_voc_ap() {
        // Two bottles; predictions: TP (0.9), a far-away FP (0.8), TP (0.7):
        // precision 1, 1/2, 2/3 at recall 1/2, 1/2, 1 → AP = 0.5·1 + 0.5·2/3.
        let mut r = ImageResult::default();
        let size = Vector3::new(0.3, 0.6, 0.3);
        for (k, x) in [-0.2, 0.2].iter().enumerate() {
            let rt = srt(Matrix3::identity(), 0.2, [*x, 0.0, 1.0]);
            r.gt_class_ids.push(1);
            r.gt_rts.push(rt);
            r.gt_scales.push(size);
            r.gt_handle_visibility.push(true);
            r.pred_class_ids.push(1);
            r.pred_scores.push([0.9, 0.7][k]);
            r.pred_rts.push(rt);
            r.pred_scales.push(size);
        }
        r.pred_class_ids.push(1);
        r.pred_scores.push(0.8);
        r.pred_rts
            .push(srt(Matrix3::identity(), 0.2, [1.0, 1.0, 3.0]));
        r.pred_scales.push(size);
        let report = evaluate(&[r], &Protocol::nocs(), IouVariant::Legacy).unwrap();
        let want = 0.5 + 0.5 * 2.0 / 3.0;
        assert!(
            (report.iou_ap[0][1] - want).abs() < 1e-6,
            "{:?}",
            report.iou_ap[0]
        );
        // The FP never matched at IoU 0.1, so pose AP sees only the two matched pairs.
        assert!((report.pose_ap[0][0] - 1.0).abs() < 1e-9);
        // Classes with neither GT nor predictions score 0, as in the reference's mean.
        assert_eq!(report.iou_ap[2][1], 0.0);
    }

    #[test]
    fn scale_agnostic_metrics_ignore_a_global_scale() {
        // An RGB-only prediction right up to scale: sR and t both doubled.
        let mut r = perfect_image();
        for m in &mut r.pred_rts {
            *m = {
                let mut d = *m * 2.0;
                d[(3, 3)] = 1.0;
                d
            };
        }
        let plain = evaluate(
            std::slice::from_ref(&r),
            &Protocol::nocs(),
            IouVariant::Corrected,
        )
        .unwrap();
        assert!(plain.mean_iou_ap(2) < 1e-9, "metric IoU75 fails");
        let p = Protocol::real275_scale_agnostic();
        let report = evaluate(&normalise_scale(&[r.clone()]), &p, IouVariant::Corrected).unwrap();
        let figures: std::collections::HashMap<String, f64> =
            report.figures().into_iter().collect();
        for k in [
            "niou75",
            "5deg0.2d",
            "5deg0.5d",
            "10deg0.2d",
            "10deg0.5d",
            "0.2d",
            "5deg",
            "10deg",
        ] {
            assert!((figures[k] - 100.0).abs() < 1e-9, "{k} = {}", figures[k]);
        }
        // Shift the camera's normalised centre by 0.3·d: fails 0.2d, passes 0.5d and 5°.
        let mut shifted = r;
        let k = 2; // camera
        let s = (shifted.pred_rts[k].fixed_view::<3, 3>(0, 0).determinant()).cbrt();
        shifted.pred_rts[k][(2, 3)] += 0.3 * s;
        let report = evaluate(&normalise_scale(&[shifted]), &p, IouVariant::Corrected).unwrap();
        let figures: std::collections::HashMap<String, f64> =
            report.figures().into_iter().collect();
        assert!(figures["camera/0.2d"].abs() < 1e-9);
        assert!((figures["camera/5deg0.5d"] - 100.0).abs() < 1e-9);
        assert!((figures["camera/5deg"] - 100.0).abs() < 1e-9);
    }

    #[test]
    fn unknown_classes_and_results_without_objects_are_refused() {
        let mut r = perfect_image();
        r.image_path = "scene_1/0000.pkl".into();
        r.pred_class_ids[2] = 1000;
        let e = evaluate(&[r], &Protocol::nocs(), IouVariant::Legacy)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("scene_1/0000.pkl") && e.contains("pred_class_ids") && e.contains("1000"),
            "{e}"
        );
        let empty = ImageResult::default();
        let e = evaluate(&[empty], &Protocol::nocs(), IouVariant::Legacy)
            .unwrap_err()
            .to_string();
        assert!(e.contains("nothing to score"), "{e}");
        assert!(evaluate(&[], &Protocol::nocs(), IouVariant::Legacy).is_err());
    }

    #[test]
    fn housecat6d_reports_its_grid() {
        let p = Protocol::housecat6d();
        assert_eq!(p.iou_thresholds.len(), 4);
        assert_eq!(p.pose_thresholds.len(), 6);
        let report = evaluate(&[perfect_image()], &p, IouVariant::Legacy).unwrap();
        let keys: Vec<String> = report
            .figures()
            .into_iter()
            .map(|(k, _)| k)
            .filter(|k| !k.contains('/'))
            .collect();
        assert_eq!(
            keys,
            [
                "iou10",
                "iou25",
                "iou50",
                "iou75",
                "5deg2cm",
                "5deg5cm",
                "5deg10cm",
                "10deg2cm",
                "10deg5cm",
                "10deg10cm"
            ]
        );
        assert_eq!(report.classes.len(), 10);
    }
}
