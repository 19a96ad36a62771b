//! `opt infer`: run a trained OPT-Pose on S views of one object and write what it predicts —
//! per-frame absolute pose (R, t, size), cameras, relative poses between the frames and the
//! metric scale — as JSON, with PNG overlays (projected 3-D box and axes) and optional PLY point
//! maps.

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail, ensure};
use burn::data::dataloader::batcher::Batcher;
use burn::tensor::{Device, Tensor};
use clap::Args;
use image::{Rgb, RgbImage};
use nalgebra::{Matrix3, Vector3};
use opt_data::crop::{CropConfig, ObjectCrop, crop_object};
use opt_data::formats::image_io::{read_gray16, read_mask8, read_rgb8};
use opt_data::pipeline::{MultiViewItem, OptPoseBatch, OptPoseBatcher};
use opt_data::{FrameRecord, ObjectRecord};
use opt_geometry::sampling::sample_mask_pixels;
use opt_geometry::{Intrinsics, Sa3, SymmetryCodes};
use opt_model::opt_pose::{ForwardMode, OptPoseOutput, PointSource};
use opt_train::plots::{draw_text, line};
use opt_train::{model_input, predicted_sa3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde_json::json;

use opt_train::load_model;
use opt_train::relative::{RelativeRoute, SensorViews, relative_poses_by_route};

#[derive(Args, Debug)]
pub struct InferArgs {
    /// Checkpoint folder, run folder (its last checkpoint), or a reference state dict
    /// (`.pt`, `.pth`, `.safetensors`).
    #[arg(long)]
    checkpoint: PathBuf,
    /// With a reference state dict: the run configuration whose `[model]` and `[data]` describe
    /// it (the paper's, configs/housecat6d.toml, when omitted).
    #[arg(long)]
    config: Option<PathBuf>,
    /// The views of one object (frame 0 first).
    #[arg(long, num_args = 1.., required = true)]
    images: Vec<PathBuf>,
    /// Depth images (16-bit PNG), one per view; required by sensor-depth checkpoints.
    #[arg(long, num_args = 1..)]
    depth: Vec<PathBuf>,
    /// Units of the depth PNGs per metre (1000: millimetres).
    #[arg(long, default_value_t = 1000.0, value_parser = positive_number)]
    depth_scale: f64,
    /// Object masks (8-bit PNG), one per view; without them the whole image is the object.
    #[arg(long, num_args = 1..)]
    mask: Vec<PathBuf>,
    /// The object's id in the masks (default: every pixel that is neither 0 nor 255).
    #[arg(long)]
    instance: Option<u8>,
    /// Known intrinsics of every view; without them the model's predicted field of view is used.
    #[arg(long, value_name = "FX,FY,CX,CY")]
    intrinsics: Option<String>,
    /// Output folder: result.json, overlay_<i>.png (and points_<i>.ply with --ply).
    #[arg(long)]
    out: PathBuf,
    /// Also write each view's point map (object pixels, frame 0's camera frame) as PLY.
    #[arg(long)]
    ply: bool,
    /// The relative pose reported first: `point_map`, `canonical`, `canonical_composed`,
    /// `pose_head` or `auto` (every route is in `result.json`; without depth only the pose
    /// head's).
    #[arg(long, default_value = "auto")]
    route: RelativeRoute,
}

/// A finite number above zero (clap value parser).
fn positive_number(text: &str) -> std::result::Result<f64, String> {
    match text.parse::<f64>() {
        Ok(v) if v.is_finite() && v > 0.0 => Ok(v),
        _ => Err(format!("expected a finite number above 0, got '{text}'")),
    }
}

fn parse_intrinsics(text: &str) -> Result<[f64; 4]> {
    let v: Vec<f64> = text
        .split(',')
        .map(|s| s.trim().parse::<f64>())
        .collect::<std::result::Result<_, _>>()
        .with_context(|| format!("--intrinsics '{text}': expected FX,FY,CX,CY numbers"))?;
    ensure!(
        v.len() == 4,
        "--intrinsics '{text}': expected 4 numbers, got {}",
        v.len()
    );
    Ok([v[0], v[1], v[2], v[3]])
}

/// One view read from disk and cropped around the object.
struct View {
    path: PathBuf,
    rgb: RgbImage,
    crop: ObjectCrop,
}

/// The object's pixels must have sensor depth: none is an error (a pose from no depth would be
/// made up), under a quarter a warning.
fn check_object_depth(path: &std::path::Path, depth: &[f32], object: &[u32]) -> Result<()> {
    let pixels = object.iter().filter(|&&o| o == 1).count();
    let with_depth = depth
        .iter()
        .zip(object)
        .filter(|&(&d, &o)| o == 1 && d > 0.0 && d.is_finite())
        .count();
    ensure!(
        with_depth > 0,
        "{}: no depth on any of the object's {pixels} pixels (all zero): the sensor saw \
         nothing there, so no metric pose can be computed from it",
        path.display()
    );
    if with_depth * 4 < pixels {
        eprintln!(
            "warning: {}: only {with_depth} of the object's {pixels} pixels have depth; the \
             pose rests on them",
            path.display()
        );
    }
    Ok(())
}

fn load_view(args: &InferArgs, i: usize, crop_config: &CropConfig) -> Result<View> {
    let path = &args.images[i];
    let (w, h, rgb) = read_rgb8(path).with_context(|| format!("reading {}", path.display()))?;
    let depth = match args.depth.get(i) {
        Some(p) => {
            let (dw, dh, d) = read_gray16(p).with_context(|| format!("reading {}", p.display()))?;
            ensure!(
                (dw, dh) == (w, h),
                "{}: {dw}×{dh}, but {} is {w}×{h}",
                p.display(),
                path.display()
            );
            Some(
                d.iter()
                    .map(|&v| (v as f64 / args.depth_scale) as f32)
                    .collect::<Vec<f32>>(),
            )
        }
        None => None,
    };
    let instances: Vec<u32> = match args.mask.get(i) {
        Some(p) => {
            let (mw, mh, m) = read_mask8(p).with_context(|| format!("reading {}", p.display()))?;
            ensure!(
                (mw, mh) == (w, h),
                "{}: {mw}×{mh}, but {} is {w}×{h}",
                p.display(),
                path.display()
            );
            let object: Vec<u32> = m
                .iter()
                .map(|&v| match args.instance {
                    Some(id) => u32::from(v == id),
                    None => u32::from(v != 0 && v != 255),
                })
                .collect();
            ensure!(
                object.contains(&1),
                "{}: no object pixel{}",
                p.display(),
                args.instance
                    .map(|id| format!(" with id {id}"))
                    .unwrap_or_default()
            );
            object
        }
        None => vec![1; w * h],
    };
    if let (Some(d), Some(p)) = (&depth, args.depth.get(i)) {
        check_object_depth(p, d, &instances)?;
    }
    let intrinsics = match &args.intrinsics {
        Some(text) => {
            let [fx, fy, cx, cy] = parse_intrinsics(text)?;
            Intrinsics::new(fx, fy, cx, cy).with_context(|| format!("--intrinsics '{text}'"))?
        }
        // Only places the crop; the model's predicted field of view is used instead.
        None => Intrinsics::new(
            w.max(h) as f64,
            w.max(h) as f64,
            w as f64 / 2.0,
            h as f64 / 2.0,
        )?,
    };
    let object = ObjectRecord {
        instance_id: 1,
        class_id: 0,
        class_name: "object".into(),
        instance_key: "object".into(),
        rotation: Matrix3::identity(),
        translation: Vector3::zeros(),
        size: Vector3::new(1.0, 1.0, 1.0),
        nocs_scale: 1.0,
        symmetry: SymmetryCodes::NONE,
        bbox: None,
    };
    let frame = FrameRecord {
        dataset: "infer".into(),
        scene: String::new(),
        frame: i.to_string(),
        color_path: path.clone(),
        width: w,
        height: h,
        rgb: rgb.clone(),
        depth,
        instances,
        nocs: None,
        intrinsics,
        objects: vec![object.clone()],
    };
    let crop = crop_object(&frame, &object, crop_config)
        .with_context(|| format!("cropping the object in {}", path.display()))?;
    let image = RgbImage::from_raw(w as u32, h as u32, rgb).context("image buffer")?;
    Ok(View {
        path: path.clone(),
        rgb: image,
        crop,
    })
}

fn host(t: Tensor<4>) -> Vec<f64> {
    t.into_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .expect("f32 tensor")
        .into_iter()
        .map(f64::from)
        .collect()
}

fn mat3_json(m: &Matrix3<f64>) -> serde_json::Value {
    json!(
        (0..3)
            .map(|r| (0..3).map(|c| m[(r, c)]).collect::<Vec<_>>())
            .collect::<Vec<_>>()
    )
}

fn vec3_json(v: &Vector3<f64>) -> serde_json::Value {
    json!([v.x, v.y, v.z])
}

/// The 3-D box and axes of `pose`, projected with `k`, drawn on `img`.
fn draw_pose(img: &mut RgbImage, pose: &Sa3, k: &Intrinsics) {
    let corner = |sx: f64, sy: f64, sz: f64| {
        pose.rotation * Vector3::new(sx * pose.size.x, sy * pose.size.y, sz * pose.size.z) / 2.0
            + pose.translation
    };
    let project = |p: Vector3<f64>| {
        k.project(&p)
            .map(|(u, v)| (u.round() as i64, v.round() as i64))
    };
    let signs = [-1.0, 1.0];
    let mut corners = Vec::new();
    for &x in &signs {
        for &y in &signs {
            for &z in &signs {
                corners.push(project(corner(x, y, z)));
            }
        }
    }
    let edges = Rgb([250, 210, 30]);
    for a in 0..8usize {
        for b in a + 1..8 {
            // Edges join corners that differ in one coordinate.
            if (a ^ b).count_ones() == 1
                && let (Some(p), Some(q)) = (corners[a], corners[b])
            {
                thick_line(img, p, q, edges);
            }
        }
    }
    let centre = project(pose.translation);
    for (axis, colour) in [
        (0, Rgb([230, 30, 30])),
        (1, Rgb([30, 200, 30])),
        (2, Rgb([40, 80, 240])),
    ] {
        let mut d = Vector3::zeros();
        d[axis] = 0.5 * pose.size.max();
        if let (Some(c), Some(e)) = (centre, project(pose.translation + pose.rotation * d)) {
            thick_line(img, c, e, colour);
        }
    }
}

fn thick_line(img: &mut RgbImage, a: (i64, i64), b: (i64, i64), c: Rgb<u8>) {
    for (dx, dy) in [(0, 0), (1, 0), (0, 1)] {
        line(img, (a.0 + dx, a.1 + dy), (b.0 + dx, b.1 + dy), c);
    }
}

fn write_ply(path: &Path, points: &[(Vector3<f64>, [u8; 3])]) -> Result<()> {
    let tmp = path.with_extension("ply.tmp");
    let mut f = std::io::BufWriter::new(
        std::fs::File::create(&tmp).with_context(|| format!("creating {}", tmp.display()))?,
    );
    writeln!(
        f,
        "ply\nformat ascii 1.0\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nend_header",
        points.len()
    )?;
    for (p, c) in points {
        writeln!(f, "{} {} {} {} {} {}", p.x, p.y, p.z, c[0], c[1], c[2])?;
    }
    f.flush()?;
    drop(f);
    std::fs::rename(&tmp, path).with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

pub fn run(args: InferArgs, device: &Device) -> Result<()> {
    let n = args.images.len();
    ensure!(
        args.depth.is_empty() || args.depth.len() == n,
        "{} depth images for {n} views",
        args.depth.len()
    );
    ensure!(
        args.mask.is_empty() || args.mask.len() == n,
        "{} masks for {n} views",
        args.mask.len()
    );
    let dir = args.checkpoint.clone();
    let (config, mcfg, model) = load_model(&args.checkpoint, args.config.as_deref(), device)?;
    if mcfg.point_source == PointSource::SensorDepth && args.depth.is_empty() {
        bail!(
            "{}: this checkpoint reads sensor depth (model.point_source = \"sensor_depth\"): give --depth for every view",
            dir.display()
        );
    }
    if mcfg.point_source == PointSource::SensorDepth && args.intrinsics.is_none() {
        bail!(
            "{}: this checkpoint back-projects sensor depth with the camera: give --intrinsics FX,FY,CX,CY",
            dir.display()
        );
    }
    let crop_config = opt_train::crop_config(&config);
    let views: Vec<View> = (0..n)
        .map(|i| load_view(&args, i, &crop_config))
        .collect::<Result<_>>()?;
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let item = MultiViewItem {
        choose: views
            .iter()
            .map(|v| sample_mask_pixels(&v.crop.mask, config.data.points, &mut rng))
            .collect(),
        views: views.iter().map(|v| v.crop.clone()).collect(),
        instance_key: "object".into(),
        category: "object".into(),
        files: args.images.clone(),
    };
    let batch = OptPoseBatcher.batch(vec![item], device);
    let mut input = model_input(&batch);
    if args.intrinsics.is_none() {
        input.intrinsics = None;
    }
    if args.depth.is_empty() {
        input.sensor_depth = None;
    }
    let out = model.forward(input, ForwardMode::Eval { seed: 0 });
    let poses = predicted_sa3(&out, mcfg.point_source);
    let crop_k = host(out.geometry.intrinsics.clone());
    let extrinsics = host(out.geometry.extrinsics.clone());
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;

    let side = config.data.image_size;
    let points = args
        .ply
        .then(|| host(out.geometry.world_points.clone().flatten::<4>(0, 1)));
    let writer = FrameWriter {
        args: &args,
        side,
        crop_k: &crop_k,
        extrinsics: &extrinsics,
        points: points.as_deref(),
    };
    let frames = views
        .iter()
        .enumerate()
        .map(|(i, view)| writer.write(i, view, &poses[i]))
        .collect::<Result<Vec<_>>>()?;
    let relative = relative_poses_json(&args, &out, &batch, mcfg.point_source);
    let result = json!({
        "checkpoint": dir.display().to_string(),
        "point_source": format!("{:?}", mcfg.point_source),
        "units": if mcfg.point_source == PointSource::SensorDepth || out.metric_scale().is_some() { "metres" } else { "normalised" },
        "metric_scale": out.metric_scale().and_then(|s| s.first().copied()),
        "frames": frames,
        "relative_poses": relative,
    });
    let path = args.out.join("result.json");
    std::fs::write(&path, serde_json::to_string_pretty(&result)?)
        .with_context(|| format!("writing {}", path.display()))?;
    println!("{}", path.display());
    Ok(())
}

/// Writes one view's results (its overlay and point cloud) and returns its JSON entry: the pose,
/// the camera in source pixels (given or predicted intrinsics, extrinsics from frame 0) and the
/// crop window.
struct FrameWriter<'a> {
    args: &'a InferArgs,
    /// Crop side (pixels).
    side: usize,
    /// The model's crop intrinsics, 9 per view.
    crop_k: &'a [f64],
    /// The model's extrinsics, 12 per view.
    extrinsics: &'a [f64],
    /// The point map, 3 per pixel per view, when `--ply`.
    points: Option<&'a [f64]>,
}

impl FrameWriter<'_> {
    fn write(&self, i: usize, view: &View, pose: &Sa3) -> Result<serde_json::Value> {
        let (args, side) = (self.args, self.side);
        // The crop camera is the source camera scaled and shifted: back to source pixels.
        let [x0, y0, window] = view.crop.window;
        let r = window / side as f64;
        let kk = &self.crop_k[i * 9..i * 9 + 9];
        let predicted = Intrinsics::new(kk[0] * r, kk[4] * r, kk[2] * r + x0, kk[5] * r + y0)
            .with_context(|| {
                format!(
                    "the model's predicted camera for {} is degenerate (an untrained camera head?): give --intrinsics FX,FY,CX,CY",
                    view.path.display()
                )
            })?;
        let (k, k_source) = match &args.intrinsics {
            Some(text) => {
                let [fx, fy, cx, cy] = parse_intrinsics(text)?;
                (Intrinsics::new(fx, fy, cx, cy)?, "given")
            }
            None => (predicted, "predicted"),
        };
        let mut overlay = view.rgb.clone();
        draw_pose(&mut overlay, pose, &k);
        draw_text(
            &mut overlay,
            6,
            6,
            &format!("view {i}"),
            Rgb([255, 255, 255]),
        );
        let overlay_path = args.out.join(format!("overlay_{i}.png"));
        overlay
            .save(&overlay_path)
            .with_context(|| format!("writing {}", overlay_path.display()))?;
        let e = &self.extrinsics[i * 12..i * 12 + 12];
        let mut frame = json!({
            "image": view.path.display().to_string(),
            "pose": {
                "rotation": mat3_json(&pose.rotation),
                "translation": vec3_json(&pose.translation),
                "size": vec3_json(&pose.size),
            },
            "camera": {
                "intrinsics": {"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy, "source": k_source},
                "predicted_intrinsics": {"fx": predicted.fx, "fy": predicted.fy, "cx": predicted.cx, "cy": predicted.cy},
                "extrinsics_from_frame0": (0..3).map(|a| e[a * 4..a * 4 + 4].to_vec()).collect::<Vec<_>>(),
            },
            "crop_window": {"x0": x0, "y0": y0, "side": window},
            "overlay": overlay_path.display().to_string(),
        });
        if let Some(points) = self.points {
            let hw = side * side;
            let mut cloud = Vec::new();
            for p in 0..hw {
                if view.crop.mask[p] {
                    let o = (i * hw + p) * 3;
                    let c = [0, 1, 2].map(|j| (view.crop.rgb[p * 3 + j] * 255.0).round() as u8);
                    cloud.push((Vector3::new(points[o], points[o + 1], points[o + 2]), c));
                }
            }
            let ply = args.out.join(format!("points_{i}.ply"));
            write_ply(&ply, &cloud)?;
            frame["point_map"] = json!(ply.display().to_string());
        }
        Ok(frame)
    }
}

/// The relative pose of the object between frame 0 and every frame s by every route
/// (`opt_train::relative`; the object is unknown, so no symmetry is assumed): `--route`'s as
/// `rotation`/`translation`, all of them under `routes`. Without depth only the pose head's
/// route (the rigid part of T_s · T_0⁻¹ of the absolute poses).
fn relative_poses_json(
    args: &InferArgs,
    out: &OptPoseOutput,
    batch: &OptPoseBatch,
    point_source: PointSource,
) -> Vec<serde_json::Value> {
    let symmetry = vec![opt_geometry::SymmetryCodes::NONE];
    let sensor = (!args.depth.is_empty()).then(|| SensorViews {
        depth: batch.depth.clone(),
        intrinsics: batch.intrinsics.clone(),
        masks: batch.masks.clone(),
        symmetry: &symmetry,
    });
    let routes = relative_poses_by_route(out, sensor.as_ref(), point_source);
    let pose_json = |p: &Option<opt_geometry::Se3>| match p {
        Some(p) => {
            json!({"rotation": mat3_json(&p.rotation), "translation": vec3_json(&p.translation)})
        }
        None => serde_json::Value::Null,
    };
    routes[0]
        .iter()
        .enumerate()
        .map(|(f, by_route)| {
            let all: serde_json::Map<String, serde_json::Value> = by_route
                .iter()
                .map(|(route, pose)| (route.name().to_string(), pose_json(pose)))
                .collect();
            let (route, pose) = by_route
                .iter()
                .find(|(route, pose)| *route == args.route && pose.is_some())
                .or_else(|| {
                    by_route
                        .iter()
                        .find(|(route, _)| *route == RelativeRoute::Auto)
                })
                .expect("auto is always there");
            let mut line = json!({"from": 0, "to": f + 1, "route": route.name(), "routes": all});
            if let Some(p) = pose {
                line["rotation"] = mat3_json(&p.rotation);
                line["translation"] = vec3_json(&p.translation);
            }
            line
        })
        .collect()
}
