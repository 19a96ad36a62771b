//! The GPU code path run for real (a build with `--features wgpu`; CI runs it on Mesa's llvmpipe,
//! a software Vulkan device, docs/architecture.md): training on wgpu starts from the very model
//! a flex run starts from and follows its objective, checkpoints cross backends both ways, and
//! `opt infer` / `opt eval` run on wgpu.
#![cfg(feature = "wgpu")]

mod common;

use std::path::{Path, PathBuf};

use common::{logged_objectives, metric_lines as metrics, run_opt, tiny_run};

/// How far a wgpu step's objective may be from flex's, relative. Measured on llvmpipe: 3.5e-7
/// at step 1, 7e-7 at step 2, 2e-7 between the two step-3 resumes across backends (f32 round-off:
/// other summation orders, the device's `exp`/`erf`). AdamW's first updates, `lr · sign(g)`,
/// could amplify round-off in gradients near zero, so later steps get ten times the room.
const FIRST_STEP_RTOL: f64 = 1e-5;
const LATER_STEP_RTOL: f64 = 1e-4;

/// Held by each test while it runs `opt` on wgpu: one at a time, so that the second finds the
/// first's kernels in Mesa's shader cache instead of compiling the same ones beside it (on a
/// machine whose cache is empty, llvmpipe's LLVM compiles are most of this file's time).
static ONE_WGPU_TEST: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn one_at_a_time() -> std::sync::MutexGuard<'static, ()> {
    ONE_WGPU_TEST
        .lock()
        .unwrap_or_else(|poisoned| poisoned.into_inner())
}

fn run_ok(args: &[String]) -> String {
    String::from_utf8_lossy(&run_opt(args).stdout).into_owned()
}

fn train(run: &Path, device: &str, steps: usize) {
    train_with(run, device, steps, &[]);
}

fn train_with(run: &Path, device: &str, steps: usize, sets: &[&str]) {
    let mut args: Vec<String> = [
        "train",
        "--device",
        device,
        "--config",
        "configs/quickstart.toml",
    ]
    .map(String::from)
    .to_vec();
    args.extend(tiny_run(run, steps));
    for set in sets {
        args.extend(["--set".to_string(), set.to_string()]);
    }
    run_ok(&args);
}

fn resume(run: &Path, device: &str, steps: usize) {
    let args: Vec<String> = [
        "train",
        "--device",
        device,
        "--resume",
        &run.display().to_string(),
        "--set",
        &format!("run.steps={steps}"),
    ]
    .map(String::from)
    .to_vec();
    run_ok(&args);
}

/// The first step's objective of a float16 run against float32's, relative: the routed products
/// round to float16's 11-bit significand (2⁻¹¹ ≈ 4.9e-4 relative per product), and a step's
/// forward chains a few dozen of them. Measured on llvmpipe: see the test's output.
const F16_RTOL: f64 = 2e-2;

fn assert_near(what: &str, a: f64, b: f64, rtol: f64) {
    assert!(
        (a - b).abs() <= rtol * a.abs().max(b.abs()),
        "{what}: {a} against {b} (relative tolerance {rtol})"
    );
}

fn checkpoint(run: &Path, step: usize) -> PathBuf {
    run.join(format!("checkpoints/step_{step:08}"))
}

#[test]
fn wgpu_trains_as_flex_does_and_checkpoints_cross_backends() {
    let _wgpu = one_at_a_time();
    let dir = tempfile::tempdir().unwrap();
    let (on_flex, on_wgpu) = (dir.path().join("flex"), dir.path().join("wgpu"));
    train(&on_flex, "flex", 2);
    train(&on_wgpu, "wgpu", 2);
    let (f, w) = (logged_objectives(&on_flex), logged_objectives(&on_wgpu));
    assert_eq!(f.len(), 2, "{f:?}");
    assert_eq!(w.len(), 2, "{w:?}");
    eprintln!("objectives: flex {f:?}, wgpu {w:?}");
    assert_near("step 1", w[0].1, f[0].1, FIRST_STEP_RTOL);
    assert_near("step 2", w[1].1, f[1].1, LATER_STEP_RTOL);

    // Each run's step-2 checkpoint resumed on the other backend: both go on to the same step 3.
    resume(&on_flex, "wgpu", 3);
    resume(&on_wgpu, "flex", 3);
    let (f, w) = (logged_objectives(&on_flex), logged_objectives(&on_wgpu));
    let last = |log: &[(u64, f64)]| *log.last().unwrap();
    assert_eq!((last(&f).0, last(&w).0), (3, 3));
    eprintln!(
        "step 3: flex run resumed on wgpu {:?}, wgpu run resumed on flex {:?}",
        last(&f),
        last(&w)
    );
    assert_near(
        "step 3 across backends",
        last(&f).1,
        last(&w).1,
        LATER_STEP_RTOL,
    );
    assert!(checkpoint(&on_flex, 3).join("model.bpk").is_file());

    // Inference and evaluation on wgpu, from the checkpoint written on wgpu.
    let json = dir.path().join("eval.json");
    let mut args: Vec<String> = [
        "eval",
        "--device",
        "wgpu",
        "--config",
        "configs/quickstart.toml",
    ]
    .map(String::from)
    .to_vec();
    args.extend([
        "--checkpoint".into(),
        checkpoint(&on_flex, 3).display().to_string(),
        "--json".into(),
        json.display().to_string(),
    ]);
    args.extend(tiny_run(&dir.path().join("unused"), 1));
    let stdout = run_ok(&args);
    assert!(stdout.contains("mean"), "{stdout}");
    assert!(json.is_file());

    let (scene, intrinsics) = common::synthetic_scene(dir.path());
    let out = dir.path().join("infer");
    let mut args = common::infer_args(&checkpoint(&on_wgpu, 3), &scene, &out);
    args.extend([
        "--device".into(),
        "wgpu".into(),
        "--intrinsics".into(),
        intrinsics,
    ]);
    run_ok(&args);
    let result: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("result.json")).unwrap()).unwrap();
    for frame in result["frames"].as_array().unwrap() {
        let t: Vec<f64> = serde_json::from_value(frame["pose"]["translation"].clone()).unwrap();
        assert!(t.iter().all(|v| v.is_finite()), "{frame}");
    }
}

#[test]
fn wgpu_trains_in_float16_with_float32_master_weights_and_a_loss_scale() {
    let _wgpu = one_at_a_time();
    let dir = tempfile::tempdir().unwrap();
    let (f32_run, f16_run) = (dir.path().join("f32"), dir.path().join("f16"));
    train(&f32_run, "flex", 1);
    train_with(&f16_run, "wgpu", 8, &["run.precision=\"f16\""]);
    let lines: Vec<serde_json::Value> = metrics(&f16_run)
        .into_iter()
        .filter(|l| l.get("objective").is_some())
        .collect();
    for l in &lines {
        eprintln!("f16: {l}");
    }
    let value = |l: &serde_json::Value, k: &str| l[k].as_f64().unwrap();
    // The first step's objective (the initial weights, the first batch) against float32's:
    // logged whether the step was kept or skipped for an overflow.
    let f32_first = metrics(&f32_run)
        .into_iter()
        .find(|l| l["step"] == 1 && l.get("objective").is_some())
        .expect("the float32 run's step");
    let (fa, fb) = (
        value(&f32_first, "objective"),
        value(&lines[0], "objective"),
    );
    eprintln!("first objective: f32 {fa}, f16 {fb}");
    assert_near("f16 objective", fb, fa, F16_RTOL);
    // The products did run in float16: float32 on wgpu matches flex to ~1e-6 (above).
    assert!(
        (fa - fb).abs() > 1e-6 * fa.abs(),
        "f16 {fb} equals f32 {fa}"
    );
    // GradScaler's rule: overflows halve the scale from 2^16 and are skipped; the others train.
    let mut scale = 65536.0;
    let mut trained = 0;
    for l in &lines {
        let logged = value(l, "loss_scale");
        match l.get("skipped") {
            Some(_) => assert_eq!(logged, scale / 2.0, "{l}"),
            None => {
                assert_eq!(logged, scale, "{l}");
                assert!(value(l, "grad_norm").is_finite(), "{l}");
                trained += 1;
            }
        }
        scale = logged;
    }
    assert!(trained >= 2, "{trained} of {} steps trained", lines.len());
    // The scale is in the checkpoint, and the run resumes with it.
    let state: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(checkpoint(&f16_run, 8).join("state.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(
        state["loss_scale"]["log2"].as_f64().map(f64::exp2),
        Some(scale),
        "{state}"
    );
    resume(&f16_run, "wgpu", 9);
    let last = metrics(&f16_run)
        .into_iter()
        .rfind(|l| l.get("objective").is_some())
        .unwrap();
    assert_eq!(last["step"].as_u64().map(|s| s >= 8), Some(true), "{last}");
    assert!(value(&last, "objective").is_finite(), "{last}");
}
