//! Multi-process data-parallel training under `mpirun` (cargo feature `mpi`; CI installs
//! OpenMPI): two ranks compute what one process computes with the same shards, a killed rank
//! stops the job instead of hanging it, and the run resumes on two ranks and on one.

#![cfg(feature = "mpi")]

use std::path::Path;
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

use burn::module::{ModuleVisitor, Param};
use burn::tensor::{Device, Tensor};

mod common;
use common::{copy_tree, exit_within, logged_objectives as objectives, send_signal, tiny_run};

/// `mpirun -np {np} opt {args}`, each rank on one core. Fails with a clear message where no
/// MPI is installed.
fn mpirun(np: usize, args: &[String]) -> Command {
    let found = Command::new("mpirun")
        .arg("--version")
        .output()
        .is_ok_and(|o| o.status.success());
    assert!(
        found,
        "mpirun is not installed: the `mpi` feature's tests need OpenMPI \
         (apt-get install openmpi-bin libopenmpi-dev)"
    );
    let mut c = Command::new("mpirun");
    c.args(["--allow-run-as-root", "--oversubscribe", "-np"])
        .arg(np.to_string())
        .args(["-x", "RAYON_NUM_THREADS=1", "-x", "OPT_DEVICE=flex"])
        .arg(env!("CARGO_BIN_EXE_opt"))
        .args(args)
        // Containers often forbid the cross-process memory attach of the shared-memory path.
        .env("OMPI_MCA_btl_vader_single_copy_mechanism", "none");
    c
}

fn succeeded(out: Output) -> String {
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(
        out.status.success(),
        "{}\n{stderr}",
        String::from_utf8_lossy(&out.stdout)
    );
    stderr
}

fn train_args(run: &Path, steps: usize, extra: &[&str]) -> Vec<String> {
    let mut args: Vec<String> = vec![
        "train".into(),
        "--config".into(),
        "configs/quickstart.toml".into(),
    ];
    args.extend(tiny_run(run, steps));
    for e in extra {
        args.extend(["--set".to_string(), e.to_string()]);
    }
    args
}

/// Every trainable parameter of a run's last checkpoint with its module path, flattened, in
/// the model's order (not the BatchNorm statistics: each rank's follow its own shards, as
/// under DDP).
fn parameters(run: &Path) -> Vec<(String, Vec<f32>)> {
    struct Collect(Vec<String>, Vec<(String, Vec<f32>)>);
    impl ModuleVisitor for Collect {
        fn enter_module(&mut self, name: &str, _: &str) {
            self.0.push(name.to_string());
        }
        fn exit_module(&mut self, _: &str, _: &str) {
            self.0.pop();
        }
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            if !param.is_require_grad() {
                return;
            }
            let values = param.val().into_data().convert::<f32>();
            self.1
                .push((self.0.join("."), values.try_into_vec::<f32>().unwrap()));
        }
    }
    let config = opt_train::TrainConfig::from_file(&run.join("config.toml"), &[]).unwrap();
    let device = Device::flex().autodiff();
    let mut model = opt_train::model_config(&config).unwrap().init(&device);
    let last = opt_train::list_checkpoints(run)
        .pop()
        .expect("a checkpoint");
    opt_train::load_weights(&mut model, &last).unwrap();
    let mut c = Collect(Vec::new(), Vec::new());
    burn::module::Module::visit(&model, &mut c);
    assert!(c.1.len() > 50, "{} parameters", c.1.len());
    c.1
}

/// The pid of rank `rank` among the processes `mpirun` (pid `launcher`) started: the child
/// whose environment names that rank.
fn rank_pid(launcher: u32, rank: usize) -> Option<u32> {
    let wanted = format!("OMPI_COMM_WORLD_RANK={rank}");
    std::fs::read_dir("/proc").ok()?.find_map(|e| {
        let pid: u32 = e.ok()?.file_name().to_str()?.parse().ok()?;
        let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
        // The parent pid is the 2nd field after the parenthesised command name.
        let parent: u32 = stat
            .rsplit(')')
            .next()?
            .split_whitespace()
            .nth(1)?
            .parse()
            .ok()?;
        let environ = std::fs::read(format!("/proc/{pid}/environ")).ok()?;
        (parent == launcher && environ.split(|&b| b == 0).any(|v| v == wanted.as_bytes()))
            .then_some(pid)
    })
}

/// The pid of rank 1 of the `mpirun` job once `run` holds the checkpoint of `step` (at most five
/// minutes; the job ending first fails the test with its log).
fn rank_1_after_checkpoint(
    job: &mut std::process::Child,
    run: &Path,
    step: usize,
    log: &Path,
) -> u32 {
    let started = Instant::now();
    let checkpoint = run.join(format!("checkpoints/step_{step:08}"));
    loop {
        assert!(
            started.elapsed() < Duration::from_secs(300),
            "no checkpoint of step {step} in 300 s: {}",
            std::fs::read_to_string(log).unwrap_or_default()
        );
        assert!(job.try_wait().unwrap().is_none(), "the job ended early");
        if let Some(pid) = rank_pid(job.id(), 1)
            && checkpoint.is_dir()
        {
            return pid;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
}

fn worst_relative(a: &[f64], b: &[f64]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs() / x.abs().max(y.abs()).max(1e-12))
        .fold(0.0, f64::max)
}

#[test]
fn two_ranks_compute_what_one_process_computes_with_two_shards() {
    let dir = tempfile::tempdir().unwrap();
    let (one, two) = (dir.path().join("one"), dir.path().join("two"));
    // 5 samples an epoch in batches of 2: batches straddle epochs and the step-3 checkpoint
    // sits at an odd position (epoch 1, position 1).
    let steps = 5;
    succeeded(
        mpirun(
            1,
            &train_args(
                &one,
                steps,
                &[
                    "run.shards=2",
                    "data.synthetic.train_scenes=5",
                    "run.keep_last=3",
                ],
            ),
        )
        .output()
        .unwrap(),
    );
    succeeded(
        mpirun(
            2,
            &train_args(
                &two,
                steps,
                &[
                    "run.check_replicas_every=1",
                    "data.synthetic.train_scenes=5",
                    "run.keep_last=3",
                ],
            ),
        )
        .output()
        .unwrap(),
    );
    // Rank 0 alone writes the run folder; InfoNCE is part of the objective (its negatives
    // come from both ranks).
    let lines = std::fs::read_to_string(two.join("metrics.jsonl")).unwrap();
    let step_lines: Vec<serde_json::Value> = lines
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|v| v.get("lr_heads").is_some())
        .collect();
    assert_eq!(step_lines.len(), steps);
    for line in &step_lines {
        let infonce = line["loss_infonce"].as_f64().expect("an InfoNCE term");
        assert!(infonce.is_finite(), "{line}");
        assert!(line["collective_fraction"].as_f64().is_some(), "{line}");
    }
    // A batch whose rows all show one instance has no negative (the term is 0), not all do.
    assert!(
        step_lines
            .iter()
            .any(|l| l["loss_infonce"].as_f64() > Some(0.0)),
        "InfoNCE never contributed"
    );
    let (a, b) = (objectives(&one), objectives(&two));
    assert_eq!(a.len(), steps);
    assert_eq!(
        a.iter().map(|x| x.0).collect::<Vec<_>>(),
        b.iter().map(|x| x.0).collect::<Vec<_>>()
    );
    let worst_loss = worst_relative(
        &a.iter().map(|x| x.1).collect::<Vec<_>>(),
        &b.iter().map(|x| x.1).collect::<Vec<_>>(),
    );
    let (pa, pb) = (parameters(&one), parameters(&two));
    assert_eq!(pa.len(), pb.len());
    let mut worst_weight = 0.0f64;
    for ((name, x), (_, y)) in pa.iter().zip(&pb) {
        let scale = x.iter().fold(0.0f32, |m, v| m.max(v.abs())).max(1e-6);
        for (u, v) in x.iter().zip(y) {
            let d = f64::from((u - v).abs() / scale);
            if d > 1e-5 {
                eprintln!("{name}: {d:.2e}");
            }
            worst_weight = worst_weight.max(d);
        }
    }
    eprintln!(
        "2 ranks vs 1 process with 2 shards over {steps} steps: worst relative difference \
         {worst_loss:.2e} in the objective, {worst_weight:.2e} in the weights"
    );
    assert!(worst_loss < 1e-5, "objective differs by {worst_loss:.2e}");
    assert!(worst_weight < 1e-5, "weights differ by {worst_weight:.2e}");

    // Two ranks resumed mid-run (from step 3: each rank restarts its own slice of the data
    // stream there) end where the uninterrupted run ended.
    let resumed = dir.path().join("resumed");
    copy_tree(&two, &resumed);
    let state = std::fs::read_to_string(resumed.join("checkpoints/step_00000003/state.json"));
    assert!(
        state.unwrap().contains("\"position\": 1"),
        "an odd resume position"
    );
    for late in ["step_00000004", "step_00000005"] {
        std::fs::remove_dir_all(resumed.join("checkpoints").join(late)).unwrap();
    }
    let args: Vec<String> = ["train", "--resume", resumed.to_str().unwrap()]
        .iter()
        .map(|s| s.to_string())
        .collect();
    succeeded(mpirun(2, &args).output().unwrap());
    let pr = parameters(&resumed);
    let same = pb.iter().zip(&pr).all(|((_, x), (_, y))| x == y);
    assert!(same, "the resumed two-rank run ends elsewhere");

    // One process with its default single shard computes the same global batch with the loss
    // over all of it (and InfoNCE's gradient through every row): close, not equal.
    let single = dir.path().join("single");
    succeeded(mpirun(1, &train_args(&single, 1, &[])).output().unwrap());
    let first = objectives(&single)[0].1;
    let gap = (first - a[0].1).abs() / first.abs();
    eprintln!(
        "step 1 objective, 1 shard vs 2 shards of the same batch: {first:.5} vs {:.5} ({gap:.2e})",
        a[0].1
    );
    assert!(gap < 0.1, "{first} vs {}", a[0].1);
}

#[test]
fn a_killed_rank_stops_the_job_and_the_run_resumes_on_two_ranks_and_on_one() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let log = dir.path().join("stderr.txt");
    let mut job = mpirun(2, &train_args(&run, 1000, &["run.collective_timeout_s=60"]))
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(&log).unwrap())
        .spawn()
        .unwrap();
    // Kill rank 1 once the run has a checkpoint of step 3.
    let pid = rank_1_after_checkpoint(&mut job, &run, 3, &log);
    let killed_at = Instant::now();
    send_signal(pid, "9");
    let status = exit_within(&mut job, Duration::from_secs(90))
        .expect("rank 0 still runs 90 s after rank 1 was killed");
    let stderr = std::fs::read_to_string(&log).unwrap();
    assert!(!status.success(), "{stderr}");
    assert!(
        stderr.contains("rank 1"),
        "the error names rank 1: {stderr}"
    );
    eprintln!(
        "the job stopped {:.1} s after rank 1 was killed",
        killed_at.elapsed().as_secs_f64()
    );

    let last = |run: &Path| -> usize {
        let ckpt = opt_train::list_checkpoints(run)
            .pop()
            .expect("a checkpoint");
        let name = ckpt.file_name().unwrap().to_str().unwrap().to_string();
        name.trim_start_matches("step_").parse().unwrap()
    };
    let resume = |np: usize, steps: usize| {
        let args: Vec<String> = [
            "train",
            "--resume",
            run.to_str().unwrap(),
            "--set",
            &format!("run.steps={steps}"),
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        succeeded(mpirun(np, &args).output().unwrap())
    };
    let from = last(&run);
    assert!(from >= 3);
    let stderr = resume(2, from + 2);
    assert!(stderr.contains("resuming from"), "{stderr}");
    assert_eq!(last(&run), from + 2);
    let stderr = resume(1, from + 4);
    assert!(
        stderr.contains("written by 2 ranks") && stderr.contains("stays 2 samples"),
        "{stderr}"
    );
    assert_eq!(last(&run), from + 4);
    let steps: Vec<u64> = objectives(&run).iter().map(|x| x.0).collect();
    assert_eq!(*steps.last().unwrap(), (from + 4) as u64);
    let state: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(
            opt_train::list_checkpoints(&run)
                .pop()
                .unwrap()
                .join("state.json"),
        )
        .unwrap(),
    )
    .unwrap();
    // The shards of the two-rank run stay: one process computes both.
    assert_eq!(
        (state["ranks"].as_u64(), state["shards"].as_u64()),
        (Some(1), Some(2))
    );
}

#[test]
fn a_signal_to_one_rank_stops_every_rank_at_one_step_with_a_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let log = dir.path().join("stderr.txt");
    let mut job = mpirun(2, &train_args(&run, 1000, &["run.collective_timeout_s=60"]))
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(&log).unwrap())
        .spawn()
        .unwrap();
    let pid = rank_1_after_checkpoint(&mut job, &run, 2, &log);
    // Rank 1 alone receives it (a node's share of a preempted job): rank 0 must stop with it
    // and write the checkpoint.
    send_signal(pid, "USR1");
    let status = exit_within(&mut job, Duration::from_secs(120))
        .expect("the job still runs 120 s after the signal");
    let stderr = std::fs::read_to_string(&log).unwrap();
    assert_eq!(status.code(), Some(75), "{stderr}");
    assert!(stderr.contains("stopped by SIGUSR1 at step"), "{stderr}");
    let record: serde_json::Value = std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .find(|v| v.get("stopped_by").is_some())
        .expect("a stopped_by record");
    let at = record["at_step"].as_u64().unwrap() as usize;
    assert!(
        run.join(format!("checkpoints/step_{at:08}/SHA256SUMS"))
            .is_file(),
        "{record}"
    );
    let resumed = [
        "train".to_string(),
        "--resume".into(),
        run.display().to_string(),
        "--set".into(),
        format!("run.steps={}", at + 2),
    ];
    succeeded(mpirun(2, &resumed).output().unwrap());
    let steps: Vec<u64> = objectives(&run).iter().map(|(s, _)| *s).collect();
    assert_eq!(steps.last().copied(), Some(at as u64 + 2), "{steps:?}");
}
