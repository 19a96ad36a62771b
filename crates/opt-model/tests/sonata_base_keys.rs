//! The Sonata base preset has exactly the tensors of `fixtures/sonata-base-state-dict-keys.json`
//! (Pointcept's pretrain config, 453 tensors, 108.46 M parameters): same names, same shapes.

use std::collections::BTreeMap;

use burn::tensor::Device;
use opt_fixtures::{json, root, shape_map};
use opt_model::sonata::SonataConfig;

#[test]
fn base_preset_matches_the_reference_state_dict() {
    let listing = json(&root().join("sonata-base-state-dict-keys.json"));
    let reference = shape_map(&listing["keys"]);
    let ours: BTreeMap<String, Vec<usize>> = SonataConfig::base()
        .init(&Device::flex())
        .reference_state_dict_shapes()
        .into_iter()
        .collect();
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
        "missing from the preset: {missing:?}\nnot in the reference: {extra:?}"
    );
    for (k, shape) in &reference {
        assert_eq!(&ours[k], shape, "{k}");
    }
    let params: usize = ours.values().map(|s| s.iter().product::<usize>()).sum();
    assert_eq!(ours.len() as u64, listing["n_tensors"].as_u64().unwrap());
    assert_eq!(params as u64, listing["n_params"].as_u64().unwrap());
    assert_eq!(SonataConfig::base().out_channels(), 1088);
}
