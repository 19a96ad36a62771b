//! VGGT (aggregator, camera head, depth and point DPT heads) against the reference
//! (fixtures/vggt-tiny): the model is built from the fixture's config.toml, its weights are
//! loaded strictly by their PyTorch key names, and every output — `aggregated_tokens.{i}`,
//! `pose_enc.{i}`, the decoded cameras, depth, point map and their confidences — must be within
//! 1e-4 (relative to max(1, max|ref|) for outputs in pixels or scene units).

use burn::tensor::Tensor;
use opt_fixtures::{TensorFile, folder, max_rel_diff, values};
use opt_model::checkpoint::{CheckpointError, LoadMode};
use opt_model::vggt::VggtConfig;

#[test]
fn vggt_tiny_matches_the_reference() {
    let dir = folder("vggt-tiny");
    let config = VggtConfig::from_toml_file(&dir.join("config.toml")).unwrap();
    let device = opt_fixtures::device();
    let mut model = config.init(&device);
    let report = model
        .load_reference(&dir.join("weights.safetensors"), LoadMode::Strict)
        .unwrap();
    assert!(report.missing.is_empty() && report.unexpected.is_empty());

    let io = TensorFile::open(&dir.join("io.safetensors"));
    let images: Tensor<5> = io.tensor("images", &device);
    let out = model.forward(images);
    let mut checks: Vec<(String, Vec<f32>)> = Vec::new();
    assert_eq!(out.aggregated_tokens.len(), config.depth);
    for (i, t) in out.aggregated_tokens.iter().enumerate() {
        checks.push((format!("aggregated_tokens.{i}"), values(t.clone())));
    }
    assert_eq!(out.pose_enc.len(), config.camera_iterations);
    for (i, t) in out.pose_enc.iter().enumerate() {
        checks.push((format!("pose_enc.{i}"), values(t.clone())));
    }
    checks.push(("depth".into(), values(out.depth.clone())));
    checks.push(("depth_conf".into(), values(out.depth_conf.clone())));
    checks.push(("world_points".into(), values(out.world_points.clone())));
    checks.push((
        "world_points_conf".into(),
        values(out.world_points_conf.clone()),
    ));
    checks.push(("extrinsics".into(), values(out.extrinsics.clone())));
    checks.push(("intrinsics".into(), values(out.intrinsics.clone())));
    assert_eq!(out.depth.dims().to_vec(), io.shape("depth"));
    assert_eq!(out.world_points.dims().to_vec(), io.shape("world_points"));

    let mut worst = 0.0f32;
    for (key, got) in &checks {
        let diff = max_rel_diff(got, &io.f32(key));
        println!("{key}: max |Δ|/max(1, max|ref|) = {diff:.3e}");
        worst = worst.max(diff);
    }
    assert!(
        worst <= 1e-4 * opt_fixtures::tolerance_factor(),
        "VGGT outputs differ from the reference by {worst:.3e} (> 1e-4)"
    );
}

#[test]
fn a_checkpoint_of_another_size_is_refused_with_every_key_listed() {
    let dir = folder("vggt-tiny");
    let mut config = VggtConfig::from_toml_file(&dir.join("config.toml")).unwrap();
    config.depth += 1; // one more frame/global block than the file has
    config.dpt_layer_idx = [0, 1, 0, 1];
    let mut model = config.init(&opt_fixtures::device());
    let strict = model.load_reference(&dir.join("weights.safetensors"), LoadMode::Strict);
    let Err(CheckpointError::Mismatch {
        missing,
        unexpected,
        ..
    }) = strict
    else {
        panic!("a strict load of a mismatched checkpoint must fail");
    };
    let extra = config.depth - 1;
    assert!(
        missing
            .iter()
            .any(|k| k.starts_with(&format!("aggregator.frame_blocks.{extra}."))),
        "{missing:?}"
    );
    assert!(
        missing
            .iter()
            .any(|k| k.starts_with(&format!("aggregator.global_blocks.{extra}."))),
        "{missing:?}"
    );
    assert!(unexpected.is_empty(), "{unexpected:?}");
    let lenient = model
        .load_reference(&dir.join("weights.safetensors"), LoadMode::Lenient)
        .unwrap();
    assert_eq!(lenient.missing, missing);
    assert!(lenient.applied > 0);

    let wrong = dir.join("config.toml");
    let err = model
        .load_reference(&wrong, LoadMode::Lenient)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("unknown checkpoint format") && err.contains("config.toml"),
        "{err}"
    );
    let err = model
        .load_reference(&dir.join("nope.safetensors"), LoadMode::Lenient)
        .unwrap_err()
        .to_string();
    assert!(err.contains("no such file"), "{err}");
}

#[test]
fn saved_weights_have_the_reference_keys_layouts_and_values() {
    let dir = folder("vggt-tiny");
    let config = VggtConfig::from_toml_file(&dir.join("config.toml")).unwrap();
    let device = opt_fixtures::device();
    let mut model = config.init(&device);
    model
        .load_reference(&dir.join("weights.safetensors"), LoadMode::Strict)
        .unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let saved = tmp.path().join("vggt.safetensors");
    model.save_reference(&saved).unwrap();
    let ours = TensorFile::open(&saved);
    let reference = TensorFile::open(&dir.join("weights.safetensors"));
    let keys = |f: &TensorFile| f.tensors.keys().cloned().collect::<Vec<_>>();
    assert_eq!(keys(&ours), keys(&reference));
    for key in reference.tensors.keys() {
        assert_eq!(ours.shape(key), reference.shape(key), "{key}");
        assert!(
            ours.f32(key) == reference.f32(key),
            "{key} changed in the round trip"
        );
    }
    let mut again = config.init(&device);
    let report = again.load_reference(&saved, LoadMode::Strict).unwrap();
    assert_eq!(report.applied, reference.tensors.len());
}
