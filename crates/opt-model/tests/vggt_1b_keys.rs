//! The full-size preset has exactly the parameters of the released VGGT-1B state dict
//! (fixtures/vggt-1b-state-dict-keys.json), track head aside: same keys, same shapes.

use std::collections::BTreeMap;

use burn::tensor::Device;
use opt_fixtures::{json, root};
use opt_model::vggt::{TRACK_HEAD_PREFIX, VggtConfig};

#[test]
fn vggt_1b_preset_matches_the_released_state_dict() {
    let listing = json(&root().join("vggt-1b-state-dict-keys.json"));
    let tensors = listing["tensors"].as_object().expect("a 'tensors' object");
    let reference: BTreeMap<String, Vec<usize>> = tensors
        .iter()
        .filter(|(k, _)| !k.starts_with(TRACK_HEAD_PREFIX))
        .map(|(k, v)| {
            let shape = v
                .as_array()
                .expect("a shape list")
                .iter()
                .map(|d| d.as_u64().unwrap() as usize)
                .collect();
            (k.clone(), shape)
        })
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
