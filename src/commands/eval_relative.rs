//! `opt eval --relative`: the relative pose of an object between an anchor and a query view,
//! with Oryon's pair protocol (docs/evaluation.md): pairs from a list or drawn by the dataset's rule, the
//! model's two-step Umeyama relative pose, the query estimate `pred_rel · gt_anchor`, and the
//! BOP metrics (AR, VSD, MSSD, MSPD), ADD(S)-0.1d and pose recalls per object and over pairs.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{Context, Result, bail};
use burn::data::dataloader::batcher::Batcher;
use burn::tensor::Device;
use nalgebra::{Matrix3, Vector3};
use opt_data::crop::CropConfig;
use opt_data::formats::ObjectModel;
use opt_data::pipeline::{FrameSource, MultiViewDataset, OptPoseBatcher, ViewGroup};
use opt_eval::relative::{
    Appearance, ObjectRef, PairInput, PairRule, PairScore, PairSpec, candidate_pairs,
    format_pair_list, gt_correspondences, read_pair_list, score,
};
use opt_model::opt_pose::{ForwardMode, OptPose};
use opt_train::relative::{RelativeRoute, SensorViews, relative_poses_by_route};
use opt_train::{TrainConfig, model_input};
use rand::SeedableRng;
use rand::seq::SliceRandom;

/// What `opt eval --relative` was asked.
pub struct RelativeOptions {
    pub pairs: Option<PathBuf>,
    pub max_pairs: usize,
    pub pair_rule: Option<PairRuleChoice>,
    pub min_gap: Option<u64>,
    pub min_correspondences: Option<usize>,
    pub write_pairs: Option<PathBuf>,
    pub json: Option<PathBuf>,
    /// Score the GT relative pose instead of the model's (checks data, models and units).
    pub oracle: bool,
    /// Score another method's predicted relative poses (an Oryon prediction file).
    pub predictions: Option<PathBuf>,
    /// Which of the model's relative poses the headline table scores (every route is in the
    /// JSON).
    pub route: RelativeRoute,
}

/// `--pair-rule`: which anchor/query pairs are drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum PairRuleChoice {
    /// Anchor and query from different scenes (NOCS REAL's protocol).
    AcrossScenes,
    /// From one scene, the query's image id at least `--min-gap` above the anchor's.
    SameScene,
}

/// Oryon's admission threshold for GT correspondences (m).
const CORRESPONDENCE_DISTANCE: f64 = 0.002;

fn rule_for(source: &dyn FrameSource, opts: &RelativeOptions) -> Result<PairRule> {
    let name = source.name();
    Ok(match opts.pair_rule {
        Some(PairRuleChoice::AcrossScenes) => PairRule::AcrossScenes,
        Some(PairRuleChoice::SameScene) => PairRule::SameScene {
            min_gap: opts.min_gap.unwrap_or(10),
        },
        // NOCS real_test: across scenes; Toyota-Light (BOP): same scene, ids ≥ 10 apart;
        // the synthetic scenes hold one short sequence each: any later view.
        None if name == "nocs" => PairRule::AcrossScenes,
        None if name == "bop" => PairRule::SameScene {
            min_gap: opts.min_gap.unwrap_or(10),
        },
        None => PairRule::SameScene {
            min_gap: opts.min_gap.unwrap_or(1),
        },
    })
}

/// The object's camera-frame points (m) in a frame: mask pixels with depth.
fn object_points(frame: &opt_data::record::FrameRecord, instance: u32) -> Vec<Vector3<f64>> {
    let Some(depth) = &frame.depth else {
        return Vec::new();
    };
    let k = &frame.intrinsics;
    (0..frame.instances.len())
        .filter(|&i| frame.instances[i] == instance && depth[i] > 0.0)
        .map(|i| {
            let (u, v) = ((i % frame.width) as f64, (i / frame.width) as f64);
            k.unproject(u, v, depth[i] as f64)
        })
        .collect()
}

type Rigid = (Matrix3<f64>, Vector3<f64>);

/// A pair's relative pose by each route (`None` where the route's fit failed).
type RoutePoses = Vec<(RelativeRoute, Option<Rigid>)>;

/// A pair's score by each route.
type RouteScores = Vec<(RelativeRoute, PairScore)>;

fn pose_of(frame: &opt_data::record::FrameRecord, key: &str) -> Option<(Rigid, u32)> {
    frame
        .objects
        .iter()
        .find(|o| o.instance_key == key)
        .map(|o| ((o.rotation, o.translation), o.instance_id))
}

/// GT relative pose anchor camera → query camera of the object: `T_q · T_a⁻¹`.
fn gt_relative(a: &Rigid, q: &Rigid) -> Rigid {
    let r = q.0 * a.0.transpose();
    (r, q.1 - r * a.1)
}

struct SourcePairs {
    source: Arc<dyn FrameSource>,
    split: String,
    pairs: Vec<(usize, usize, String, PairSpec)>,
}

/// The pair-list line of a drawn pair; `anchor` is the anchor frame when the caller has it
/// loaded already (a NOCS-style line needs the object's class id).
fn spec_of(
    source: &dyn FrameSource,
    split: &str,
    a: &Appearance,
    q: &Appearance,
    anchor: Option<&opt_data::record::FrameRecord>,
) -> Result<PairSpec> {
    let object = match a.key.strip_prefix("obj_").and_then(|id| id.parse().ok()) {
        Some(id) if source.name() == "bop" => ObjectRef::Id(id),
        _ => {
            let loaded;
            let frame = match anchor {
                Some(f) => f,
                None => {
                    loaded = source.load(a.frame)?;
                    &loaded
                }
            };
            let class_id = frame
                .objects
                .iter()
                .find(|o| o.instance_key == a.key)
                .map_or(0, |o| o.class_id);
            ObjectRef::Named {
                class_id,
                name: a.key.clone(),
            }
        }
    };
    Ok(PairSpec {
        split: split.to_string(),
        anchor: opt_eval::relative::FrameRef {
            scene: a.scene.clone(),
            image: a.image.clone(),
        },
        query: opt_eval::relative::FrameRef {
            scene: q.scene.clone(),
            image: q.image.clone(),
        },
        object,
    })
}

fn appearances(source: &dyn FrameSource) -> Result<Vec<Appearance>> {
    let mut out = Vec::new();
    for i in 0..source.len() {
        let (scene, image) = source.frame_key(i)?;
        for (key, _) in source.instances(i)? {
            out.push(Appearance {
                frame: i,
                scene: scene.clone(),
                image: image.clone(),
                key,
            });
        }
    }
    Ok(out)
}

fn select_pairs(
    sources: Vec<(Arc<dyn FrameSource>, String)>,
    opts: &RelativeOptions,
    seed: u64,
) -> Result<Vec<SourcePairs>> {
    let listed = opts.pairs.as_ref().map(|p| read_pair_list(p)).transpose()?;
    let single_source = sources.len() == 1;
    let mut assigned = 0usize;
    let mut out = Vec::new();
    for (source, split) in sources {
        let apps = appearances(source.as_ref())
            .with_context(|| format!("listing the frames of {}", source.name()))?;
        let mut pairs = Vec::new();
        if let Some(list) = &listed {
            for spec in list
                .iter()
                .filter(|s| single_source || split_matches(&s.split, &split))
            {
                assigned += 1;
                let key = spec.object.instance_key();
                let find = |f: &opt_eval::relative::FrameRef| {
                    apps.iter()
                        .find(|a| a.key == key && f.names(&a.scene, &a.image))
                        .map(|a| a.frame)
                };
                match (find(&spec.anchor), find(&spec.query)) {
                    (Some(a), Some(q)) => pairs.push((a, q, key, spec.clone())),
                    _ => bail!(
                        "{}: pair '{}' names a frame or object that {} ({split}) does not have",
                        opts.pairs.as_ref().unwrap().display(),
                        format_pair_list(std::slice::from_ref(spec)).trim_end(),
                        source.name()
                    ),
                }
            }
        } else {
            let rule = rule_for(source.as_ref(), opts)?;
            let min_corr = opts
                .min_correspondences
                .unwrap_or(if source.name() == "synthetic" { 0 } else { 100 });
            let mut candidates = candidate_pairs(&apps, rule);
            candidates.shuffle(&mut rand_chacha::ChaCha8Rng::seed_from_u64(seed));
            for (i, j) in candidates {
                if pairs.len() >= opts.max_pairs {
                    break;
                }
                let (a, q) = (&apps[i], &apps[j]);
                let mut anchor = None;
                if min_corr > 0 {
                    let fa = source.load(a.frame)?;
                    let fq = source.load(q.frame)?;
                    let (Some((pa, ia)), Some((pq, iq))) =
                        (pose_of(&fa, &a.key), pose_of(&fq, &q.key))
                    else {
                        continue;
                    };
                    let n = gt_correspondences(
                        &object_points(&fa, ia),
                        &object_points(&fq, iq),
                        &gt_relative(&pa, &pq),
                        CORRESPONDENCE_DISTANCE,
                    );
                    if n < min_corr {
                        continue;
                    }
                    anchor = Some(fa);
                }
                let spec = spec_of(source.as_ref(), &split, a, q, anchor.as_ref())?;
                pairs.push((a.frame, q.frame, a.key.clone(), spec));
            }
        }
        out.push(SourcePairs {
            source,
            split,
            pairs,
        });
    }
    if let (Some(list), Some(path)) = (&listed, &opts.pairs)
        && assigned < list.len()
    {
        let splits: Vec<&str> = out.iter().map(|s| s.split.as_str()).collect();
        bail!(
            "{}: {} listed pairs name a split none of the held-out sources has (they have {splits:?})",
            path.display(),
            list.len() - assigned
        );
    }
    Ok(out)
}

/// Whether a pair list's split names a source's split: equal, or one is the other with a
/// dataset prefix (Oryon's NOCS lists say `real_test` for REAL's `test`).
fn split_matches(listed: &str, source: &str) -> bool {
    listed == source
        || listed.ends_with(&format!("_{source}"))
        || source.ends_with(&format!("_{listed}"))
}

/// Runs the relative-pose evaluation on the held-out sources: of `model`, or (without one) of
/// the predictions file of the options.
pub fn run(
    config: &TrainConfig,
    sources: Vec<(Arc<dyn FrameSource>, String)>,
    model: Option<&OptPose>,
    opts: &RelativeOptions,
    device: &Device,
) -> Result<()> {
    let predictions = opts
        .predictions
        .as_ref()
        .map(|p| opt_eval::relative::read_oryon_predictions(p))
        .transpose()?;
    let selected = select_pairs(sources, opts, config.run.seed)?;
    let total: usize = selected.iter().map(|s| s.pairs.len()).sum();
    if total == 0 {
        bail!(
            "no anchor/query pair: the held-out data has no instance seen twice under the pair rule \
             (or none with {} GT correspondences; see --pair-rule, --min-gap, --min-correspondences)",
            opts.min_correspondences.unwrap_or(100)
        );
    }
    if let Some(path) = &opts.write_pairs {
        let specs: Vec<PairSpec> = selected
            .iter()
            .flat_map(|s| s.pairs.iter().map(|p| p.3.clone()))
            .collect();
        std::fs::write(path, format_pair_list(&specs))
            .with_context(|| format!("writing {}", path.display()))?;
    }
    let scoring = PairScoring {
        config,
        crop: opt_train::crop_config(config),
        predictor: match (model, &predictions) {
            _ if opts.oracle => Predictor::Oracle,
            (_, Some(preds)) => Predictor::File {
                predictions: preds,
                path: opts.predictions.as_deref().expect("predictions"),
            },
            (Some(model), None) => Predictor::Model(model),
            (None, None) => bail!("no model and no --predictions to score"),
        },
        route: opts.route,
        device,
    };
    let mut routes: BTreeMap<RelativeRoute, Vec<PairScore>> = BTreeMap::new();
    // How far the object turns between anchor and query: the error of guessing "no motion".
    let mut gt_motion_deg: Vec<f64> = Vec::new();
    for sp in &selected {
        for (scored, motion) in scoring.score_source(sp)? {
            for (route, score) in scored {
                routes.entry(route).or_default().push(score);
            }
            gt_motion_deg.push(motion);
        }
    }
    // The oracle and a predictions file give one pose per pair, filed under `--route`.
    let Some(scores) = routes.get(&opts.route).cloned() else {
        bail!("no pair was scored by the route {}", opts.route.name());
    };
    let failed = scores.iter().filter(|s| s.recalls.is_none()).count();
    if failed > 0 {
        println!(
            "{failed} of {} pairs have no relative pose (too few object pixels with depth, or a \
             degenerate fit): they count 0 everywhere, as Oryon's failures",
            scores.len()
        );
    }
    let motion = gt_motion_deg.iter().sum::<f64>() / gt_motion_deg.len().max(1) as f64;
    println!(
        "mean GT relative rotation of the pairs: {motion:.1}° (the error of predicting no motion)"
    );
    let mut json = serde_json::Map::new();
    json.insert("protocol".into(), "relative".into());
    json.insert("gt_relative_rotation_deg".into(), motion.into());
    if routes.len() > 1 {
        json.insert("route".into(), opts.route.name().into());
        print_routes(&routes, &mut json);
    }
    crate::commands::metrics::print_relative(&scores, json, opts.json.as_deref())
}

/// One line per route of the model (mean over pairs), and each route's figures into `json` as
/// `routes/<route>/<figure>`.
fn print_routes(
    routes: &BTreeMap<RelativeRoute, Vec<PairScore>>,
    json: &mut serde_json::Map<String, serde_json::Value>,
) {
    let columns = [
        ("add_s_0.1d", "ADD(S)-0.1d"),
        ("ar", "AR"),
        ("recall_5deg10cm", "5°10cm"),
        ("rotation_error_deg", "rot °"),
        ("translation_error_cm", "trans cm"),
    ];
    let mut header = format!("{:<22}", "route (mean, %)");
    for (_, title) in columns {
        header += &format!("{title:>13}");
    }
    println!("{header}");
    for (route, scores) in routes {
        let figures = opt_eval::relative::summarise(&scores.iter().collect::<Vec<_>>());
        let mut row = format!("{:<22}", route.name());
        for (key, _) in columns {
            let v = figures.iter().find(|(n, _)| n == key).and_then(|(_, v)| *v);
            row += &format!("{:>13}", v.map_or("-".into(), |x| format!("{x:.1}")));
        }
        println!("{row}");
        for (k, v) in figures {
            json.insert(format!("routes/{}/{k}", route.name()), serde_json::json!(v));
        }
        let keys: std::collections::BTreeSet<&str> =
            scores.iter().map(|s| s.key.as_str()).collect();
        for key in keys {
            let of_key: Vec<&PairScore> = scores.iter().filter(|s| s.key == key).collect();
            for (k, v) in opt_eval::relative::summarise(&of_key) {
                let name = format!("routes/{}/{key}/{k}", route.name());
                json.insert(name, serde_json::json!(v));
            }
        }
    }
}

/// Where a pair's predicted relative pose comes from.
enum Predictor<'a> {
    /// The ground truth (checks data, models and units).
    Oracle,
    /// Another method's predictions file.
    File {
        predictions: &'a opt_eval::relative::Predictions,
        path: &'a std::path::Path,
    },
    /// The model's two-step Umeyama on the views' point maps and depth.
    Model(&'a OptPose),
}

/// Scores the pairs of the held-out sources.
struct PairScoring<'a> {
    config: &'a TrainConfig,
    crop: CropConfig,
    predictor: Predictor<'a>,
    /// The headline route, under which the oracle's and a file's poses are filed.
    route: RelativeRoute,
    device: &'a Device,
}

impl PairScoring<'_> {
    /// Each pair of one source: its score by every route (one for the oracle and a predictions
    /// file) and how far the object turns between the views (degrees).
    fn score_source(&self, sp: &SourcePairs) -> Result<Vec<(RouteScores, f64)>> {
        let config = self.config;
        let groups: Vec<ViewGroup> = sp
            .pairs
            .iter()
            .map(|(a, q, key, _)| ViewGroup {
                frames: vec![*a, *q],
                instance_key: key.clone(),
            })
            .collect();
        let set = MultiViewDataset::new(
            sp.source.clone(),
            groups,
            self.crop.clone(),
            config.data.points,
            None,
            config.run.seed.wrapping_add(7),
        );
        let mut models: BTreeMap<String, ObjectModel> = BTreeMap::new();
        let mut out = Vec::new();
        let batch_size = config.run.batch_size.max(1);
        for start in (0..set.len()).step_by(batch_size) {
            let end = (start + batch_size).min(set.len());
            let items = (start..end)
                .map(|i| {
                    set.get(i, 0)
                        .with_context(|| format!("pair {i} of {} ({})", sp.source.name(), sp.split))
                })
                .collect::<Result<Vec<_>>>()?;
            let relative = self.model_relative_poses(&items);
            for (b, item) in items.iter().enumerate() {
                let pair = &sp.pairs[start + b];
                let key = &pair.2;
                if !models.contains_key(key) {
                    models.insert(key.clone(), object_model(sp, pair.1, key)?);
                }
                let ga = &item.views[0].object;
                let gq = &item.views[1].object;
                let (gt_anchor, gt_query) =
                    ((ga.rotation, ga.translation), (gq.rotation, gq.translation));
                let predicted: Vec<(RelativeRoute, Option<Rigid>)> = match &self.predictor {
                    Predictor::Oracle => {
                        vec![(self.route, Some(gt_relative(&gt_anchor, &gt_query)))]
                    }
                    Predictor::File { predictions, path } => vec![(
                        self.route,
                        Some(predicted_in_file(sp, pair, predictions, path)?),
                    )],
                    Predictor::Model(_) => relative.as_ref().expect("the model ran")[b].clone(),
                };
                let motion = gt_relative(&gt_anchor, &gt_query);
                let motion_deg =
                    opt_geometry::geodesic_angle(&motion.0, &Matrix3::identity()).to_degrees();
                let query = sp.source.load(pair.1)?;
                let depth: Option<Vec<f64>> = query
                    .depth
                    .as_ref()
                    .map(|d| d.iter().map(|&z| z as f64 * 1000.0).collect());
                let scored = predicted
                    .into_iter()
                    .map(|(route, predicted_relative)| {
                        let input = PairInput {
                            key: key.clone(),
                            predicted_relative,
                            gt_anchor,
                            gt_query,
                            intrinsics: query.intrinsics,
                            image_size: (query.width, query.height),
                            depth: depth.clone(),
                            model: &models[key],
                        };
                        (route, score(&input))
                    })
                    .collect();
                out.push((scored, motion_deg));
            }
        }
        Ok(out)
    }

    /// The model's relative pose of each pair of `items` by every route (`None` unless the
    /// model predicts); a route whose fit failed gives no pose.
    fn model_relative_poses(
        &self,
        items: &[opt_data::pipeline::MultiViewItem],
    ) -> Option<Vec<RoutePoses>> {
        let Predictor::Model(model) = self.predictor else {
            return None;
        };
        let batch = OptPoseBatcher.batch(items.to_vec(), self.device);
        let out = model.forward(model_input(&batch), ForwardMode::Eval { seed: 0 });
        // One symmetry per sample: the anchor view's.
        let views = items.first().map_or(1, |i| i.views.len());
        let symmetry: Vec<_> = batch.symmetry.iter().step_by(views).copied().collect();
        let sensor = SensorViews {
            depth: batch.depth.clone(),
            intrinsics: batch.intrinsics.clone(),
            masks: batch.masks.clone(),
            symmetry: &symmetry,
        };
        let routes = relative_poses_by_route(&out, Some(&sensor), self.config.model.point_source);
        Some(
            routes
                .into_iter()
                .map(|pair| {
                    pair[0]
                        .iter()
                        .map(|(route, pose)| (*route, pose.map(|p| (p.rotation, p.translation))))
                        .collect()
                })
                .collect(),
        )
    }
}

/// The 3-D model of object `key` in frame `query` of a source.
fn object_model(sp: &SourcePairs, query: usize, key: &str) -> Result<ObjectModel> {
    sp.source.object_model(query, key)?.with_context(|| {
        format!(
            "{} has no 3-D model of '{key}': relative-pose metrics need the object models (a BOP \
             models folder, or the synthetic scenes)",
            sp.source.name()
        )
    })
}

/// A pair's relative pose in another method's predictions file; an error naming the file when
/// the pair is missing.
fn predicted_in_file(
    sp: &SourcePairs,
    (a, q, key, spec): &(usize, usize, String, PairSpec),
    predictions: &opt_eval::relative::Predictions,
    path: &std::path::Path,
) -> Result<(Matrix3<f64>, Vector3<f64>)> {
    let (sa, ia) = sp.source.frame_key(*a)?;
    let (sq, iq) = sp.source.frame_key(*q)?;
    let k = opt_eval::relative::PairKey::new((&sa, &ia), (&sq, &iq), key);
    match predictions.get(&k) {
        Some(p) => Ok(*p),
        None => bail!(
            "{}: no prediction for the pair '{}'",
            path.display(),
            format_pair_list(std::slice::from_ref(spec)).trim_end()
        ),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn oryon_split_names_match_the_dataset_splits() {
        assert!(split_matches("test", "test"));
        assert!(split_matches("real_test", "test"));
        assert!(split_matches("test", "real_test"));
        assert!(!split_matches("real_test", "val"));
        assert!(!split_matches("val", "test"));
    }
}
