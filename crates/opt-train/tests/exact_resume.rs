//! A killed run resumes exactly. Alone in its test binary: the device RNG is process-global, and
//! a concurrent test would draw from it.

use std::collections::BTreeMap;

use burn::store::{BurnpackStore, ModuleStore};
use burn::tensor::Device;
use opt_train::{Start, run_data, train};

mod common;
use common::config;

/// Objective of every logged step, in order.
fn logged_objectives(run: &std::path::Path) -> Vec<(u64, f64)> {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .filter_map(|v| Some((v["step"].as_u64()?, v["objective"].as_f64()?)))
        .collect()
}

#[test]
fn a_killed_run_resumes_exactly() {
    // ndarray cannot train OPT-Pose (Burn 0.22.1 has no bilinear-interpolation backward there);
    // flex on the CPU is deterministic run to run.
    let device = Device::flex().autodiff();
    let overrides = [
        "run.steps=6".to_string(),
        "run.log_every=1".into(),
        "run.checkpoint_every=3".into(),
        "run.eval_every=0".into(),
        "data.augment=true".into(),
    ];
    let whole = tempfile::tempdir().unwrap();
    let cfg = config(whole.path(), &overrides);
    let data = run_data(&cfg, &|_, _| unreachable!()).unwrap();
    train(&cfg, &device, Start::New, data, &mut |_| {}).unwrap();
    let uninterrupted = logged_objectives(whole.path());
    assert_eq!(uninterrupted.len(), 6);

    // The same run killed after its step-3 checkpoint: later work is lost, then it resumes.
    let killed = tempfile::tempdir().unwrap();
    let cfg = config(killed.path(), &overrides);
    let data = run_data(&cfg, &|_, _| unreachable!()).unwrap();
    train(&cfg, &device, Start::New, data, &mut |_| {}).unwrap();
    std::fs::remove_dir_all(killed.path().join("checkpoints/step_00000006")).unwrap();
    // The killed run's metrics still hold steps 4..6: resume drops them before running them
    // again.
    let data = run_data(&cfg, &|_, _| unreachable!()).unwrap();
    let resumed = train(&cfg, &device, Start::Resume, data, &mut |_| {}).unwrap();
    assert_eq!(resumed.losses.len(), 3, "steps 4..6 ran again");
    assert_eq!(
        logged_objectives(killed.path()),
        uninterrupted,
        "the resumed loss trajectory equals the uninterrupted one"
    );
    // The whole state, not only the objective: every tensor of the model (weights and
    // BatchNorm running statistics) and both optimizers' states at the last step.
    let last = |run: &std::path::Path| run.join("checkpoints/step_00000006");
    let (a, b) = (
        model_tensors(&last(whole.path())),
        model_tensors(&last(killed.path())),
    );
    assert_eq!(
        a.keys().collect::<Vec<_>>(),
        b.keys().collect::<Vec<_>>(),
        "the same tensors"
    );
    let running = a.keys().filter(|k| k.contains("running_")).count();
    assert!(running > 0, "the model has BatchNorm running statistics");
    for (name, bytes) in &a {
        assert!(b[name] == *bytes, "{name} differs after the resume");
    }
    for file in ["optim_heads.bin", "optim_backbone.bin"] {
        let (a, b) = (
            optimizer_state(&last(whole.path()).join(file)),
            optimizer_state(&last(killed.path()).join(file)),
        );
        assert!(!a.is_empty(), "{file} holds no state");
        assert_eq!(
            a.keys().collect::<Vec<_>>(),
            b.keys().collect::<Vec<_>>(),
            "{file}: the same entries"
        );
        for (name, bytes) in &a {
            assert!(b[name] == *bytes, "{file}: {name} differs after the resume");
        }
    }
    assert_eq!(
        std::fs::read_to_string(last(whole.path()).join("state.json")).unwrap(),
        std::fs::read_to_string(last(killed.path()).join("state.json")).unwrap()
    );
}

/// Every tensor and scalar of an optimizer record, keyed by the parameter's module path (the
/// parameter ids differ between two runs) and the entry's name, as raw bytes.
fn optimizer_state(file: &std::path::Path) -> BTreeMap<String, Vec<u8>> {
    let reader = burn_pack::Reader::from_file(file).unwrap();
    let paths = reader.metadata().clone();
    let by_path = |name: &str| -> String {
        let (id, rest) = name.split_once('.').unwrap_or((name, ""));
        format!("{}.{rest}", paths.get(id).map_or(id, String::as_str))
    };
    let mut out: BTreeMap<String, Vec<u8>> = reader
        .scalars()
        .iter()
        .map(|(k, v)| (by_path(k), format!("{v:?}").into_bytes()))
        .collect();
    for t in reader.into_tensors().unwrap() {
        let (name, _, shape, _, bytes) = t.into_parts().unwrap();
        let mut v = format!("{shape:?}").into_bytes();
        v.extend_from_slice(&bytes);
        out.insert(by_path(&name), v);
    }
    out
}

/// Every tensor of a checkpoint's `model.bpk`, by name, as raw bytes.
fn model_tensors(checkpoint: &std::path::Path) -> BTreeMap<String, Vec<u8>> {
    let mut store = BurnpackStore::from_file(checkpoint.join("model.bpk"));
    store
        .get_all_tensors()
        .unwrap()
        .iter()
        .map(|(name, t)| (name.clone(), t.to_bytes().unwrap().to_vec()))
        .collect()
}
