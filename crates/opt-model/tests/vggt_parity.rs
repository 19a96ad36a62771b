//! VGGT (aggregator, camera head, depth and point DPT heads) against the reference
//! (fixtures/vggt-tiny): weights loaded by their PyTorch key names, every output —
//! `aggregated_tokens.{i}`, `pose_enc.{i}`, the decoded cameras, depth, point map and their
//! confidences — within 1e-4 (relative to max(1, |ref|) for outputs in pixels or metres).

use burn::tensor::{Device, Tensor};
use opt_fixtures::{TensorFile, folder, values};
use opt_geometry::{ImageSize, batched::cameras_from_pose_encoding};
use opt_model::checkpoint::load_safetensors;
use opt_model::vggt::{
    AggregatorConfig, CameraHeadConfig, DptActivation, DptHeadConfig, REFERENCE_RENAMES,
};

/// Reads `key = integer` lines of the fixture's config.toml.
fn config_value(text: &str, key: &str) -> usize {
    text.lines()
        .filter_map(|l| l.split_once('='))
        .find(|(k, _)| k.trim() == key)
        .and_then(|(_, v)| v.trim().parse().ok())
        .unwrap_or_else(|| panic!("config.toml has no integer '{key}'"))
}

#[test]
fn vggt_tiny_matches_the_reference() {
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
    let patch_start = aggregator.patch_start_idx();
    assert_eq!(outputs.len(), c("depth"));
    let mut worst = 0.0f32;
    for (i, out) in outputs.iter().cloned().enumerate() {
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

    // Depth and point-map DPT heads.
    let list = |k: &str| -> Vec<usize> {
        let line = text
            .lines()
            .find(|l| l.split('=').next().is_some_and(|n| n.trim() == k))
            .unwrap_or_else(|| panic!("config.toml has no '{k}'"));
        let inner = line
            .split('=')
            .nth(1)
            .unwrap()
            .trim()
            .trim_matches(|ch| ch == '[' || ch == ']');
        inner
            .split(',')
            .map(|v| v.trim().parse().unwrap())
            .collect()
    };
    let oc = list("dpt_out_channels");
    let li = list("dpt_layer_idx");
    let mut worst = 0.0f32;
    for (prefix, output_dim, activation, value_key, conf_key) in [
        ("depth_head", 2, DptActivation::Exp, "depth", "depth_conf"),
        (
            "point_head",
            4,
            DptActivation::InvLog,
            "world_points",
            "world_points_conf",
        ),
    ] {
        let mut head = DptHeadConfig::new(2 * c("embed_dim"), output_dim, activation)
            .with_features(c("dpt_features"))
            .with_out_channels([oc[0], oc[1], oc[2], oc[3]])
            .with_layer_idx([li[0], li[1], li[2], li[3]])
            .with_patch_size(c("patch_size"))
            .init(&device);
        let strip = format!("^{prefix}\\.");
        let mut renames = vec![(strip.as_str(), "")];
        renames.extend_from_slice(REFERENCE_RENAMES);
        let report =
            load_safetensors(&mut head, &dir.join("weights.safetensors"), &renames).unwrap();
        assert!(
            report.missing.is_empty(),
            "{prefix} missing: {:?}",
            report.missing
        );
        let (v, confidence) = head.forward(&outputs, (h, w), patch_start);
        for (key, got) in [(value_key, values(v)), (conf_key, values(confidence))] {
            let want = io.f32(key);
            assert_eq!(got.len(), want.len(), "{key} size");
            let scale = want.iter().fold(1.0f32, |m, x| m.max(x.abs()));
            let diff = max_diff(&got, &want) / scale;
            println!("{key}: max |Δ|/max(1, max|ref|) = {diff:.3e}");
            worst = worst.max(diff);
        }
    }
    assert!(worst <= 1e-4, "DPT outputs differ by {worst:.3e} (> 1e-4)");
}

fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .fold(0.0f32, |m, (x, y)| m.max((x - y).abs()))
}
