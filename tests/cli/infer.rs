//! `opt infer`: poses from a checkpoint on a synthetic scene, with and without depth.

use crate::common::{self, opt, run_opt, tiny_run};

/// `opt infer` with a sensor-depth checkpoint on a scene `opt synth` wrote: JSON and overlays.
pub(crate) fn infer_on_a_synthetic_scene(ckpt: &std::path::Path, dir: &std::path::Path) {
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
    // With depth every route; `auto` first: a rotation matrix, metres.
    let rel = &result["relative_poses"][0];
    assert_eq!(rel["route"], "auto", "{rel}");
    for route in [
        "point_map",
        "canonical",
        "canonical_composed",
        "pose_head",
        "auto",
    ] {
        assert!(rel["routes"].get(route).is_some(), "{route}: {rel}");
    }
    assert_eq!(rel["rotation"], rel["routes"]["auto"]["rotation"]);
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
