//! The GPU code path run for real (a build with `--features wgpu`; CI runs it on Mesa's llvmpipe,
//! a software Vulkan device, docs/architecture.md): training on wgpu starts from the very model
//! a flex run starts from and follows its objective, checkpoints cross backends both ways, and
//! `opt infer` / `opt eval` run on wgpu.
#![cfg(feature = "wgpu")]

mod common;

use std::path::{Path, PathBuf};

use common::{logged_objectives, run_opt, tiny_run};

/// How far a wgpu step's objective may be from flex's, relative. Measured on llvmpipe: 3.5e-7
/// at step 1, 7e-7 at step 2, 2e-7 between the two step-3 resumes across backends (f32 round-off:
/// other summation orders, the device's `exp`/`erf`). AdamW's first updates, `lr · sign(g)`,
/// could amplify round-off in gradients near zero, so later steps get ten times the room.
const FIRST_STEP_RTOL: f64 = 1e-5;
const LATER_STEP_RTOL: f64 = 1e-4;

fn run_ok(args: &[String]) -> String {
    String::from_utf8_lossy(&run_opt(args).stdout).into_owned()
}

fn train(run: &Path, device: &str, steps: usize) {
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
