//! Hostile PLY files, evaluation inputs, configurations and loader failures.

use super::*;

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
pub(crate) struct PanickingSource;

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
