//! Synthetic scenes generated on the fly as a [`FrameSource`].

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Arc;

use opt_geometry::SymmetryCodes;

use crate::formats::{DataError, FrameSource};
use crate::record::FrameRecord;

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
            self.seed.wrapping_add(scene as u64),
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
