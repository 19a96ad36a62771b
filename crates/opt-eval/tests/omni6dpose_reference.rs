//! The Omni6DPose protocol against cutoop's outputs (tests/data/README.md): per-pair IoU,
//! calibrated rotation error and shift, and every figure per class and mean.

use std::path::Path;

use opt_eval::omni6dpose::{criteria, evaluate};
use opt_eval::results::read_omni6dpose_results;

#[test]
fn matched_pairs_match_cutoop() {
    let data = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data");
    let pairs = read_omni6dpose_results(&data.join("omni6dpose_results.json")).unwrap();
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
        evaluate(&pairs).figures().into_iter().collect();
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
