//! `opt train`, `opt finetune` and `opt export`: a run, its resume, fine-tuning, export, and
//! the multi-stage command.

use crate::common::{logged_objectives, opt, run_opt, tiny_run};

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
    // ... and the per-class pose accuracy, whose objects add up to the line's count.
    for e in &evals {
        let classes = e["per_class"].as_object().expect("per_class record");
        let counted: u64 = classes
            .values()
            .map(|c| c["objects"].as_u64().unwrap())
            .sum();
        assert_eq!(Some(counted), e["objects"].as_u64(), "{e}");
        assert!(e["eval"]["class_mean_10deg5cm"].as_f64().is_some(), "{e}");
    }
    // stderr is a pipe here, not a terminal: plain progress lines instead of the bar.
    let progress = String::from_utf8_lossy(&out.stderr);
    // The validation a person reads: the geometry's headline and the short per-class table.
    assert!(
        progress.contains("validation: camera rotation")
            && progress.contains("class        objects")
            && progress.contains("class mean"),
        "{progress}"
    );
    assert!(
        progress.contains("objects: an accuracy near 50 % is known to"),
        "a validation of few objects says so: {progress}"
    );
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
    let steps: Vec<u64> = logged_objectives(&run).iter().map(|s| s.0).collect();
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

    crate::infer::infer_on_a_synthetic_scene(&ckpt, dir.path());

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
    // Every protocol starts with the per-class pose accuracy (ground-truth masks and classes).
    assert!(
        stdout.contains("pose accuracy per class") && stdout.contains("class mean"),
        "{stdout}"
    );
    let scored = figures["pose_accuracy_per_class"]
        .as_object()
        .expect("per-class record")
        .values()
        .map(|c| c["objects"].as_u64().unwrap())
        .sum::<u64>();
    assert!(scored > 0, "{figures}");
    assert!(
        figures["pose_accuracy"]["rot_deg"].as_f64().is_some(),
        "{figures}"
    );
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
    crate::eval::relative_eval_on_synthetic_and_bop(&ckpt, dir.path());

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

#[test]
fn mixed_precision_on_the_cpu_backend_is_refused_with_the_reason() {
    let dir = tempfile::tempdir().unwrap();
    let mut args = [
        "train",
        "--device",
        "flex",
        "--config",
        "configs/quickstart.toml",
    ]
    .map(String::from)
    .to_vec();
    args.extend(tiny_run(dir.path(), 1));
    args.extend(["--set".to_string(), "run.precision=\"f16\"".into()]);
    let refs: Vec<&str> = args.iter().map(String::as_str).collect();
    let out = opt(&refs);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("run.precision = \"f16\"") && err.contains("float32 only"),
        "{err}"
    );
    assert!(!dir.path().join("checkpoints").exists(), "nothing trained");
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
