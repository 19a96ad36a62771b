//! `opt metrics`: evaluate result files of any method with a standard protocol.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::{Args, ValueEnum};
use opt_eval::nocs::{IouVariant, MapReport, Protocol, evaluate};
use opt_eval::relative::{PairScore, rt_distances, summarise};
use opt_eval::results::read_nocs_results;

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ProtocolName {
    /// NOCS CAMERA25 / REAL275 mAP (NOCS result pickles).
    Nocs,
    /// HouseCat6D mAP (result pickles with HouseCat6D class ids).
    Housecat6d,
    /// REAL275 scale-agnostic metrics (LaPose).
    Real275ScaleAgnostic,
    /// Omni6DPose accuracies, AUC and VUS (cutoop; matched pairs as JSON).
    Omni6dpose,
    /// Relative pose (BOP VSD/MSSD/MSPD/AR, ADD(S)-0.1d; pairs as JSON).
    Bop,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum IouChoice {
    /// The published numbers (per-corner min/max, NOCS issue 47).
    Legacy,
    /// Per-axis min/max.
    Corrected,
    /// Both, legacy first.
    Both,
}

impl IouChoice {
    /// The variants to report, legacy first.
    pub fn variants(self) -> Vec<IouVariant> {
        match self {
            IouChoice::Legacy => vec![IouVariant::Legacy],
            IouChoice::Corrected => vec![IouVariant::Corrected],
            IouChoice::Both => vec![IouVariant::Legacy, IouVariant::Corrected],
        }
    }
}

/// Prints the mAP tables of `results` for each IoU variant and writes every figure (`null` for
/// NaN) under the variant's name into `json` — which already holds the caller's header keys —
/// and then to `json_path`.
pub fn report_map(
    results: &[opt_eval::nocs::ImageResult],
    protocol: &Protocol,
    iou: IouChoice,
    mut json: serde_json::Map<String, serde_json::Value>,
    json_path: Option<&std::path::Path>,
) -> Result<()> {
    for (i, variant) in iou.variants().into_iter().enumerate() {
        let report = evaluate(results, protocol, variant)?;
        if i > 0 {
            println!();
        }
        print_table(&report);
        let figures: serde_json::Map<String, serde_json::Value> = report
            .figures()
            .into_iter()
            .map(|(k, v)| (k, serde_json::json!(v.is_finite().then_some(v))))
            .collect();
        json.insert(variant.name().into(), figures.into());
    }
    write_json(&json, json_path)
}

fn write_json(
    json: &serde_json::Map<String, serde_json::Value>,
    path: Option<&std::path::Path>,
) -> Result<()> {
    if let Some(path) = path {
        std::fs::write(path, serde_json::to_string_pretty(json)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

/// Prints the relative-pose table (one row per object, then the mean over pairs) of `scores`
/// and writes every figure of [`summarise`] — per object as `<key>/<figure>` — into `json`,
/// which already holds the caller's header keys, and then to `json_path`.
pub fn print_relative(
    scores: &[PairScore],
    mut json: serde_json::Map<String, serde_json::Value>,
    json_path: Option<&std::path::Path>,
) -> Result<()> {
    let show = |v: Option<f64>| v.map_or("-".to_string(), |x| format!("{x:.1}"));
    let columns = [
        ("ar", "AR"),
        ("vsd", "VSD"),
        ("mssd", "MSSD"),
        ("mspd", "MSPD"),
        ("add_s_0.1d", "ADD(S)-0.1d"),
        ("recall_5deg10cm", "5°10cm"),
        ("rotation_error_deg", "rot °"),
        ("translation_error_cm", "trans cm"),
        ("pairs", "pairs"),
    ];
    println!("relative pose (Oryon protocol; recalls in %)");
    let mut header = format!("{:<28}", "object");
    for (_, title) in columns {
        header += &format!("{title:>12}");
    }
    println!("{header}");
    let keys: std::collections::BTreeSet<&str> = scores.iter().map(|s| s.key.as_str()).collect();
    let mut line = |name: &str, sel: Vec<&PairScore>, prefix: &str| {
        let figures = summarise(&sel);
        let mut row = format!("{name:<28}");
        for (k, _) in columns {
            let v = figures.iter().find(|(n, _)| n == k).and_then(|(_, v)| *v);
            row += &format!(
                "{:>12}",
                if k == "pairs" {
                    v.map_or("-".into(), |x| format!("{x:.0}"))
                } else {
                    show(v)
                }
            );
        }
        println!("{row}");
        for (k, v) in figures {
            json.insert(format!("{prefix}{k}"), serde_json::json!(v));
        }
    };
    for key in &keys {
        line(
            key,
            scores.iter().filter(|s| s.key == *key).collect(),
            &format!("{key}/"),
        );
    }
    line("mean (over pairs)", scores.iter().collect(), "");
    write_json(&json, json_path)
}

#[derive(Args, Debug)]
pub struct MetricsArgs {
    /// Evaluation protocol.
    #[arg(long, value_enum)]
    protocol: ProtocolName,
    /// Result files: a folder (searched recursively) or one file.
    #[arg(long)]
    results: PathBuf,
    /// Which 3-D IoU (NOCS-style protocols).
    #[arg(long, value_enum, default_value_t = IouChoice::Both)]
    iou: IouChoice,
    /// Write every figure (per class and mean, in %) as JSON.
    #[arg(long)]
    json: Option<PathBuf>,
}

pub fn print_table(report: &MapReport) {
    let figures = report.figures();
    let mean_keys: Vec<&String> = figures
        .iter()
        .map(|(k, _)| k)
        .filter(|k| !k.contains('/'))
        .collect();
    println!(
        "{} mAP (%), {} IoU, {} images",
        report.protocol,
        report.iou_variant.name(),
        report.images
    );
    print!("{:<10}", "class");
    for k in &mean_keys {
        print!("{k:>10}");
    }
    println!();
    let value = |key: &str| {
        figures
            .iter()
            .find(|(k, _)| k == key)
            .map_or(f64::NAN, |(_, v)| *v)
    };
    for class in &report.classes {
        print!("{class:<10}");
        for k in &mean_keys {
            print!("{:>10.1}", value(&format!("{class}/{k}")));
        }
        println!();
    }
    print!("{:<10}", "mean");
    for k in &mean_keys {
        print!("{:>10.1}", value(k));
    }
    println!();
}

fn run_omni6dpose(args: &MetricsArgs) -> Result<()> {
    let results = opt_eval::results::read_omni6dpose_results(&args.results)
        .with_context(|| format!("reading results from {}", args.results.display()))?;
    let report =
        opt_eval::omni6dpose::evaluate_detections(&results.pairs, results.gt_n_objects.as_ref())
            .with_context(|| format!("{}", args.results.display()))?;
    print_omni(&report, serde_json::Map::new(), args.json.as_deref())
}

/// Prints the Omni6DPose table (and writes its JSON).
pub fn print_omni(
    report: &opt_eval::omni6dpose::OmniReport,
    mut json: serde_json::Map<String, serde_json::Value>,
    json_path: Option<&std::path::Path>,
) -> Result<()> {
    let figures = report.figures();
    let keys: Vec<String> = figures
        .iter()
        .map(|(k, _)| k.clone())
        .filter(|k| !k.contains('/'))
        .collect();
    println!(
        "omni6dpose ({} matched pairs; %, means in ° and cm)",
        report.pairs
    );
    let value = |key: &str| {
        figures
            .iter()
            .find(|(k, _)| k == key)
            .map_or(f64::NAN, |(_, v)| *v)
    };
    for k in &keys {
        print!("{k:>13}");
    }
    println!("  class");
    for class in report.classes.keys() {
        for k in &keys {
            print!("{:>13.2}", value(&format!("{class}/{k}")));
        }
        println!("  {class}");
    }
    for k in &keys {
        print!("{:>13.2}", value(k));
    }
    println!("  mean");
    json.insert("protocol".into(), "omni6dpose".into());
    json.insert("pairs".into(), report.pairs.into());
    for (k, v) in figures {
        json.insert(k, serde_json::json!(v.is_finite().then_some(v)));
    }
    write_json(&json, json_path)
}

fn run_bop(args: &MetricsArgs) -> Result<()> {
    let (pairs, models) = opt_eval::results::read_bop_pairs(&args.results)
        .with_context(|| format!("reading pairs from {}", args.results.display()))?;
    // The poses of the file as given (mm): no float16 cast here, unlike `opt eval --relative`.
    let metres = |p: &opt_eval::bop::Pose| (p.0, p.1 / 1000.0);
    let scores: Vec<PairScore> = pairs
        .iter()
        .map(|p| {
            let (rotation_error_deg, translation_error_cm) =
                rt_distances(&metres(&p.est), &metres(&p.gt));
            PairScore {
                key: opt_eval::relative::ObjectRef::Id(p.obj_id).instance_key(),
                recalls: Some(opt_eval::bop::score_pair(
                    p,
                    &models[&p.obj_id],
                    opt_eval::bop::ORYON_SYM_STEP,
                )),
                rotation_error_deg,
                translation_error_cm,
            }
        })
        .collect();
    let mut json = serde_json::Map::new();
    json.insert("protocol".into(), "bop".into());
    print_relative(&scores, json, args.json.as_deref())
}

pub fn run(args: MetricsArgs) -> Result<()> {
    if args.protocol == ProtocolName::Omni6dpose {
        return run_omni6dpose(&args);
    }
    if args.protocol == ProtocolName::Bop {
        return run_bop(&args);
    }
    let protocol = match args.protocol {
        ProtocolName::Nocs => Protocol::nocs(),
        ProtocolName::Housecat6d => Protocol::housecat6d(),
        ProtocolName::Real275ScaleAgnostic => Protocol::real275_scale_agnostic(),
        other => bail!("protocol {other:?} is not available"),
    };
    let results = read_nocs_results(&args.results)
        .with_context(|| format!("reading results from {}", args.results.display()))?;
    let results = if args.protocol == ProtocolName::Real275ScaleAgnostic {
        opt_eval::nocs::normalise_scale(&results)
    } else {
        results
    };
    let mut json = serde_json::Map::new();
    json.insert("protocol".into(), protocol.name.into());
    json.insert("images".into(), results.len().into());
    report_map(&results, &protocol, args.iou, json, args.json.as_deref())
}
