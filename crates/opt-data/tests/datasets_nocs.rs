//! The NOCS REAL275 / CAMERA25 readers against fixtures/datasets (README there): every frame
//! loads with the poses, sizes, boxes, intrinsics and pixel counts of `ground_truth.json`, the
//! decoded NOCS map and depth give the pose back by Umeyama, the NOCS results pickles give the
//! same objects as the labels, and corrupted copies fail naming the file.

mod common;

use std::path::Path;

use common::{check_frame, datasets, truth};
use nalgebra::Vector3;
use opt_data::formats::{DataError, NocsDataset, NocsSource};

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

#[test]
fn synthetic_scenes_round_trip_through_the_nocs_reader() {
    use opt_data::synth::{SynthConfig, generate_sample, write_nocs_scene};
    use opt_geometry::{ImageSize, geodesic_angle};
    let config = SynthConfig {
        size: ImageSize::new(96, 128),
        views: 2,
        ..SynthConfig::default()
    };
    let dir = tempfile::tempdir().unwrap();
    let samples: Vec<_> = (0..2).map(|seed| generate_sample(&config, seed)).collect();
    for (i, s) in samples.iter().enumerate() {
        write_nocs_scene(dir.path(), "train", i, s).unwrap();
    }
    let ds = NocsDataset::open(dir.path(), NocsSource::Synthetic, "train").unwrap();
    assert_eq!(ds.frames().len(), 4);
    for id in ds.frames() {
        let record = ds.load(id).unwrap_or_else(|e| panic!("{e}"));
        let scene: usize = id.scene.trim_start_matches("scene_").parse().unwrap();
        let frame: usize = id.frame.parse().unwrap();
        let truth = &samples[scene].views[frame];
        assert_eq!((record.width, record.height), (128, 96));
        assert!((record.intrinsics.fx - truth.intrinsics.fx).abs() < 1e-9);
        let annotated: Vec<_> = truth
            .objects
            .iter()
            .filter(|o| o.category_id.is_some())
            .collect();
        assert_eq!(record.objects.len(), annotated.len());
        for want in annotated {
            let got = record
                .objects
                .iter()
                .find(|o| o.instance_id == want.instance_id as u32)
                .unwrap();
            assert_eq!(got.class_id, want.category_id.unwrap());
            assert!(geodesic_angle(&got.rotation, &want.pose.rotation) < 1e-9);
            assert!((got.translation - want.pose.translation).norm() < 1e-9);
            assert!((got.size - want.metric_size()).norm() < 1e-9);
            assert!((got.nocs_scale - want.pose.scale).abs() < 1e-9);
            assert_eq!(got.instance_key, want.model_name);
        }
        // Depth to the millimetre, masks exactly, NOCS to the 8-bit step.
        let depth = record.depth.as_ref().unwrap();
        for (a, b) in depth.iter().zip(&truth.depth) {
            assert!((a - b).abs() <= 0.0005 + 1e-6, "{a} vs {b}");
        }
        for (a, b) in record.instances.iter().zip(&truth.mask) {
            assert_eq!(*a, if *b == 255 { 0 } else { *b as u32 });
        }
        let nocs = record.nocs.as_ref().unwrap();
        for (i, (a, b)) in nocs.iter().zip(&truth.nocs).enumerate() {
            if truth.mask[i] != 255 {
                for c in 0..3 {
                    assert!(
                        (a[c] - b[c]).abs() <= 0.5 / 255.0 + 1e-6,
                        "pixel {i}: {a:?} vs {b:?}"
                    );
                }
            }
        }
    }
}

#[test]
fn list_files_select_frames_and_composed_depth_is_preferred() {
    let dir = copy_real(|scene| {
        // A composed depth (16-bit grey, mm) twice the plain one: the reader must take it.
        let (w, h, mm) = opt_data::formats::read_gray16(&scene.join("0000_depth.png")).unwrap();
        let doubled: Vec<u16> = mm.iter().map(|v| v.saturating_mul(2)).collect();
        let img = image::ImageBuffer::<image::Luma<u16>, _>::from_raw(w as u32, h as u32, doubled)
            .unwrap();
        img.save(scene.join("0000_composed.png")).unwrap();
    });
    let list = dir.path().join("Real/test_list.txt");
    std::fs::write(&list, "test/scene_1/0000\n").unwrap();
    let ds = NocsDataset::open_list(dir.path(), NocsSource::Real, "test", &list).unwrap();
    assert_eq!(ds.frames().len(), 1);
    let plain = NocsDataset::open(&datasets().join("nocs"), NocsSource::Real, "test").unwrap();
    let a = ds.load(&ds.frames()[0]).unwrap();
    let b = plain.load(&plain.frames()[0]).unwrap();
    let (da, db) = (a.depth.unwrap(), b.depth.unwrap());
    let i = da.iter().position(|d| *d > 0.0).unwrap();
    assert!((da[i] - 2.0 * db[i]).abs() < 1e-6);
    std::fs::write(&list, "test/scene_1/0007\n").unwrap();
    let err = NocsDataset::open_list(dir.path(), NocsSource::Real, "test", &list)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("test_list.txt") && err.contains("line 1"),
        "{err}"
    );
}
