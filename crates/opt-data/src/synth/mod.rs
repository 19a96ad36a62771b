//! The synthetic scene generator: procedural objects of the NOCS categories rendered by a
//! software rasteriser with exact depth, masks and NOCS maps, in memory or in the NOCS REAL
//! on-disk layout. Deterministic: the same seed gives the same bytes.

mod families;
mod mesh;
mod raster;
mod scene;
mod source;
mod writer;

pub use families::{Family, Material, ObjectModel, Pattern, sample_model};
pub use mesh::Mesh;
pub use raster::{
    BACKGROUND, Backdrop, Light, NEAR_PLANE, RenderObject, RenderOutput, TablePlane, render,
};
pub use scene::{
    Frame, MultiViewSample, ObjectAnnotation, SensorEffects, SynthConfig, generate_sample,
};
pub use source::{SyntheticSource, synthetic_frame_record};
pub use writer::{WriteError, encode_coord, write_nocs_scene};
