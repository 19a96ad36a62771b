//! Writes synthetic samples in the NOCS REAL on-disk layout, so they go through the same
//! loader as the real dataset.
//!
//! ```text
//! ROOT/<split>/scene_<i>/<f:04>_color.png   8-bit RGB
//!                        <f:04>_depth.png   16-bit grey, millimetres, 0 = no depth
//!                        <f:04>_mask.png    8-bit grey, instance id, 255 = background
//!                        <f:04>_coord.png   8-bit RGB NOCS: R=(x+½)·255, G=(y+½)·255, B=(½−z)·255
//!                        <f:04>_meta.txt    "inst_id class_id model_name" (class 0 = distractor)
//!                        <f:04>_gt.json     exact ground truth (schema in docs/datasets.md)
//! ROOT/obj_models/<split>/<model_name>.txt  metric extents (m) of each model, one line
//! ROOT/obj_models/<split>/<model_name>.obj  the mesh in NOCS coordinates (unit diagonal), as
//!                                           NOCS ships its `*_norm.obj` models
//! ```

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use serde_json::json;
use thiserror::Error;

use super::scene::{Frame, MultiViewSample};

/// A file that could not be written.
#[derive(Debug, Error)]
pub enum WriteError {
    /// Creating or writing a file failed.
    #[error("cannot write {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    /// PNG encoding failed.
    #[error("cannot encode {path}: {source}")]
    Png {
        path: PathBuf,
        source: png::EncodingError,
    },
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> WriteError + '_ {
    move |source| WriteError::Io {
        path: path.to_path_buf(),
        source,
    }
}

fn write_png(
    path: &Path,
    width: usize,
    height: usize,
    colour: png::ColorType,
    depth: png::BitDepth,
    data: &[u8],
) -> Result<(), WriteError> {
    let file = File::create(path).map_err(io_err(path))?;
    let mut encoder = png::Encoder::new(BufWriter::new(file), width as u32, height as u32);
    encoder.set_color(colour);
    encoder.set_depth(depth);
    let png_err = |source| WriteError::Png {
        path: path.to_path_buf(),
        source,
    };
    let mut writer = encoder.write_header().map_err(png_err)?;
    writer.write_image_data(data).map_err(png_err)?;
    writer.finish().map_err(png_err)
}

fn write_text(path: &Path, text: &str) -> Result<(), WriteError> {
    let mut file = File::create(path).map_err(io_err(path))?;
    file.write_all(text.as_bytes()).map_err(io_err(path))
}

/// The NOCS `coord.png` byte of a coordinate in [−0.5, 0.5].
fn coord_byte(v: f32) -> u8 {
    (v.clamp(0.0, 1.0) * 255.0).round() as u8
}

/// Encodes a frame's NOCS map as NOCS's `coord.png` stores it (background = 0, 0, 0).
pub fn encode_coord(frame: &Frame) -> Vec<u8> {
    let mut out = Vec::with_capacity(frame.nocs.len() * 3);
    for (c, &m) in frame.nocs.iter().zip(&frame.mask) {
        if m == super::raster::BACKGROUND {
            out.extend([0, 0, 0]);
        } else {
            out.extend([
                coord_byte(c[0] + 0.5),
                coord_byte(c[1] + 0.5),
                coord_byte(0.5 - c[2]),
            ]);
        }
    }
    out
}

fn frame_json(frame: &Frame) -> serde_json::Value {
    let k = frame.intrinsics;
    let objects: Vec<_> = frame
        .objects
        .iter()
        .map(|o| {
            let m = o.pose.to_matrix4();
            let rows: Vec<Vec<f64>> = (0..4).map(|r| (0..4).map(|c| m[(r, c)]).collect()).collect();
            json!({
                "instance_id": o.instance_id,
                "class_id": o.category_id.unwrap_or(0),
                "class_name": o.family.name(),
                "model_name": o.model_name,
                "sRT": rows,
                "scale": o.pose.scale,
                "rotation": (0..3).map(|r| (0..3).map(|c| o.pose.rotation[(r, c)]).collect::<Vec<_>>()).collect::<Vec<_>>(),
                "translation": o.pose.translation.iter().collect::<Vec<_>>(),
                "nocs_size": o.nocs_extent.iter().collect::<Vec<_>>(),
                "metric_size": o.metric_size().iter().collect::<Vec<_>>(),
                "symmetric": o.symmetric,
                "handle_visibility": o.handle_visible as u8,
                "visible_pixels": o.visible_pixels,
                "silhouette_pixels": o.silhouette_pixels,
                "bbox_y1x1y2x2": o.bbox,
            })
        })
        .collect();
    let e = frame.camera_from_world.to_matrix4();
    json!({
        "width": frame.size.width,
        "height": frame.size.height,
        "intrinsics": {"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy},
        "camera_from_world": (0..4).map(|r| (0..4).map(|c| e[(r, c)]).collect::<Vec<_>>()).collect::<Vec<_>>(),
        "depth_unit": "mm",
        "objects": objects,
    })
}

/// Writes one sample as scene `scene_<index>` of `split` under `root`; returns the scene folder.
pub fn write_nocs_scene(
    root: &Path,
    split: &str,
    index: usize,
    sample: &MultiViewSample,
) -> Result<PathBuf, WriteError> {
    let scene_dir = root.join(split).join(format!("scene_{index}"));
    std::fs::create_dir_all(&scene_dir).map_err(io_err(&scene_dir))?;
    let models_dir = root.join("obj_models").join(split);
    std::fs::create_dir_all(&models_dir).map_err(io_err(&models_dir))?;
    for model in &sample.models {
        let extent = model.extent * model.scale;
        let path = models_dir.join(format!("{}.txt", model.name));
        write_text(&path, &format!("{} {} {}\n", extent.x, extent.y, extent.z))?;
        let mut obj = String::new();
        for p in &model.mesh.positions {
            obj += &format!("v {} {} {}\n", p.x, p.y, p.z);
        }
        for t in &model.mesh.triangles {
            obj += &format!("f {} {} {}\n", t[0] + 1, t[1] + 1, t[2] + 1);
        }
        write_text(&models_dir.join(format!("{}.obj", model.name)), &obj)?;
    }
    for (f, frame) in sample.views.iter().enumerate() {
        let (w, h) = (frame.size.width, frame.size.height);
        let base = scene_dir.join(format!("{f:04}"));
        let name = |suffix: &str| PathBuf::from(format!("{}_{suffix}", base.display()));
        let rgb: Vec<u8> = frame.rgb.iter().flatten().copied().collect();
        write_png(
            &name("color.png"),
            w,
            h,
            png::ColorType::Rgb,
            png::BitDepth::Eight,
            &rgb,
        )?;
        let depth: Vec<u8> = frame
            .depth
            .iter()
            .flat_map(|z| ((z * 1000.0).round().clamp(0.0, u16::MAX as f32) as u16).to_be_bytes())
            .collect();
        write_png(
            &name("depth.png"),
            w,
            h,
            png::ColorType::Grayscale,
            png::BitDepth::Sixteen,
            &depth,
        )?;
        write_png(
            &name("mask.png"),
            w,
            h,
            png::ColorType::Grayscale,
            png::BitDepth::Eight,
            &frame.mask,
        )?;
        write_png(
            &name("coord.png"),
            w,
            h,
            png::ColorType::Rgb,
            png::BitDepth::Eight,
            &encode_coord(frame),
        )?;
        let meta: String = frame
            .objects
            .iter()
            .map(|o| {
                format!(
                    "{} {} {}\n",
                    o.instance_id,
                    o.category_id.unwrap_or(0),
                    o.model_name
                )
            })
            .collect();
        write_text(&name("meta.txt"), &meta)?;
        let gt = serde_json::to_string_pretty(&frame_json(frame)).expect("ground truth serialises");
        write_text(&name("gt.json"), &gt)?;
    }
    Ok(scene_dir)
}
