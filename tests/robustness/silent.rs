//! Nothing accepted silently: missing files, boxes, classes, sizes and values.

use super::*;
use crate::common::{copy_tree, exit_within};
use crate::pickles::{Py, f64_array, i64_array, pickle};
use crate::runs::{opt_owned, train_tiny};

#[test]
fn a_frame_missing_its_colour_image_or_nocs_map_is_named() {
    for missing in ["0001_color.png", "0001_coord.png"] {
        let dir = nocs_copy();
        std::fs::remove_file(dir.path().join("Real/test/scene_1").join(missing)).unwrap();
        let out = opt(&[
            "data",
            "check",
            "--format",
            "nocs-real",
            "--root",
            dir.path().to_str().unwrap(),
            "--split",
            "test",
        ]);
        assert_clear_failure(&out, &[missing, "1 of 2 frames could not be loaded"]);
    }
}

#[test]
fn a_bop_visible_box_outside_the_image_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    copy_tree(
        &opt_fixtures::folder("datasets").join("bop/tyol"),
        dir.path(),
    );
    let info_path = dir.path().join("test/000001/scene_gt_info.json");
    let mut info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&info_path).unwrap()).unwrap();
    let (key, entries) = info.as_object_mut().unwrap().iter_mut().next().unwrap();
    let key = key.clone();
    entries[0]["bbox_visib"] = serde_json::json!([1e12, -5, 3]);
    std::fs::write(&info_path, info.to_string()).unwrap();
    let out = opt(&[
        "data",
        "check",
        "--format",
        "bop",
        "--root",
        dir.path().to_str().unwrap(),
        "--split",
        "test",
    ]);
    assert_clear_failure(
        &out,
        &[
            "scene_gt_info.json",
            &format!("{key}[0].bbox_visib"),
            "not four whole numbers",
        ],
    );
}

/// A NOCS results pickle of one image: ground truth `gt` and predictions `pred` (class ids;
/// every object the same box).
pub(crate) fn nocs_results_pickle(gt: &[i64], pred: &[i64]) -> Vec<u8> {
    let rt = |n: usize| {
        let one = [
            0.2, 0.0, 0.0, 0.0, 0.0, 0.2, 0.0, 0.0, 0.0, 0.0, 0.2, 0.7, 0.0, 0.0, 0.0, 1.0,
        ];
        f64_array(&one.repeat(n), &[n as i128, 4, 4])
    };
    let sizes = |n: usize| f64_array(&vec![0.5; 3 * n], &[n as i128, 3]);
    pickle(&Py::Dict(vec![
        ("gt_class_ids", i64_array(gt)),
        ("gt_RTs", rt(gt.len())),
        ("gt_scales", sizes(gt.len())),
        ("pred_class_ids", i64_array(pred)),
        (
            "pred_scores",
            f64_array(&vec![0.9; pred.len()], &[pred.len() as i128]),
        ),
        ("pred_RTs", rt(pred.len())),
        ("pred_scales", sizes(pred.len())),
    ]))
}

#[test]
fn metrics_over_unknown_classes_or_nothing_are_errors() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("results_0000.pkl");
    let metrics = |protocol: &str, results: &Path| {
        opt(&[
            "metrics",
            "--protocol",
            protocol,
            "--results",
            results.to_str().unwrap(),
        ])
    };
    std::fs::write(&file, nocs_results_pickle(&[1, 2], &[1, 2])).unwrap();
    let out = metrics("nocs", &file);
    assert_succeeded(&out);
    std::fs::write(&file, nocs_results_pickle(&[1, 2], &[1, 1000])).unwrap();
    assert_clear_failure(
        &metrics("nocs", &file),
        &["pred_class_ids", "class 1000", "classes 1–6"],
    );
    std::fs::write(&file, nocs_results_pickle(&[], &[])).unwrap();
    assert_clear_failure(&metrics("nocs", &file), &["nothing to score"]);
    let omni = dir.path().join("omni");
    std::fs::create_dir_all(&omni).unwrap();
    std::fs::write(omni.join("frame_0.json"), r#"{"objects": []}"#).unwrap();
    assert_clear_failure(&metrics("omni6dpose", &omni), &["nothing to score"]);
}

#[test]
fn infer_on_a_zero_depth_map_and_an_unwritable_export_are_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let out = train_tiny(&run, 1, &[]);
    assert_succeeded(&out);
    let (scene, intrinsics) = common::synthetic_scene(dir.path());
    let zero = image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::new(
        image::image_dimensions(common::scene_file(&scene, 0, "depth"))
            .unwrap()
            .0,
        image::image_dimensions(common::scene_file(&scene, 0, "depth"))
            .unwrap()
            .1,
    );
    zero.save(common::scene_file(&scene, 1, "depth")).unwrap();
    let mut args = common::infer_args(&run, &scene, &dir.path().join("out"));
    args.extend(["--intrinsics".into(), intrinsics]);
    let out = opt_owned(&args);
    assert_clear_failure(&out, &["0001_depth.png", "no depth on any of the object's"]);
    let target = dir.path().join("no/such/folder/x.safetensors");
    let out = opt(&[
        "export",
        "--checkpoint",
        run.to_str().unwrap(),
        "--out",
        target.to_str().unwrap(),
    ]);
    assert_clear_failure(&out, &[&format!("cannot write {}", target.display())]);
}

#[test]
fn sizes_beyond_the_memory_are_refused_before_anything_is_allocated() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let run_s = format!("run.output_dir={:?}", run.display().to_string());
    let cases: &[(&[&str], &str)] = &[
        (&["data.image_size=14000"], "data.image_size = 14000"),
        (&["data.image_size=100002"], "data.image_size = 100002"),
        (&["data.points=10000000"], "data.points = 10000000"),
        (&["run.batch_size=100000"], "run.batch_size = 100000"),
        (&["data.views=100"], "data.views = 100"),
        (
            &["model.num_keypoints=1000000"],
            "model.num_keypoints = 1000000",
        ),
        (
            &["data.synthetic.train_scenes=1000000000000000"],
            "data.synthetic.train_scenes = 1000000000000000",
        ),
        (
            &[
                "data.synthetic.width=100000",
                "data.synthetic.height=100000",
            ],
            "data.synthetic.width = 100000",
        ),
        (&["data.workers=100000"], "data.workers = 100000"),
    ];
    for (sets, needle) in cases {
        let mut args = vec![
            "train",
            "--config",
            "configs/quickstart.toml",
            "--set",
            &run_s,
            "--set",
            "run.max_memory=\"2GiB\"",
        ];
        for s in *sets {
            args.extend(["--set", s]);
        }
        let started = std::time::Instant::now();
        let out = opt(&args);
        assert_clear_failure(&out, &[needle]);
        assert!(
            started.elapsed().as_secs() < 60,
            "{needle}: refused only after {:?}",
            started.elapsed()
        );
        assert!(
            !run.join("checkpoints").exists(),
            "{needle}: the run started"
        );
    }
    // The machine's own limit, as a cluster job's `ulimit -v` sets it: the same refusal.
    let out = std::process::Command::new("prlimit")
        .arg("--as=8589934592")
        .arg(env!("CARGO_BIN_EXE_opt"))
        .args([
            "train",
            "--config",
            "configs/quickstart.toml",
            "--set",
            &run_s,
            "--set",
            "data.image_size=14000",
        ])
        .env("OPT_DEVICE", "flex")
        .env_remove("RUST_BACKTRACE")
        .output()
        .expect("prlimit(1) runs opt");
    assert_clear_failure(&out, &["data.image_size = 14000", "ulimit -v"]);
}

/// Every integer key of the resolved quickstart configuration.
pub(crate) fn integer_keys(value: &toml::Value, prefix: &str, out: &mut Vec<String>) {
    match value {
        toml::Value::Table(t) => {
            for (k, v) in t {
                let key = if prefix.is_empty() {
                    k.clone()
                } else {
                    format!("{prefix}.{k}")
                };
                integer_keys(v, &key, out);
            }
        }
        toml::Value::Integer(_) => out.push(prefix.to_string()),
        _ => {}
    }
}

#[test]
fn no_integer_value_aborts_or_panics_a_run() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    // The configuration the test runs, resolved (every default written out).
    let mut args: Vec<String> = vec![
        "train".into(),
        "--config".into(),
        "configs/quickstart.toml".into(),
    ];
    args.extend(tiny_run(&run, 1));
    args.extend(["--set".into(), "run.max_memory=\"2GiB\"".into()]);
    let out = opt_owned(&args);
    assert_succeeded(&out);
    let resolved: toml::Value =
        toml::from_str(&std::fs::read_to_string(run.join("config.toml")).unwrap()).unwrap();
    let mut keys = Vec::new();
    integer_keys(&resolved, "", &mut keys);
    assert!(keys.len() > 20, "{keys:?}");
    for key in keys {
        for value in ["0", "1000000000000000"] {
            let mut case = args.clone();
            case.extend([
                "--overwrite".into(),
                "--set".into(),
                format!("{key}={value}"),
            ]);
            let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_opt"))
                .args(&case)
                .env("OPT_DEVICE", "flex")
                .env_remove("RUST_BACKTRACE")
                .stdout(std::process::Stdio::null())
                .stderr(std::fs::File::create(dir.path().join("case.log")).unwrap())
                .spawn()
                .unwrap();
            // A value that only makes the run long (run.steps = 10¹⁵) is no failure: stopped
            // after a while, as a user would.
            let status = exit_within(&mut child, std::time::Duration::from_secs(15));
            let log = std::fs::read_to_string(dir.path().join("case.log")).unwrap();
            let case = format!("{key}={value}");
            assert!(
                !log.contains("panicked") && !log.contains("memory allocation of"),
                "{case}: {log}"
            );
            if let Some(status) = status {
                assert!(
                    matches!(status.code(), Some(0 | 1)),
                    "{case}: exit {status}: {log}"
                );
                if !status.success() {
                    assert!(
                        log.contains("Error"),
                        "{case}: failed without a message: {log}"
                    );
                }
            }
        }
    }
}

#[test]
fn a_checkpoint_that_cannot_be_written_leaves_no_temporary_folder() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let mut args: Vec<String> = vec![
        "train".into(),
        "--config".into(),
        "configs/quickstart.toml".into(),
    ];
    args.extend(tiny_run(&run, 1));
    // A 1 MiB file-size limit (as a full disk): the logs fit, the model's 7 MB do not.
    let out = std::process::Command::new("prlimit")
        .arg("--fsize=1048576")
        .arg(env!("CARGO_BIN_EXE_opt"))
        .args(&args)
        .env("OPT_DEVICE", "flex")
        .env_remove("RUST_BACKTRACE")
        .output()
        .expect("prlimit(1) runs opt");
    assert_clear_failure(&out, &["model.bpk"]);
    let left: Vec<String> = std::fs::read_dir(run.join("checkpoints"))
        .map(|r| {
            r.filter_map(|e| e.ok()?.file_name().to_str().map(str::to_string))
                .collect()
        })
        .unwrap_or_default();
    assert!(left.is_empty(), "left behind: {left:?}");
}

#[test]
fn model_sizes_beyond_any_model_are_refused_before_the_model_is_built() {
    let dir = tempfile::tempdir().unwrap();
    let small = std::fs::read_to_string("configs/models/vggt-small.toml").unwrap();
    for (key, value) in [("embed_dim", "1000000000000000"), ("dpt_features", "65536")] {
        let sizes = dir.path().join(format!("{key}.toml"));
        let edited: String = small
            .lines()
            .map(|l| match l.starts_with(&format!("{key} = ")) {
                true => format!("{key} = {value}\n"),
                false => format!("{l}\n"),
            })
            .collect();
        assert_ne!(edited, small);
        std::fs::write(&sizes, edited).unwrap();
        let out = train_tiny(
            &dir.path().join(format!("run_{key}")),
            1,
            &[
                "--set",
                &format!("model.vggt={:?}", sizes.display().to_string()),
                "--set",
                "run.max_memory=\"2GiB\"",
            ],
        );
        assert_clear_failure(&out, &["model.vggt"]);
    }
}
