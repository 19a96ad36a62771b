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

/// (step, objective) of every logged step of a run folder's metrics.jsonl (torn or unreadable
/// lines skipped, as the trainer's readers do).
#[allow(dead_code)]
pub fn logged_objectives(run: &std::path::Path) -> Vec<(u64, f64)> {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter_map(|v| Some((v["step"].as_u64()?, v["objective"].as_f64()?)))
        .collect()
}
