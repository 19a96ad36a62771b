//! The Omni6DPose protocol against cutoop's outputs (tests/data/README.md): per-pair IoU,
//! calibrated rotation error and shift, and every figure per class and mean.

use std::path::Path;

use opt_eval::omni6dpose::{criteria, evaluate};
use opt_eval::results::read_omni6dpose_results;

#[test]
fn matched_pairs_match_cutoop() {
    let data = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data");
    let pairs = read_omni6dpose_results(&data.join("omni6dpose_results.json"))
        .unwrap()
        .pairs;
    let expected: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(data.join("omni6dpose_expected.json")).unwrap(),
    )
    .unwrap();
    let want = expected["pairs"].as_array().unwrap();
    assert_eq!(pairs.len(), want.len());
    for (i, (p, w)) in pairs.iter().zip(want).enumerate() {
        let (iou, deg, cm) = criteria(p);
        let (wi, wd, wc) = (
            w["iou"].as_f64().unwrap(),
            w["deg"].as_f64().unwrap(),
            w["cm"].as_f64().unwrap(),
        );
        assert!(
            (iou - wi).abs() < 1e-6,
            "pair {i} ({:?}): IoU {iou} vs {wi}",
            p.symmetry
        );
        assert!(
            (deg - wd).abs() < 1e-4,
            "pair {i} ({:?}): {deg}° vs {wd}°",
            p.symmetry
        );
        assert!((cm - wc).abs() < 1e-9, "pair {i}: {cm} cm vs {wc}");
    }
    let ours: std::collections::HashMap<String, f64> =
        evaluate(&pairs).unwrap().figures().into_iter().collect();
    let figures = expected["figures"].as_object().unwrap();
    for (k, v) in figures {
        let w = v.as_f64().unwrap();
        let got = ours
            .get(k)
            .copied()
            .unwrap_or_else(|| panic!("missing {k}"));
        assert!((got - w).abs() < 1e-6, "{k}: {got} vs {w}");
    }
    assert_eq!(ours.len(), figures.len());
}

#[test]
fn detection_average_precisions_match_cutoop() {
    let data = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data");
    let results = read_omni6dpose_results(&data.join("omni6dpose_detections.json")).unwrap();
    let counts = results.gt_n_objects.as_ref().expect("gt_n_objects");
    assert!(results.pairs.iter().all(|p| p.score.is_some()));
    let report = opt_eval::omni6dpose::evaluate_detections(&results.pairs, Some(counts)).unwrap();
    let ours: std::collections::HashMap<String, f64> = report.figures().into_iter().collect();
    let expected: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(data.join("omni6dpose_detections_expected.json")).unwrap(),
    )
    .unwrap();
    let figures = expected["figures"].as_object().unwrap();
    assert_eq!(figures.len(), 7 * 6, "7 APs for the mean and 5 classes");
    for (k, v) in figures {
        let w = v.as_f64().unwrap();
        let got = ours[k];
        assert!((got - w).abs() < 1e-6, "{k}: {got} vs {w}");
    }
    // Without the GT counts the same pairs give no AP; with counts, a pair without a score is
    // an error naming it.
    let plain = evaluate(&results.pairs).unwrap().figures();
    assert!(plain.iter().all(|(k, _)| !k.contains("ap_")));
    let mut unscored = results.pairs.clone();
    unscored[3].score = None;
    let e = opt_eval::omni6dpose::evaluate_detections(&unscored, Some(counts)).unwrap_err();
    assert_eq!(
        e.to_string(),
        "pair 3 has no detection score (needed with gt_n_objects)"
    );
}
