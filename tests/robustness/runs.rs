//! Training runs on bad data and broken run folders: refused, resumable, exact.

use super::*;

pub(crate) fn opt_owned(args: &[String]) -> Output {
    let refs: Vec<&str> = args.iter().map(String::as_str).collect();
    opt(&refs)
}

#[test]
fn training_with_only_bad_samples_stops_with_an_error() {
    let dir = nocs_copy();
    for f in ["0000", "0001"] {
        let color = dir.path().join(format!("Real/test/scene_1/{f}_color.png"));
        std::fs::write(&color, b"not a png").unwrap();
    }
    let run = dir.path().join("run");
    let config = nocs_skip_bad_config(dir.path(), &run, 3);
    let config_path = dir.path().join("bad.toml");
    std::fs::write(&config_path, config).unwrap();
    let started = std::time::Instant::now();
    let out = opt(&["train", "--config", config_path.to_str().unwrap()]);
    assert_clear_failure(&out, &["yielded no training sample", "0000_color.png"]);
    assert!(
        started.elapsed().as_secs() < 120,
        "took {:?}",
        started.elapsed()
    );
}

#[test]
fn a_state_position_past_the_epoch_is_a_clear_error_on_resume() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let mut args: Vec<String> = vec![
        "train".into(),
        "--config".into(),
        "configs/quickstart.toml".into(),
    ];
    args.extend(tiny_run(&run, 1));
    let out = opt_owned(&args);
    assert_succeeded(&out);
    let ckpt = std::fs::read_dir(run.join("checkpoints"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| p.join("state.json").is_file())
        .expect("a checkpoint");
    let state_path = ckpt.join("state.json");
    let mut state: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&state_path).unwrap()).unwrap();
    state["position"] = serde_json::json!(1_000_000);
    state["step"] = serde_json::json!(0);
    std::fs::write(&state_path, state.to_string()).unwrap();
    // Without the manifest (which would refuse the edit) the position itself is checked.
    std::fs::remove_file(ckpt.join("SHA256SUMS")).unwrap();
    let out = opt(&[
        "train",
        "--resume",
        run.to_str().unwrap(),
        "--set",
        "run.steps=2",
    ]);
    assert_clear_failure(&out, &["state.json", "position 1000000 is past the end"]);
}

#[test]
fn a_bop_continuous_symmetry_with_a_zero_axis_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("models_info.json");
    std::fs::write(
        &path,
        r#"{"1": {"diameter": 100.0, "min_x": -50, "min_y": -50, "min_z": -50,
            "size_x": 100, "size_y": 100, "size_z": 100,
            "symmetries_continuous": [{"axis": [0, 0, 0], "offset": [0, 0, 0]}]}}"#,
    )
    .unwrap();
    let err = opt_data::formats::read_models_info(&path)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("models_info.json") && err.contains("not a direction"),
        "{err}"
    );
}

/// `opt train` on the quickstart shrunk to `steps` steps into `run`, with `extra` arguments.
pub(crate) fn train_tiny(run: &Path, steps: usize, extra: &[&str]) -> Output {
    let mut args: Vec<String> = vec![
        "train".into(),
        "--config".into(),
        "configs/quickstart.toml".into(),
    ];
    args.extend(tiny_run(run, steps));
    args.extend(extra.iter().map(|s| s.to_string()));
    opt_owned(&args)
}

#[test]
fn a_new_run_refuses_a_folder_that_holds_a_run_unless_told_to_overwrite() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let out = train_tiny(&run, 1, &[]);
    assert_succeeded(&out);
    let out = train_tiny(&run, 1, &[]);
    assert_clear_failure(&out, &["already holds a run", "--overwrite"]);
    let out = train_tiny(&run, 2, &["--overwrite"]);
    assert_succeeded(&out);
    let steps: Vec<u64> = logged_objectives(&run).iter().map(|(s, _)| *s).collect();
    assert_eq!(steps, vec![1, 2], "only the new run's steps");
}

#[test]
fn a_failed_resume_leaves_the_run_resumable() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let out = train_tiny(&run, 1, &[]);
    assert_succeeded(&out);
    let config = std::fs::read_to_string(run.join("config.toml")).unwrap();
    let run_s = run.to_str().unwrap();
    let out = opt(&[
        "train",
        "--resume",
        run_s,
        "--set",
        "model.num_keypoints=16",
    ]);
    assert_clear_failure(&out, &["model.bpk"]);
    assert_eq!(
        std::fs::read_to_string(run.join("config.toml")).unwrap(),
        config,
        "the failed resume rewrote config.toml"
    );
    // A kill mid-line left a torn record: the resumed run's records still parse.
    let metrics = run.join("metrics.jsonl");
    let mut bytes = std::fs::read(&metrics).unwrap();
    bytes.extend(b"{\"step\": 1, \"obj");
    std::fs::write(&metrics, bytes).unwrap();
    let out = opt(&["train", "--resume", run_s, "--set", "run.steps=2"]);
    assert_succeeded(&out);
    // Resume drops the torn line (and anything past the checkpoint) before appending.
    let text = std::fs::read_to_string(&metrics).unwrap();
    for line in text.lines() {
        assert!(
            serde_json::from_str::<serde_json::Value>(line).is_ok(),
            "a torn or merged record: {line}"
        );
    }
    assert!(
        text.lines().any(|l| {
            serde_json::from_str::<serde_json::Value>(l)
                .is_ok_and(|v| v["step"] == 2 && v.get("objective").is_some())
        }),
        "{text}"
    );
}

#[test]
fn resume_falls_back_past_an_unreadable_checkpoint_and_says_so() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let out = train_tiny(&run, 2, &["--set", "run.keep_last=3"]);
    assert_succeeded(&out);
    let newest = run.join("checkpoints/step_00000002/model.bpk");
    let bytes = std::fs::read(&newest).unwrap();
    std::fs::write(&newest, &bytes[..bytes.len() / 3]).unwrap();
    let out = opt(&[
        "train",
        "--resume",
        run.to_str().unwrap(),
        "--set",
        "run.steps=3",
    ]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(
        stderr.contains("skipped an unreadable checkpoint")
            && stderr.contains("step_00000002")
            && stderr.contains("resuming from")
            && stderr.contains("step_00000001"),
        "{stderr}"
    );
}

#[test]
fn plots_skip_a_torn_or_corrupted_metrics_line() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let out = train_tiny(&run, 2, &[]);
    assert_succeeded(&out);
    let metrics = run.join("metrics.jsonl");
    let mut bytes = std::fs::read(&metrics).unwrap();
    bytes.extend(b"\xff\xfe not utf-8\n{\"step\": 3, \"objec");
    std::fs::write(&metrics, bytes).unwrap();
    let out = opt(&["plots", run.to_str().unwrap()]);
    assert!(
        out.status.success(),
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn an_optimizer_state_of_another_model_is_refused_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    for (run, extra) in [(&a, vec![]), (&b, vec!["--set", "model.num_keypoints=16"])] {
        let out = train_tiny(run, 1, &extra);
        assert_succeeded(&out);
    }
    let ckpt = |run: &Path| run.join("checkpoints/step_00000001");
    std::fs::copy(
        ckpt(&b).join("optim_heads.bin"),
        ckpt(&a).join("optim_heads.bin"),
    )
    .unwrap();
    // The checksum would refuse the swapped file first: without the manifest (a checkpoint of
    // an earlier version) the optimizer state itself is checked against the model.
    std::fs::remove_file(ckpt(&a).join("SHA256SUMS")).unwrap();
    let out = opt(&[
        "train",
        "--resume",
        a.to_str().unwrap(),
        "--set",
        "run.steps=2",
    ]);
    assert_clear_failure(&out, &["optim_heads.bin", "state tensor"]);
}

/// A NOCS training configuration on `root` (the fixture copy) into `run`, skipping bad samples.
pub(crate) fn nocs_skip_bad_config(root: &Path, run: &Path, steps: usize) -> String {
    format!(
        r#"[run]
output_dir = {run:?}
steps = {steps}
batch_size = 1
log_every = 1
eval_every = 0
checkpoint_every = 2
keep_last = 5
[model]
preset = "tiny"
[data]
views = 1
points = 16
image_size = 28
workers = 0
skip_bad = true
[[data.sources]]
format = "nocs-real"
root = {root:?}
split = "test"
"#,
        run = run.display().to_string(),
        root = root.display().to_string()
    )
}

#[test]
fn a_skip_bad_run_resumes_exactly_and_counts_every_skip() {
    let dir = nocs_copy();
    std::fs::write(
        dir.path().join("Real/test/scene_1/0001_color.png"),
        b"not a png",
    )
    .unwrap();
    let train = |run: &Path, steps: usize, resume: bool| {
        let config = dir.path().join(format!(
            "{}.toml",
            run.file_name().unwrap().to_str().unwrap()
        ));
        std::fs::write(&config, nocs_skip_bad_config(dir.path(), run, steps)).unwrap();
        let out = if resume {
            opt(&[
                "train",
                "--resume",
                run.to_str().unwrap(),
                "--set",
                &format!("run.steps={steps}"),
            ])
        } else {
            opt(&["train", "--config", config.to_str().unwrap()])
        };
        let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
        assert!(out.status.success(), "{stderr}");
        stderr
    };
    // Three good samples an epoch (frame 0's objects), three bad (frame 1's): seven steps run
    // three epochs.
    let whole = dir.path().join("whole");
    let stderr = train(&whole, 7, false);
    assert!(
        stderr.contains("bad sample skipped") && stderr.contains("0001_color.png"),
        "{stderr}"
    );
    let summary: serde_json::Value = std::fs::read_to_string(whole.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .find(|v| v.get("skipped_samples").is_some() && v.get("eval").is_none())
        .expect("a skipped_samples line");
    assert!(
        summary["skipped_samples"].as_u64().unwrap() >= 6,
        "every epoch's skips are counted: {summary}"
    );
    // The same run stopped after its step-4 checkpoint (mid-epoch, past skipped samples) and
    // resumed.
    let killed = dir.path().join("killed");
    train(&killed, 7, false);
    for late in ["step_00000006", "step_00000007"] {
        std::fs::remove_dir_all(killed.join("checkpoints").join(late)).unwrap();
    }
    let metrics = killed.join("metrics.jsonl");
    let kept: String = std::fs::read_to_string(&metrics)
        .unwrap()
        .lines()
        .filter(|l| {
            serde_json::from_str::<serde_json::Value>(l).unwrap()["step"]
                .as_u64()
                .is_some_and(|s| s <= 4)
                && l.contains("objective")
        })
        .map(|l| format!("{l}\n"))
        .collect();
    std::fs::write(&metrics, kept).unwrap();
    train(&killed, 7, true);
    assert_eq!(logged_objectives(&killed), logged_objectives(&whole));
}
