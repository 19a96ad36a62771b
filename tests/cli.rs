//! End-to-end checks of the `opt` binary.

mod common;
use common::{opt, run_opt, tiny_run};

#[test]
fn devices_lists_the_compiled_backends() {
    let out = opt(&["devices"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("compiled backends:"), "{stdout}");
    assert!(stdout.contains("selected device:"), "{stdout}");
}

#[test]
fn an_unknown_backend_is_a_clear_error() {
    let out = opt(&["--device", "tpu", "devices"]);
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("unknown backend 'tpu'"), "{stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");
}

#[test]
fn umeyama_benchmark_recovers_its_transforms() {
    let out = opt(&["bench", "umeyama", "--fits", "200", "--points", "64"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    let worst: f64 = stdout
        .split("worst rotation error ")
        .nth(1)
        .and_then(|s| s.split_whitespace().next())
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("no error figure in: {stdout}"));
    assert!(worst < 1e-3, "{stdout}");
}

#[test]
fn metrics_benchmark_runs_every_protocol() {
    let out = opt(&[
        "bench",
        "metrics",
        "--images",
        "6",
        "--pairs",
        "10",
        "--bop-pairs",
        "2",
        "--ransac-points",
        "300",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    for line in [
        "NOCS mAP: 6 images",
        "Omni6DPose: 10 pairs",
        "BOP (VSD",
        "relative pose",
    ] {
        assert!(stdout.contains(line), "{line}: {stdout}");
    }
    let err: f64 = stdout
        .split("rotation error ")
        .nth(1)
        .and_then(|s| s.trim_end().strip_suffix('°'))
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("no rotation error in: {stdout}"));
    assert!(err < 0.5, "{stdout}");
}

#[test]
fn block_benchmark_runs_a_tiny_step() {
    let out = opt(&[
        "bench", "block", "--dim", "32", "--heads", "4", "--tokens", "16", "--steps", "1",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(String::from_utf8_lossy(&out.stdout).contains("ms/step"));
    let bad = opt(&["bench", "block", "--dim", "30", "--heads", "4"]);
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("divisible"));
}

#[test]
fn synth_writes_the_nocs_layout_and_refuses_to_clobber() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("synth");
    let out_s = out.to_str().unwrap();
    let args = [
        "synth", "--out", out_s, "--scenes", "2", "--views", "2", "--width", "64", "--height",
        "48", "--seed", "3",
    ];
    let run = opt(&args);
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    for scene in ["scene_0", "scene_1"] {
        for frame in ["0000", "0001"] {
            for suffix in [
                "color.png",
                "depth.png",
                "mask.png",
                "coord.png",
                "meta.txt",
                "gt.json",
            ] {
                let path = out
                    .join("train")
                    .join(scene)
                    .join(format!("{frame}_{suffix}"));
                assert!(path.is_file(), "missing {}", path.display());
            }
        }
    }
    let gt: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(out.join("train/scene_0/0000_gt.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(gt["width"], 64);
    assert!(gt["objects"][0]["class_id"].as_u64().unwrap() >= 1);
    assert!(out.join("synth.json").is_file());
    // A second run into the same folder must not overwrite it silently.
    let again = opt(&args);
    assert!(!again.status.success());
    assert!(String::from_utf8_lossy(&again.stderr).contains("is not empty"));
    let bad = opt(&[
        "synth",
        "--out",
        dir.path().join("x").to_str().unwrap(),
        "--families",
        "teapot",
    ]);
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("unknown family 'teapot'"));
}

#[test]
fn geometry_reproduces_the_reference_outputs_of_the_fixture() {
    let fixture = opt_fixtures::folder("vggt-tiny");
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("geometry.safetensors");
    let run = opt(&[
        "geometry",
        "--weights",
        fixture.join("weights.safetensors").to_str().unwrap(),
        "--model-config",
        fixture.join("config.toml").to_str().unwrap(),
        "--input",
        fixture.join("io.safetensors").to_str().unwrap(),
        "--output",
        out.to_str().unwrap(),
    ]);
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let ours = opt_fixtures::TensorFile::open(&out);
    let reference = opt_fixtures::TensorFile::open(&fixture.join("io.safetensors"));
    let mut keys = 0;
    for key in reference.tensors.keys().filter(|k| *k != "images") {
        assert_eq!(ours.shape(key), reference.shape(key), "{key}");
        let want = reference.f32(key);
        let scale = want.iter().fold(1.0f32, |m, v| m.max(v.abs()));
        opt_fixtures::assert_close(key, &ours.f32(key), &want, 1e-4 * scale, 0.0);
        keys += 1;
    }
    assert!(keys >= 8, "only {keys} outputs compared");
}

#[test]
fn geometry_preprocesses_image_files_and_names_bad_inputs() {
    let fixture = opt_fixtures::folder("vggt-tiny");
    let dir = tempfile::tempdir().unwrap();
    let mut frames = Vec::new();
    for i in 0..2u32 {
        let path = dir.path().join(format!("frame{i}.png"));
        let mut img = image::RgbImage::new(320, 240);
        for (x, y, p) in img.enumerate_pixels_mut() {
            *p = image::Rgb([(x + 40 * i) as u8, y as u8, 128]);
        }
        img.save(&path).unwrap();
        frames.push(path);
    }
    let out = dir.path().join("geometry.safetensors");
    let weights = fixture.join("weights.safetensors");
    let config = fixture.join("config.toml");
    let mut args = vec![
        "geometry",
        "--weights",
        weights.to_str().unwrap(),
        "--model-config",
        config.to_str().unwrap(),
        "--output",
        out.to_str().unwrap(),
        "--input",
    ];
    args.extend(frames.iter().map(|p| p.to_str().unwrap()));
    let run = opt(&args);
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    // 240 · 518/320 = 388.5 → 392 rows after rounding to a multiple of 14.
    assert_eq!(
        opt_fixtures::TensorFile::open(&out).shape("depth"),
        vec![1, 2, 392, 518, 1]
    );

    let missing = dir.path().join("missing.png");
    let bad = opt(&[
        "geometry",
        "--weights",
        weights.to_str().unwrap(),
        "--model-config",
        config.to_str().unwrap(),
        "--output",
        out.to_str().unwrap(),
        "--input",
        missing.to_str().unwrap(),
    ]);
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("missing.png"));
}

#[test]
fn data_check_counts_a_fixture_dataset_and_names_bad_files() {
    let root = opt_fixtures::folder("datasets").join("nocs");
    let root_s = root.to_str().unwrap();
    let out = opt(&[
        "data",
        "check",
        "--format",
        "nocs-real",
        "--root",
        root_s,
        "--split",
        "test",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("2 frames loaded, 6 objects"), "{stdout}");
    assert!(stdout.contains("laptop"), "{stdout}");

    // A copy with a truncated colour image: the check fails and names the file.
    let dir = common::nocs_copy();
    let color = dir.path().join("Real/test/scene_1/0001_color.png");
    let bytes = std::fs::read(&color).unwrap();
    std::fs::write(&color, &bytes[..100]).unwrap();
    let out = opt(&[
        "data",
        "check",
        "--format",
        "nocs-real",
        "--root",
        dir.path().to_str().unwrap(),
    ]);
    assert!(!out.status.success());
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        stdout.contains("bad:") && stdout.contains("0001_color.png"),
        "{stdout}"
    );
    assert!(stdout.contains("1 frames loaded"), "{stdout}");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!stderr.contains("panicked"), "{stderr}");
}

fn metric_steps(run: &std::path::Path) -> Vec<(u64, f64)> {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .filter_map(|v| Some((v["step"].as_u64()?, v["objective"].as_f64()?)))
        .collect()
}

#[test]
fn train_resumes_finetunes_and_exports() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let base = ["train", "--config", "configs/quickstart.toml"].map(String::from);

    // Two steps, then resume the same run to four.
    let mut args = base.to_vec();
    args.extend(tiny_run(&run, 2));
    let out = run_opt(&args);
    assert!(String::from_utf8_lossy(&out.stdout).contains("validation after"));
    // Validation lines carry the pose, depth and camera metrics.
    let evals: Vec<serde_json::Value> = std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .filter(|v| v.get("eval").is_some())
        .collect();
    assert!(!evals.is_empty());
    for key in [
        "rot_deg",
        "10deg5cm",
        "depth_abs_rel",
        "depth_delta_1.25",
        "camera_rot_deg",
        "camera_trans",
    ] {
        assert!(
            evals
                .iter()
                .all(|e| e["eval"][key].as_f64().is_some_and(f64::is_finite)),
            "{key} missing: {evals:?}"
        );
    }
    // stderr is a pipe here, not a terminal: plain progress lines instead of the bar.
    let progress = String::from_utf8_lossy(&out.stderr);
    for step in 1..=2 {
        assert!(
            progress.contains(&format!("step {step}/2  loss ")),
            "no progress line for step {step}: {progress}"
        );
    }
    assert!(progress.contains("eta "), "{progress}");
    assert!(run.join("config.toml").is_file());
    assert!(run.join("checkpoints/step_00000002/model.bpk").is_file());
    assert!(run.join("checkpoints/step_00000002/config.toml").is_file());
    let mut args = vec![
        "train".to_string(),
        "--resume".into(),
        run.display().to_string(),
    ];
    args.extend(["--set".to_string(), "run.steps=4".into()]);
    run_opt(&args);
    let steps: Vec<u64> = metric_steps(&run).iter().map(|s| s.0).collect();
    assert_eq!(steps, [1, 2, 3, 4], "the resumed run continues at step 3");
    let kept: Vec<_> = std::fs::read_dir(run.join("checkpoints"))
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .collect();
    assert_eq!(kept.len(), 2, "keep_last = 2: {kept:?}");

    // Fine-tune from the checkpoint with a re-initialised pose head.
    let ft = dir.path().join("ft");
    let ckpt = run.join("checkpoints/step_00000004");
    let mut args = vec![
        "finetune".to_string(),
        "--config".into(),
        "configs/quickstart.toml".into(),
        "--from".into(),
        ckpt.display().to_string(),
        "--reinit".into(),
        "pose_head".into(),
    ];
    args.extend(tiny_run(&ft, 1));
    run_opt(&args);
    let resolved = std::fs::read_to_string(ft.join("config.toml")).unwrap();
    assert!(resolved.contains("pose_head"), "{resolved}");
    let mut args = vec!["finetune".to_string(), "--config".into()];
    args.extend(["configs/quickstart.toml", "--from"].map(String::from));
    args.extend([ckpt.display().to_string(), "--reinit".into(), "tail".into()]);
    args.extend(tiny_run(&dir.path().join("bad"), 1));
    let refs: Vec<&str> = args.iter().map(String::as_str).collect();
    let out = opt(&refs);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("'tail'"));

    // Export with reference key names; it loads back strictly and equals the checkpoint.
    let st = dir.path().join("model.safetensors");
    let args = ["export", "--checkpoint"].map(String::from);
    let mut a = args.to_vec();
    a.extend([
        run.display().to_string(),
        "--out".into(),
        st.display().to_string(),
    ]);
    run_opt(&a);
    let mut a = args.to_vec();
    let bpk = dir.path().join("model.bpk");
    a.extend([
        ckpt.display().to_string(),
        "--out".into(),
        bpk.display().to_string(),
    ]);
    run_opt(&a);
    // `opt geometry` reads the VGGT part of the export (the object branch is skipped).
    let fixture = opt_fixtures::folder("vggt-tiny");
    let geometry = dir.path().join("geometry.safetensors");
    let g = [
        "geometry".to_string(),
        "--weights".into(),
        st.display().to_string(),
        "--model-config".into(),
        fixture.join("config.toml").display().to_string(),
        "--input".into(),
        fixture.join("io.safetensors").display().to_string(),
        "--output".into(),
        geometry.display().to_string(),
    ];
    let out = run_opt(&g);
    assert!(
        geometry.is_file(),
        "{}",
        String::from_utf8_lossy(&out.stdout)
    );
    let mut a = args.to_vec();
    a.extend([
        ckpt.display().to_string(),
        "--out".into(),
        "model.pt".into(),
    ]);
    let refs: Vec<&str> = a.iter().map(String::as_str).collect();
    assert!(!opt(&refs).status.success());

    infer_on_a_synthetic_scene(&ckpt, dir.path());

    // `opt eval` on the configuration's held-out synthetic scenes.
    let json = dir.path().join("eval.json");
    let mut e = vec![
        "eval".to_string(),
        "--config".into(),
        "configs/quickstart.toml".into(),
        "--checkpoint".into(),
        ckpt.display().to_string(),
        "--json".into(),
        json.display().to_string(),
    ];
    e.extend(tiny_run(&dir.path().join("unused"), 1));
    let out = run_opt(&e);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        stdout.contains("legacy IoU") && stdout.contains("mean"),
        "{stdout}"
    );
    let figures: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(figures["protocol"], "nocs");
    for key in ["iou25", "5deg2cm", "10deg5cm"] {
        assert!(figures["corrected"].get(key).is_some(), "{key}: {figures}");
    }
    // Single- and four-view evaluation of the same checkpoint.
    for views in [1, 4] {
        let mut e1 = e.clone();
        e1.extend(["--set".to_string(), format!("data.views={views}")]);
        let out = run_opt(&e1);
        let stdout = String::from_utf8_lossy(&out.stdout);
        assert!(
            stdout.contains(&format!("of {views} view(s)")) && stdout.contains("mean"),
            "{stdout}"
        );
    }
    relative_eval_on_synthetic_and_bop(&ckpt, dir.path());

    let device = burn::tensor::Device::flex();
    let config = opt_train::TrainConfig::from_file(&ckpt.join("config.toml"), &[]).unwrap();
    let mcfg = opt_train::model_config(&config).unwrap();
    let mut from_ckpt = mcfg.init(&device);
    opt_train::load_weights(&mut from_ckpt, &bpk).unwrap();
    let mut from_export = mcfg.init(&device);
    let report = from_export
        .load_reference(&st, opt_model::checkpoint::LoadMode::Strict)
        .unwrap();
    assert!(
        report.missing.is_empty() && report.unexpected.is_empty(),
        "{report:?}"
    );
    use burn::store::ModuleSnapshot;
    let values = |m: &opt_model::opt_pose::OptPose| {
        m.collect(None, None, false)
            .iter()
            .map(|t| {
                let data = burn::store::bridge::to_data(t).unwrap();
                (t.name.clone(), data.try_to_vec::<f32>().unwrap_or_default())
            })
            .collect::<std::collections::BTreeMap<_, _>>()
    };
    let (a, b) = (values(&from_ckpt), values(&from_export));
    assert_eq!(a.len(), b.len());
    assert!(a.len() > 100);
    for (k, v) in &a {
        assert_eq!(Some(v), b.get(k), "{k} differs after the export round trip");
    }
}

#[test]
fn train_names_a_bad_config_key() {
    let dir = tempfile::tempdir().unwrap();
    let mut args = ["train", "--config", "configs/quickstart.toml"]
        .map(String::from)
        .to_vec();
    args.extend(tiny_run(dir.path(), 1));
    args.extend(["--set".to_string(), "optim.heads_lrr=1e-3".into()]);
    let refs: Vec<&str> = args.iter().map(String::as_str).collect();
    let out = opt(&refs);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("heads_lrr"), "{err}");
    let out = opt(&["train", "--config", "no/such.toml"]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("no/such.toml"));
}

#[cfg(not(feature = "mpi"))]
#[test]
fn an_mpi_launch_of_a_build_without_mpi_is_refused() {
    // What mpirun puts in each rank's environment: N copies of this binary would each train
    // alone into the same run folder.
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_opt"))
        .env("OMPI_COMM_WORLD_SIZE", "2")
        .env("OPT_DEVICE", "flex")
        .args(["train", "--config", "configs/quickstart.toml"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("without the `mpi` feature") && err.contains("--features mpi"),
        "{err}"
    );
}

#[test]
fn the_removed_devices_flag_points_to_mpirun() {
    let out = opt(&[
        "train",
        "--config",
        "configs/quickstart.toml",
        "--devices",
        "2",
    ]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("mpirun -np N") && !err.contains("panicked"),
        "{err}"
    );
}

#[test]
fn metrics_reads_nocs_result_pickles() {
    let dir = tempfile::tempdir().unwrap();
    let json = dir.path().join("map.json");
    let results = "crates/opt-eval/tests/data/nocs_results";
    let out = opt(&[
        "metrics",
        "--protocol",
        "nocs",
        "--results",
        results,
        "--json",
        json.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        stdout.contains("legacy IoU") && stdout.contains("corrected IoU"),
        "{stdout}"
    );
    assert!(
        stdout.contains("mug") && stdout.contains("5deg2cm"),
        "{stdout}"
    );
    let figures: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let expected: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string("crates/opt-eval/tests/data/nocs_results_expected.json").unwrap(),
    )
    .unwrap();
    for key in [
        "iou25", "iou50", "iou75", "5deg2cm", "5deg5cm", "10deg2cm", "10deg5cm",
    ] {
        let (got, want) = (
            figures["legacy"][key].as_f64(),
            expected["legacy"][key].as_f64(),
        );
        assert!((got.unwrap() - want.unwrap()).abs() < 1e-6, "{key}");
    }
    // The fixture pickle (class NaN → null), and clear errors.
    let fixture =
        opt_fixtures::folder("pickle").join("nocs_results_real_test_scene_1_0000_proto2.pkl");
    let out = opt(&[
        "metrics",
        "--protocol",
        "nocs",
        "--results",
        fixture.to_str().unwrap(),
        "--iou",
        "legacy",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let bad = dir.path().join("bad.pkl");
    std::fs::write(&bad, b"not a pickle").unwrap();
    let out = opt(&[
        "metrics",
        "--protocol",
        "nocs",
        "--results",
        bad.to_str().unwrap(),
    ]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("bad.pkl") && !err.contains("panicked"),
        "{err}"
    );
    let out = opt(&[
        "metrics",
        "--protocol",
        "real275-scale-agnostic",
        "--results",
        results,
    ]);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success() && stdout.contains("niou75") && stdout.contains("10deg0.5d"),
        "{stdout}"
    );
    let out = opt(&["metrics", "--protocol", "bop", "--results", results]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("nocs_results") && !err.contains("panicked"),
        "{err}"
    );
    let omni = "crates/opt-eval/tests/data/omni6dpose_results.json";
    let json = dir.path().join("omni.json");
    let out = opt(&[
        "metrics",
        "--protocol",
        "omni6dpose",
        "--results",
        omni,
        "--json",
        json.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let figures: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert!(
        figures["vus_10deg5cm"].as_f64().is_some() && figures["pairs"] == 60,
        "{figures}"
    );
}

/// `opt infer` with a sensor-depth checkpoint on a scene `opt synth` wrote: JSON and overlays.
/// `opt eval --relative`: drawn pairs, the oracle (every figure 100 when data, models and units
/// agree), pair lists written and read back, on the synthetic scenes and the BOP fixture.
fn relative_eval_on_synthetic_and_bop(ckpt: &std::path::Path, dir: &std::path::Path) {
    let relative = |config: &str, extra: &[String], sets: &[String]| {
        let json = dir.join("relative.json");
        let mut e = vec![
            "eval".to_string(),
            "--config".into(),
            config.to_string(),
            "--checkpoint".into(),
            ckpt.display().to_string(),
            "--relative".into(),
            "--json".into(),
            json.display().to_string(),
        ];
        e.extend(extra.iter().cloned());
        e.extend(sets.iter().cloned());
        let out = run_opt(&e);
        let stdout = String::from_utf8_lossy(&out.stdout).to_string();
        assert!(stdout.contains("mean (over pairs)"), "{stdout}");
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
        v
    };
    let sets = tiny_run(&dir.join("unused"), 1);
    let pairs = dir.join("pairs.txt");
    let oracle = relative(
        "configs/quickstart.toml",
        &[
            "--oracle".into(),
            "--write-pairs".into(),
            pairs.display().to_string(),
        ],
        &sets,
    );
    assert_eq!(oracle["protocol"], "relative");
    let n = oracle["pairs"].as_f64().unwrap();
    assert!(n >= 2.0, "{oracle}");
    for key in ["ar", "vsd", "mssd", "mspd", "add_s_0.1d", "recall_5deg10cm"] {
        assert_eq!(oracle[key].as_f64(), Some(100.0), "{key}: {oracle}");
    }
    let list = std::fs::read_to_string(&pairs).unwrap();
    assert_eq!(list.lines().count() as f64, n, "{list}");
    assert!(list.starts_with("val, "), "{list}");
    let model = relative(
        "configs/quickstart.toml",
        &["--pairs".into(), pairs.display().to_string()],
        &sets,
    );
    assert_eq!(model["pairs"].as_f64(), Some(n));
    let ar = model["ar"].as_f64().unwrap();
    assert!((0.0..=100.0).contains(&ar), "{model}");

    // Scenes on disk in the NOCS layout: the models are the `obj_models/<split>/<name>.obj`
    // meshes (NOCS coordinates) times each object's NOCS scale.
    let nocs = dir.join("nocs_layout");
    run_opt(
        &[
            "synth",
            "--out",
            nocs.to_str().unwrap(),
            "--scenes",
            "1",
            "--views",
            "2",
            "--width",
            "320",
            "--height",
            "240",
        ]
        .map(String::from),
    );
    assert!(
        std::fs::read_dir(nocs.join("obj_models/train"))
            .unwrap()
            .any(|e| e.unwrap().path().extension().is_some_and(|x| x == "obj"))
    );
    let quickstart = std::fs::read_to_string("configs/quickstart.toml").unwrap();
    let config = dir.join("nocs_layout.toml");
    std::fs::write(
        &config,
        format!(
            "{quickstart}\n[[data.sources]]\nformat = \"synthetic\"\nroot = {:?}\n\
             split = \"train\"\nval_split = \"train\"\nweight = 0.0\n",
            nocs.display().to_string()
        ),
    )
    .unwrap();
    let mut nocs_sets = sets.clone();
    nocs_sets.extend(["--set".into(), "data.synthetic.val_scenes=0".into()]);
    let oracle = relative(
        config.to_str().unwrap(),
        &[
            "--oracle".into(),
            "--pair-rule".into(),
            "same-scene".into(),
            "--min-gap".into(),
            "1".into(),
        ],
        &nocs_sets,
    );
    assert!(oracle["pairs"].as_f64().unwrap() >= 1.0, "{oracle}");
    for key in ["ar", "vsd", "mssd", "mspd", "add_s_0.1d"] {
        assert_eq!(oracle[key].as_f64(), Some(100.0), "{key}: {oracle}");
    }

    // The BOP fixture (Toyota-Light format): frames 0 and 10 of scene 1, two objects.
    let bop = opt_fixtures::folder("datasets").join("bop/tyol");
    let config = dir.join("bop.toml");
    let quickstart = std::fs::read_to_string("configs/quickstart.toml").unwrap();
    std::fs::write(
        &config,
        format!(
            "{quickstart}\n[[data.sources]]\nformat = \"bop\"\nroot = {:?}\nsplit = \"test\"\n\
             val_split = \"test\"\nweight = 0.0\n",
            bop.display().to_string()
        ),
    )
    .unwrap();
    let mut bop_sets = sets.clone();
    bop_sets.extend(["--set".into(), "data.synthetic.val_scenes=0".into()]);
    let config = config.display().to_string();
    let oracle = relative(
        &config,
        &[
            "--oracle".into(),
            "--write-pairs".into(),
            pairs.display().to_string(),
        ],
        &bop_sets,
    );
    assert_eq!(oracle["pairs"].as_f64(), Some(2.0), "{oracle}");
    assert_eq!(oracle["obj_000001/vsd"].as_f64(), Some(100.0), "{oracle}");
    assert_eq!(oracle["ar"].as_f64(), Some(100.0), "{oracle}");
    let mut list: Vec<String> = std::fs::read_to_string(&pairs)
        .unwrap()
        .lines()
        .map(String::from)
        .collect();
    list.sort();
    assert_eq!(list, ["test, 1 0, 1 10, 1", "test, 1 0, 1 10, 2"]);
    // Another method's predictions in Oryon's format, scored on the same pairs without a
    // checkpoint: the exact GT relative poses score 100, a missing pair is an error.
    let gt: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(bop.join("test/000001/scene_gt.json")).unwrap(),
    )
    .unwrap();
    let pose = |im: &str, k: usize| {
        let o = &gt[im][k];
        let r: Vec<f64> = serde_json::from_value(o["cam_R_m2c"].clone()).unwrap();
        let t: Vec<f64> = serde_json::from_value(o["cam_t_m2c"].clone()).unwrap();
        (
            nalgebra::Matrix3::from_row_slice(&r),
            nalgebra::Vector3::new(t[0], t[1], t[2]) / 1000.0,
        )
    };
    let mut lines = String::new();
    for k in 0..2 {
        let (ra, ta) = pose("0", k);
        let (rq, tq) = pose("10", k);
        let r = rq * ra.transpose();
        let t = tq - r * ta;
        let obj = gt["0"][k]["obj_id"].as_u64().unwrap();
        let m: Vec<String> = (0..3)
            .flat_map(|i| [r[(i, 0)], r[(i, 1)], r[(i, 2)], t[i]])
            .map(|v| format!("{v}"))
            .collect();
        lines += &format!("1 0 {obj}, 1 10 {obj}, {}\n", m.join(" "));
    }
    let preds = dir.join("oryon_preds.txt");
    std::fs::write(&preds, &lines).unwrap();
    let predicted = relative(
        &config,
        &["--predictions".into(), preds.display().to_string()],
        &bop_sets,
    );
    assert_eq!(predicted["pairs"].as_f64(), Some(2.0), "{predicted}");
    assert_eq!(predicted["ar"].as_f64(), Some(100.0), "{predicted}");
    std::fs::write(&preds, lines.lines().next().unwrap()).unwrap();
    let mut e = vec![
        "eval".to_string(),
        "--config".into(),
        config.clone(),
        "--relative".into(),
        "--predictions".into(),
        preds.display().to_string(),
    ];
    e.extend(bop_sets.iter().cloned());
    let refs: Vec<&str> = e.iter().map(String::as_str).collect();
    let out = opt(&refs);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(stderr.contains("no prediction for the pair"), "{stderr}");

    // Oryon's admission test: 10 000 GT correspondences are more than the objects show.
    let mut e = vec![
        "eval".to_string(),
        "--config".into(),
        config.clone(),
        "--checkpoint".into(),
        ckpt.display().to_string(),
        "--relative".into(),
        "--min-correspondences".into(),
        "10000".into(),
    ];
    e.extend(bop_sets.iter().cloned());
    let refs: Vec<&str> = e.iter().map(String::as_str).collect();
    let out = opt(&refs);
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("no anchor/query pair"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // A pair list naming a frame the dataset does not have.
    std::fs::write(&pairs, "test, 1 0, 1 20, 1\n").unwrap();
    let mut e = e[..6].to_vec();
    e.extend(["--pairs".into(), pairs.display().to_string()]);
    e.extend(bop_sets.iter().cloned());
    let refs: Vec<&str> = e.iter().map(String::as_str).collect();
    let out = opt(&refs);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        stderr.contains("pairs.txt") && stderr.contains("test, 1 0, 1 20, 1"),
        "{stderr}"
    );
    assert!(!stderr.contains("panicked"), "{stderr}");
    // With two held-out sources (BOP test, synthetic val) a list's split picks the source; a
    // split neither has is an error, not silently no pairs.
    std::fs::write(&pairs, "train, 1 0, 1 10, 1\n").unwrap();
    let mut e = e[..6].to_vec();
    e.extend(["--pairs".into(), pairs.display().to_string()]);
    e.extend(sets.iter().cloned());
    let refs: Vec<&str> = e.iter().map(String::as_str).collect();
    let out = opt(&refs);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(stderr.contains("name a split none"), "{stderr}");
}

fn infer_on_a_synthetic_scene(ckpt: &std::path::Path, dir: &std::path::Path) {
    let (scene, intrinsics) = common::synthetic_scene(dir);
    let file = |f: usize, kind: &str| common::scene_file(&scene, f, kind);
    let out = dir.join("infer");
    let args = common::infer_args(ckpt, &scene, &out);
    let mut with_k = args.clone();
    with_k.extend(["--intrinsics".into(), intrinsics, "--ply".into()]);
    run_opt(&with_k);
    let result: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("result.json")).unwrap()).unwrap();
    let frames = result["frames"].as_array().unwrap();
    assert_eq!(frames.len(), 2);
    for (i, f) in frames.iter().enumerate() {
        let t: Vec<f64> = serde_json::from_value(f["pose"]["translation"].clone()).unwrap();
        let size: Vec<f64> = serde_json::from_value(f["pose"]["size"].clone()).unwrap();
        assert!(t.iter().chain(&size).all(|v| v.is_finite()), "{f}");
        assert_eq!(f["camera"]["intrinsics"]["source"], "given");
        let overlay = image::open(out.join(format!("overlay_{i}.png"))).unwrap();
        assert_eq!((overlay.width(), overlay.height()), (640, 480));
        let original = image::open(file(i, "color")).unwrap();
        assert_ne!(overlay.to_rgb8(), original.to_rgb8(), "the box is drawn");
        assert!(out.join(format!("points_{i}.ply")).is_file());
    }
    assert_eq!(result["relative_poses"].as_array().unwrap().len(), 1);
    // With depth, the paper's two-step relative pose: a rotation matrix, metres.
    let rel = &result["relative_poses"][0];
    assert!(
        rel["method"].as_str().unwrap().starts_with("two-step"),
        "{rel}"
    );
    let r: Vec<Vec<f64>> = serde_json::from_value(rel["rotation"].clone()).unwrap();
    let r = nalgebra::Matrix3::from_fn(|i, j| r[i][j]);
    assert!(
        (r * r.transpose() - nalgebra::Matrix3::identity()).norm() < 1e-6,
        "{r}"
    );
    assert_eq!(result["units"], "metres");
    // The same weights as a reference state dict (`opt export`), read with the run's
    // configuration: the same poses.
    let st = dir.join("infer-reference.safetensors");
    run_opt(&[
        "export".into(),
        "--checkpoint".into(),
        ckpt.display().to_string(),
        "--out".into(),
        st.display().to_string(),
    ]);
    let out_ref = dir.join("infer-reference");
    let mut from_file: Vec<String> = with_k
        .iter()
        .map(|a| {
            if a == &ckpt.display().to_string() {
                st.display().to_string()
            } else if a == &out.display().to_string() {
                out_ref.display().to_string()
            } else {
                a.clone()
            }
        })
        .collect();
    from_file.extend([
        "--config".into(),
        ckpt.join("config.toml").display().to_string(),
    ]);
    run_opt(&from_file);
    let again: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out_ref.join("result.json")).unwrap())
            .unwrap();
    for (a, b) in again["frames"]
        .as_array()
        .unwrap()
        .iter()
        .zip(result["frames"].as_array().unwrap())
    {
        for key in ["pose", "camera", "crop_window"] {
            assert_eq!(a[key], b[key], "the reference file gives the same {key}");
        }
    }
    // A reference file the configuration's model does not take is an error naming the keys.
    let other = dir.join("pointnet2.toml");
    std::fs::write(
        &other,
        std::fs::read_to_string("configs/quickstart.toml")
            .unwrap()
            .replace(
                "geometric_encoder = \"sonata\"",
                "geometric_encoder = \"pointnet2\"",
            ),
    )
    .unwrap();
    let err = opt(&[
        "infer",
        "--checkpoint",
        st.to_str().unwrap(),
        "--config",
        other.to_str().unwrap(),
        "--images",
        &file(0, "color"),
        "--out",
        out_ref.to_str().unwrap(),
    ]);
    let stderr = String::from_utf8_lossy(&err.stderr);
    assert!(
        !err.status.success()
            && stderr.contains("does not take it")
            && stderr.contains("infer-reference.safetensors")
            && !stderr.contains("panicked"),
        "{stderr}"
    );
    // A sensor-depth checkpoint refuses, with the reason, to run without intrinsics or depth.
    let refs: Vec<&str> = args.iter().map(String::as_str).collect();
    let err = opt(&refs);
    let stderr = String::from_utf8_lossy(&err.stderr);
    assert!(
        !err.status.success() && stderr.contains("--intrinsics"),
        "{stderr}"
    );
    assert!(!stderr.contains("panicked"), "{stderr}");
    let (c0, c1) = (file(0, "color"), file(1, "color"));
    let no_depth = [
        "infer",
        "--checkpoint",
        ckpt.to_str().unwrap(),
        "--images",
        c0.as_str(),
        c1.as_str(),
        "--out",
        out.to_str().unwrap(),
    ];
    let err = opt(&no_depth);
    let stderr = String::from_utf8_lossy(&err.stderr);
    assert!(
        !err.status.success() && stderr.contains("--depth"),
        "{stderr}"
    );
}

#[test]
fn infer_with_a_point_map_checkpoint_uses_the_predicted_camera() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("synth");
    run_opt(
        &[
            "synth",
            "--out",
            data.to_str().unwrap(),
            "--scenes",
            "1",
            "--views",
            "2",
        ]
        .map(String::from),
    );
    let scene = data.join("train/scene_0");
    let file = |f: usize| {
        scene
            .join(format!("{f:04}_color.png"))
            .display()
            .to_string()
    };
    let mask = |f: usize| scene.join(format!("{f:04}_mask.png")).display().to_string();
    // One training step from a seeded initialisation: seed 4's camera head predicts a usable
    // field of view, seed 0's a zero one (its ReLU), which must be a clear error naming the
    // image and the way out, not a panic or an infinite camera. (Checked with PointNet++ as the
    // geometric encoder: the seeds' behaviour depends on the whole first step.)
    for (seed, usable) in [(4, true), (0, false)] {
        let run = dir.path().join(format!("run{seed}"));
        let mut args = ["train", "--config", "configs/quickstart.toml"]
            .map(String::from)
            .to_vec();
        args.extend(tiny_run(&run, 1));
        args.extend([
            "--set".to_string(),
            "model.point_source=\"point_map\"".into(),
            "--set".into(),
            "model.geometric_encoder=\"pointnet2\"".into(),
            "--set".into(),
            format!("run.seed={seed}"),
        ]);
        run_opt(&args);
        let out = dir.path().join(format!("infer{seed}"));
        let args = [
            "infer".to_string(),
            "--checkpoint".into(),
            run.display().to_string(),
            "--images".into(),
            file(0),
            file(1),
            "--mask".into(),
            mask(0),
            mask(1),
            "--out".into(),
            out.display().to_string(),
        ];
        let refs: Vec<&str> = args.iter().map(String::as_str).collect();
        let run = opt(&refs);
        let stderr = String::from_utf8_lossy(&run.stderr);
        assert!(!stderr.contains("panicked"), "{stderr}");
        if !usable {
            assert!(!run.status.success());
            assert!(
                stderr.contains("--intrinsics") && stderr.contains("0000_color.png"),
                "{stderr}"
            );
            continue;
        }
        assert!(run.status.success(), "{stderr}");
        let result: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out.join("result.json")).unwrap())
                .unwrap();
        let k = &result["frames"][0]["camera"]["intrinsics"];
        assert_eq!(k["source"], "predicted");
        let fx = k["fx"].as_f64().unwrap();
        assert!(fx.is_finite() && fx > 0.0, "{k}");
        assert_eq!(
            result["frames"][0]["camera"]["predicted_intrinsics"]["fx"].as_f64(),
            Some(fx)
        );
        assert!(out.join("overlay_0.png").is_file() && out.join("overlay_1.png").is_file());
        let t: Vec<f64> =
            serde_json::from_value(result["frames"][1]["pose"]["translation"].clone()).unwrap();
        assert!(t.iter().all(|v| v.is_finite()));
    }
}

#[test]
fn metrics_scores_relative_pose_pairs_with_bop_metrics() {
    use nalgebra::{Matrix3, Vector3};
    let dir = tempfile::tempdir().unwrap();
    let models = dir.path().join("models");
    std::fs::create_dir_all(&models).unwrap();
    // A 100 mm cube, continuous symmetry about z.
    std::fs::write(
        models.join("models_info.json"),
        r#"{"1": {"diameter": 173.2, "min_x": -50, "min_y": -50, "min_z": -50, "size_x": 100, "size_y": 100, "size_z": 100,
              "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}}"#,
    )
    .unwrap();
    let cube = opt_data::synth::Mesh::cuboid(Vector3::repeat(100.0));
    let mut ply = format!(
        "ply\nformat ascii 1.0\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\nelement face {}\nproperty list uchar int vertex_indices\nend_header\n",
        cube.positions.len(),
        cube.triangles.len()
    );
    for v in &cube.positions {
        ply += &format!("{} {} {}\n", v.x, v.y, v.z);
    }
    for t in &cube.triangles {
        ply += &format!("3 {} {} {}\n", t[0], t[1], t[2]);
    }
    std::fs::write(models.join("obj_000001.ply"), ply).unwrap();
    // The query depth: the cube rendered at its GT pose.
    let k = opt_geometry::Intrinsics::new(600.0, 600.0, 80.0, 60.0).unwrap();
    let gt = (Matrix3::identity(), Vector3::new(0.0, 0.0, 800.0));
    let mesh = opt_data::formats::read_ply(&models.join("obj_000001.ply")).unwrap();
    let depth = opt_eval::bop::render_depth(&mesh.vertices, &mesh.faces, &gt, &k, 160, 120);
    let png = image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_raw(
        160,
        120,
        depth.iter().map(|d| d.round() as u16).collect(),
    )
    .unwrap();
    png.save(dir.path().join("depth.png")).unwrap();
    let pose =
        |t: [f64; 3]| serde_json::json!({"rotation": [[1,0,0],[0,1,0],[0,0,1]], "translation": t});
    let pairs = serde_json::json!({"models": "models", "pairs": [
        {"obj_id": 1, "est": pose([0.0, 0.0, 800.0]), "gt": pose([0.0, 0.0, 800.0]),
         "intrinsics": [600, 600, 80, 60], "image_size": [160, 120], "depth": "depth.png"},
        {"obj_id": 1, "est": pose([300.0, 0.0, 800.0]), "gt": pose([0.0, 0.0, 800.0]),
         "intrinsics": [600, 600, 80, 60], "image_size": [160, 120], "depth": "depth.png"}
    ]});
    let file = dir.path().join("pairs.json");
    std::fs::write(&file, pairs.to_string()).unwrap();
    let metrics = |out: &std::path::Path| -> serde_json::Value {
        run_opt(
            &[
                "metrics",
                "--protocol",
                "bop",
                "--results",
                file.to_str().unwrap(),
                "--json",
                out.to_str().unwrap(),
            ]
            .map(String::from),
        );
        serde_json::from_str(&std::fs::read_to_string(out).unwrap()).unwrap()
    };
    let figures = metrics(&dir.path().join("bop.json"));
    // One exact pair (all recalls 1) and one 30 cm off (all 0).
    for key in ["ar", "vsd", "mssd", "mspd", "add_s_0.1d"] {
        assert!(
            (figures[key].as_f64().unwrap() - 50.0).abs() < 1e-9,
            "{key}: {figures}"
        );
    }
    // The same model as OBJ (NOCS ships OBJ models): the same figures.
    let mut obj = String::new();
    for v in &mesh.vertices {
        obj += &format!("v {} {} {}\n", v.x, v.y, v.z);
    }
    for f in &mesh.faces {
        obj += &format!("f {} {} {}\n", f[0] + 1, f[1] + 1, f[2] + 1);
    }
    std::fs::remove_file(models.join("obj_000001.ply")).unwrap();
    std::fs::write(models.join("obj_000001.obj"), obj).unwrap();
    let from_obj = metrics(&dir.path().join("bop_obj.json"));
    assert_eq!(from_obj, figures);
}

#[test]
fn two_stages_run_in_one_command_the_second_from_the_first() {
    let dir = tempfile::tempdir().unwrap();
    let (geo, obj) = (dir.path().join("geo"), dir.path().join("obj"));
    // The shipped stage configurations, each into its own run folder.
    let stage = |shipped: &str, run: &std::path::Path| -> String {
        let text = std::fs::read_to_string(shipped).unwrap();
        let line = text
            .lines()
            .find(|l| l.starts_with("output_dir"))
            .expect("an output_dir line");
        let path = dir
            .path()
            .join(std::path::Path::new(shipped).file_name().unwrap());
        let moved = text.replace(
            line,
            &format!("output_dir = {:?}", run.display().to_string()),
        );
        std::fs::write(&path, moved).unwrap();
        path.display().to_string()
    };
    let mut args: Vec<String> = vec![
        "train".into(),
        "--config".into(),
        stage("configs/pretrain-geometry.toml", &geo),
        "--config".into(),
        stage("configs/quickstart-object.toml", &obj),
    ];
    // The tiny sizes for both stages (not the output folder).
    args.extend(tiny_run(&geo, 2).into_iter().skip(2));
    let out = run_opt(&args);
    let stderr = String::from_utf8_lossy(&out.stderr);
    let first = geo.join("checkpoints").join("step_00000002");
    assert!(
        stderr.contains("stage 2 of 2") && stderr.contains(&format!("from {}", first.display())),
        "{stderr}"
    );
    let evals = |run: &std::path::Path| -> Vec<serde_json::Value> {
        std::fs::read_to_string(run.join("metrics.jsonl"))
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
            .filter_map(|v| v.get("eval").cloned())
            .collect()
    };
    // The geometry stage validates the geometry alone; the object stage the poses as well.
    let g = evals(&geo);
    assert!(!g.is_empty());
    for e in &g {
        assert!(e.get("point_error_aligned").is_some() && e.get("depth_abs_rel").is_some());
        assert!(e.get("rot_deg").is_none(), "{e}");
    }
    assert!(evals(&obj).iter().all(|e| e.get("rot_deg").is_some()));
    let config = std::fs::read_to_string(obj.join("config.toml")).unwrap();
    assert!(config.contains("step_00000002"), "{config}");
    // The same command again continues both run folders instead of refusing them.
    let out = run_opt(&args);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("continuing its run folder"), "{stderr}");
}
