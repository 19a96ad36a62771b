//! A killed run resumes exactly. Alone in its test binary: the device RNG is process-global, and
//! a concurrent test would draw from it.

use burn::tensor::Device;
use opt_train::{run_data, train};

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
    train(&cfg, &device, false, data, &mut |_| {}).unwrap();
    let uninterrupted = logged_objectives(whole.path());
    assert_eq!(uninterrupted.len(), 6);

    // The same run killed after its step-3 checkpoint: later work is lost, then it resumes.
    let killed = tempfile::tempdir().unwrap();
    let cfg = config(killed.path(), &overrides);
    let data = run_data(&cfg, &|_, _| unreachable!()).unwrap();
    train(&cfg, &device, false, data, &mut |_| {}).unwrap();
    std::fs::remove_dir_all(killed.path().join("checkpoints/step_00000006")).unwrap();
    let metrics = killed.path().join("metrics.jsonl");
    let kept: Vec<String> = std::fs::read_to_string(&metrics)
        .unwrap()
        .lines()
        .filter(|l| {
            serde_json::from_str::<serde_json::Value>(l).unwrap()["step"]
                .as_u64()
                .is_some_and(|s| s <= 3)
                && l.contains("objective")
        })
        .map(|l| format!("{l}\n"))
        .collect();
    std::fs::write(&metrics, kept.concat()).unwrap();
    let data = run_data(&cfg, &|_, _| unreachable!()).unwrap();
    let resumed = train(&cfg, &device, true, data, &mut |_| {}).unwrap();
    assert_eq!(resumed.losses.len(), 3, "steps 4..6 ran again");
    assert_eq!(
        logged_objectives(killed.path()),
        uninterrupted,
        "the resumed loss trajectory equals the uninterrupted one"
    );
}
