//! The object-centric pipeline: frames of any source → S views of one object instance →
//! crops, K sampled mask pixels, augmentations → [`OptPoseBatch`] tensors through a Burn
//! [`Batcher`]; multi-threaded loading with a bounded queue; deterministic by seed; bad data
//! either stops the run (naming the file) or is skipped and counted.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, mpsc};

use burn::data::dataloader::batcher::Batcher;
use burn::tensor::{Device, Int, Tensor, TensorData};
use nalgebra::{Matrix3, Vector3};
use opt_geometry::SymmetryCodes;
use opt_geometry::sampling::sample_mask_pixels;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::crop::{Augmentations, Background, CropConfig, ObjectCrop, crop_object};
use crate::formats::DataError;
pub use crate::formats::{BopScenes, ConcatSource, FrameSource};
pub use crate::synth::{SyntheticSource, synthetic_frame_record};

/// S frames showing the same object instance.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ViewGroup {
    /// Frame indices into the source.
    pub frames: Vec<usize>,
    /// The instance key.
    pub instance_key: String,
}

/// Groups of `views` consecutive appearances of each instance within each scene (frames in
/// source order; non-overlapping; a remainder shorter than `views` is dropped).
pub fn group_consecutive(
    source: &dyn FrameSource,
    views: usize,
) -> Result<Vec<ViewGroup>, DataError> {
    assert!(views > 0, "a group needs at least one view");
    let mut by_instance: BTreeMap<(String, String), Vec<usize>> = BTreeMap::new();
    for i in 0..source.len() {
        for (key, _) in source.instances(i)? {
            by_instance
                .entry((source.scene(i), key))
                .or_default()
                .push(i);
        }
    }
    let mut groups = Vec::new();
    for ((_, key), frames) in by_instance {
        for chunk in frames.chunks_exact(views) {
            groups.push(ViewGroup {
                frames: chunk.to_vec(),
                instance_key: key.clone(),
            });
        }
    }
    Ok(groups)
}

/// Anchor/query pairs of the same instance seen in two different scenes (the unseen-object
/// relative-pose protocol): for each instance, every ordered pair of scenes, first frame each.
pub fn group_across_scenes(source: &dyn FrameSource) -> Result<Vec<ViewGroup>, DataError> {
    let mut first: BTreeMap<String, BTreeMap<String, usize>> = BTreeMap::new();
    for i in 0..source.len() {
        for (key, _) in source.instances(i)? {
            first
                .entry(key)
                .or_default()
                .entry(source.scene(i))
                .or_insert(i);
        }
    }
    let mut groups = Vec::new();
    for (key, scenes) in first {
        let frames: Vec<usize> = scenes.values().copied().collect();
        for &a in &frames {
            for &q in &frames {
                if a != q {
                    groups.push(ViewGroup {
                        frames: vec![a, q],
                        instance_key: key.clone(),
                    });
                }
            }
        }
    }
    Ok(groups)
}

/// One training/evaluation sample: S crops of one instance with K pixels each.
#[derive(Debug, Clone, PartialEq)]
pub struct MultiViewItem {
    /// The crops, view 0 first.
    pub views: Vec<ObjectCrop>,
    /// Sampled pixel indices per view.
    pub choose: Vec<Vec<usize>>,
    /// Instance key.
    pub instance_key: String,
    /// Class name.
    pub category: String,
    /// The source frames' colour files (for messages).
    pub files: Vec<PathBuf>,
}

impl MultiViewItem {
    /// Keeps the first `views` views (all of them when there are fewer): a batch of a smaller
    /// view count drawn from groups of more frames.
    pub fn keep_views(&mut self, views: usize) {
        self.views.truncate(views);
        self.choose.truncate(views);
        self.files.truncate(views);
    }
}

/// What to do with a sample whose files are bad.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BadDataPolicy {
    /// Return the error (the run stops, naming the file).
    FailFast,
    /// Skip the sample and count it.
    Skip,
}

/// Samples of a source: view groups, crops, pixel sampling and augmentation.
pub struct MultiViewDataset {
    source: Arc<dyn FrameSource>,
    groups: Vec<ViewGroup>,
    crop: CropConfig,
    points: usize,
    augmentations: Option<Augmentations>,
    seed: u64,
}

impl MultiViewDataset {
    /// Samples of `groups` from `source`.
    pub fn new(
        source: Arc<dyn FrameSource>,
        groups: Vec<ViewGroup>,
        crop: CropConfig,
        points: usize,
        augmentations: Option<Augmentations>,
        seed: u64,
    ) -> Self {
        Self {
            source,
            groups,
            crop,
            points,
            augmentations,
            seed,
        }
    }

    /// Number of samples.
    pub fn len(&self) -> usize {
        self.groups.len()
    }

    /// The view groups, one per sample.
    pub fn groups(&self) -> &[ViewGroup] {
        &self.groups
    }

    /// Whether there is no sample.
    pub fn is_empty(&self) -> bool {
        self.groups.is_empty()
    }

    /// Sample `index` for `epoch` (augmentation and pixels depend on both, deterministically).
    pub fn get(&self, index: usize, epoch: u64) -> Result<MultiViewItem, DataError> {
        let group = &self.groups[index];
        let mut rng = ChaCha8Rng::seed_from_u64(
            self.seed
                ^ (index as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
                ^ epoch.wrapping_mul(0xD1B5_4A32_D192_ED03),
        );
        let mut views = Vec::new();
        let mut choose = Vec::new();
        let mut files = Vec::new();
        let mut category = String::new();
        for &f in &group.frames {
            let frame = self.source.load(f)?;
            let object = frame
                .objects
                .iter()
                .find(|o| o.instance_key == group.instance_key)
                .ok_or_else(|| DataError::Inconsistent {
                    path: frame.color_path.clone(),
                    message: format!("instance '{}' is not annotated here", group.instance_key),
                })?;
            let mut crop = crop_object(&frame, object, &self.crop)?;
            if let Some(aug) = &self.augmentations {
                aug.apply(&mut crop, &mut rng);
            }
            category = object.class_name.clone();
            choose.push(sample_mask_pixels(&crop.mask, self.points, &mut rng));
            files.push(frame.color_path.clone());
            views.push(crop);
        }
        Ok(MultiViewItem {
            views,
            choose,
            instance_key: group.instance_key.clone(),
            category,
            files,
        })
    }
}

/// Counts of a pass over a dataset.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct LoadReport {
    /// Samples delivered.
    pub loaded: usize,
    /// Samples skipped for bad data, with the error of each.
    pub skipped: Vec<String>,
}

/// Loads samples on `workers` threads, in `order`, through a queue of at most `capacity`
/// finished samples; yields them in order. With [`BadDataPolicy::Skip`] bad samples are left
/// out and recorded in [`Prefetcher::report`].
pub struct Prefetcher {
    receiver: mpsc::Receiver<(usize, Result<MultiViewItem, DataError>)>,
    pending: BTreeMap<usize, Result<MultiViewItem, DataError>>,
    /// The dataset sample of each position.
    order: Arc<Vec<usize>>,
    next: usize,
    total: usize,
    policy: BadDataPolicy,
    report: LoadReport,
    workers: Vec<std::thread::JoinHandle<()>>,
}

impl Prefetcher {
    /// Starts the workers.
    pub fn new(
        dataset: Arc<MultiViewDataset>,
        order: Vec<usize>,
        epoch: u64,
        workers: usize,
        capacity: usize,
        policy: BadDataPolicy,
    ) -> Self {
        let (sender, receiver) = mpsc::sync_channel(capacity.max(1));
        let order = Arc::new(order);
        let cursor = Arc::new(AtomicUsize::new(0));
        let handles = (0..workers.max(1))
            .map(|_| {
                let (dataset, order, cursor, sender) = (
                    dataset.clone(),
                    order.clone(),
                    cursor.clone(),
                    sender.clone(),
                );
                std::thread::spawn(move || {
                    loop {
                        let pos = cursor.fetch_add(1, Ordering::SeqCst);
                        if pos >= order.len() {
                            break;
                        }
                        let sample = order[pos];
                        // A panic while loading one sample becomes that sample's error, so the
                        // bad-data policy sees it instead of the epoch silently ending early.
                        let item = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                            dataset.get(sample, epoch)
                        }))
                        .unwrap_or_else(|panic| {
                            let message = panic
                                .downcast_ref::<&str>()
                                .map(|s| s.to_string())
                                .or_else(|| panic.downcast_ref::<String>().cloned())
                                .unwrap_or_else(|| "unknown panic".into());
                            Err(DataError::Panic { sample, message })
                        });
                        if sender.send((pos, item)).is_err() {
                            break;
                        }
                    }
                })
            })
            .collect();
        let total = order.len();
        Self {
            receiver,
            pending: BTreeMap::new(),
            order,
            next: 0,
            total,
            policy,
            report: LoadReport::default(),
            workers: handles,
        }
    }

    /// What was loaded and skipped so far.
    pub fn report(&self) -> &LoadReport {
        &self.report
    }

    /// Entries of the order consumed so far, delivered or skipped: where a loader restarted on
    /// `order[consumed..]` goes on.
    pub fn consumed(&self) -> usize {
        self.next
    }
}

impl Iterator for Prefetcher {
    type Item = Result<MultiViewItem, DataError>;

    fn next(&mut self) -> Option<Self::Item> {
        loop {
            if self.next >= self.total {
                for h in self.workers.drain(..) {
                    let _ = h.join();
                }
                return None;
            }
            if let Some(item) = self.pending.remove(&self.next) {
                self.next += 1;
                match item {
                    Ok(v) => {
                        self.report.loaded += 1;
                        return Some(Ok(v));
                    }
                    Err(e) if self.policy == BadDataPolicy::Skip => {
                        self.report.skipped.push(e.to_string());
                        continue;
                    }
                    Err(e) => return Some(Err(e)),
                }
            }
            match self.receiver.recv() {
                Ok((pos, item)) => {
                    self.pending.insert(pos, item);
                }
                // Every worker is gone with samples still owed: never end the epoch quietly.
                Err(_) => {
                    let at = self.next;
                    self.next = self.total;
                    return Some(Err(DataError::Panic {
                        sample: self.order[at],
                        message: format!(
                            "the loader threads stopped at position {at} of {} in the epoch",
                            self.total
                        ),
                    }));
                }
            }
        }
    }
}

/// Model input and ground truth of a batch of [`MultiViewItem`]s (B samples × S views).
#[derive(Debug, Clone)]
pub struct OptPoseBatch {
    /// Images `[B, S, 3, H, W]` in [0, 1] (background zeroed, unless `background` is kept).
    pub images: Tensor<5>,
    /// What the images hold outside the masks (the same for every view of the batch).
    pub background: Background,
    /// Object masks `[B, S, H, W]` (1 = object).
    pub masks: Tensor<4>,
    /// Sampled pixels `[B, S, K]`.
    pub choose: Tensor<3, Int>,
    /// Depth (m) `[B, S, H, W]`, 0 = none.
    pub depth: Tensor<4>,
    /// Dense NOCS `[B, S, H, W, 3]` when every view has it.
    pub nocs: Option<Tensor<5>>,
    /// Crop intrinsics `[B, S, 3, 3]`.
    pub intrinsics: Tensor<4>,
    /// Camera s from camera 0 `[B, S, 3, 4]` (from the object poses: the object is static).
    pub extrinsics: Tensor<4>,
    /// Object → camera `[B, S, 3, 4]` (m).
    pub abs_extrinsics: Tensor<4>,
    /// Metric sizes `[B, S, 3]`.
    pub sizes: Tensor<3>,
    /// Crop boxes `[B, S, 4]`.
    pub crop_boxes: Tensor<3>,
    /// Symmetry codes per view (`B·S`).
    pub symmetry: Vec<SymmetryCodes>,
    /// Instance ids per view (`B·S`; equal ids = same instance).
    pub seq_ids: Vec<i64>,
    /// Category names per view (`B·S`).
    pub categories: Vec<String>,
}

/// Stacks [`MultiViewItem`]s into an [`OptPoseBatch`] on a device.
#[derive(Debug, Clone, Default)]
pub struct OptPoseBatcher;

fn stable_id(key: &str) -> i64 {
    // FNV-1a: the same key gets the same id in every batch and run.
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in key.bytes() {
        h ^= b as u64;
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    (h >> 1) as i64
}

impl Batcher<MultiViewItem, OptPoseBatch> for OptPoseBatcher {
    fn batch(&self, items: Vec<MultiViewItem>, device: &Device) -> OptPoseBatch {
        assert!(!items.is_empty(), "an empty batch");
        let b = items.len();
        let s = items[0].views.len();
        let n = items[0].views[0].size;
        let k = items[0].choose[0].len();
        let background = items[0].views[0].background;
        for item in &items {
            assert!(
                item.views.len() == s
                    && item
                        .views
                        .iter()
                        .all(|v| v.size == n && v.background == background)
                    && item.choose.iter().all(|c| c.len() == k),
                "every sample of a batch needs the same views, crop size, background and K"
            );
        }
        let (mut images, mut masks, mut depth, mut nocs) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        let (mut choose, mut intr, mut ext, mut abs, mut sizes, mut boxes) = (
            Vec::new(),
            Vec::new(),
            Vec::new(),
            Vec::new(),
            Vec::new(),
            Vec::new(),
        );
        let (mut symmetry, mut seq_ids, mut categories) = (Vec::new(), Vec::new(), Vec::new());
        let all_nocs = items
            .iter()
            .all(|it| it.views.iter().all(|v| v.nocs.is_some()));
        for item in &items {
            let (r0, t0) = (
                item.views[0].object.rotation,
                item.views[0].object.translation,
            );
            for (view, pix) in item.views.iter().zip(&item.choose) {
                for c in 0..3 {
                    images.extend(view.rgb.iter().skip(c).step_by(3).copied());
                }
                masks.extend(view.mask.iter().map(|m| if *m { 1f32 } else { 0.0 }));
                depth.extend(view.depth.iter().copied());
                if all_nocs {
                    nocs.extend(
                        view.nocs
                            .as_ref()
                            .expect("checked")
                            .iter()
                            .flatten()
                            .copied(),
                    );
                }
                choose.extend(pix.iter().map(|p| *p as i64));
                let kk = &view.intrinsics;
                intr.extend(
                    [kk.fx, 0.0, kk.cx, 0.0, kk.fy, kk.cy, 0.0, 0.0, 1.0].map(|v| v as f32),
                );
                let (r, t) = (view.object.rotation, view.object.translation);
                // Camera s from camera 0 for a static object: T_s · T_0⁻¹.
                let rel_r: Matrix3<f64> = r * r0.transpose();
                let rel_t: Vector3<f64> = t - rel_r * t0;
                push_3x4(&mut ext, &rel_r, &rel_t);
                push_3x4(&mut abs, &r, &t);
                sizes.extend(view.object.size.iter().map(|v| *v as f32));
                boxes.extend(view.crop_box);
                symmetry.push(view.object.symmetry);
                seq_ids.push(stable_id(&item.instance_key));
                categories.push(item.category.clone());
            }
        }
        let t4 = |v: Vec<f32>, shape: [usize; 4]| {
            Tensor::<4>::from_data(TensorData::new(v, shape), device)
        };
        OptPoseBatch {
            images: Tensor::from_data(TensorData::new(images, [b, s, 3, n, n]), device),
            background,
            masks: t4(masks, [b, s, n, n]),
            choose: Tensor::from_data(TensorData::new(choose, [b, s, k]), device),
            depth: t4(depth, [b, s, n, n]),
            nocs: all_nocs
                .then(|| Tensor::from_data(TensorData::new(nocs, [b, s, n, n, 3]), device)),
            intrinsics: t4(intr, [b, s, 3, 3]),
            extrinsics: t4(ext, [b, s, 3, 4]),
            abs_extrinsics: t4(abs, [b, s, 3, 4]),
            sizes: Tensor::from_data(TensorData::new(sizes, [b, s, 3]), device),
            crop_boxes: Tensor::from_data(TensorData::new(boxes, [b, s, 4]), device),
            symmetry,
            seq_ids,
            categories,
        }
    }
}

fn push_3x4(out: &mut Vec<f32>, r: &Matrix3<f64>, t: &Vector3<f64>) {
    for i in 0..3 {
        for j in 0..3 {
            out.push(r[(i, j)] as f32);
        }
        out.push(t[i] as f32);
    }
}
