//! The paper preset has exactly the tensors of the paper's OPT model
//! (`fixtures/opt-pose-paper-state-dict-keys.json`: 2,458 tensors as the HouseCat6D config
//! builds it, and the 32 `rel_scale_head.*` tensors the evaluation script's constructor adds),
//! so the official `abs_pose_housecat.pt` loads strictly.

use std::collections::BTreeMap;

use burn::tensor::Device;
use opt_fixtures::{json, root, shape_map};
use opt_model::opt_pose::{OptPose, OptPoseConfig};

fn compare(
    what: &str,
    ours: &BTreeMap<String, Vec<usize>>,
    reference: &BTreeMap<String, Vec<usize>>,
) {
    let missing: Vec<_> = reference
        .keys()
        .filter(|k| !ours.contains_key(*k))
        .collect();
    let extra: Vec<_> = ours
        .keys()
        .filter(|k| !reference.contains_key(*k))
        .collect();
    let differ: Vec<_> = reference
        .iter()
        .filter(|(k, s)| ours.get(*k).is_some_and(|o| o != *s))
        .map(|(k, s)| format!("{k}: ours {:?}, reference {s:?}", ours[k]))
        .collect();
    assert!(
        missing.is_empty() && extra.is_empty() && differ.is_empty(),
        "{what}:\nmissing from the preset ({}): {missing:?}\nnot in the reference ({}): {extra:?}\nshapes differ ({}): {differ:?}",
        missing.len(),
        extra.len(),
        differ.len()
    );
}

#[test]
fn paper_preset_matches_the_paper_state_dict() {
    let listing = json(&root().join("opt-pose-paper-state-dict-keys.json"));
    let mut reference = shape_map(&listing["tensors"]);
    // PyTorch's BatchNorm step counters have no Burn counterpart (skipped on import).
    reference.retain(|k, _| !k.ends_with(opt_model::checkpoint::BATCH_NORM_COUNTER));
    let extra = shape_map(&listing["test_script_variant"]["extra_tensors"]);

    let device = Device::flex();
    let start = std::time::Instant::now();
    let mut model: OptPose = OptPoseConfig::paper().init(&device);
    let ours: BTreeMap<String, Vec<usize>> =
        model.reference_state_dict_shapes().into_iter().collect();
    println!(
        "built and listed the paper model in {:.1} s",
        start.elapsed().as_secs_f64()
    );
    compare(
        "training config (no relative-scale head)",
        &ours,
        &reference,
    );

    // The evaluation script's model differs by its relative-scale head alone.
    let eval = OptPoseConfig::paper_with_rel_scale();
    model.rel_scale_head = Some(
        eval.relative_scale
            .expect("a relative-scale head")
            .init(&device),
    );
    let ours: BTreeMap<String, Vec<usize>> =
        model.reference_state_dict_shapes().into_iter().collect();
    reference.extend(extra);
    compare(
        "evaluation script (with the relative-scale head)",
        &ours,
        &reference,
    );
}
