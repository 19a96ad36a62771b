//! Shared checks of the dataset tests: a loaded frame against its `ground_truth.json` entry.

use std::path::PathBuf;

use nalgebra::{Matrix3, Vector3};
use opt_data::{FrameRecord, ObjectRecord};
use opt_geometry::{geodesic_angle, umeyama_sim3};
use serde_json::Value;

pub fn datasets() -> PathBuf {
    opt_fixtures::folder("datasets")
}

pub fn truth() -> Value {
    opt_fixtures::json(&datasets().join("ground_truth.json"))
}

pub fn mat(v: &Value) -> Matrix3<f64> {
    let r: Vec<f64> = v
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|row| row.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()))
        .collect();
    Matrix3::from_row_slice(&r)
}

pub fn vec3(v: &Value) -> Vector3<f64> {
    let a: Vec<f64> = v
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    Vector3::new(a[0], a[1], a[2])
}

/// Compares a loaded frame with its `ground_truth.json` entry.
pub fn check_frame(name: &str, record: &FrameRecord, dataset: &Value, frame: &Value) {
    let k = &dataset["intrinsics"];
    let close = |a: f64, b: f64, tol: f64, what: &str| {
        assert!((a - b).abs() <= tol, "{name} {what}: {a} vs {b}")
    };
    close(record.intrinsics.fx, k["fx"].as_f64().unwrap(), 1e-9, "fx");
    close(record.intrinsics.fy, k["fy"].as_f64().unwrap(), 1e-9, "fy");
    close(record.intrinsics.cx, k["cx"].as_f64().unwrap(), 1e-9, "cx");
    close(record.intrinsics.cy, k["cy"].as_f64().unwrap(), 1e-9, "cy");
    assert_eq!(
        record.width as u64,
        k["width"].as_u64().unwrap(),
        "{name} width"
    );
    assert_eq!(
        record.height as u64,
        k["height"].as_u64().unwrap(),
        "{name} height"
    );
    let objects = frame["objects"].as_array().unwrap();
    assert_eq!(record.objects.len(), objects.len(), "{name}: object count");
    for want in objects {
        let id = want["instance_id"].as_u64().unwrap() as u32;
        let got: &ObjectRecord = record
            .objects
            .iter()
            .find(|o| o.instance_id == id)
            .unwrap_or_else(|| panic!("{name}: no instance {id}"));
        let what = |w: &str| format!("instance {id} {w}");
        assert_eq!(
            got.class_id as u64,
            want["class_id"].as_u64().unwrap(),
            "{name} {}",
            what("class")
        );
        let angle = geodesic_angle(&got.rotation, &mat(&want["R"])).to_degrees();
        assert!(angle < 1e-3, "{name} {}: {angle}°", what("rotation"));
        assert!(
            (got.translation - vec3(&want["t_m"])).norm() < 1e-6,
            "{name} {}",
            what("translation")
        );
        let extent = vec3(&want["extent_m"]);
        assert!(
            (got.size - extent).norm() < 1e-5 * extent.norm().max(1.0),
            "{name} {}: {:?} vs {extent:?}",
            what("size"),
            got.size
        );
        close(
            got.nocs_scale,
            want["nocs_scale"].as_f64().unwrap(),
            1e-6,
            &what("nocs scale"),
        );
        let b: Vec<u32> = want["bbox_y1x1y2x2"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_u64().unwrap() as u32)
            .collect();
        assert_eq!(
            got.bbox,
            Some([b[0], b[1], b[2], b[3]]),
            "{name} {}",
            what("bbox")
        );
        let visible = record.instances.iter().filter(|v| **v == id).count();
        assert_eq!(
            visible as u64,
            want["pixels_visible"].as_u64().unwrap(),
            "{name} {}",
            what("visible pixels")
        );
        if let Some(with_depth) = want["pixels_visible_with_depth"].as_u64() {
            assert_eq!(
                record.valid_pixels(id).len() as u64,
                with_depth,
                "{name} {}",
                what("pixels with depth")
            );
        }
        if let Some(nocs) = &record.nocs {
            // Umeyama from the decoded NOCS map to the back-projected depth gives the pose.
            let depth = record.depth.as_ref().expect("depth");
            let (src, dst): (Vec<Vector3<f64>>, Vec<Vector3<f64>>) = record
                .valid_pixels(id)
                .into_iter()
                .map(|i| {
                    let n = nocs[i];
                    let p = record.intrinsics.unproject(
                        (i % record.width) as f64,
                        (i / record.width) as f64,
                        depth[i] as f64,
                    );
                    (Vector3::new(n[0] as f64, n[1] as f64, n[2] as f64), p)
                })
                .unzip();
            let fit = umeyama_sim3(&src, &dst, None).expect("fit");
            let rot = geodesic_angle(&fit.rotation, &got.rotation).to_degrees();
            let t = (fit.translation - got.translation).norm() * 1000.0;
            let s = (fit.scale / got.nocs_scale - 1.0).abs() * 100.0;
            assert!(
                rot < 0.5 && t < 2.0 && s < 0.5,
                "{name} {}: {rot}°, {t} mm, {s} %",
                what("NOCS Umeyama")
            );
        }
    }
}
