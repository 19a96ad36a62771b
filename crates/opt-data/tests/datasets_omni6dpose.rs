//! The Omni6DPose reader against fixtures/datasets/omni6dpose (ROPE and SOPE): poses, metric
//! sizes, boxes, intrinsics, pixel counts of `ground_truth.json` (SOPE also through its NOCS
//! map: Umeyama recovers the pose), and the symmetry tags.

mod common;

use common::{check_frame, datasets, truth};
use opt_data::formats::{Omni6dPoseDataset, OmniSubset};

fn check(key: &str, subset: OmniSubset, dir: &str, meta: &str) {
    let t = truth();
    let dataset = &t["datasets"][key];
    let root = datasets().join("omni6dpose");
    let ds =
        Omni6dPoseDataset::open(&root.join(dir), subset, &root.join("Meta").join(meta)).unwrap();
    let frames = dataset["frames"].as_object().unwrap();
    assert_eq!(ds.frames().len(), frames.len(), "{key}");
    for path in ds.frames() {
        let record = ds.load(path).unwrap_or_else(|e| panic!("{e}"));
        check_frame(
            &format!("{key}/{}", record.frame),
            &record,
            dataset,
            &frames[&record.frame],
        );
    }
}

#[test]
fn rope_frames_match_their_ground_truth() {
    check(
        "omni6dpose_rope",
        OmniSubset::Rope,
        "ROPE",
        "real_obj_meta.json",
    );
}

#[test]
fn sope_frames_match_their_ground_truth_and_tags() {
    check("omni6dpose_sope", OmniSubset::Sope, "SOPE", "obj_meta.json");
    let root = datasets().join("omni6dpose");
    let ds = Omni6dPoseDataset::open(
        &root.join("SOPE"),
        OmniSubset::Sope,
        &root.join("Meta/obj_meta.json"),
    )
    .unwrap();
    let record = ds.load(&ds.frames()[0]).unwrap();
    let bottle = record
        .objects
        .iter()
        .find(|o| o.class_name == "bottle")
        .unwrap();
    assert_eq!(bottle.symmetry.codes(), [0, 1, 0], "y: any");
    let box_ = record
        .objects
        .iter()
        .find(|o| o.class_name == "box")
        .unwrap();
    assert_eq!(box_.symmetry.codes(), [0, 0, 0]);
    // Blender's 65504 "nothing hit" depth is zeroed.
    assert!(record.depth.as_ref().unwrap().iter().all(|d| *d < 1e3));
}

#[test]
fn a_missing_object_meta_entry_is_named() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(
        dir.path().join("meta.json"),
        r#"{"class_list": [], "instance_dict": {}}"#,
    )
    .unwrap();
    let root = datasets().join("omni6dpose");
    let ds = Omni6dPoseDataset::open(
        &root.join("ROPE"),
        OmniSubset::Rope,
        &dir.path().join("meta.json"),
    )
    .unwrap();
    let err = ds.load(&ds.frames()[0]).unwrap_err().to_string();
    assert!(
        err.contains("meta.json") && err.contains("real-box_tea_001"),
        "{err}"
    );
}
