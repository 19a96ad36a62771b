//! The VGGT aggregator and camera head against the reference (fixtures/vggt-tiny): weights by key
//! name; every
//! layer's `aggregated_tokens.{i}`, every `pose_enc.{i}` and the decoded cameras within 1e-4.

use burn::tensor::{Device, Tensor};
use opt_fixtures::{TensorFile, folder, values};
use opt_geometry::{ImageSize, batched::cameras_from_pose_encoding};
use opt_model::checkpoint::load_safetensors;
use opt_model::vggt::{AggregatorConfig, CameraHeadConfig, REFERENCE_RENAMES};

/// Reads `key = integer` lines of the fixture's config.toml.
fn config_value(text: &str, key: &str) -> usize {
    text.lines()
        .filter_map(|l| l.split_once('='))
        .find(|(k, _)| k.trim() == key)
        .and_then(|(_, v)| v.trim().parse().ok())
        .unwrap_or_else(|| panic!("config.toml has no integer '{key}'"))
}

#[test]
fn aggregator_and_camera_head_match_the_reference() {
    let dir = folder("vggt-tiny");
    let text = std::fs::read_to_string(dir.join("config.toml")).expect("config.toml");
    let c = |k| config_value(&text, k);
    let config = AggregatorConfig::new(
        c("embed_dim"),
        c("depth"),
        c("num_heads"),
        c("dino_depth"),
        c("dino_num_heads"),
    )
    .with_img_size(c("img_size"))
    .with_patch_size(c("patch_size"))
    .with_num_register_tokens(c("num_register_tokens"));
    let device = Device::flex();
    let mut aggregator = config.init(&device);
    let report = load_safetensors(
        &mut aggregator,
        &dir.join("weights.safetensors"),
        &[("^aggregator\\.", "")],
    )
    .unwrap();
    assert!(report.missing.is_empty(), "missing: {:?}", report.missing);
    assert!(
        report
            .unused
            .iter()
            .all(|k| !k.starts_with("patch_embed") && !k.contains("_blocks")),
        "unused: {:?}",
        report.unused
    );

    let io = TensorFile::open(&dir.join("io.safetensors"));
    let images: Tensor<5> = io.tensor("images", &device);
    let [_, _, _, h, w] = images.dims();
    let outputs = aggregator.forward(images);
    let last = outputs.last().cloned().expect("at least one layer");
    assert_eq!(outputs.len(), c("depth"));
    let mut worst = 0.0f32;
    for (i, out) in outputs.into_iter().enumerate() {
        let key = format!("aggregated_tokens.{i}");
        assert_eq!(out.dims().to_vec(), io.shape(&key), "{key} shape");
        let got = values(out);
        let want = io.f32(&key);
        let diff = got
            .iter()
            .zip(&want)
            .fold(0.0f32, |m, (a, b)| m.max((a - b).abs()));
        println!("{key}: max |Δ| = {diff:.3e}");
        worst = worst.max(diff);
    }
    assert!(
        worst <= 1e-4,
        "aggregated tokens differ by {worst:.3e} (> 1e-4)"
    );

    // Camera head on the last layer, then the decoded cameras.
    let camera = CameraHeadConfig::new(2 * c("embed_dim"))
        .with_trunk_depth(c("camera_trunk_depth"))
        .with_num_heads(c("camera_num_heads"));
    let mut head = camera.init(&device);
    let mut renames = vec![("^camera_head\\.", "")];
    renames.extend_from_slice(REFERENCE_RENAMES);
    let report = load_safetensors(&mut head, &dir.join("weights.safetensors"), &renames).unwrap();
    assert!(
        report.missing.is_empty(),
        "camera head missing: {:?}",
        report.missing
    );
    let encodings = head.forward(last, c("camera_iterations"));
    let mut worst = 0.0f32;
    for (i, enc) in encodings.iter().enumerate() {
        let key = format!("pose_enc.{i}");
        let diff = max_diff(&values(enc.clone()), &io.f32(&key));
        println!("{key}: max |Δ| = {diff:.3e}");
        worst = worst.max(diff);
    }
    let (extrinsics, intrinsics) =
        cameras_from_pose_encoding(encodings.last().cloned().unwrap(), ImageSize::new(h, w));
    for (key, t) in [("extrinsics", extrinsics), ("intrinsics", intrinsics)] {
        let want = io.f32(key);
        // Intrinsics are in pixels: compare relative to their magnitude.
        let scale = want.iter().fold(1.0f32, |m, v| m.max(v.abs()));
        let diff = max_diff(&values(t), &want) / scale;
        println!("{key}: max |Δ|/max(1, max|ref|) = {diff:.3e}");
        worst = worst.max(diff);
    }
    assert!(
        worst <= 1e-4,
        "camera outputs differ by {worst:.3e} (> 1e-4)"
    );
}

fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .fold(0.0f32, |m, (x, y)| m.max((x - y).abs()))
}
