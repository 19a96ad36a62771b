//! `opt eval` and `opt metrics`: the dataset protocols from result files and the relative-pose
//! evaluation of a checkpoint.

use crate::common::{assert_succeeded, opt, run_opt, tiny_run};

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
    assert_succeeded(&out);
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
    assert_succeeded(&out);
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
    assert_succeeded(&out);
    let figures: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert!(
        figures["vus_10deg5cm"].as_f64().is_some() && figures["pairs"] == 60,
        "{figures}"
    );
}

/// `opt eval --relative`: drawn pairs, the oracle (every figure 100 when data, models and units
/// agree), pair lists written and read back, on the synthetic scenes and the BOP fixture.
pub(crate) fn relative_eval_on_synthetic_and_bop(ckpt: &std::path::Path, dir: &std::path::Path) {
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
    // Every route of the model is scored; the headline is `auto` unless `--route` says.
    assert_eq!(model["route"], "auto");
    for route in [
        "point_map",
        "canonical",
        "canonical_composed",
        "pose_head",
        "auto",
    ] {
        let pairs = model[format!("routes/{route}/pairs")].as_f64();
        assert_eq!(pairs, Some(n), "{route}: {model}");
        let add = model[format!("routes/{route}/add_s_0.1d")]
            .as_f64()
            .unwrap();
        assert!((0.0..=100.0).contains(&add), "{route}: {model}");
    }
    assert_eq!(model["ar"], model["routes/auto/ar"]);
    let canonical = relative(
        "configs/quickstart.toml",
        &[
            "--pairs".into(),
            pairs.display().to_string(),
            "--route".into(),
            "canonical".into(),
        ],
        &sets,
    );
    assert_eq!(canonical["route"], "canonical");
    for key in ["ar", "add_s_0.1d", "rotation_error_deg"] {
        assert_eq!(
            canonical[key],
            model[format!("routes/canonical/{key}")],
            "{key}"
        );
    }
    let bad = opt(&[
        "eval",
        "--config",
        "configs/quickstart.toml",
        "--relative",
        "--route",
        "best",
    ]);
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("one of: point_map"));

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
