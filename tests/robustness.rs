//! Hostile inputs (issue 18): every corrupted file, bad value or broken state here is made by
//! the test itself, and each must end in a clear error that names the file or key — never a
//! panic, an abort, a hang or silently wrong numbers. `cargo test --test robustness` runs them
//! all; add the next hostile case here.

use std::path::{Path, PathBuf};
use std::process::Output;
use std::sync::Arc;

use opt_data::formats::{DataError, NocsDataset, NocsSource, read_ply};
use opt_data::pickle::parse_pickle;
use opt_data::pipeline::{BadDataPolicy, FrameSource, MultiViewDataset, Prefetcher, ViewGroup};
use opt_data::record::FrameRecord;

mod common;
use common::{logged_objectives, nocs_copy, opt, tiny_run};

/// The command failed with a message containing every one of `needles`, without a panic.
fn assert_clear_failure(out: &Output, needles: &[&str]) {
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(!out.status.success(), "succeeded: {text}");
    assert!(!text.contains("panicked"), "panicked: {text}");
    for n in needles {
        assert!(text.contains(n), "no '{n}' in: {text}");
    }
}

// ------------------------------------------------------------------ a pickle writer

/// The Python values the test pickles are made of.
enum Py {
    Int(i128),
    List(Vec<Py>),
    /// A numpy array via `numpy._core.numeric._frombuffer(bytes, dtype, shape, order)`.
    Array {
        dtype: &'static str,
        shape: Vec<i128>,
        bytes: Vec<u8>,
        order: &'static str,
    },
    Dict(Vec<(&'static str, Py)>),
}

fn f64_array(values: &[f64], shape: &[i128]) -> Py {
    Py::Array {
        dtype: "<f8",
        shape: shape.to_vec(),
        bytes: values.iter().flat_map(|v| v.to_le_bytes()).collect(),
        order: "C",
    }
}

fn i64_array(values: &[i64]) -> Py {
    Py::Array {
        dtype: "<i8",
        shape: vec![values.len() as i128],
        bytes: values.iter().flat_map(|v| v.to_le_bytes()).collect(),
        order: "C",
    }
}

fn emit(v: &Py, out: &mut Vec<u8>) {
    let text = |s: &str, out: &mut Vec<u8>| {
        out.push(b'X');
        out.extend((s.len() as u32).to_le_bytes());
        out.extend(s.as_bytes());
    };
    match v {
        Py::Int(i) => {
            // LONG1: little-endian two's complement.
            let bytes = i.to_le_bytes();
            out.extend([0x8a, 16]);
            out.extend(bytes);
        }
        Py::List(items) => {
            out.extend(b"](");
            for i in items {
                emit(i, out);
            }
            out.push(b'e');
        }
        Py::Array {
            dtype,
            shape,
            bytes,
            order,
        } => {
            out.extend(b"cnumpy._core.numeric\n_frombuffer\n(");
            out.push(b'B');
            out.extend((bytes.len() as u32).to_le_bytes());
            out.extend(bytes);
            out.extend(b"cnumpy\ndtype\n(");
            text(dtype, out);
            out.extend(b"tR(");
            for d in shape {
                emit(&Py::Int(*d), out);
            }
            out.push(b't');
            text(order, out);
            out.extend(b"tR");
        }
        Py::Dict(pairs) => {
            out.extend(b"}(");
            for (k, v) in pairs {
                text(k, out);
                emit(v, out);
            }
            out.push(b'u');
        }
    }
}

fn pickle(v: &Py) -> Vec<u8> {
    let mut out = vec![0x80, 2];
    emit(v, &mut out);
    out.push(b'.');
    out
}

// ------------------------------------------------------------------ NOCS fixtures

/// A NOCS label of the fixture's frame 0 (three objects, instance ids 1–3 of its meta file),
/// with `edit` applied to the fields.
fn nocs_label(edit: impl FnOnce(&mut Vec<(&'static str, Py)>)) -> Vec<u8> {
    let eye: Vec<f64> = (0..3)
        .flat_map(|_| [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0])
        .collect();
    let mut fields = vec![
        ("class_ids", i64_array(&[4, 3, 5])),
        (
            "instance_ids",
            Py::List(vec![Py::Int(1), Py::Int(2), Py::Int(3)]),
        ),
        ("rotations", f64_array(&eye, &[3, 3, 3])),
        (
            "translations",
            f64_array(&[0.0, 0.0, 0.6, 0.1, 0.0, 0.7, -0.1, 0.0, 0.8], &[3, 3]),
        ),
        ("scales", f64_array(&[0.2, 0.2, 0.3], &[3])),
        ("size", f64_array(&[0.5; 9], &[3, 3])),
        (
            "bboxes",
            i64_array(&[10, 10, 50, 50, 20, 20, 60, 60, 5, 5, 40, 40]),
        ),
        ("handle_visibility", i64_array(&[1, 1, 1])),
    ];
    edit(&mut fields);
    pickle(&Py::Dict(fields))
}

fn set(fields: &mut [(&'static str, Py)], key: &str, value: Py) {
    fields.iter_mut().find(|(k, _)| *k == key).unwrap().1 = value;
}

fn load_frame_0(root: &Path) -> Result<FrameRecord, DataError> {
    let ds = NocsDataset::open(root, NocsSource::Real, "test").unwrap();
    let id = ds.frames()[0].clone();
    ds.load(&id)
}

fn label_path(root: &Path) -> PathBuf {
    root.join("Real/test/scene_1/0000_label.pkl")
}

#[test]
fn the_pickle_writer_makes_a_label_the_reader_accepts() {
    let dir = nocs_copy();
    std::fs::write(label_path(dir.path()), nocs_label(|_| {})).unwrap();
    let frame = load_frame_0(dir.path()).unwrap();
    assert_eq!(frame.objects.len(), 3);
    assert_eq!(frame.objects[1].bbox, Some([20, 20, 60, 60]));
}

#[test]
fn nocs_label_with_short_bboxes_is_named_in_data_check() {
    let dir = nocs_copy();
    let label = nocs_label(|f| set(f, "bboxes", i64_array(&[10, 10, 20, 20, 5, 5])));
    std::fs::write(label_path(dir.path()), label).unwrap();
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
    assert_clear_failure(
        &out,
        &["0000_label.pkl", "'bboxes' has 6 values, expected 12"],
    );
}

#[test]
fn nocs_labels_with_unusable_poses_or_ids_are_refused() {
    let dir = nocs_copy();
    let cases: Vec<(Vec<u8>, &str)> = vec![
        (
            nocs_label(|f| {
                let mut t = vec![0.0, 0.0, 0.6, 0.1, 0.0, 0.7, -0.1, 0.0, 0.8];
                t[2] = 1e300;
                set(f, "translations", f64_array(&t, &[3, 3]));
            }),
            "translation",
        ),
        (
            nocs_label(|f| set(f, "rotations", f64_array(&[0.0; 27], &[3, 3, 3]))),
            "not a rotation matrix",
        ),
        (
            nocs_label(|f| {
                let mut r: Vec<f64> = (0..3)
                    .flat_map(|_| [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0])
                    .collect();
                r[0] = f64::NAN;
                set(f, "rotations", f64_array(&r, &[3, 3, 3]));
            }),
            "non-finite",
        ),
        (
            nocs_label(|f| set(f, "scales", f64_array(&[0.2, -0.2, 0.3], &[3]))),
            "size",
        ),
        (
            nocs_label(|f| {
                set(
                    f,
                    "instance_ids",
                    Py::List(vec![Py::Int(1), Py::Int((1 << 32) + 2), Py::Int(3)]),
                )
            }),
            "not an id in 0..2³²",
        ),
        (
            nocs_label(|f| set(f, "handle_visibility", i64_array(&[]))),
            "'handle_visibility' has 0 values, expected 3",
        ),
        (
            nocs_label(|f| set(f, "class_ids", i64_array(&[1, 99, 3]))),
            "'class_ids' value 99 is not a NOCS category",
        ),
    ];
    for (bytes, needle) in cases {
        std::fs::write(label_path(dir.path()), bytes).unwrap();
        let err = load_frame_0(dir.path()).expect_err(needle).to_string();
        assert!(
            err.contains("0000_label.pkl") && err.contains(needle),
            "{needle}: {err}"
        );
    }
}

#[test]
fn nocs_results_pickle_with_empty_handle_visibility_is_named() {
    let dir = nocs_copy();
    std::fs::remove_file(label_path(dir.path())).unwrap();
    let mut rts = Vec::new();
    for z in [0.6, 0.7, 0.8] {
        rts.extend([
            0.2, 0.0, 0.0, 0.0, 0.0, 0.2, 0.0, 0.0, 0.0, 0.0, 0.2, z, 0.0, 0.0, 0.0, 1.0,
        ]);
    }
    let results = pickle(&Py::Dict(vec![
        ("gt_class_ids", i64_array(&[4, 3, 5])),
        ("gt_RTs", f64_array(&rts, &[3, 4, 4])),
        ("gt_scales", f64_array(&[0.5; 9], &[3, 3])),
        ("gt_bboxes", i64_array(&[0; 12])),
        ("gt_handle_visibility", i64_array(&[])),
    ]));
    let path = dir
        .path()
        .join("gts/real_test/results_real_test_scene_1_0000.pkl");
    std::fs::write(&path, results).unwrap();
    let err = load_frame_0(dir.path()).unwrap_err().to_string();
    assert!(
        err.contains("results_real_test_scene_1_0000.pkl")
            && err.contains("'gt_handle_visibility' has 0 values, expected 3"),
        "{err}"
    );
}

// ------------------------------------------------------------------ pickles

#[test]
fn hostile_pickles_are_errors_not_crashes() {
    let cases: Vec<(&str, Vec<u8>)> = vec![
        // BINUNICODE8 announcing ~2⁶⁴ bytes.
        ("huge length", {
            let mut p = vec![0x80, 4, 0x8d];
            p.extend(u64::MAX.to_le_bytes());
            p
        }),
        // A dtype whose kind is a multi-byte character.
        (
            "non-ASCII dtype",
            pickle(&Py::Array {
                dtype: "é8",
                shape: vec![1],
                bytes: vec![0; 8],
                order: "C",
            }),
        ),
        // A Fortran-order array whose element count overflows.
        (
            "overflowing shape",
            pickle(&Py::Array {
                dtype: "<f8",
                shape: vec![(1 << 63) + 1, 2],
                bytes: vec![0; 16],
                order: "F",
            }),
        ),
        // 100 bytes that double a list 40 times through DUP + APPEND.
        ("DUP bomb", {
            let mut p = vec![0x80, 2, b']'];
            for _ in 0..40 {
                p.extend(b"2a");
            }
            p.push(b'.');
            p
        }),
        // A million nested lists.
        ("deep nesting", {
            let mut p = vec![0x80, 2];
            p.extend(std::iter::repeat_n(b']', 1_000_000));
            p.extend(std::iter::repeat_n(b'a', 999_999));
            p.push(b'.');
            p
        }),
    ];
    for (what, bytes) in cases {
        let started = std::time::Instant::now();
        let result = parse_pickle(&bytes);
        assert!(result.is_err(), "{what}: accepted");
        assert!(
            started.elapsed().as_secs_f64() < 10.0,
            "{what}: took {:?}",
            started.elapsed()
        );
    }
}

#[test]
fn a_hostile_pickle_inside_a_dataset_names_its_file() {
    let dir = nocs_copy();
    let mut p = vec![0x80, 2];
    p.extend(std::iter::repeat_n(b']', 200_000));
    p.extend(std::iter::repeat_n(b'a', 199_999));
    p.push(b'.');
    std::fs::write(label_path(dir.path()), p).unwrap();
    let err = load_frame_0(dir.path()).unwrap_err().to_string();
    assert!(
        err.contains("0000_label.pkl") && err.contains("nested deeper"),
        "{err}"
    );
}

// ------------------------------------------------------------------ PLY

#[test]
fn hostile_ply_files_are_errors() {
    let dir = tempfile::tempdir().unwrap();
    let ascii = |body: &str| {
        format!(
            "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n\
             property float z\nelement face 1\nproperty list uchar int vertex_indices\n\
             end_header\n{body}"
        )
    };
    let mut binary_16gib = b"ply\nformat binary_little_endian 1.0\nelement vertex 715827882\n\
property double x\nproperty double y\nproperty double z\nend_header\n"
        .to_vec();
    binary_16gib.extend([0u8; 48]);
    let cases: Vec<(&str, Vec<u8>, &str)> = vec![
        (
            "face count 1e30",
            ascii("0 0 0\n1 0 0\n0 1 0\n1e30 0 1 2\n").into_bytes(),
            "not a count",
        ),
        ("16 GiB header", binary_16gib, "bytes of data"),
        (
            "NaN vertex",
            ascii("0 0 0\nnan 0 0\n0 1 0\n3 0 1 2\n").into_bytes(),
            "not finite",
        ),
        (
            "negative index",
            ascii("0 0 0\n1 0 0\n0 1 0\n3 0 -1 2\n").into_bytes(),
            "not an index",
        ),
        (
            "no coordinates",
            b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nend_header\n1\n2\n"
                .to_vec(),
            "no 'y' property",
        ),
    ];
    let empty = dir.path().join("empty.ply");
    std::fs::write(
        &empty,
        "ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\n\
         property float z\nend_header\n",
    )
    .unwrap();
    let err = opt_data::formats::read_mesh(&empty)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("empty.ply") && err.contains("no vertices"),
        "{err}"
    );
    for (what, bytes, needle) in cases {
        let path = dir.path().join(format!("{}.ply", what.replace(' ', "_")));
        std::fs::write(&path, bytes).unwrap();
        let err = read_ply(&path).expect_err(what).to_string();
        assert!(
            err.contains(path.file_name().unwrap().to_str().unwrap()) && err.contains(needle),
            "{what}: {err}"
        );
    }
}

// ------------------------------------------------------------------ evaluation inputs

#[test]
fn omni6dpose_results_with_a_zero_rotation_or_negative_size_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let pair = |rotation: &str, size: &str| {
        format!(
            r#"{{"objects": [{{"class": "mug", "symmetry": "none",
            "gt": {{"rotation": [[1,0,0],[0,1,0],[0,0,1]], "translation": [0,0,1], "size": [0.1,0.1,0.1]}},
            "pred": {{"rotation": {rotation}, "translation": [0,0,1], "size": {size}}}}}]}}"#
        )
    };
    for (json, needle) in [
        (
            pair("[[0,0,0],[0,0,0],[0,0,0]]", "[0.1,0.1,0.1]"),
            "pred.rotation",
        ),
        (
            pair("[[1,0,0],[0,1,0],[0,0,1]]", "[0.1,-0.1,0.1]"),
            "pred.size",
        ),
    ] {
        let file = dir.path().join("frame_0.json");
        std::fs::write(&file, json).unwrap();
        let err = opt_eval::results::read_omni6dpose_results(dir.path())
            .expect_err(needle)
            .to_string();
        assert!(err.contains(needle), "{err}");
    }
}

#[test]
fn infer_refuses_a_zero_depth_scale() {
    let out = opt(&[
        "infer",
        "--checkpoint",
        "none",
        "--images",
        "a.png",
        "--out",
        "o",
        "--depth-scale",
        "0",
    ]);
    assert_clear_failure(&out, &["--depth-scale", "above 0"]);
}

// ------------------------------------------------------------------ configurations

#[test]
fn float_keys_must_be_finite_and_signed_right() {
    let base = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/quickstart.toml"),
    )
    .unwrap();
    for (key, value) in [
        ("optim.heads_weight_decay", "nan"),
        ("optim.backbone_weight_decay", "-0.1"),
        ("loss.pose", "-1.0"),
        ("loss.nocs", "nan"),
        ("loss.pose_soft_min_temperature", "-0.05"),
        ("optim.clip_norm", "inf"),
        ("data.synthetic.width", "0"),
        ("data.synthetic.height", "1"),
    ] {
        let err = opt_train::config::TrainConfig::from_toml_str(
            &base,
            "quickstart.toml",
            &[format!("{key}={value}")],
        )
        .expect_err(key)
        .to_string();
        assert!(err.contains(key), "{key}={value}: {err}");
    }
}

// ------------------------------------------------------------------ the loader

/// Three frames of one object; loading frame 1 panics (a bug in a reader).
struct PanickingSource;

impl FrameSource for PanickingSource {
    fn name(&self) -> String {
        "panicking".into()
    }
    fn len(&self) -> usize {
        3
    }
    fn scene(&self, _: usize) -> String {
        "s".into()
    }
    fn load(&self, i: usize) -> Result<FrameRecord, DataError> {
        if i == 1 {
            panic!("reader bug on frame {i}");
        }
        let scene = opt_data::synth::SynthConfig::default();
        let sample = opt_data::synth::generate_sample(&scene, 7);
        Ok(opt_data::pipeline::synthetic_frame_record(
            &sample.views[0],
            0,
            0,
        ))
    }
}

#[test]
fn a_loader_panic_is_the_samples_error_not_a_quiet_end() {
    let source: Arc<dyn FrameSource> = Arc::new(PanickingSource);
    let frame = source.load(0).unwrap();
    let key = frame.objects[0].instance_key.clone();
    let groups = (0..3)
        .map(|f| ViewGroup {
            frames: vec![f],
            instance_key: key.clone(),
        })
        .collect();
    let dataset = Arc::new(MultiViewDataset::new(
        source,
        groups,
        opt_data::crop::CropConfig {
            size: 28,
            ..Default::default()
        },
        16,
        None,
        0,
    ));
    let fail_fast: Vec<_> = Prefetcher::new(
        dataset.clone(),
        vec![0, 1, 2],
        0,
        2,
        2,
        BadDataPolicy::FailFast,
    )
    .collect();
    assert_eq!(fail_fast.len(), 3, "the epoch ended early");
    let err = fail_fast[1].as_ref().unwrap_err().to_string();
    assert!(
        err.contains("panicked") && err.contains("reader bug"),
        "{err}"
    );
    let mut skip = Prefetcher::new(dataset, vec![0, 1, 2], 0, 2, 2, BadDataPolicy::Skip);
    assert_eq!(skip.by_ref().filter(Result::is_ok).count(), 2);
    assert_eq!(skip.report().skipped.len(), 1);
    assert_eq!(skip.consumed(), 3);
}

// ------------------------------------------------------------------ training runs

fn opt_owned(args: &[String]) -> Output {
    let refs: Vec<&str> = args.iter().map(String::as_str).collect();
    opt(&refs)
}

#[test]
fn training_with_only_bad_samples_stops_with_an_error() {
    let dir = nocs_copy();
    for f in ["0000", "0001"] {
        let color = dir.path().join(format!("Real/test/scene_1/{f}_color.png"));
        std::fs::write(&color, b"not a png").unwrap();
    }
    let run = dir.path().join("run");
    let config = nocs_skip_bad_config(dir.path(), &run, 3);
    let config_path = dir.path().join("bad.toml");
    std::fs::write(&config_path, config).unwrap();
    let started = std::time::Instant::now();
    let out = opt(&["train", "--config", config_path.to_str().unwrap()]);
    assert_clear_failure(&out, &["yielded no training sample", "0000_color.png"]);
    assert!(
        started.elapsed().as_secs() < 120,
        "took {:?}",
        started.elapsed()
    );
}

#[test]
fn a_state_position_past_the_epoch_is_a_clear_error_on_resume() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let mut args: Vec<String> = vec![
        "train".into(),
        "--config".into(),
        "configs/quickstart.toml".into(),
    ];
    args.extend(tiny_run(&run, 1));
    let out = opt_owned(&args);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let ckpt = std::fs::read_dir(run.join("checkpoints"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| p.join("state.json").is_file())
        .expect("a checkpoint");
    let state_path = ckpt.join("state.json");
    let mut state: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&state_path).unwrap()).unwrap();
    state["position"] = serde_json::json!(1_000_000);
    state["step"] = serde_json::json!(0);
    std::fs::write(&state_path, state.to_string()).unwrap();
    // Without the manifest (which would refuse the edit) the position itself is checked.
    std::fs::remove_file(ckpt.join("SHA256SUMS")).unwrap();
    let out = opt(&[
        "train",
        "--resume",
        run.to_str().unwrap(),
        "--set",
        "run.steps=2",
    ]);
    assert_clear_failure(&out, &["state.json", "position 1000000 is past the end"]);
}

#[test]
fn a_bop_continuous_symmetry_with_a_zero_axis_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("models_info.json");
    std::fs::write(
        &path,
        r#"{"1": {"diameter": 100.0, "min_x": -50, "min_y": -50, "min_z": -50,
            "size_x": 100, "size_y": 100, "size_z": 100,
            "symmetries_continuous": [{"axis": [0, 0, 0], "offset": [0, 0, 0]}]}}"#,
    )
    .unwrap();
    let err = opt_data::formats::read_models_info(&path)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("models_info.json") && err.contains("not a direction"),
        "{err}"
    );
}

/// `opt train` on the quickstart shrunk to `steps` steps into `run`, with `extra` arguments.
fn train_tiny(run: &Path, steps: usize, extra: &[&str]) -> Output {
    let mut args: Vec<String> = vec![
        "train".into(),
        "--config".into(),
        "configs/quickstart.toml".into(),
    ];
    args.extend(tiny_run(run, steps));
    args.extend(extra.iter().map(|s| s.to_string()));
    opt_owned(&args)
}

#[test]
fn a_new_run_refuses_a_folder_that_holds_a_run_unless_told_to_overwrite() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let out = train_tiny(&run, 1, &[]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let out = train_tiny(&run, 1, &[]);
    assert_clear_failure(&out, &["already holds a run", "--overwrite"]);
    let out = train_tiny(&run, 2, &["--overwrite"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let steps: Vec<u64> = std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|v| v.get("objective").is_some())
        .filter_map(|v| v["step"].as_u64())
        .collect();
    assert_eq!(steps, vec![1, 2], "only the new run's steps");
}

#[test]
fn a_failed_resume_leaves_the_run_resumable() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let out = train_tiny(&run, 1, &[]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let config = std::fs::read_to_string(run.join("config.toml")).unwrap();
    let run_s = run.to_str().unwrap();
    let out = opt(&[
        "train",
        "--resume",
        run_s,
        "--set",
        "model.num_keypoints=16",
    ]);
    assert_clear_failure(&out, &["model.bpk"]);
    assert_eq!(
        std::fs::read_to_string(run.join("config.toml")).unwrap(),
        config,
        "the failed resume rewrote config.toml"
    );
    // A kill mid-line left a torn record: the resumed run's records still parse.
    let metrics = run.join("metrics.jsonl");
    let mut bytes = std::fs::read(&metrics).unwrap();
    bytes.extend(b"{\"step\": 1, \"obj");
    std::fs::write(&metrics, bytes).unwrap();
    let out = opt(&["train", "--resume", run_s, "--set", "run.steps=2"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // Resume drops the torn line (and anything past the checkpoint) before appending.
    let text = std::fs::read_to_string(&metrics).unwrap();
    for line in text.lines() {
        assert!(
            serde_json::from_str::<serde_json::Value>(line).is_ok(),
            "a torn or merged record: {line}"
        );
    }
    assert!(
        text.lines().any(|l| {
            serde_json::from_str::<serde_json::Value>(l)
                .is_ok_and(|v| v["step"] == 2 && v.get("objective").is_some())
        }),
        "{text}"
    );
}

#[test]
fn resume_falls_back_past_an_unreadable_checkpoint_and_says_so() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let out = train_tiny(&run, 2, &["--set", "run.keep_last=3"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let newest = run.join("checkpoints/step_00000002/model.bpk");
    let bytes = std::fs::read(&newest).unwrap();
    std::fs::write(&newest, &bytes[..bytes.len() / 3]).unwrap();
    let out = opt(&[
        "train",
        "--resume",
        run.to_str().unwrap(),
        "--set",
        "run.steps=3",
    ]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(
        stderr.contains("skipped an unreadable checkpoint")
            && stderr.contains("step_00000002")
            && stderr.contains("resuming from")
            && stderr.contains("step_00000001"),
        "{stderr}"
    );
}

#[test]
fn plots_skip_a_torn_or_corrupted_metrics_line() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let out = train_tiny(&run, 2, &[]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let metrics = run.join("metrics.jsonl");
    let mut bytes = std::fs::read(&metrics).unwrap();
    bytes.extend(b"\xff\xfe not utf-8\n{\"step\": 3, \"objec");
    std::fs::write(&metrics, bytes).unwrap();
    let out = opt(&["plots", run.to_str().unwrap()]);
    assert!(
        out.status.success(),
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn an_optimizer_state_of_another_model_is_refused_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    for (run, extra) in [(&a, vec![]), (&b, vec!["--set", "model.num_keypoints=16"])] {
        let out = train_tiny(run, 1, &extra);
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    let ckpt = |run: &Path| run.join("checkpoints/step_00000001");
    std::fs::copy(
        ckpt(&b).join("optim_heads.bin"),
        ckpt(&a).join("optim_heads.bin"),
    )
    .unwrap();
    // The checksum would refuse the swapped file first: without the manifest (a checkpoint of
    // an earlier version) the optimizer state itself is checked against the model.
    std::fs::remove_file(ckpt(&a).join("SHA256SUMS")).unwrap();
    let out = opt(&[
        "train",
        "--resume",
        a.to_str().unwrap(),
        "--set",
        "run.steps=2",
    ]);
    assert_clear_failure(&out, &["optim_heads.bin", "state tensor"]);
}

/// A NOCS training configuration on `root` (the fixture copy) into `run`, skipping bad samples.
fn nocs_skip_bad_config(root: &Path, run: &Path, steps: usize) -> String {
    format!(
        r#"[run]
output_dir = {run:?}
steps = {steps}
batch_size = 1
log_every = 1
eval_every = 0
checkpoint_every = 2
keep_last = 5
[model]
preset = "tiny"
[data]
views = 1
points = 16
image_size = 28
workers = 0
skip_bad = true
[[data.sources]]
format = "nocs-real"
root = {root:?}
split = "test"
"#,
        run = run.display().to_string(),
        root = root.display().to_string()
    )
}

#[test]
fn a_skip_bad_run_resumes_exactly_and_counts_every_skip() {
    let dir = nocs_copy();
    std::fs::write(
        dir.path().join("Real/test/scene_1/0001_color.png"),
        b"not a png",
    )
    .unwrap();
    let train = |run: &Path, steps: usize, resume: bool| {
        let config = dir.path().join(format!(
            "{}.toml",
            run.file_name().unwrap().to_str().unwrap()
        ));
        std::fs::write(&config, nocs_skip_bad_config(dir.path(), run, steps)).unwrap();
        let out = if resume {
            opt(&[
                "train",
                "--resume",
                run.to_str().unwrap(),
                "--set",
                &format!("run.steps={steps}"),
            ])
        } else {
            opt(&["train", "--config", config.to_str().unwrap()])
        };
        let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
        assert!(out.status.success(), "{stderr}");
        stderr
    };
    // Three good samples an epoch (frame 0's objects), three bad (frame 1's): seven steps run
    // three epochs.
    let whole = dir.path().join("whole");
    let stderr = train(&whole, 7, false);
    assert!(
        stderr.contains("bad sample skipped") && stderr.contains("0001_color.png"),
        "{stderr}"
    );
    let summary: serde_json::Value = std::fs::read_to_string(whole.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .find(|v| v.get("skipped_samples").is_some() && v.get("eval").is_none())
        .expect("a skipped_samples line");
    assert!(
        summary["skipped_samples"].as_u64().unwrap() >= 6,
        "every epoch's skips are counted: {summary}"
    );
    // The same run stopped after its step-4 checkpoint (mid-epoch, past skipped samples) and
    // resumed.
    let killed = dir.path().join("killed");
    train(&killed, 7, false);
    for late in ["step_00000006", "step_00000007"] {
        std::fs::remove_dir_all(killed.join("checkpoints").join(late)).unwrap();
    }
    let metrics = killed.join("metrics.jsonl");
    let kept: String = std::fs::read_to_string(&metrics)
        .unwrap()
        .lines()
        .filter(|l| {
            serde_json::from_str::<serde_json::Value>(l).unwrap()["step"]
                .as_u64()
                .is_some_and(|s| s <= 4)
                && l.contains("objective")
        })
        .map(|l| format!("{l}\n"))
        .collect();
    std::fs::write(&metrics, kept).unwrap();
    train(&killed, 7, true);
    assert_eq!(logged_objectives(&killed), logged_objectives(&whole));
}

// ------------------------------------------------------------------ a shared cluster

/// `opt train` on the quickstart shrunk to `steps` steps into `run`, started in the background
/// with its stderr in `run`'s sibling `<name>.log` (a pipe would fill and stall it).
fn spawn_train_tiny(run: &Path, steps: usize, extra: &[&str]) -> (std::process::Child, PathBuf) {
    let log = run.with_extension("log");
    let mut args: Vec<String> = vec![
        "train".into(),
        "--config".into(),
        "configs/quickstart.toml".into(),
    ];
    args.extend(tiny_run(run, steps));
    args.extend(extra.iter().map(|s| s.to_string()));
    let child = std::process::Command::new(env!("CARGO_BIN_EXE_opt"))
        .args(&args)
        .env("OPT_DEVICE", "flex")
        .env_remove("RUST_BACKTRACE")
        .stdout(std::process::Stdio::null())
        .stderr(std::fs::File::create(&log).unwrap())
        .spawn()
        .expect("start opt train");
    (child, log)
}

/// Waits (at most two minutes) until `run` has logged its first step.
fn wait_for_first_step(run: &Path, child: &mut std::process::Child, log: &Path) {
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(120);
    loop {
        let logged = std::fs::read_to_string(run.join("metrics.jsonl"))
            .is_ok_and(|t| t.lines().any(|l| l.contains("\"objective\"")));
        if logged {
            return;
        }
        if let Some(status) = child.try_wait().unwrap() {
            panic!(
                "opt train ended ({status}) before its first step:\n{}",
                std::fs::read_to_string(log).unwrap_or_default()
            );
        }
        assert!(
            std::time::Instant::now() < deadline,
            "no step logged in two minutes"
        );
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
}

/// Sends `signal` (`TERM`, `USR1`, ...) to a process.
fn send_signal(pid: u32, signal: &str) {
    let sent = std::process::Command::new("kill")
        .args([format!("-{signal}"), pid.to_string()])
        .status()
        .unwrap();
    assert!(sent.success(), "kill -{signal} {pid}");
}

#[test]
fn two_processes_never_share_a_run_folder() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let (mut child, log) = spawn_train_tiny(&run, 100_000, &["--set", "run.checkpoint_every=0"]);
    wait_for_first_step(&run, &mut child, &log);
    let holder = format!("in use by pid {}", child.id());
    let run_s = run.to_str().unwrap();
    // The same run started again, another seed into the same folder, a resume and an overwrite
    // while it trains: each is refused, naming the holder.
    let refused = [
        train_tiny(&run, 5, &[]),
        train_tiny(&run, 5, &["--set", "run.seed=1"]),
        opt(&["train", "--resume", run_s]),
        train_tiny(&run, 5, &["--overwrite"]),
    ];
    let alive = child.try_wait().unwrap().is_none();
    send_signal(child.id(), "KILL");
    child.wait().unwrap();
    assert!(alive, "the long run ended early");
    for out in &refused {
        assert_clear_failure(out, &[&holder, ".lock"]);
    }
    // kill -9 leaves no stale lock: the folder is resumable at once (its metrics show the
    // refused processes wrote nothing).
    let steps: Vec<u64> = logged_objectives(&run).iter().map(|(s, _)| *s).collect();
    let mut unique = steps.clone();
    unique.dedup();
    assert_eq!(steps, unique, "two runs logged into one metrics.jsonl");
    let out = train_tiny(&run, 5, &["--overwrite"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn a_stop_signal_saves_a_checkpoint_and_the_resume_is_exact() {
    let dir = tempfile::tempdir().unwrap();
    let steps = 40;
    // Checkpoints only at the end: the stop writes its own.
    let sparse = [
        "--set",
        "run.checkpoint_every=0",
        "--set",
        "run.eval_every=10",
    ];
    let whole = dir.path().join("whole");
    let out = train_tiny(&whole, steps, &sparse);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    for (signal, name) in [("USR1", "SIGUSR1"), ("TERM", "SIGTERM")] {
        let run = dir.path().join(format!("stopped_{signal}"));
        let (mut child, log) = spawn_train_tiny(&run, steps, &sparse);
        wait_for_first_step(&run, &mut child, &log);
        send_signal(child.id(), signal);
        let status = child.wait().unwrap();
        let stderr = std::fs::read_to_string(&log).unwrap();
        assert_eq!(status.code(), Some(75), "{stderr}");
        assert!(
            stderr.contains(&format!("stopped by {name} at step"))
                && stderr.contains(&format!("opt train --resume {}", run.display()))
                && !stderr.contains("panicked"),
            "{stderr}"
        );
        let record: serde_json::Value = std::fs::read_to_string(run.join("metrics.jsonl"))
            .unwrap()
            .lines()
            .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
            .find(|v| v.get("stopped_by").is_some())
            .expect("a stopped_by record");
        let at = record["at_step"].as_u64().unwrap() as usize;
        assert!(at > 0 && at < steps, "stopped at step {at} of {steps}");
        let ckpt = run.join(format!("checkpoints/step_{at:08}"));
        assert!(ckpt.join("SHA256SUMS").is_file(), "{record}");
        let out = opt(&["train", "--resume", run.to_str().unwrap()]);
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        // The resumed run is the uninterrupted one: every logged loss, the same validations
        // (none repeated at the resumed step) and the final weights bit for bit.
        assert_eq!(logged_objectives(&run), logged_objectives(&whole));
        let evals = |r: &Path| -> Vec<String> {
            std::fs::read_to_string(r.join("metrics.jsonl"))
                .unwrap()
                .lines()
                .filter(|l| l.contains("\"eval\""))
                .map(str::to_string)
                .collect()
        };
        assert_eq!(evals(&run), evals(&whole));
        let last = format!("checkpoints/step_{steps:08}/model.bpk");
        assert!(
            model_tensors(&run.join(&last)) == model_tensors(&whole.join(&last)),
            "the final weights differ after a stop by {name}"
        );
    }
}

/// Every tensor of a `model.bpk`, by name, as raw bytes (the file's parameter ids differ
/// between two runs).
fn model_tensors(file: &Path) -> std::collections::BTreeMap<String, Vec<u8>> {
    use burn::store::{BurnpackStore, ModuleStore};
    BurnpackStore::from_file(file)
        .get_all_tensors()
        .unwrap()
        .iter()
        .map(|(name, t)| (name.clone(), t.to_bytes().unwrap().to_vec()))
        .collect()
}

#[test]
fn a_damaged_checkpoint_is_refused_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let out = train_tiny(&run, 2, &["--set", "run.keep_last=3"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // 4,000 flipped bytes in the middle of the newest model.bpk: the file keeps its size and
    // still parses, only the checksum sees it.
    let newest = run.join("checkpoints/step_00000002");
    let weights = newest.join("model.bpk");
    let mut bytes = std::fs::read(&weights).unwrap();
    let middle = bytes.len() / 2;
    for b in &mut bytes[middle - 2000..middle + 2000] {
        *b = !*b;
    }
    std::fs::write(&weights, &bytes).unwrap();
    let weights_s = weights.display().to_string();
    let newest_s = newest.display().to_string();
    let exported = dir.path().join("x.safetensors");
    let out = opt(&[
        "export",
        "--checkpoint",
        &newest_s,
        "--out",
        exported.to_str().unwrap(),
    ]);
    assert_clear_failure(&out, &[&weights_s, "damaged", "SHA256SUMS"]);
    assert!(!exported.exists());
    let config = run.join("config.toml");
    let out = opt(&[
        "eval",
        "--config",
        config.to_str().unwrap(),
        "--checkpoint",
        &newest_s,
    ]);
    assert_clear_failure(&out, &[&weights_s, "damaged"]);
    // A resume falls back to the checkpoint before, saying why.
    let out = opt(&[
        "train",
        "--resume",
        run.to_str().unwrap(),
        "--set",
        "run.steps=3",
    ]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(
        stderr.contains("skipped an unreadable checkpoint")
            && stderr.contains("damaged")
            && stderr.contains("resuming from")
            && stderr.contains("step_00000001"),
        "{stderr}"
    );
}

#[test]
fn a_run_whose_steps_are_all_skipped_stops_with_an_error() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    // The first update throws the weights to ~1e30: every later step is non-finite and skipped.
    let out = train_tiny(&run, 4, &["--set", "optim.heads_lr=1e30"]);
    assert_clear_failure(&out, &["diverged", "optim.heads_lr"]);
    let steps = opt_train::list_checkpoints(&run);
    assert!(
        steps.iter().all(|c| !c.ends_with("step_00000004")),
        "the diverged model was checkpointed: {steps:?}"
    );
}

#[test]
fn an_empty_output_dir_and_a_state_past_the_run_are_refused() {
    let out = opt(&[
        "train",
        "--config",
        "configs/quickstart.toml",
        "--set",
        "run.output_dir=\"\"",
    ]);
    assert_clear_failure(&out, &["run.output_dir", "empty"]);
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let out = train_tiny(&run, 1, &[]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let state_path = run.join("checkpoints/step_00000001/state.json");
    let mut state: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&state_path).unwrap()).unwrap();
    state["step"] = serde_json::json!(1_000_000_000_000_000u64);
    std::fs::write(&state_path, state.to_string()).unwrap();
    // The edit breaks the checksum: refused as damaged, naming the file.
    let out = opt(&["train", "--resume", run.to_str().unwrap()]);
    assert_clear_failure(&out, &["state.json", "damaged"]);
    // Without a manifest (a checkpoint of an earlier version) the step itself is checked.
    std::fs::remove_file(run.join("checkpoints/step_00000001/SHA256SUMS")).unwrap();
    let out = opt(&["train", "--resume", run.to_str().unwrap()]);
    assert_clear_failure(
        &out,
        &[
            "state.json",
            "step 1000000000000000 is past this run's last step 1",
        ],
    );
}

// ------------------------------------------------------------------ nothing accepted silently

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

/// A copy of the folder tree `from` under `to`.
fn copy_tree(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let p = e.unwrap().path();
        let dst = to.join(p.file_name().unwrap());
        if p.is_dir() {
            copy_tree(&p, &dst);
        } else {
            std::fs::copy(&p, &dst).unwrap();
        }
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
fn nocs_results_pickle(gt: &[i64], pred: &[i64]) -> Vec<u8> {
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
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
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
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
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
fn integer_keys(value: &toml::Value, prefix: &str, out: &mut Vec<String>) {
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
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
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
            let deadline = std::time::Instant::now() + std::time::Duration::from_secs(15);
            let status = loop {
                if let Some(status) = child.try_wait().unwrap() {
                    break Some(status);
                }
                if std::time::Instant::now() > deadline {
                    child.kill().unwrap();
                    child.wait().unwrap();
                    break None;
                }
                std::thread::sleep(std::time::Duration::from_millis(50));
            };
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
