//! The NOCS REAL275 / CAMERA25 readers against fixtures/datasets (README there): every frame
//! loads with the poses, sizes, boxes, intrinsics and pixel counts of `ground_truth.json`, the
//! decoded NOCS map and depth give the pose back by Umeyama, the NOCS results pickles give the
//! same objects as the labels, and corrupted copies fail naming the file.

use std::path::{Path, PathBuf};

use nalgebra::{Matrix3, Vector3};
use opt_data::formats::{DataError, NocsDataset, NocsSource};
use opt_data::{FrameRecord, ObjectRecord};
use opt_geometry::{geodesic_angle, umeyama_sim3};
use serde_json::Value;

fn datasets() -> PathBuf {
    opt_fixtures::folder("datasets")
}

fn truth() -> Value {
    opt_fixtures::json(&datasets().join("ground_truth.json"))
}

fn mat(v: &Value) -> Matrix3<f64> {
    let r: Vec<f64> = v
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|row| row.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()))
        .collect();
    Matrix3::from_row_slice(&r)
}

fn vec3(v: &Value) -> Vector3<f64> {
    let a: Vec<f64> = v
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    Vector3::new(a[0], a[1], a[2])
}

/// Compares a loaded frame with its `ground_truth.json` entry.
fn check_frame(name: &str, record: &FrameRecord, dataset: &Value, frame: &Value) {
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
        assert_eq!(
            record.valid_pixels(id).len() as u64,
            want["pixels_visible_with_depth"].as_u64().unwrap(),
            "{name} {}",
            what("pixels with depth")
        );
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

fn check_dataset(key: &str, source: NocsSource, split: &str) {
    let t = truth();
    let dataset = &t["datasets"][key];
    let ds = NocsDataset::open(&datasets().join("nocs"), source, split).expect("open");
    let frames = dataset["frames"].as_object().unwrap();
    assert_eq!(ds.frames().len(), frames.len(), "{key}: frame count");
    for id in ds.frames() {
        let record = ds.load(id).unwrap_or_else(|e| panic!("{e}"));
        check_frame(
            &format!("{key}/{}", id.frame),
            &record,
            dataset,
            &frames[&id.frame],
        );
    }
}

#[test]
fn real275_frames_match_their_ground_truth() {
    check_dataset("nocs_real275", NocsSource::Real, "test");
}

#[test]
fn camera25_frames_match_their_ground_truth() {
    check_dataset("nocs_camera25", NocsSource::Camera, "val");
}

/// Copies the REAL split into a temporary root, optionally editing it.
fn copy_real(edit: impl Fn(&Path)) -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    let src = datasets().join("nocs");
    for sub in ["Real/test/scene_1", "gts/real_test", "obj_models/real_test"] {
        let from = src.join(sub);
        let to = dir.path().join(sub);
        std::fs::create_dir_all(&to).unwrap();
        for entry in std::fs::read_dir(&from).unwrap() {
            let p = entry.unwrap().path();
            std::fs::copy(&p, to.join(p.file_name().unwrap())).unwrap();
        }
    }
    edit(&dir.path().join("Real/test/scene_1"));
    dir
}

#[test]
fn results_pickles_give_the_same_objects_as_the_labels() {
    let dir = copy_real(|scene| {
        std::fs::remove_file(scene.join("0000_label.pkl")).unwrap();
        std::fs::remove_file(scene.join("0001_label.pkl")).unwrap();
    });
    let t = truth();
    let dataset = &t["datasets"]["nocs_real275"];
    let ds = NocsDataset::open(dir.path(), NocsSource::Real, "test").unwrap();
    for id in ds.frames() {
        let record = ds.load(id).unwrap_or_else(|e| panic!("{e}"));
        check_frame(
            &format!("results/{}", id.frame),
            &record,
            dataset,
            &dataset["frames"][&id.frame],
        );
    }
    let extent = ds.model_extent("can_arizona_tea_norm").unwrap();
    assert!((extent - Vector3::new(0.068, 0.122, 0.068)).norm() < 1e-6);
}

fn load_error(edit: impl Fn(&Path)) -> DataError {
    let dir = copy_real(edit);
    let ds = NocsDataset::open(dir.path(), NocsSource::Real, "test").unwrap();
    let id = ds.frames()[0].clone();
    ds.load(&id).expect_err("the corrupted frame must not load")
}

#[test]
fn corrupted_files_give_errors_naming_them() {
    let truncated = load_error(|scene| {
        let p = scene.join("0000_depth.png");
        let bytes = std::fs::read(&p).unwrap();
        std::fs::write(&p, &bytes[..bytes.len() / 3]).unwrap();
    });
    assert!(
        truncated.to_string().contains("0000_depth.png"),
        "{truncated}"
    );

    let meta = load_error(|scene| {
        let p = scene.join("0000_meta.txt");
        let text = std::fs::read_to_string(&p).unwrap();
        let kept: Vec<&str> = text.lines().skip(1).collect();
        std::fs::write(&p, kept.join("\n")).unwrap();
    });
    assert!(meta.to_string().contains("0000_meta.txt"), "{meta}");

    let bad_line = load_error(|scene| {
        std::fs::write(scene.join("0000_meta.txt"), "1 4\n").unwrap();
    });
    assert!(bad_line.to_string().contains("line 1"), "{bad_line}");

    let global = load_error(|scene| {
        // A pickle calling os.system.
        std::fs::write(
            scene.join("0000_label.pkl"),
            b"\x80\x02cposix\nsystem\nq\x00.",
        )
        .unwrap();
    });
    let text = global.to_string();
    assert!(
        text.contains("0000_label.pkl") && text.contains("posix.system"),
        "{text}"
    );

    let missing = load_error(|scene| {
        std::fs::remove_file(scene.join("0000_mask.png")).unwrap();
    });
    assert!(missing.to_string().contains("0000_mask.png"), "{missing}");
}
