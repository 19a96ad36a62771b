//! The HouseCat6D reader against fixtures/datasets/housecat6d: poses, sizes, boxes,
//! intrinsics and pixel counts of `ground_truth.json`; a corrupted label fails naming it.

mod common;

use common::{check_frame, datasets, truth};
use opt_data::formats::HouseCat6dDataset;

#[test]
fn housecat6d_frames_match_their_ground_truth() {
    let t = truth();
    let dataset = &t["datasets"]["housecat6d"];
    let ds = HouseCat6dDataset::open(&datasets().join("housecat6d")).unwrap();
    let frames = dataset["frames"].as_object().unwrap();
    assert_eq!(ds.frames().len(), frames.len());
    for id in ds.frames() {
        let record = ds.load(id).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(record.objects[0].instance_key, "box-cereal_box_1");
        check_frame(
            &format!("housecat6d/{}", id.frame),
            &record,
            dataset,
            &frames[&id.frame],
        );
    }
}

#[test]
fn a_wrong_label_names_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let src = datasets().join("housecat6d/test_scene1");
    let dst = dir.path().join("test_scene1");
    for sub in ["rgb", "depth", "instance", "labels"] {
        std::fs::create_dir_all(dst.join(sub)).unwrap();
        for e in std::fs::read_dir(src.join(sub)).unwrap() {
            let p = e.unwrap().path();
            std::fs::copy(&p, dst.join(sub).join(p.file_name().unwrap())).unwrap();
        }
    }
    for f in ["meta.txt", "intrinsics.txt"] {
        std::fs::copy(src.join(f), dst.join(f)).unwrap();
    }
    std::fs::write(
        dst.join("labels/000000_label.pkl"),
        b"\x80\x04\x95\x05\x00\x00\x00\x00\x00\x00\x00K\x01.",
    )
    .unwrap();
    let ds = HouseCat6dDataset::open(dir.path()).unwrap();
    let err = ds.load(&ds.frames()[0]).unwrap_err().to_string();
    assert!(err.contains("000000_label.pkl"), "{err}");
    std::fs::write(dst.join("intrinsics.txt"), "910 0 548\n").unwrap();
    let err = ds.load(&ds.frames()[0]).unwrap_err().to_string();
    assert!(
        err.contains("intrinsics.txt") && err.contains("9 numbers"),
        "{err}"
    );
}
