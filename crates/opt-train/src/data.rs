//! A run's data: the training samples with their mixing order, the held-out validation samples,
//! and the sample order of each epoch.

use std::sync::Arc;

use opt_data::crop::{Augmentations, CropConfig};
use opt_data::pipeline::{
    BadDataPolicy, ConcatSource, FrameSource, MultiViewDataset, MultiViewItem, Prefetcher,
    SyntheticSource, group_consecutive,
};
use opt_data::synth::SynthConfig;
use opt_geometry::ImageSize;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::checkpoint::LoopState;
use crate::config::TrainConfig;
use crate::error::TrainError;

/// A run's data: training samples (with their mixing order) and held-out validation samples.
pub struct RunData {
    pub(crate) train: Arc<MultiViewDataset>,
    pub(crate) weights: Vec<f64>,
    pub(crate) val: Option<Arc<MultiViewDataset>>,
}

impl RunData {
    /// The held-out samples (validation splits and synthetic validation scenes), if any.
    pub fn validation(&self) -> Option<&Arc<MultiViewDataset>> {
        self.val.as_ref()
    }

    /// Training samples per epoch.
    pub fn train_samples(&self) -> usize {
        self.weights.len()
    }
}

fn synthetic(
    config: &TrainConfig,
    scenes: usize,
    seed: u64,
    training: bool,
) -> Option<Arc<dyn FrameSource>> {
    let s = config.data.synthetic.as_ref()?;
    let mut synth = SynthConfig {
        size: ImageSize::new(s.height, s.width),
        views: if training {
            training_views(config)
        } else {
            config.data.views
        },
        distractors: s.distractors,
        view_turn_deg: s.view_turn_deg,
        ..SynthConfig::default()
    };
    if !s.families.is_empty() {
        // Validated with the configuration.
        synth.families = s
            .families
            .iter()
            .filter_map(|f| opt_data::synth::Family::from_name(f))
            .collect();
    }
    if training {
        synth.family_weights = s.train_family_weights.clone();
    }
    Some(Arc::new(SyntheticSource::new(synth, scenes, seed)))
}

/// Opens a configured dataset on disk for a split.
pub type SourceOpener =
    dyn Fn(&crate::config::SourceSection, &str) -> Result<Arc<dyn FrameSource>, TrainError>;

/// A frame source with the name of its split.
pub type NamedSource = (Arc<dyn FrameSource>, String);

/// The held-out sources of a configuration, each with its split's name: the synthetic
/// validation scenes (`val`) and every source's `val_split`.
pub fn validation_sources(
    config: &TrainConfig,
    open_source: &SourceOpener,
) -> Result<Vec<NamedSource>, TrainError> {
    let mut out = Vec::new();
    if let Some(s) = &config.data.synthetic
        && s.val_scenes > 0
    {
        out.push((
            synthetic(
                config,
                s.val_scenes,
                config.run.seed.wrapping_add(1_000_000),
                false,
            )
            .expect("synthetic section"),
            "val".to_string(),
        ));
    }
    for src in &config.data.sources {
        if let Some(v) = &src.val_split {
            out.push((open_source(src, v)?, v.clone()));
        }
    }
    Ok(out)
}

/// How a configuration crops its views (training, validation, `opt eval`, `opt infer`).
pub fn crop_config(config: &TrainConfig) -> CropConfig {
    CropConfig {
        size: config.data.image_size,
        padding: config.data.crop_padding,
        background: config.data.background,
    }
}

/// The validation samples of a configuration alone (`opt eval` renders no training scene):
/// the first `data.eval_samples` groups of `data.views` frames of its held-out sources, `None`
/// without any.
pub fn validation_data(
    config: &TrainConfig,
    open_source: &SourceOpener,
) -> Result<Option<Arc<MultiViewDataset>>, TrainError> {
    let val_sources: Vec<Arc<dyn FrameSource>> = validation_sources(config, open_source)?
        .into_iter()
        .map(|(s, _)| s)
        .collect();
    if val_sources.is_empty() {
        return Ok(None);
    }
    let concat = ConcatSource::new(val_sources);
    let mut groups = group_consecutive(&concat, config.data.views)?;
    groups.truncate(config.data.eval_samples.max(1));
    Ok(Some(Arc::new(MultiViewDataset::new(
        Arc::new(concat),
        groups,
        crop_config(config),
        config.data.points,
        None,
        config.run.seed.wrapping_add(7),
    ))))
}

/// Builds the datasets of a configuration (`open_source` opens a dataset on disk).
pub fn run_data(config: &TrainConfig, open_source: &SourceOpener) -> Result<RunData, TrainError> {
    let mut sources: Vec<(Arc<dyn FrameSource>, f64)> = Vec::new();
    if let Some(s) = &config.data.synthetic {
        sources.push((
            synthetic(config, s.train_scenes, config.run.seed, true).expect("synthetic section"),
            1.0,
        ));
    }
    for src in &config.data.sources {
        // Weight 0: a validation-only source.
        if src.weight > 0.0 {
            sources.push((open_source(src, &src.split)?, src.weight));
        }
    }
    // The held-out data first: a bad validation source fails before the training scenes render.
    let val = validation_data(config, open_source)?;
    let crop = crop_config(config);
    let concat = ConcatSource::new(sources.iter().map(|(s, _)| s.clone()).collect());
    let groups = group_consecutive(&concat, training_views(config))?;
    if groups.is_empty() {
        return Err(TrainError::Setup(format!(
            "the training data has no group of {} views of one object",
            training_views(config)
        )));
    }
    let weights: Vec<f64> = groups
        .iter()
        .map(|g| sources[concat.locate(g.frames[0]).0].1)
        .collect();
    let aug = config.data.augment.then(Augmentations::default);
    let train = Arc::new(MultiViewDataset::new(
        Arc::new(concat),
        groups,
        crop,
        config.data.points,
        aug,
        config.run.seed,
    ));
    Ok(RunData {
        train,
        weights,
        val,
    })
}

/// The range of training view counts: `data.train_views`, else `data.views` alone.
fn train_view_range(config: &TrainConfig) -> (usize, usize) {
    match config.data.train_views {
        Some([min, max]) => (min, max),
        None => (config.data.views, config.data.views),
    }
}

/// Frames per training group: the most views a training batch has.
fn training_views(config: &TrainConfig) -> usize {
    train_view_range(config).1
}

/// The view count of the training batch of `step`: uniform in `data.train_views` (the
/// reference's random view count), deterministic in (seed, step) so every rank and a resumed
/// run draw the same; `data.views` when that is unset.
pub fn batch_views(config: &TrainConfig, step: usize) -> usize {
    let (min, max) = train_view_range(config);
    if max == min {
        return min;
    }
    let mut rng = ChaCha8Rng::seed_from_u64(
        config.run.seed ^ 0x7669_6577_7300 ^ (step as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15),
    );
    rng.random_range(min..=max)
}

/// The sample order of an epoch: `len` draws in proportion to the weights (a plain shuffle when
/// every weight is equal), deterministic in (seed, epoch).
pub fn epoch_order(weights: &[f64], seed: u64, epoch: u64) -> Vec<usize> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xE90C_5EED ^ epoch.wrapping_mul(0x9E37_79B9));
    if weights.iter().all(|w| (*w - weights[0]).abs() < 1e-12) {
        let mut order: Vec<usize> = (0..weights.len()).collect();
        order.shuffle(&mut rng);
        return order;
    }
    let total: f64 = weights.iter().sum();
    (0..weights.len())
        .map(|_| {
            let mut x = rng.random::<f64>() * total;
            weights
                .iter()
                .position(|w| {
                    x -= w;
                    x <= 0.0
                })
                .unwrap_or(weights.len() - 1)
        })
        .collect()
}

/// The training samples of a run, batch after batch: the epochs' orders one after the other
/// (a batch that ends an epoch is completed from the next), loaded ahead on worker threads,
/// bad samples skipped or fatal per `data.skip_bad`. Where it is ([`LoopState`]'s epoch and
/// position) is what a checkpoint records, so a resumed run draws the same batches.
pub(crate) struct BatchLoader {
    dataset: Arc<MultiViewDataset>,
    weights: Vec<f64>,
    seed: u64,
    workers: usize,
    policy: BadDataPolicy,
    order_len: usize,
    loader: Prefetcher,
    /// Where the current loader's order starts in the epoch's (a resumed loader starts
    /// mid-epoch) and the samples it delivered.
    loader_start: usize,
    epoch_samples: usize,
    skipped_seen: usize,
    /// Bad samples skipped over the whole run, and the first one's error.
    pub skipped_total: usize,
    pub first_skipped: Option<String>,
    /// The items of each global batch this rank computes.
    items: std::ops::Range<usize>,
    /// `Some` when this rank loads only its own items (see [`BatchLoader::new`]): the epoch and
    /// position the run (re)started at, and the epoch the current loader reads.
    own: Option<OwnItems>,
}

#[derive(Clone, Copy)]
struct OwnItems {
    origin: (u64, usize),
    epoch: u64,
}

impl BatchLoader {
    /// Starts at `state`'s epoch and position; [`BatchLoader::next_batch`] gives the `items`
    /// of each global batch (a rank's slice). Without bad-sample skipping, a batch is exactly
    /// the next `run.batch_size` positions of the epochs' orders, so a rank loads only its own
    /// items; with skipping, which samples fill a batch is known only once they are loaded, so
    /// every rank loads the whole batch and keeps its slice.
    pub fn new(
        data: &RunData,
        config: &TrainConfig,
        state: &LoopState,
        items: std::ops::Range<usize>,
    ) -> Self {
        let policy = if config.data.skip_bad {
            BadDataPolicy::Skip
        } else {
            BadDataPolicy::FailFast
        };
        let own = (policy == BadDataPolicy::FailFast && items.len() < config.run.batch_size)
            .then_some(OwnItems {
                origin: (state.epoch, state.position),
                epoch: state.epoch,
            });
        let full = epoch_order(&data.weights, config.run.seed, state.epoch);
        let order_len = full.len();
        let order = match own {
            Some(_) => own_positions(
                &full,
                state.epoch,
                (state.epoch, state.position),
                config.run.batch_size,
                &items,
            ),
            None => full[state.position..].to_vec(),
        };
        let workers = config.data.workers;
        Self {
            dataset: data.train.clone(),
            weights: data.weights.clone(),
            seed: config.run.seed,
            workers,
            policy,
            order_len,
            loader: Prefetcher::new(
                data.train.clone(),
                order,
                state.epoch,
                workers,
                2 * workers.max(1),
                policy,
            ),
            loader_start: state.position,
            epoch_samples: 0,
            skipped_seen: 0,
            skipped_total: 0,
            first_skipped: None,
            items,
            own,
        }
    }

    /// The next global batch's items of this rank (its share of `batch_size` samples: the
    /// range given to [`BatchLoader::new`]); advances `state`'s epoch and position. `on_bad`
    /// receives the error of every sample skipped on the way.
    pub fn next_batch(
        &mut self,
        batch_size: usize,
        state: &mut LoopState,
        on_bad: &mut dyn FnMut(&str) -> Result<(), TrainError>,
    ) -> Result<Vec<MultiViewItem>, TrainError> {
        let Some(mut own) = self.own else {
            let batch = self.next_whole_batch(batch_size, state, on_bad)?;
            return Ok(batch
                .into_iter()
                .skip(self.items.start)
                .take(self.items.len())
                .collect());
        };
        let mut items = Vec::with_capacity(self.items.len());
        while items.len() < self.items.len() {
            match self.loader.next() {
                Some(item) => items.push(item?),
                None => {
                    own.epoch += 1;
                    let full = epoch_order(&self.weights, self.seed, own.epoch);
                    let order =
                        own_positions(&full, own.epoch, own.origin, batch_size, &self.items);
                    self.loader = Prefetcher::new(
                        self.dataset.clone(),
                        order,
                        own.epoch,
                        self.workers,
                        2 * self.workers.max(1),
                        self.policy,
                    );
                }
            }
        }
        self.own = Some(own);
        // Where the whole batch ends, as one process loading all of it would record it: an
        // epoch ends only when the next batch starts past it.
        state.position += batch_size;
        while state.position > self.order_len {
            state.epoch += 1;
            state.position -= self.order_len;
        }
        Ok(items)
    }

    /// The next `batch_size` good samples; advances `state`'s epoch and position.
    fn next_whole_batch(
        &mut self,
        batch_size: usize,
        state: &mut LoopState,
        on_bad: &mut dyn FnMut(&str) -> Result<(), TrainError>,
    ) -> Result<Vec<MultiViewItem>, TrainError> {
        let mut items = Vec::with_capacity(batch_size);
        while items.len() < batch_size {
            let next = self.loader.next();
            let skipped = &self.loader.report().skipped;
            for e in &skipped[self.skipped_seen..] {
                self.first_skipped.get_or_insert_with(|| e.clone());
                on_bad(e)?;
            }
            self.skipped_total += skipped.len() - self.skipped_seen;
            self.skipped_seen = skipped.len();
            match next {
                Some(item) => {
                    items.push(item?);
                    // Counts skipped samples too, so a resumed loader restarts after them.
                    state.position = self.loader_start + self.loader.consumed();
                    self.epoch_samples += 1;
                }
                None => {
                    if self.epoch_samples == 0 && self.loader_start == 0 {
                        return Err(TrainError::Setup(format!(
                            "epoch {} yielded no training sample: all {} were bad ({} \
                             skipped; first: {})",
                            state.epoch,
                            self.order_len,
                            skipped.len(),
                            skipped.first().map_or("none", String::as_str)
                        )));
                    }
                    state.epoch += 1;
                    state.position = 0;
                    (self.loader_start, self.epoch_samples, self.skipped_seen) = (0, 0, 0);
                    let order = epoch_order(&self.weights, self.seed, state.epoch);
                    self.order_len = order.len();
                    self.loader = Prefetcher::new(
                        self.dataset.clone(),
                        order,
                        state.epoch,
                        self.workers,
                        2 * self.workers.max(1),
                        self.policy,
                    );
                }
            }
        }
        Ok(items)
    }
}

/// The samples of `epoch`'s order (`order`) that fall in the `items` of their global batch,
/// batches of `batch` positions counted from `origin` (epoch, position), in order.
fn own_positions(
    order: &[usize],
    epoch: u64,
    origin: (u64, usize),
    batch: usize,
    items: &std::ops::Range<usize>,
) -> Vec<usize> {
    let len = order.len();
    let start = if epoch == origin.0 { origin.1 } else { 0 };
    (start..len)
        .filter(|&q| {
            let stream = (epoch - origin.0) as usize * len + q - origin.1;
            items.contains(&(stream % batch))
        })
        .map(|q| order[q])
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_ranks_own_positions_tile_the_stream_of_batches() {
        // 7 samples an epoch, batches of 3 from position 2 of epoch 0, two ranks (items 0..2
        // and 2..3): every position of the stream belongs to exactly one rank.
        let order: Vec<usize> = (0..7).map(|i| 100 + i).collect();
        let (a, b) = (0..2, 2..3);
        assert_eq!(
            own_positions(&order, 0, (0, 2), 3, &a),
            [102, 103, 105, 106]
        );
        assert_eq!(own_positions(&order, 0, (0, 2), 3, &b), [104]);
        // Epoch 1: the batch from position 5 of epoch 0 ends at its position 0.
        assert_eq!(
            own_positions(&order, 1, (0, 2), 3, &a),
            [101, 102, 104, 105]
        );
        assert_eq!(own_positions(&order, 1, (0, 2), 3, &b), [100, 103, 106]);
    }

    #[test]
    fn batch_view_counts_cover_the_train_views_range_and_repeat() {
        use crate::config::tests::MINIMAL;
        let fixed = TrainConfig::from_toml_str(MINIMAL, "cfg.toml", &[]).unwrap();
        assert!((0..50).all(|s| batch_views(&fixed, s) == fixed.data.views));
        let set = ["data.train_views=[2, 4]".to_string()];
        let ranged = TrainConfig::from_toml_str(MINIMAL, "cfg.toml", &set).unwrap();
        let counts: Vec<usize> = (0..300).map(|s| batch_views(&ranged, s)).collect();
        for v in 2..=4 {
            let n = counts.iter().filter(|&&c| c == v).count();
            assert!(n > 60, "{v} views in {n} of 300 batches");
        }
        assert!(counts.iter().all(|c| (2..=4).contains(c)), "{counts:?}");
        let again: Vec<usize> = (0..300).map(|s| batch_views(&ranged, s)).collect();
        assert_eq!(counts, again);
    }
}
