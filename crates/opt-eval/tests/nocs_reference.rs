//! The NOCS mAP protocol against the NOCS reference code's outputs on result pickles, and the
//! REAL275 scale-agnostic protocol against LaPose's, and HouseCat6D against AG-Pose's
//! (tests/data/README.md): every figure, per
//! class and mean, legacy and corrected IoU.

use std::path::Path;

use opt_eval::nocs::{IouVariant, Protocol, evaluate};
use opt_eval::results::read_nocs_results;

fn check(results: &Path, expected: &Path) {
    check_protocol(results, expected, &Protocol::nocs(), false);
}

#[test]
fn housecat6d_figures_match_ag_pose() {
    let data = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data");
    check_protocol(
        &data.join("housecat6d_results"),
        &data.join("housecat6d_results_expected.json"),
        &Protocol::housecat6d(),
        false,
    );
}

/// Every figure of `expected` (the reference's outputs) equals ours, and there are as many.
fn check_protocol(results: &Path, expected: &Path, protocol: &Protocol, scale_agnostic: bool) {
    let results = read_nocs_results(results).unwrap();
    let results = if scale_agnostic {
        opt_eval::nocs::normalise_scale(&results)
    } else {
        results
    };
    let expected: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(expected).unwrap()).unwrap();
    for (variant, key) in [
        (IouVariant::Legacy, "legacy"),
        (IouVariant::Corrected, "corrected"),
    ] {
        let ours: std::collections::HashMap<String, f64> = evaluate(&results, protocol, variant)
            .unwrap()
            .figures()
            .into_iter()
            .collect();
        let want = expected[key].as_object().unwrap();
        assert_eq!(ours.len(), want.len(), "{key}: figure count");
        for (k, v) in want {
            let got = ours[k];
            // NaN (a class without GT) is written as null.
            match v.as_f64() {
                Some(w) => assert!((got - w).abs() < 1e-6, "{key} {k}: {got} vs {w}"),
                None => assert!(got.is_nan(), "{key} {k}: {got} vs NaN"),
            }
        }
    }
}

#[test]
fn synthetic_results_match_the_reference_figures() {
    let data = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data");
    check(
        &data.join("nocs_results"),
        &data.join("nocs_results_expected.json"),
    );
}

#[test]
fn the_fixture_result_pickle_matches_the_reference_figures() {
    let file =
        opt_fixtures::folder("pickle").join("nocs_results_real_test_scene_1_0000_proto2.pkl");
    let data = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data");
    check(&file, &data.join("nocs_fixture_expected.json"));
}

#[test]
fn scale_agnostic_figures_match_lapose() {
    let data = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data");
    check_protocol(
        &data.join("nocs_results"),
        &data.join("lapose_scale_agnostic_expected.json"),
        &Protocol::real275_scale_agnostic(),
        true,
    );
}
