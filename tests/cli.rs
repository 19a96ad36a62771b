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
