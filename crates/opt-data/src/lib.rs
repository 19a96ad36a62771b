//! Data for OPT-Pose: the real dataset formats, the synthetic scene generator, object-centric
//! crops, pixel sampling and batching (docs/design.md §7).
//!
//! Present so far: [`categories`], the category tables and their symmetries — the single
//! source of truth that loaders, losses configuration and evaluation import. Loaders and the
//! synthetic generator are added by their issues.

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
