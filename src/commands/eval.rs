//! `opt eval`: run a checkpoint on the held-out data of a configuration and report the standard
//! tables (NOCS or HouseCat6D mAP, legacy and corrected IoU; Omni6DPose; with `--relative` the
//! relative-pose protocol of `eval_relative`).

use std::collections::HashSet;
use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use burn::data::dataloader::batcher::Batcher;
use burn::tensor::Device;
use clap::Args;
use nalgebra::{Matrix3, Matrix4, Vector3};
use opt_data::pipeline::{MultiViewItem, OptPoseBatcher};
use opt_eval::nocs::{ImageResult, Protocol};
use opt_eval::{ClassPoseAccuracy, rotation_error_deg, translation_error_cm};
use opt_geometry::{Sa3, SymmetryCodes};
use opt_model::opt_pose::ForwardMode;
use opt_train::{TrainConfig, model_input, predicted_sa3};

use crate::commands::metrics::{IouChoice, print_omni, report_map};
use opt_train::load_model;
use opt_train::open_configured;

#[derive(Args, Debug)]
pub struct EvalArgs {
    /// Configuration whose validation data is evaluated (`val_split` of each source, synthetic
    /// validation scenes).
    #[arg(long)]
    config: PathBuf,
    /// Checkpoint folder or run folder (its last checkpoint); not needed with `--predictions`.
    #[arg(long, required_unless_present = "predictions")]
    checkpoint: Option<PathBuf>,
    /// Override a configuration key (`--set data.views=1` for single-view evaluation).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    overrides: Vec<String>,
    /// Evaluate at most this many samples (default: all).
    #[arg(long)]
    samples: Option<usize>,
    /// Protocol (default: from the category names).
    #[arg(long, value_enum)]
    protocol: Option<EvalProtocol>,
    /// Which 3-D IoU.
    #[arg(long, value_enum, default_value_t = IouChoice::Both)]
    iou: IouChoice,
    /// Write every figure as JSON.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Relative pose between an anchor and a query view of each object (Oryon's protocol: BOP
    /// AR/VSD/MSSD/MSPD, ADD(S)-0.1d, pose recalls) instead of the absolute-pose tables.
    #[arg(long)]
    relative: bool,
    /// Relative pose: an Oryon pair list (`split, scene image, scene image, object` per line)
    /// instead of drawing the pairs.
    #[arg(long, requires = "relative")]
    pairs: Option<PathBuf>,
    /// Relative pose: at most this many drawn pairs per held-out source.
    #[arg(long, default_value_t = 500, requires = "relative")]
    max_pairs: usize,
    /// Relative pose: `across-scenes` (NOCS default) or `same-scene` (BOP and others).
    #[arg(long, value_enum, requires = "relative")]
    pair_rule: Option<crate::commands::eval_relative::PairRuleChoice>,
    /// Relative pose: the route the headline table scores (every route is in the JSON).
    /// `point_map`, `canonical`, `canonical_composed`, `pose_head` or `auto`.
    #[arg(long, default_value = "auto")]
    route: opt_train::relative::RelativeRoute,
    /// Relative pose, same-scene rule: the query's image id is at least this much above the
    /// anchor's (BOP default 10, others 1).
    #[arg(long, requires = "relative")]
    min_gap: Option<u64>,
    /// Relative pose: drawn pairs need this many GT correspondences within 2 mm (Oryon: 100;
    /// default 0 for synthetic scenes, whose low resolution leaves few).
    #[arg(long, requires = "relative")]
    min_correspondences: Option<usize>,
    /// Relative pose: write the pairs used as an Oryon pair list.
    #[arg(long, requires = "relative")]
    write_pairs: Option<PathBuf>,
    /// Relative pose: score the ground-truth relative pose instead of the model's — a check of
    /// the data, the object models and their units (every figure should be close to 100).
    #[arg(long, requires = "relative")]
    oracle: bool,
    /// Relative pose: score another method's predictions instead of a checkpoint — an Oryon
    /// prediction file (`scene_a image_a object, scene_q image_q object, 3×4 pose` per line,
    /// metres), on the same pairs and data.
    #[arg(long, requires = "relative")]
    predictions: Option<PathBuf>,
}

/// NOCS-convention sRT (`[s·R | t]`, s = ‖size‖) and NOCS-unit box of a metric pose.
fn nocs_srt(
    rotation: &Matrix3<f64>,
    translation: &Vector3<f64>,
    size: &Vector3<f64>,
) -> (Matrix4<f64>, Vector3<f64>) {
    let s = size.norm().max(1e-12);
    let mut m = Matrix4::identity();
    m.fixed_view_mut::<3, 3>(0, 0).copy_from(&(rotation * s));
    m[(0, 3)] = translation.x;
    m[(1, 3)] = translation.y;
    m[(2, 3)] = translation.z;
    (m, size / s)
}

fn no_held_out_data(config: &std::path::Path) -> anyhow::Error {
    anyhow::anyhow!(
        "{}: no held-out data (give a source a val_split, or [data.synthetic] val_scenes)",
        config.display()
    )
}

/// The model as it was trained (its checkpoint's own configuration; a reference state dict
/// takes the evaluation configuration's `[model]`); the data follow the evaluation's
/// configuration (and `--set`).
fn trained_model(
    checkpoint: &std::path::Path,
    eval_config: &std::path::Path,
    device: &Device,
) -> Result<(
    opt_model::opt_pose::OptPoseConfig,
    opt_model::opt_pose::OptPose,
)> {
    let (_, mcfg, model) = load_model(checkpoint, Some(eval_config), device)?;
    Ok((mcfg, model))
}

pub fn run(args: EvalArgs, device: &Device) -> Result<()> {
    let mut overrides = args.overrides.clone();
    overrides.push(format!(
        "data.eval_samples={}",
        args.samples.unwrap_or(usize::MAX >> 1)
    ));
    let config = TrainConfig::from_file(&args.config, &overrides)?;
    let opener = open_configured;
    if args.relative {
        return run_relative(&args, &config, &opener, device);
    }
    let val = opt_train::validation_data(&config, &opener).context("cannot prepare the data")?;
    let Some(val) = val else {
        return Err(no_held_out_data(&args.config));
    };
    let Some(checkpoint) = &args.checkpoint else {
        bail!("give --checkpoint (--predictions is for --relative)");
    };
    let (mcfg, model) = trained_model(checkpoint, &args.config, device)?;
    let mut collected = Collected::new(args.protocol);
    let views = config.data.views;
    let score = |items: Vec<MultiViewItem>, collected: &mut Collected| {
        if items.is_empty() {
            return;
        }
        let batch = OptPoseBatcher.batch(items.clone(), device);
        let out = model.forward(model_input(&batch), ForwardMode::Eval { seed: 0 });
        collected.add(&items, &predicted_sa3(&out, mcfg.point_source), views);
    };
    let mut items = Vec::new();
    for i in 0..val.len() {
        items.push(
            val.get(i, 0)
                .with_context(|| format!("validation sample {i}"))?,
        );
        if items.len() == config.run.batch_size {
            score(std::mem::take(&mut items), &mut collected);
        }
    }
    score(items, &mut collected);
    collected.report(&args, &config, val.len())
}

/// `opt eval --relative`: the relative-pose protocol on the held-out data's anchor/query pairs.
fn run_relative(
    args: &EvalArgs,
    config: &TrainConfig,
    opener: &opt_train::data::SourceOpener,
    device: &Device,
) -> Result<()> {
    let sources =
        opt_train::validation_sources(config, opener).context("cannot open the held-out data")?;
    if sources.is_empty() {
        return Err(no_held_out_data(&args.config));
    }
    let model = match (&args.predictions, &args.checkpoint) {
        (Some(_), _) => None,
        (None, Some(ckpt)) => Some(trained_model(ckpt, &args.config, device)?.1),
        (None, None) => bail!("give --checkpoint (or --predictions with --relative)"),
    };
    let opts = crate::commands::eval_relative::RelativeOptions {
        pairs: args.pairs.clone(),
        max_pairs: args.max_pairs,
        pair_rule: args.pair_rule,
        min_gap: args.min_gap,
        min_correspondences: args.min_correspondences,
        write_pairs: args.write_pairs.clone(),
        json: args.json.clone(),
        oracle: args.oracle,
        predictions: args.predictions.clone(),
        route: args.route,
    };
    crate::commands::eval_relative::run(config, sources, model.as_ref(), &opts, device)
}

/// `--protocol`: the absolute-pose protocol an evaluation is scored with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum EvalProtocol {
    /// NOCS / REAL275 mAP (the NOCS categories).
    Nocs,
    /// HouseCat6D's variant of the NOCS mAP (its ten categories).
    Housecat6d,
    /// Omni6DPose's symmetry-calibrated metrics (any category).
    Omni6dpose,
}

impl EvalProtocol {
    /// The protocol of a category: NOCS's, HouseCat6D's, else Omni6DPose's.
    fn of_category(name: &str) -> Self {
        if opt_data::NOCS.by_name(name).is_some() {
            EvalProtocol::Nocs
        } else if opt_data::HOUSECAT6D.by_name(name).is_some() {
            EvalProtocol::Housecat6d
        } else {
            EvalProtocol::Omni6dpose
        }
    }
}

/// The predictions of an evaluation, gathered for the protocol: one result per source frame,
/// each (frame, instance) scored once.
struct Collected {
    /// The protocol (`--protocol`, else guessed from the first object's category).
    protocol: Option<EvalProtocol>,
    images: Vec<(PathBuf, ImageResult)>,
    seen: HashSet<(PathBuf, String)>,
    omni_pairs: Vec<opt_eval::omni6dpose::MatchedPair>,
    /// Every object's pose error, by class.
    accuracy: ClassPoseAccuracy,
    /// Objects of classes outside the protocol's table.
    skipped: usize,
}

impl Collected {
    fn new(protocol: Option<EvalProtocol>) -> Self {
        Self {
            protocol,
            images: Vec::new(),
            seen: HashSet::new(),
            omni_pairs: Vec::new(),
            accuracy: ClassPoseAccuracy::new(),
            skipped: 0,
        }
    }

    /// A batch's items and their predicted poses (`views` per item).
    fn add(&mut self, items: &[MultiViewItem], poses: &[Sa3], views: usize) {
        for (b, item) in items.iter().enumerate() {
            for (v, crop) in item.views.iter().enumerate() {
                let file = item.files[v].clone();
                if !self.seen.insert((file.clone(), item.instance_key.clone())) {
                    continue;
                }
                let protocol = *self
                    .protocol
                    .get_or_insert_with(|| EvalProtocol::of_category(&item.category));
                let (object, pose) = (&crop.object, &poses[b * views + v]);
                self.accuracy.add(
                    &item.category,
                    rotation_error_deg(
                        &pose.rotation,
                        &object.rotation,
                        object.symmetry == SymmetryCodes::CONTINUOUS_Y,
                    ),
                    translation_error_cm(&pose.translation, &object.translation),
                );
                if protocol == EvalProtocol::Omni6dpose {
                    self.omni_pairs.push(opt_eval::omni6dpose::MatchedPair {
                        class: item.category.clone(),
                        symmetry: object.symmetry,
                        gt: (object.rotation, object.translation, object.size),
                        pred: (pose.rotation, pose.translation, pose.size),
                        score: None,
                    });
                    continue;
                }
                let table = if protocol == EvalProtocol::Housecat6d {
                    opt_data::HOUSECAT6D
                } else {
                    opt_data::NOCS
                };
                let Some(category) = table.by_name(&item.category) else {
                    self.skipped += 1;
                    continue;
                };
                self.add_nocs_object(file, category, object, pose);
            }
        }
    }

    /// One object of frame `file` into its NOCS-style result: the ground truth with its handle
    /// visibility, and the prediction (ground-truth masks and classes: score 1).
    fn add_nocs_object(
        &mut self,
        file: PathBuf,
        category: &opt_data::categories::Category,
        object: &opt_data::record::ObjectRecord,
        pose: &Sa3,
    ) {
        let (gt_rt, gt_size) = nocs_srt(&object.rotation, &object.translation, &object.size);
        let (pred_rt, pred_size) = nocs_srt(&pose.rotation, &pose.translation, &pose.size);
        let index = match self.images.iter().position(|(f, _)| *f == file) {
            Some(i) => i,
            None => {
                self.images.push((
                    file.clone(),
                    ImageResult {
                        image_path: file.display().to_string(),
                        ..ImageResult::default()
                    },
                ));
                self.images.len() - 1
            }
        };
        let r = &mut self.images[index].1;
        // A mug is annotated symmetric exactly when its handle is hidden.
        let handle_visible = object.symmetry != SymmetryCodes::CONTINUOUS_Y
            || category.symmetry != opt_data::Symmetry::ContinuousYUnlessHandleVisible;
        r.gt_class_ids.push(category.id);
        r.gt_rts.push(gt_rt);
        r.gt_scales.push(gt_size);
        r.gt_handle_visibility.push(handle_visible);
        r.pred_class_ids.push(category.id);
        r.pred_scores.push(1.0);
        r.pred_rts.push(pred_rt);
        r.pred_scales.push(pred_size);
    }

    /// Scores what was collected with the protocol and prints (and writes) the tables.
    fn report(self, args: &EvalArgs, config: &TrainConfig, samples: usize) -> Result<()> {
        let mut json = serde_json::Map::new();
        json.insert("views".into(), config.data.views.into());
        if !self.accuracy.is_empty() {
            println!(
                "pose accuracy per class (ground-truth masks and classes; mean and median \
                 rotation in °, mean translation in cm, accuracies in %)\n{}\n",
                self.accuracy.table()
            );
            json.insert("pose_accuracy".into(), self.accuracy.summary_json());
            json.insert(
                "pose_accuracy_per_class".into(),
                self.accuracy.per_class_json(),
            );
        }
        if self.protocol == Some(EvalProtocol::Omni6dpose) {
            println!("{samples} samples of {} view(s)", config.data.views);
            let report = opt_eval::omni6dpose::evaluate(&self.omni_pairs)
                .context("the evaluation matched no object")?;
            return print_omni(&report, json, args.json.as_deref());
        }
        let protocol = match self.protocol {
            Some(EvalProtocol::Housecat6d) => Protocol::housecat6d(),
            _ => Protocol::nocs(),
        };
        let results: Vec<ImageResult> = self.images.into_iter().map(|(_, r)| r).collect();
        println!(
            "{samples} samples of {} view(s), {} frames, {} objects{}",
            config.data.views,
            results.len(),
            results.iter().map(|r| r.gt_class_ids.len()).sum::<usize>(),
            if self.skipped > 0 {
                format!(
                    " ({} of classes outside the protocol skipped)",
                    self.skipped
                )
            } else {
                String::new()
            }
        );
        json.insert("protocol".into(), protocol.name.into());
        println!();
        report_map(&results, &protocol, args.iou, json, args.json.as_deref())
    }
}
