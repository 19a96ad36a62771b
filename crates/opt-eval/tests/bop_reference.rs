//! MSSD, MSPD, ADD, ADD-S and the symmetry transformations against bop_toolkit's values on
//! 12 random pose pairs of a 300-point model with a discrete and a continuous symmetry
//! (tests/data/README.md).

use std::path::Path;

use nalgebra::{Matrix3, Matrix4, Vector3};
use opt_data::formats::ModelInfo;
use opt_eval::bop::{add, adi, mspd, mssd, symmetry_transformations};
use opt_geometry::Intrinsics;

fn v3(v: &serde_json::Value) -> Vector3<f64> {
    let a: Vec<f64> = serde_json::from_value(v.clone()).unwrap();
    Vector3::new(a[0], a[1], a[2])
}

fn m3(v: &serde_json::Value) -> Matrix3<f64> {
    let a: Vec<Vec<f64>> = serde_json::from_value(v.clone()).unwrap();
    Matrix3::from_fn(|r, c| a[r][c])
}

#[test]
fn pose_errors_match_bop_toolkit() {
    let data = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/bop_errors_expected.json");
    let d: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(data).unwrap()).unwrap();
    let points: Vec<Vector3<f64>> = d["points"].as_array().unwrap().iter().map(v3).collect();
    let k = m3(&d["K"]);
    let k = Intrinsics::new(k[(0, 0)], k[(1, 1)], k[(0, 2)], k[(1, 2)]).unwrap();
    let disc: Vec<f64> =
        serde_json::from_value(d["info"]["symmetries_discrete"][0].clone()).unwrap();
    let cont = &d["info"]["symmetries_continuous"][0];
    let info = |discrete: bool, continuous: bool| ModelInfo {
        diameter: 120.0,
        min: Vector3::zeros(),
        size: Vector3::zeros(),
        symmetries_discrete: if discrete {
            vec![Matrix4::from_row_slice(&disc)]
        } else {
            vec![]
        },
        symmetries_continuous: if continuous {
            vec![(v3(&cont["axis"]), v3(&cont["offset"]))]
        } else {
            vec![]
        },
    };
    let sets = [
        ("full", symmetry_transformations(&info(true, true), 0.01)),
        ("disc", symmetry_transformations(&info(true, false), 0.01)),
        ("none", symmetry_transformations(&info(false, false), 0.01)),
    ];
    for case in d["cases"].as_array().unwrap() {
        let gt = (m3(&case["R_gt"]), v3(&case["t_gt"]));
        let est = (m3(&case["R_est"]), v3(&case["t_est"]));
        for (name, syms) in &sets {
            assert_eq!(
                syms.len() as u64,
                case[format!("nsyms_{name}")].as_u64().unwrap()
            );
            let want = case[format!("mssd_{name}")].as_f64().unwrap();
            let got = mssd(&est, &gt, &points, syms);
            assert!(
                (got - want).abs() < 1e-9 * want.max(1.0),
                "mssd {name}: {got} vs {want}"
            );
            let want = case[format!("mspd_{name}")].as_f64().unwrap();
            let got = mspd(&est, &gt, &k, &points, syms);
            assert!(
                (got - want).abs() < 1e-9 * want.max(1.0),
                "mspd {name}: {got} vs {want}"
            );
        }
        let want = case["add"].as_f64().unwrap();
        assert!((add(&est, &gt, &points) - want).abs() < 1e-9 * want);
        let want = case["adi"].as_f64().unwrap();
        assert!((adi(&est, &gt, &points) - want).abs() < 1e-9 * want);
    }
}
