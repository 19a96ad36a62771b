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
use rand::SeedableRng;
use rand::seq::{IndexedRandom, index::sample};
use rand_chacha::ChaCha8Rng;

use crate::crop::{Augmentations, CropConfig, ObjectCrop, crop_object};
use crate::formats::{BopScene, DataError, HouseCat6dDataset, NocsDataset, Omni6dPoseDataset};
use crate::record::FrameRecord;

/// A list of frames of one dataset.
pub trait FrameSource: Send + Sync {
    /// Dataset name for messages.
    fn name(&self) -> String;
    /// Number of frames.
    fn len(&self) -> usize;
    /// Whether there is no frame.
    fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Scene of frame `i` (views are grouped within a scene).
    fn scene(&self, i: usize) -> String;
    /// Loads frame `i`.
    fn load(&self, i: usize) -> Result<FrameRecord, DataError>;
    /// `(instance key, instance id)` of the objects of frame `i` (defaults to loading it).
    fn instances(&self, i: usize) -> Result<Vec<(String, u32)>, DataError> {
        Ok(self
            .load(i)?
            .objects
            .iter()
            .map(|o| (o.instance_key.clone(), o.instance_id))
            .collect())
    }
    /// `(scene id, frame id)` of frame `i` as the dataset names them (BOP `000001`/`50`, NOCS
    /// `scene_1`/`0000`): what pair lists refer to (defaults to loading the frame).
    fn frame_key(&self, i: usize) -> Result<(String, String), DataError> {
        let f = self.load(i)?;
        Ok((f.scene, f.frame))
    }
    /// The 3-D model (mm) of instance `key` seen in frame `i`, when the dataset ships one
    /// (BOP models, synthetic meshes); `None` otherwise.
    fn object_model(
        &self,
        i: usize,
        key: &str,
    ) -> Result<Option<crate::formats::ObjectModel>, DataError> {
        let _ = (i, key);
        Ok(None)
    }
}

impl FrameSource for NocsDataset {
    fn name(&self) -> String {
        "nocs".into()
    }
    fn len(&self) -> usize {
        self.frames().len()
    }
    fn scene(&self, i: usize) -> String {
        self.frames()[i].scene.clone()
    }
    fn load(&self, i: usize) -> Result<FrameRecord, DataError> {
        NocsDataset::load(self, &self.frames()[i])
    }
    fn frame_key(&self, i: usize) -> Result<(String, String), DataError> {
        let f = &self.frames()[i];
        Ok((f.scene.clone(), f.frame.clone()))
    }
    /// The model's NOCS-space mesh (`obj_models`) times the object's NOCS scale, in mm;
    /// continuous symmetry about y for the classes symmetric about it (not the mug: the model
    /// has its handle).
    fn object_model(
        &self,
        i: usize,
        key: &str,
    ) -> Result<Option<crate::formats::ObjectModel>, DataError> {
        let Some(path) = self.model_mesh_path(key) else {
            return Ok(None);
        };
        let frame = FrameSource::load(self, i)?;
        let Some(object) = frame.objects.iter().find(|o| o.instance_key == key) else {
            return Ok(None);
        };
        let mesh = crate::formats::read_obj(&path)?;
        let mm = object.nocs_scale * 1000.0;
        let vertices: Vec<_> = mesh.vertices.iter().map(|p| p * mm).collect();
        let mut info = crate::formats::ModelInfo::of_vertices(&vertices);
        if crate::categories::NOCS
            .by_name(&object.class_name)
            .is_some_and(|c| c.symmetry == crate::categories::Symmetry::ContinuousY)
        {
            info.symmetries_continuous
                .push((nalgebra::Vector3::y(), nalgebra::Vector3::zeros()));
        }
        Ok(Some(crate::formats::ObjectModel {
            vertices,
            faces: mesh.faces,
            info,
        }))
    }
    fn instances(&self, i: usize) -> Result<Vec<(String, u32)>, DataError> {
        self.meta_instances(&self.frames()[i])
    }
}

impl FrameSource for HouseCat6dDataset {
    fn name(&self) -> String {
        "housecat6d".into()
    }
    fn len(&self) -> usize {
        self.frames().len()
    }
    fn scene(&self, i: usize) -> String {
        self.frames()[i].scene.clone()
    }
    fn load(&self, i: usize) -> Result<FrameRecord, DataError> {
        HouseCat6dDataset::load(self, &self.frames()[i])
    }
}

impl FrameSource for Omni6dPoseDataset {
    fn name(&self) -> String {
        "omni6dpose".into()
    }
    fn len(&self) -> usize {
        self.frames().len()
    }
    fn scene(&self, i: usize) -> String {
        self.frames()[i]
            .parent()
            .map(|p| p.display().to_string())
            .unwrap_or_default()
    }
    fn load(&self, i: usize) -> Result<FrameRecord, DataError> {
        Omni6dPoseDataset::load(self, &self.frames()[i].clone())
    }
}

/// Several BOP scenes as one source.
#[derive(Debug, Clone)]
pub struct BopScenes(pub Vec<BopScene>);

impl BopScenes {
    fn locate(&self, mut i: usize) -> (usize, u32) {
        for (s, scene) in self.0.iter().enumerate() {
            if i < scene.frames().len() {
                return (s, scene.frames()[i]);
            }
            i -= scene.frames().len();
        }
        panic!("frame index out of range")
    }
}

impl FrameSource for BopScenes {
    fn name(&self) -> String {
        "bop".into()
    }
    fn len(&self) -> usize {
        self.0.iter().map(|s| s.frames().len()).sum()
    }
    fn scene(&self, i: usize) -> String {
        self.locate(i).0.to_string()
    }
    fn load(&self, i: usize) -> Result<FrameRecord, DataError> {
        let (s, im) = self.locate(i);
        self.0[s].load(im)
    }
    fn frame_key(&self, i: usize) -> Result<(String, String), DataError> {
        let (s, im) = self.locate(i);
        Ok((self.0[s].scene_id(), im.to_string()))
    }
    fn object_model(
        &self,
        i: usize,
        key: &str,
    ) -> Result<Option<crate::formats::ObjectModel>, DataError> {
        let (s, _) = self.locate(i);
        match key.strip_prefix("obj_").and_then(|id| id.parse().ok()) {
            Some(id) => self.0[s].object_model(id).map(Some),
            None => Ok(None),
        }
    }
}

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

/// K pixel indices from a mask (with replacement only when it has fewer than K pixels); an
/// empty mask falls back to every pixel.
pub fn sample_pixels(mask: &[bool], k: usize, rng: &mut ChaCha8Rng) -> Vec<usize> {
    let object: Vec<usize> = (0..mask.len()).filter(|&i| mask[i]).collect();
    let pool: Vec<usize> = if object.is_empty() {
        (0..mask.len()).collect()
    } else {
        object
    };
    if pool.len() >= k {
        sample(rng, pool.len(), k)
            .into_iter()
            .map(|i| pool[i])
            .collect()
    } else {
        (0..k)
            .map(|_| *pool.choose(rng).expect("non-empty pool"))
            .collect()
    }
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
            choose.push(sample_pixels(&crop.mask, self.points, &mut rng));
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
    /// Images `[B, S, 3, H, W]` in [0, 1] (background zeroed).
    pub images: Tensor<5>,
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
        for item in &items {
            assert!(
                item.views.len() == s
                    && item.views.iter().all(|v| v.size == n)
                    && item.choose.iter().all(|c| c.len() == k),
                "every sample of a batch needs the same views, crop size and K"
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

/// Synthetic scenes generated on the fly (deterministic by seed), as a [`FrameSource`]: frame
/// `i` is view `i % views` of scene `i / views`. Scenes are rendered once and kept.
pub struct SyntheticSource {
    config: crate::synth::SynthConfig,
    scenes: usize,
    seed: u64,
    cache: std::sync::Mutex<BTreeMap<usize, Arc<crate::synth::MultiViewSample>>>,
}

impl SyntheticSource {
    /// `scenes` scenes of `config.views` views, scene `s` drawn with seed `seed + s`.
    pub fn new(config: crate::synth::SynthConfig, scenes: usize, seed: u64) -> Self {
        Self {
            config,
            scenes,
            seed,
            cache: std::sync::Mutex::new(BTreeMap::new()),
        }
    }

    fn sample(&self, scene: usize) -> Arc<crate::synth::MultiViewSample> {
        if let Some(s) = self.cache.lock().expect("cache lock").get(&scene) {
            return s.clone();
        }
        let s = Arc::new(crate::synth::generate_sample(
            &self.config,
            self.seed + scene as u64,
        ));
        self.cache
            .lock()
            .expect("cache lock")
            .insert(scene, s.clone());
        s
    }
}

/// A rendered synthetic frame as a [`FrameRecord`] (distractors left out of the objects).
pub fn synthetic_frame_record(
    frame: &crate::synth::Frame,
    scene: usize,
    view: usize,
) -> FrameRecord {
    use crate::categories::NOCS;
    let objects = frame
        .objects
        .iter()
        .filter_map(|o| {
            let class_id = o.category_id?;
            let category = NOCS.by_id(class_id)?;
            Some(crate::record::ObjectRecord {
                instance_id: o.instance_id as u32,
                class_id,
                class_name: category.name.to_string(),
                instance_key: o.model_name.clone(),
                rotation: o.pose.rotation,
                translation: o.pose.translation,
                size: o.metric_size(),
                nocs_scale: o.pose.scale,
                symmetry: if o.symmetric {
                    SymmetryCodes::CONTINUOUS_Y
                } else {
                    SymmetryCodes::NONE
                },
                bbox: o.bbox,
            })
        })
        .collect();
    FrameRecord {
        dataset: "synthetic".into(),
        scene: format!("scene_{scene}"),
        frame: format!("{view:04}"),
        color_path: PathBuf::from(format!("<synthetic scene {scene} view {view}>")),
        width: frame.size.width,
        height: frame.size.height,
        rgb: frame.rgb.iter().flatten().copied().collect(),
        depth: Some(frame.depth.clone()),
        instances: frame
            .mask
            .iter()
            .map(|m| if *m == 255 { 0 } else { *m as u32 })
            .collect(),
        nocs: Some(frame.nocs.clone()),
        intrinsics: frame.intrinsics,
        objects,
    }
}

impl FrameSource for SyntheticSource {
    fn name(&self) -> String {
        "synthetic".into()
    }
    fn len(&self) -> usize {
        self.scenes * self.config.views
    }
    fn scene(&self, i: usize) -> String {
        format!("scene_{}", i / self.config.views)
    }
    fn load(&self, i: usize) -> Result<FrameRecord, DataError> {
        let (scene, view) = (i / self.config.views, i % self.config.views);
        Ok(synthetic_frame_record(
            &self.sample(scene).views[view],
            scene,
            view,
        ))
    }
    fn instances(&self, i: usize) -> Result<Vec<(String, u32)>, DataError> {
        let (scene, view) = (i / self.config.views, i % self.config.views);
        Ok(self.sample(scene).views[view]
            .objects
            .iter()
            .filter(|o| o.category_id.is_some())
            .map(|o| (o.model_name.clone(), o.instance_id as u32))
            .collect())
    }
    fn frame_key(&self, i: usize) -> Result<(String, String), DataError> {
        let (scene, view) = (i / self.config.views, i % self.config.views);
        Ok((format!("scene_{scene}"), format!("{view:04}")))
    }
    /// The procedural mesh, metric (mm) in the object frame of the annotations; continuous
    /// symmetry about y for the rotationally symmetric families (a mug's handle breaks it).
    fn object_model(
        &self,
        i: usize,
        key: &str,
    ) -> Result<Option<crate::formats::ObjectModel>, DataError> {
        let sample = self.sample(i / self.config.views);
        let Some(model) = sample.models.iter().find(|m| m.name == key) else {
            return Ok(None);
        };
        let mm = model.scale * 1000.0;
        let vertices: Vec<_> = model.mesh.positions.iter().map(|p| p * mm).collect();
        let mut info = crate::formats::ModelInfo::of_vertices(&vertices);
        if model.family.symmetry() == crate::categories::Symmetry::ContinuousY {
            info.symmetries_continuous
                .push((nalgebra::Vector3::y(), nalgebra::Vector3::zeros()));
        }
        Ok(Some(crate::formats::ObjectModel {
            vertices,
            faces: model.mesh.triangles.clone(),
            info,
        }))
    }
}

/// Several sources as one (frame indices concatenated; scenes prefixed by the source index so
/// groups never mix sources).
pub struct ConcatSource {
    sources: Vec<Arc<dyn FrameSource>>,
    offsets: Vec<usize>,
}

impl ConcatSource {
    /// Concatenates `sources` in order.
    pub fn new(sources: Vec<Arc<dyn FrameSource>>) -> Self {
        let mut offsets = Vec::with_capacity(sources.len());
        let mut total = 0;
        for s in &sources {
            offsets.push(total);
            total += s.len();
        }
        Self { sources, offsets }
    }

    /// `(source, local index)` of global frame `i`.
    pub fn locate(&self, i: usize) -> (usize, usize) {
        let s = self.offsets.partition_point(|o| *o <= i) - 1;
        (s, i - self.offsets[s])
    }
}

impl FrameSource for ConcatSource {
    fn name(&self) -> String {
        self.sources
            .iter()
            .map(|s| s.name())
            .collect::<Vec<_>>()
            .join("+")
    }
    fn len(&self) -> usize {
        self.sources.iter().map(|s| s.len()).sum()
    }
    fn scene(&self, i: usize) -> String {
        let (s, j) = self.locate(i);
        format!("{s}:{}", self.sources[s].scene(j))
    }
    fn load(&self, i: usize) -> Result<FrameRecord, DataError> {
        let (s, j) = self.locate(i);
        self.sources[s].load(j)
    }
    fn instances(&self, i: usize) -> Result<Vec<(String, u32)>, DataError> {
        let (s, j) = self.locate(i);
        self.sources[s].instances(j)
    }
    fn frame_key(&self, i: usize) -> Result<(String, String), DataError> {
        let (s, j) = self.locate(i);
        self.sources[s].frame_key(j)
    }
    fn object_model(
        &self,
        i: usize,
        key: &str,
    ) -> Result<Option<crate::formats::ObjectModel>, DataError> {
        let (s, j) = self.locate(i);
        self.sources[s].object_model(j, key)
    }
}
