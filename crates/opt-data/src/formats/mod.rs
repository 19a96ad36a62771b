//! Readers of the real dataset formats (docs/design.md §7), each producing
//! [`crate::record::FrameRecord`]s and failing with a [`DataError`] that names the file.

pub mod bop;
mod error;
pub mod housecat6d;
pub mod image_io;
pub mod nocs;
pub mod obj;
pub mod omni6dpose;
mod pickle_fields;
pub mod ply;
mod source;

pub use bop::{BopScene, BopScenes, ModelInfo, ObjectModel, read_models_info};
pub use error::DataError;
pub use housecat6d::{HouseCat6dDataset, HouseCatFrameId};
pub use image_io::{decode_coord, read_gray16, read_mask8, read_rgb8};
pub use nocs::{NocsDataset, NocsFrameId, NocsSource};
pub use obj::{model_file, read_mesh, read_obj};
pub use omni6dpose::{Omni6dPoseDataset, OmniSubset, bbox_of};
pub use ply::{Mesh, read_ply};
pub use source::{ConcatSource, FrameSource};
