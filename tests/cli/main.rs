//! End-to-end checks of the `opt` binary: the tools (devices, benchmarks, synth, geometry, data
//! check) here; training, fine-tuning and export in `train.rs`; evaluation and metrics in
//! `eval.rs`; inference in `infer.rs`.

#[path = "../common/mod.rs"]
mod common;
mod eval;
mod infer;
mod train;

use common::{assert_succeeded, opt};

#[test]
fn devices_lists_the_compiled_backends() {
    let out = opt(&["devices"]);
    assert_succeeded(&out);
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
    assert_succeeded(&out);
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
    assert_succeeded(&out);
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
    assert_succeeded(&out);
    assert!(String::from_utf8_lossy(&out.stdout).contains("ms/step"));
    let bad = opt(&["bench", "block", "--dim", "30", "--heads", "4"]);
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("divisible"));
}

#[test]
fn object_heads_benchmark_times_the_branch_at_the_papers_widths() {
    let out = opt(&[
        "bench",
        "object-heads",
        "--batch",
        "1",
        "--points",
        "64",
        "--keypoints",
        "8",
        "--runs",
        "1",
    ]);
    assert_succeeded(&out);
    let stdout = String::from_utf8_lossy(&out.stdout);
    for line in ["s/forward", "forward+backward", "D 256"] {
        assert!(stdout.contains(line), "{line}: {stdout}");
    }
    let bad = opt(&["bench", "object-heads", "--points", "5000"]);
    assert!(!bad.status.success());
    let stderr = String::from_utf8_lossy(&bad.stderr);
    assert!(stderr.contains("--points must be between"), "{stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");
}

#[test]
fn train_step_benchmark_breaks_a_step_into_its_parts() {
    let dir = tempfile::tempdir().unwrap();
    let mut args = ["bench", "train-step", "--steps", "2", "--warmup", "1"]
        .map(String::from)
        .to_vec();
    // The tiny run's sizes; its output folder is replaced by the benchmark's own.
    args.extend(crate::common::tiny_run(&dir.path().join("unused"), 1));
    let refs: Vec<&str> = args.iter().map(String::as_str).collect();
    let out = opt(&refs);
    assert_succeeded(&out);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("s/step"), "{stdout}");
    let share = |part: &str| -> f64 {
        let line = stdout
            .lines()
            .find(|l| l.starts_with(part))
            .unwrap_or_else(|| panic!("no {part} row: {stdout}"));
        line.split_whitespace()
            .last()
            .unwrap()
            .trim_end_matches('%')
            .parse()
            .unwrap()
    };
    let parts = [
        "data loading",
        "forward: backbone (VGGT)",
        "forward: point encoder and fusion",
        "forward: object heads",
        "losses",
        "backward",
        "optimizer (AdamW)",
    ];
    for part in parts {
        assert!(share(part) >= 0.0, "{part}");
    }
    let rest = share("rest");
    assert!(
        (0.0..=20.0).contains(&rest),
        "the parts cover the step: {stdout}"
    );
    assert!(
        !dir.path().join("unused").exists(),
        "the benchmark's run folder is its own"
    );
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
    assert_succeeded(&run);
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
    assert_succeeded(&run);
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
    assert_succeeded(&run);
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
    assert_succeeded(&out);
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
