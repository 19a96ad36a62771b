//! [`FrameSource`]: the frames of one dataset, as the pipeline reads them; each format (and the
//! synthetic generator) implements it in its own file, and [`ConcatSource`] joins several.

use std::sync::Arc;

use super::{DataError, ObjectModel};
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
    fn object_model(&self, i: usize, key: &str) -> Result<Option<ObjectModel>, DataError> {
        let _ = (i, key);
        Ok(None)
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
    fn object_model(&self, i: usize, key: &str) -> Result<Option<ObjectModel>, DataError> {
        let (s, j) = self.locate(i);
        self.sources[s].object_model(j, key)
    }
}
