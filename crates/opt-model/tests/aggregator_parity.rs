//! The VGGT aggregator against the reference (fixtures/vggt-tiny): weights by key name, every
//! layer's `aggregated_tokens.{i}` within 1e-4.

use burn::tensor::{Device, Tensor};
use opt_fixtures::{TensorFile, folder, values};
use opt_model::checkpoint::load_safetensors;
use opt_model::vggt::AggregatorConfig;

/// Reads `key = integer` lines of the fixture's config.toml.
fn config_value(text: &str, key: &str) -> usize {
    text.lines()
        .filter_map(|l| l.split_once('='))
        .find(|(k, _)| k.trim() == key)
        .and_then(|(_, v)| v.trim().parse().ok())
        .unwrap_or_else(|| panic!("config.toml has no integer '{key}'"))
}

#[test]
fn aggregated_tokens_match_the_reference() {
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
    let outputs = aggregator.forward(images);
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
}
