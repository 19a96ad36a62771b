//! Data for OPT-Pose: the real dataset formats, the synthetic scene generator, object-centric
//! crops, pixel sampling and batching (docs/design.md §7).
//!
//! [`categories`] holds the category tables and their symmetries (the one source that loaders,
//! losses and evaluation import); [`record`] the frame record every reader produces; [`formats`]
//! the readers of NOCS, HouseCat6D, Omni6DPose, BOP and PLY/OBJ models, over [`pickle`] (a
//! pickle reader that executes nothing); [`synth`] the synthetic scene generator; [`crop`] the
//! object crops with their virtual camera; [`pipeline`] the frame sources, multi-view grouping,
//! the dataset, the prefetching loader and the batcher; [`vggt_input`] images as VGGT reads them
//! (docs/datasets.md).

pub mod categories;
pub mod crop;
pub mod formats;
pub mod pickle;
pub mod pipeline;
pub mod record;
pub mod synth;
pub mod vggt_input;

pub use categories::{Category, CategoryTable, HOUSECAT6D, NOCS, Symmetry};
pub use record::{FrameRecord, ObjectRecord};
