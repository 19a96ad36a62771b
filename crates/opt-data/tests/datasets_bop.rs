//! The BOP reader against fixtures/datasets/bop/tyol: poses (mm → m), sizes from
//! models_info, visible-mask pixel counts, boxes (BOP `[x, y, w, h]` → exclusive-end
//! `[y1, x1, y2, x2]`), intrinsics and depth scale of `ground_truth.json`; the PLY models and
//! the discrete symmetry of object 1.

mod common;

use common::{check_frame, datasets, truth};
use opt_data::formats::{BopScene, read_ply};
use serde_json::Value;

#[test]
fn tyol_frames_match_their_ground_truth() {
    let t = truth();
    let dataset = &t["datasets"]["bop_tyol"];
    let root = datasets().join("bop/tyol");
    let scene = BopScene::open(&root.join("test/000001"), &root.join("models")).unwrap();
    let frames = dataset["frames"].as_object().unwrap();
    assert_eq!(scene.frames().len(), frames.len());
    for &im in scene.frames() {
        let record = scene.load(im).unwrap_or_else(|e| panic!("{e}"));
        // The record numbers GT k as instance k + 1 (0 is background).
        let mut frame: Value = frames[&record.frame].clone();
        for o in frame["objects"].as_array_mut().unwrap() {
            let id = o["instance_id"].as_u64().unwrap();
            o["instance_id"] = Value::from(id + 1);
        }
        check_frame(&format!("bop/{}", record.frame), &record, dataset, &frame);
    }
    let info = &scene.models()[&1];
    assert!((info.diameter - 208.1465829649865).abs() < 1e-9);
    assert_eq!(info.symmetry_codes().codes(), [0, 0, 3], "180° about z");
    assert_eq!(scene.models()[&2].symmetry_codes().codes(), [0, 0, 0]);
    let mesh = read_ply(&root.join("models/obj_000001.ply")).unwrap();
    assert_eq!((mesh.vertices.len(), mesh.faces.len()), (8, 12));
    let max = mesh.vertices.iter().map(|v| v.norm()).fold(0.0, f64::max);
    assert!(
        (2.0 * max - info.diameter).abs() < 1e-6,
        "box diagonal = diameter"
    );
}

#[test]
fn bad_scene_files_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let root = datasets().join("bop/tyol");
    std::fs::write(dir.path().join("scene_gt.json"), "{\"0\": [").unwrap();
    std::fs::copy(
        root.join("test/000001/scene_camera.json"),
        dir.path().join("scene_camera.json"),
    )
    .unwrap();
    let err = BopScene::open(dir.path(), &root.join("models"))
        .unwrap_err()
        .to_string();
    assert!(err.contains("scene_gt.json"), "{err}");
}
