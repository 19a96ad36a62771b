//! End-to-end checks of the `opt` binary.

use std::process::Command;

fn opt(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_opt"))
        .args(args)
        .env_remove("OPT_DEVICE")
        .env_remove("RUST_BACKTRACE")
        .output()
        .expect("run opt")
}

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
