//! Helpers of the end-to-end tests that run the `opt` binary (each test file includes this
//! module; not every file uses every helper).
#![allow(dead_code)]

use std::process::{Command, Output};

/// Runs the `opt` binary with `args` on flex (a build with `wgpu` would default to it; a test
/// that wants another backend says `--device`), with no backtrace setting inherited.
pub fn opt(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_opt"))
        .args(args)
        .env("OPT_DEVICE", "flex")
        .env_remove("RUST_BACKTRACE")
        .output()
        .expect("run opt")
}

/// Fails the test, with the command's stderr, unless it succeeded.
pub fn assert_succeeded(out: &Output) {
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// Runs `opt` as [`opt`] does and fails the test, with its stderr, unless it succeeds.
pub fn run_opt(args: &[String]) -> Output {
    let refs: Vec<&str> = args.iter().map(String::as_str).collect();
    let out = opt(&refs);
    assert!(
        out.status.success(),
        "opt {args:?} failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// `--set` overrides that shrink the quickstart to seconds.
pub fn tiny_run(out: &std::path::Path, steps: usize) -> Vec<String> {
    [
        format!("run.output_dir={:?}", out.display().to_string()),
        format!("run.steps={steps}"),
        "run.batch_size=2".into(),
        "run.log_every=1".into(),
        "run.eval_every=0".into(),
        "run.checkpoint_every=1".into(),
        "data.points=32".into(),
        "data.image_size=28".into(),
        "data.workers=0".into(),
        "data.eval_samples=2".into(),
        "data.synthetic.train_scenes=4".into(),
        "data.synthetic.val_scenes=2".into(),
        "data.synthetic.width=64".into(),
        "data.synthetic.height=48".into(),
    ]
    .into_iter()
    .flat_map(|s| ["--set".to_string(), s])
    .collect()
}

/// A copy of the NOCS fixture dataset (REAL test split, two frames of scene_1).
pub fn nocs_copy() -> tempfile::TempDir {
    let root = opt_fixtures::folder("datasets").join("nocs");
    let dir = tempfile::tempdir().unwrap();
    for sub in ["Real/test/scene_1", "gts/real_test", "obj_models/real_test"] {
        std::fs::create_dir_all(dir.path().join(sub)).unwrap();
        for e in std::fs::read_dir(root.join(sub)).unwrap() {
            let p = e.unwrap().path();
            std::fs::copy(&p, dir.path().join(sub).join(p.file_name().unwrap())).unwrap();
        }
    }
    dir
}

/// Every line of a run folder's metrics.jsonl (torn or unreadable lines skipped, as the
/// trainer's readers do).
#[allow(dead_code)]
pub fn metric_lines(run: &std::path::Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect()
}

/// (step, objective) of every logged step of a run folder's metrics.jsonl.
#[allow(dead_code)]
pub fn logged_objectives(run: &std::path::Path) -> Vec<(u64, f64)> {
    metric_lines(run)
        .into_iter()
        .filter_map(|v| Some((v["step"].as_u64()?, v["objective"].as_f64()?)))
        .collect()
}

/// One synthetic two-view scene written by `opt synth` under `dir/synth`: the scene's folder and
/// its intrinsics as `--intrinsics` takes them (`FX,FY,CX,CY`).
pub fn synthetic_scene(dir: &std::path::Path) -> (std::path::PathBuf, String) {
    let data = dir.join("synth");
    let data_s = data.display().to_string();
    let out = opt(&["synth", "--out", &data_s, "--scenes", "1", "--views", "2"]);
    assert!(
        out.status.success(),
        "opt synth failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let scene = data.join("train/scene_0");
    let gt: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(scene.join("0000_gt.json")).unwrap())
            .unwrap();
    let k = &gt["intrinsics"];
    let intrinsics = format!("{},{},{},{}", k["fx"], k["fy"], k["cx"], k["cy"]);
    (scene, intrinsics)
}

/// Frame `f`'s file of `kind` (`color`, `depth`, `mask`) in a synthetic scene.
pub fn scene_file(scene: &std::path::Path, f: usize, kind: &str) -> String {
    scene
        .join(format!("{f:04}_{kind}.png"))
        .display()
        .to_string()
}

/// `opt infer` on frames 0 and 1 of a synthetic scene (colour, depth, mask of instance 1) from
/// `ckpt` into `out`.
pub fn infer_args(
    ckpt: &std::path::Path,
    scene: &std::path::Path,
    out: &std::path::Path,
) -> Vec<String> {
    let file = |f: usize, kind: &str| scene_file(scene, f, kind);
    let mut args: Vec<String> = ["infer", "--checkpoint"].map(String::from).to_vec();
    args.push(ckpt.display().to_string());
    args.push("--images".into());
    args.extend([file(0, "color"), file(1, "color")]);
    args.push("--depth".into());
    args.extend([file(0, "depth"), file(1, "depth")]);
    args.push("--mask".into());
    args.extend([file(0, "mask"), file(1, "mask")]);
    args.extend([
        "--instance".into(),
        "1".into(),
        "--out".into(),
        out.display().to_string(),
    ]);
    args
}

/// Copies the folder `from` to `to`, recursively.
pub fn copy_tree(from: &std::path::Path, to: &std::path::Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let p = e.unwrap().path();
        let dst = to.join(p.file_name().unwrap());
        if p.is_dir() {
            copy_tree(&p, &dst);
        } else {
            std::fs::copy(&p, &dst).unwrap();
        }
    }
}

/// Sends `signal` (`TERM`, `USR1`, `9`, ...) to process `pid`.
pub fn send_signal(pid: u32, signal: &str) {
    let sent = Command::new("kill")
        .args([format!("-{signal}"), pid.to_string()])
        .status()
        .unwrap();
    assert!(sent.success(), "kill -{signal} {pid}");
}

/// The exit status of `child` once it ends within `limit`; `None` (the child killed) when it
/// runs longer.
pub fn exit_within(
    child: &mut std::process::Child,
    limit: std::time::Duration,
) -> Option<std::process::ExitStatus> {
    let deadline = std::time::Instant::now() + limit;
    loop {
        if let Some(status) = child.try_wait().unwrap() {
            return Some(status);
        }
        if std::time::Instant::now() > deadline {
            let _ = child.kill();
            let _ = child.wait();
            return None;
        }
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
}
