//! The run loop writes metrics and a resumable checkpoint, and a resumed run continues; its
//! validation runs off autodiff, and no stage runs Burn's generic ops in place of a kernel.

use burn::module::Module;
use burn::tensor::Device;
use opt_train::validation::evaluate;
use opt_train::{Start, model_config, run_data, train};

mod common;
use common::config;

#[test]
fn the_loop_logs_checkpoints_and_resumes() {
    let fallbacks = opt_kernels::mixed_route_fallbacks();
    let dir = tempfile::tempdir().unwrap();
    let device = Device::flex().autodiff();
    let cfg = config(dir.path(), &[]);
    let data = run_data(&cfg, &|_, _| unreachable!("synthetic only")).unwrap();
    let mut lines = Vec::new();
    let summary = train(&cfg, &device, Start::New, data, &mut |l| {
        lines.push(l.clone())
    })
    .unwrap();
    assert_eq!(summary.steps, 6);
    assert!(summary.first_eval.is_some() && summary.last_eval.is_some());
    let metrics = std::fs::read_to_string(dir.path().join("metrics.jsonl")).unwrap();
    assert!(
        metrics.lines().any(|l| l.contains("\"objective\"")),
        "{metrics}"
    );
    assert!(
        metrics.lines().any(|l| l.contains("\"10deg5cm\"")),
        "{metrics}"
    );
    assert!(dir.path().join("config.toml").is_file());
    let checkpoints = opt_train::list_checkpoints(dir.path());
    assert_eq!(checkpoints.len(), 2, "keep_last = 2: {checkpoints:?}");
    assert!(checkpoints.last().unwrap().ends_with("step_00000006"));
    // Resume with more steps: continues from step 6.
    let more = config(dir.path(), &["run.steps=8".into()]);
    let data = run_data(&more, &|_, _| unreachable!()).unwrap();
    let resumed = train(&more, &device, Start::Resume, data, &mut |_| {}).unwrap();
    assert_eq!(resumed.steps, 8);
    assert_eq!(resumed.losses.len(), 2, "only the remaining steps ran");
    // Every layer of the steps and validations had its operands on one device: none ran
    // Burn's generic op in place of its kernel.
    assert_eq!(opt_kernels::mixed_route_fallbacks(), fallbacks);
}

/// The Sonata encoder, the second stage's frozen backbone and the geometry stage keep every
/// layer's operands on one device too: no kernel falls back to Burn's generic op.
#[test]
fn no_stage_runs_burns_generic_ops_in_place_of_a_kernel() {
    let device = Device::flex().autodiff();
    let sonata = "model.geometric_encoder=\"sonata\"".to_string();
    let frozen = "model.freeze=[\"aggregator\", \"depth_head\", \"point_head\"]".to_string();
    for stage in [
        vec![sonata.clone()],
        vec![sonata, frozen],
        vec!["run.stage=\"geometry\"".to_string()],
    ] {
        let dir = tempfile::tempdir().unwrap();
        let mut set = vec![
            "run.steps=2".to_string(),
            "run.eval_every=2".into(),
            "run.checkpoint_every=0".into(),
        ];
        set.extend(stage.iter().cloned());
        let cfg = config(dir.path(), &set);
        let data = run_data(&cfg, &|_, _| unreachable!("synthetic only")).unwrap();
        let before = opt_kernels::mixed_route_fallbacks();
        let summary = train(&cfg, &device, Start::New, data, &mut |_| {}).unwrap();
        assert!(summary.last_eval.is_some(), "{stage:?}: no validation ran");
        assert_eq!(opt_kernels::mixed_route_fallbacks(), before, "{stage:?}");
    }
}

#[test]
fn each_batch_draws_its_view_count_from_train_views() {
    let dir = tempfile::tempdir().unwrap();
    let device = Device::flex().autodiff();
    let set = [
        "data.train_views=[1, 3]".to_string(),
        "run.log_every=1".into(),
        "run.eval_every=0".into(),
        "run.checkpoint_every=0".into(),
    ];
    let cfg = config(dir.path(), &set);
    let data = run_data(&cfg, &|_, _| unreachable!("synthetic only")).unwrap();
    let summary = train(&cfg, &device, Start::New, data, &mut |_| {}).unwrap();
    assert_eq!(summary.steps, 6);
    let logged: Vec<u64> = std::fs::read_to_string(dir.path().join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .filter_map(|v| v["views"].as_u64())
        .collect();
    // The log line of step n + 1 is written after the batch of step n.
    let drawn: Vec<u64> = (0..6)
        .map(|s| opt_train::data::batch_views(&cfg, s) as u64)
        .collect();
    assert_eq!(logged, drawn);
    assert!(logged.iter().all(|v| (1..=3).contains(v)), "{logged:?}");
    let mut distinct = logged.clone();
    distinct.dedup();
    assert!(
        distinct.len() > 1,
        "one view count in every batch: {logged:?}"
    );
}

/// The trainer's validation on its autodiff device gives the plain device's numbers (`opt
/// eval`'s) to the bit: the kernels of `opt_kernels`, not Burn's generic ops, which would run
/// every layer whose input sat on the autodiff device beside the evaluation-mode parameters.
#[test]
fn validation_on_the_autodiff_device_equals_the_plain_devices_to_the_bit() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = config(dir.path(), &[]);
    let data = run_data(&cfg, &|_, _| unreachable!("synthetic only")).unwrap();
    let val = data.validation().expect("synthetic validation scenes");
    let autodiff = Device::flex().autodiff();
    let model = model_config(&cfg).unwrap().init(&autodiff).valid();
    let summary = |device: &Device| {
        let (acc, geometry, skipped) = evaluate(
            &model,
            val,
            cfg.run.batch_size,
            cfg.model.point_source,
            false,
            device,
        )
        .unwrap();
        assert!(skipped.is_empty() && !acc.is_empty(), "{skipped:?}");
        let mut lines = acc.summary();
        lines.extend(geometry.summary());
        lines
            .into_iter()
            .map(|(k, v)| (k, v.to_bits()))
            .collect::<Vec<_>>()
    };
    assert_eq!(summary(&autodiff), summary(&Device::flex()));
}
