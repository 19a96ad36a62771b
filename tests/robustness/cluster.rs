//! A shared cluster: one process per run folder, stop signals, damaged checkpoints.

use super::*;
use crate::common::{exit_within, send_signal};
use crate::runs::train_tiny;

/// `opt train` on the quickstart shrunk to `steps` steps into `run`, started in the background
/// with its stderr in `run`'s sibling `<name>.log` (a pipe would fill and stall it).
pub(crate) fn spawn_train_tiny(
    run: &Path,
    steps: usize,
    extra: &[&str],
) -> (std::process::Child, PathBuf) {
    let log = run.with_extension("log");
    let mut args: Vec<String> = vec![
        "train".into(),
        "--config".into(),
        "configs/quickstart.toml".into(),
    ];
    args.extend(tiny_run(run, steps));
    args.extend(extra.iter().map(|s| s.to_string()));
    let child = std::process::Command::new(env!("CARGO_BIN_EXE_opt"))
        .args(&args)
        .env("OPT_DEVICE", "flex")
        .env_remove("RUST_BACKTRACE")
        .stdout(std::process::Stdio::null())
        .stderr(std::fs::File::create(&log).unwrap())
        .spawn()
        .expect("start opt train");
    (child, log)
}

/// Waits (at most two minutes) until `run` has logged its first step.
pub(crate) fn wait_for_first_step(run: &Path, child: &mut std::process::Child, log: &Path) {
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(120);
    loop {
        let logged = std::fs::read_to_string(run.join("metrics.jsonl"))
            .is_ok_and(|t| t.lines().any(|l| l.contains("\"objective\"")));
        if logged {
            return;
        }
        if let Some(status) = child.try_wait().unwrap() {
            panic!(
                "opt train ended ({status}) before its first step:\n{}",
                std::fs::read_to_string(log).unwrap_or_default()
            );
        }
        assert!(
            std::time::Instant::now() < deadline,
            "no step logged in two minutes"
        );
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
}

/// A run into `run` that would take hours, without periodic checkpoints, once it has logged its
/// first step.
fn spawn_a_long_run(run: &Path) -> (std::process::Child, PathBuf) {
    let (mut child, log) = spawn_train_tiny(run, 100_000, &["--set", "run.checkpoint_every=0"]);
    wait_for_first_step(run, &mut child, &log);
    (child, log)
}

#[test]
fn two_processes_never_share_a_run_folder() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let (mut child, _log) = spawn_a_long_run(&run);
    let holder = format!("in use by pid {}", child.id());
    let run_s = run.to_str().unwrap();
    // The same run started again, another seed into the same folder, a resume and an overwrite
    // while it trains: each is refused, naming the holder.
    let refused = [
        train_tiny(&run, 5, &[]),
        train_tiny(&run, 5, &["--set", "run.seed=1"]),
        opt(&["train", "--resume", run_s]),
        train_tiny(&run, 5, &["--overwrite"]),
    ];
    let alive = child.try_wait().unwrap().is_none();
    send_signal(child.id(), "KILL");
    child.wait().unwrap();
    assert!(alive, "the long run ended early");
    for out in &refused {
        assert_clear_failure(out, &[&holder, ".lock"]);
    }
    // kill -9 leaves no stale lock: the folder is resumable at once (its metrics show the
    // refused processes wrote nothing).
    let steps: Vec<u64> = logged_objectives(&run).iter().map(|(s, _)| *s).collect();
    let mut unique = steps.clone();
    unique.dedup();
    assert_eq!(steps, unique, "two runs logged into one metrics.jsonl");
    let out = train_tiny(&run, 5, &["--overwrite"]);
    assert_succeeded(&out);
}

#[test]
fn a_stop_signal_saves_a_checkpoint_and_the_resume_is_exact() {
    let dir = tempfile::tempdir().unwrap();
    let steps = 40;
    // Checkpoints only at the end: the stop writes its own.
    let sparse = [
        "--set",
        "run.checkpoint_every=0",
        "--set",
        "run.eval_every=10",
    ];
    let whole = dir.path().join("whole");
    let out = train_tiny(&whole, steps, &sparse);
    assert_succeeded(&out);
    for (signal, name) in [("USR1", "SIGUSR1"), ("TERM", "SIGTERM"), ("INT", "SIGINT")] {
        let run = dir.path().join(format!("stopped_{signal}"));
        let (mut child, log) = spawn_train_tiny(&run, steps, &sparse);
        wait_for_first_step(&run, &mut child, &log);
        send_signal(child.id(), signal);
        let status = child.wait().unwrap();
        let stderr = std::fs::read_to_string(&log).unwrap();
        assert_eq!(status.code(), Some(75), "{stderr}");
        assert!(
            stderr.contains(&format!("stopped by {name} at step"))
                && stderr.contains(&format!("opt train --resume {}", run.display()))
                && !stderr.contains("panicked"),
            "{stderr}"
        );
        let record: serde_json::Value = std::fs::read_to_string(run.join("metrics.jsonl"))
            .unwrap()
            .lines()
            .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
            .find(|v| v.get("stopped_by").is_some())
            .expect("a stopped_by record");
        let at = record["at_step"].as_u64().unwrap() as usize;
        assert!(at > 0 && at < steps, "stopped at step {at} of {steps}");
        let ckpt = run.join(format!("checkpoints/step_{at:08}"));
        assert!(ckpt.join("SHA256SUMS").is_file(), "{record}");
        let out = opt(&["train", "--resume", run.to_str().unwrap()]);
        assert_succeeded(&out);
        let stdout = String::from_utf8_lossy(&out.stdout);
        assert!(
            stdout.contains(&format!(
                "validation before: not repeated (resumed at step {at})"
            )),
            "{stdout}"
        );
        // The resumed run is the uninterrupted one: every logged loss, the same validations
        // (none repeated at the resumed step) and the final weights bit for bit.
        assert_eq!(logged_objectives(&run), logged_objectives(&whole));
        let evals = |r: &Path| -> Vec<String> {
            std::fs::read_to_string(r.join("metrics.jsonl"))
                .unwrap()
                .lines()
                .filter(|l| l.contains("\"eval\""))
                .map(str::to_string)
                .collect()
        };
        assert_eq!(evals(&run), evals(&whole));
        let last = format!("checkpoints/step_{steps:08}/model.bpk");
        assert!(
            model_tensors(&run.join(&last)) == model_tensors(&whole.join(&last)),
            "the final weights differ after a stop by {name}"
        );
    }
}

#[test]
fn a_second_stop_signal_exits_at_once_without_a_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let (mut child, log) = spawn_a_long_run(&run);
    // Both signals pending while the process is stopped: on SIGCONT the first is the stop
    // request and the second finds one already made, whatever the step is doing then.
    send_signal(child.id(), "STOP");
    send_signal(child.id(), "TERM");
    send_signal(child.id(), "INT");
    send_signal(child.id(), "CONT");
    let status = exit_within(&mut child, std::time::Duration::from_secs(20))
        .expect("the run still ran 20 s after a second signal");
    let stderr = std::fs::read_to_string(&log).unwrap();
    // An exit code at all says the handler ran (a process a signal kills has none); its notice
    // may be lost, the second signal interrupting the first's handler before it writes.
    assert!(
        [Some(128 + 2), Some(128 + 15)].contains(&status.code()),
        "{status}: {stderr}"
    );
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert!(
        opt_train::list_checkpoints(&run).is_empty(),
        "a checkpoint was written after the second signal"
    );
    let metrics = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    assert!(!metrics.contains("stopped_by"), "{metrics}");
}

/// Every tensor of a `model.bpk`, by name, as raw bytes (the file's parameter ids differ
/// between two runs).
pub(crate) fn model_tensors(file: &Path) -> std::collections::BTreeMap<String, Vec<u8>> {
    use burn::store::{BurnpackStore, ModuleStore};
    BurnpackStore::from_file(file)
        .get_all_tensors()
        .unwrap()
        .iter()
        .map(|(name, t)| (name.clone(), t.to_bytes().unwrap().to_vec()))
        .collect()
}

#[test]
fn a_damaged_checkpoint_is_refused_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let out = train_tiny(&run, 2, &["--set", "run.keep_last=3"]);
    assert_succeeded(&out);
    // 4,000 flipped bytes in the middle of the newest model.bpk: the file keeps its size and
    // still parses, only the checksum sees it.
    let newest = run.join("checkpoints/step_00000002");
    let weights = newest.join("model.bpk");
    let mut bytes = std::fs::read(&weights).unwrap();
    let middle = bytes.len() / 2;
    for b in &mut bytes[middle - 2000..middle + 2000] {
        *b = !*b;
    }
    std::fs::write(&weights, &bytes).unwrap();
    let weights_s = weights.display().to_string();
    let newest_s = newest.display().to_string();
    let exported = dir.path().join("x.safetensors");
    let out = opt(&[
        "export",
        "--checkpoint",
        &newest_s,
        "--out",
        exported.to_str().unwrap(),
    ]);
    assert_clear_failure(&out, &[&weights_s, "damaged", "SHA256SUMS"]);
    assert!(!exported.exists());
    let config = run.join("config.toml");
    let out = opt(&[
        "eval",
        "--config",
        config.to_str().unwrap(),
        "--checkpoint",
        &newest_s,
    ]);
    assert_clear_failure(&out, &[&weights_s, "damaged"]);
    // A resume falls back to the checkpoint before, saying why.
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
            && stderr.contains("damaged")
            && stderr.contains("resuming from")
            && stderr.contains("step_00000001"),
        "{stderr}"
    );
}

#[test]
fn a_run_whose_steps_are_all_skipped_stops_with_an_error() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    // The first update throws the weights to ~1e30: every later step is non-finite and skipped.
    let out = train_tiny(&run, 4, &["--set", "optim.heads_lr=1e30"]);
    assert_clear_failure(&out, &["diverged", "optim.heads_lr"]);
    let steps = opt_train::list_checkpoints(&run);
    assert!(
        steps.iter().all(|c| !c.ends_with("step_00000004")),
        "the diverged model was checkpointed: {steps:?}"
    );
}

/// The peak resident memory (KiB) of `opt train` on the shrunk quickstart for `steps` steps
/// whose every update after the first is skipped (the first throws the weights to ~1e30).
#[cfg(target_os = "linux")]
fn peak_kib_of_a_skipping_run(dir: &Path, steps: usize) -> i64 {
    let run = dir.join(format!("run{steps}"));
    let extra = [
        "--set",
        "optim.heads_lr=1e30",
        "--set",
        "run.max_bad_steps=1000",
        // No checkpoint before the end, where the run stops as diverged.
        "--set",
        "run.checkpoint_every=0",
    ];
    let (child, log) = spawn_train_tiny(&run, steps, &extra);
    let mut status = 0;
    // SAFETY: an all-zero rusage is a valid value for wait4 to overwrite.
    let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
    // SAFETY: the child is ours and not waited for elsewhere; both pointers are valid.
    let pid = unsafe { libc::wait4(child.id() as libc::pid_t, &mut status, 0, &mut usage) };
    assert_eq!(pid, child.id() as libc::pid_t, "wait4 failed");
    let stderr = std::fs::read_to_string(&log).unwrap_or_default();
    assert!(stderr.contains("diverged"), "{stderr}");
    usage.ru_maxrss
}

#[test]
#[cfg(target_os = "linux")]
fn skipped_steps_do_not_keep_their_activations() {
    // A skipped step's objective is dropped without a backward; Burn's autodiff would keep its
    // graph, so every consecutive skip held one more step's activations (~14 MiB a step here,
    // +280 MiB over 20 skips before the fix).
    let dir = tempfile::tempdir().unwrap();
    let short = peak_kib_of_a_skipping_run(dir.path(), 4);
    let long = peak_kib_of_a_skipping_run(dir.path(), 24);
    assert!(
        long - short < 60 * 1024,
        "20 more skipped steps raised the peak from {short} to {long} KiB"
    );
}

#[test]
fn an_empty_output_dir_and_a_state_past_the_run_are_refused() {
    let out = opt(&[
        "train",
        "--config",
        "configs/quickstart.toml",
        "--set",
        "run.output_dir=\"\"",
    ]);
    assert_clear_failure(&out, &["run.output_dir", "empty"]);
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let out = train_tiny(&run, 1, &[]);
    assert_succeeded(&out);
    let state_path = run.join("checkpoints/step_00000001/state.json");
    let mut state: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&state_path).unwrap()).unwrap();
    state["step"] = serde_json::json!(1_000_000_000_000_000u64);
    std::fs::write(&state_path, state.to_string()).unwrap();
    // The edit breaks the checksum: refused as damaged, naming the file.
    let out = opt(&["train", "--resume", run.to_str().unwrap()]);
    assert_clear_failure(&out, &["state.json", "damaged"]);
    // Without a manifest (a checkpoint of an earlier version) the step itself is checked.
    std::fs::remove_file(run.join("checkpoints/step_00000001/SHA256SUMS")).unwrap();
    let out = opt(&["train", "--resume", run.to_str().unwrap()]);
    assert_clear_failure(
        &out,
        &[
            "state.json",
            "step 1000000000000000 is past this run's last step 1",
        ],
    );
}
