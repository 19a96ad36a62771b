//! `opt metrics`: evaluate result files of any method with a standard protocol.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::{Args, ValueEnum};
use opt_eval::nocs::{IouVariant, MapReport, Protocol, evaluate};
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
    print_omni(&report, args.json.as_deref())
}

/// Prints the Omni6DPose table (and writes its JSON).
pub fn print_omni(
    report: &opt_eval::omni6dpose::OmniReport,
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
    if let Some(path) = json_path {
        let mut json = serde_json::Map::new();
        json.insert("protocol".into(), "omni6dpose".into());
        json.insert("pairs".into(), report.pairs.into());
        for (k, v) in figures {
            json.insert(k, serde_json::json!(v.is_finite().then_some(v)));
        }
        std::fs::write(path, serde_json::to_string_pretty(&json)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

fn run_bop(args: &MetricsArgs) -> Result<()> {
    let (pairs, models) = opt_eval::results::read_bop_pairs(&args.results)
        .with_context(|| format!("reading pairs from {}", args.results.display()))?;
    let scores: Vec<(u32, opt_eval::bop::PairRecalls)> = pairs
        .iter()
        .map(|p| {
            (
                p.obj_id,
                opt_eval::bop::score_pair(p, &models[&p.obj_id], opt_eval::bop::ORYON_SYM_STEP),
            )
        })
        .collect();
    let summary = |sel: &[&opt_eval::bop::PairRecalls]| -> Vec<(String, Option<f64>)> {
        let mean = |f: &dyn Fn(&opt_eval::bop::PairRecalls) -> Option<f64>| {
            let v: Option<Vec<f64>> = sel.iter().map(|r| f(r)).collect();
            v.filter(|v| !v.is_empty())
                .map(|v| 100.0 * v.iter().sum::<f64>() / v.len() as f64)
        };
        vec![
            ("ar".into(), mean(&|r| r.ar())),
            ("vsd".into(), mean(&|r| r.vsd)),
            ("mssd".into(), mean(&|r| Some(r.mssd))),
            ("mspd".into(), mean(&|r| Some(r.mspd))),
            (
                "add_s_0.1d".into(),
                mean(&|r| Some(f64::from(u8::from(r.add_s)))),
            ),
        ]
    };
    let show = |v: Option<f64>| v.map_or("-".to_string(), |x| format!("{x:.1}"));
    println!("relative pose (BOP metrics, %), {} pairs", pairs.len());
    println!(
        "{:<8}{:>8}{:>8}{:>8}{:>8}{:>12}",
        "object", "AR", "VSD", "MSSD", "MSPD", "ADD(S)-0.1d"
    );
    let mut json = serde_json::Map::new();
    json.insert("protocol".into(), "bop".into());
    json.insert("pairs".into(), pairs.len().into());
    for obj in models.keys() {
        let sel: Vec<&opt_eval::bop::PairRecalls> = scores
            .iter()
            .filter(|(o, _)| o == obj)
            .map(|(_, r)| r)
            .collect();
        let s = summary(&sel);
        println!(
            "{:<8}{:>8}{:>8}{:>8}{:>8}{:>12}",
            obj,
            show(s[0].1),
            show(s[1].1),
            show(s[2].1),
            show(s[3].1),
            show(s[4].1)
        );
        for (k, v) in s {
            json.insert(format!("obj_{obj}/{k}"), serde_json::json!(v));
        }
    }
    let all: Vec<&opt_eval::bop::PairRecalls> = scores.iter().map(|(_, r)| r).collect();
    let s = summary(&all);
    println!(
        "{:<8}{:>8}{:>8}{:>8}{:>8}{:>12}",
        "mean",
        show(s[0].1),
        show(s[1].1),
        show(s[2].1),
        show(s[3].1),
        show(s[4].1)
    );
    for (k, v) in s {
        json.insert(k, serde_json::json!(v));
    }
    if let Some(path) = &args.json {
        std::fs::write(path, serde_json::to_string_pretty(&json)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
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
    let variants = match args.iou {
        IouChoice::Legacy => vec![IouVariant::Legacy],
        IouChoice::Corrected => vec![IouVariant::Corrected],
        IouChoice::Both => vec![IouVariant::Legacy, IouVariant::Corrected],
    };
    let mut json = serde_json::Map::new();
    json.insert("protocol".into(), protocol.name.into());
    json.insert("images".into(), results.len().into());
    for (i, variant) in variants.iter().enumerate() {
        let report = evaluate(&results, &protocol, *variant);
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
    if let Some(path) = &args.json {
        std::fs::write(path, serde_json::to_string_pretty(&json)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}
