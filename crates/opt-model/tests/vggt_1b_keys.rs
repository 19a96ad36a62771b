//! The full-size preset has exactly the parameters of the released VGGT-1B state dict
//! (fixtures/vggt-1b-state-dict-keys.json), track head aside: same keys, same shapes.

use std::collections::BTreeMap;

use burn::tensor::Device;
use opt_fixtures::{json, root, shape_map};
use opt_model::vggt::{TRACK_HEAD_PREFIX, VggtConfig};

#[test]
fn vggt_1b_preset_matches_the_released_state_dict() {
    let listing = json(&root().join("vggt-1b-state-dict-keys.json"));
    let tensors = shape_map(&listing["tensors"]);
    let reference: BTreeMap<String, Vec<usize>> = tensors
        .clone()
        .into_iter()
        .filter(|(k, _)| !k.starts_with(TRACK_HEAD_PREFIX))
        .collect();
    let ignored = tensors.len() - reference.len();
    assert!(ignored > 0, "the listing has no track head keys to ignore");

    let start = std::time::Instant::now();
    let model = VggtConfig::vggt_1b().init(&Device::flex());
    let ours: BTreeMap<String, Vec<usize>> =
        model.reference_state_dict_shapes().into_iter().collect();
    println!(
        "built and listed the 1B model in {:.1} s",
        start.elapsed().as_secs_f64()
    );

    let missing: Vec<_> = reference
        .keys()
        .filter(|k| !ours.contains_key(*k))
        .collect();
    let extra: Vec<_> = ours
        .keys()
        .filter(|k| !reference.contains_key(*k))
        .collect();
    assert!(
        missing.is_empty() && extra.is_empty(),
        "missing from the model: {missing:?}\nnot in the release: {extra:?}"
    );
    for (k, shape) in &reference {
        assert_eq!(&ours[k], shape, "{k}");
    }
    let params: usize = ours.values().map(|s| s.iter().product::<usize>()).sum();
    println!(
        "{} tensors, {params} parameters (track head: {ignored} tensors ignored)",
        ours.len()
    );
}

/// Writes a random VGGT-1B with the reference names (4.8 GB) and loads it back strictly.
/// Run by hand: `cargo test --release -p opt-model --test vggt_1b_keys -- --ignored`.
#[test]
#[ignore = "writes a 4.8 GB checkpoint; run by hand"]
fn vggt_1b_round_trips_through_a_reference_state_dict() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("vggt-1b.safetensors");
    let device = Device::flex();
    let start = std::time::Instant::now();
    VggtConfig::vggt_1b()
        .init(&device)
        .save_reference(&path)
        .unwrap();
    let bytes = std::fs::metadata(&path).unwrap().len();
    println!(
        "wrote {bytes} bytes in {:.1} s",
        start.elapsed().as_secs_f64()
    );
    let start = std::time::Instant::now();
    let mut model = VggtConfig::vggt_1b().init(&device);
    let report = model
        .load_reference(&path, opt_model::checkpoint::LoadMode::Strict)
        .unwrap();
    println!(
        "loaded {} tensors strictly in {:.1} s",
        report.applied,
        start.elapsed().as_secs_f64()
    );
    assert_eq!(report.applied, 1403);
}
