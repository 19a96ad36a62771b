//! Multi-view synthetic samples: one object instance (plus distractors) on a table, seen by
//! `S` cameras around it, with exact absolute poses, relative poses and point maps.

use nalgebra::{Matrix3, Vector3};
use opt_geometry::{ImageSize, Intrinsics, Se3, Sim3, rotation::rotation_about_y};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::families::{Family, ObjectModel, sample_model};
use super::raster::{Backdrop, Light, RenderObject, RenderOutput, TablePlane, render};
use crate::categories::Symmetry;

/// Sensor imperfections applied after rendering (all off by default: exact ground truth).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SensorEffects {
    /// Standard deviation of depth noise at 1 m (m); it grows with z² as for stereo sensors.
    pub depth_noise_at_1m: f64,
    /// Drop depth where |cos(normal, ray)| is below this (holes at grazing angles); 0 = none.
    pub grazing_cosine: f64,
    /// Maximum relative brightness/contrast jitter of the colour image (0 = none).
    pub colour_jitter: f64,
}

impl Default for SensorEffects {
    fn default() -> Self {
        Self {
            depth_noise_at_1m: 0.0,
            grazing_cosine: 0.0,
            colour_jitter: 0.0,
        }
    }
}

/// Settings of the generator.
#[derive(Debug, Clone, PartialEq)]
pub struct SynthConfig {
    /// Image size of every view.
    pub size: ImageSize,
    /// Views per sample (S).
    pub views: usize,
    /// Distractor boxes around the object.
    pub distractors: usize,
    /// Families the target object is drawn from.
    pub families: Vec<Family>,
    /// Relative frequency of each family (same length as `families`); empty: uniform.
    pub family_weights: Vec<f64>,
    /// Range of the horizontal field of view (degrees).
    pub fov_deg: (f64, f64),
    /// Whether each view draws its own intrinsics (camera-agnostic training) or all share one.
    pub per_view_intrinsics: bool,
    /// Camera elevation above the table (degrees).
    pub elevation_deg: (f64, f64),
    /// Largest azimuth of a view about the object from view 0's (degrees; views after the first
    /// draw theirs uniformly within ± this of view 0's); `None`: every view's azimuth is
    /// independent (pairs turn ~90° about the vertical on average).
    pub view_turn_deg: Option<f64>,
    /// Camera distance as a multiple of the object's NOCS scale.
    pub distance_factor: (f64, f64),
    /// Draw a textured table the object stands on.
    pub table: bool,
    /// Sensor effects.
    pub sensor: SensorEffects,
}

impl Default for SynthConfig {
    fn default() -> Self {
        Self {
            size: ImageSize::new(480, 640),
            views: 2,
            distractors: 2,
            families: Family::CATEGORIES.to_vec(),
            family_weights: Vec::new(),
            fov_deg: (50.0, 70.0),
            per_view_intrinsics: true,
            elevation_deg: (10.0, 60.0),
            view_turn_deg: None,
            distance_factor: (2.5, 4.0),
            table: true,
            sensor: SensorEffects::default(),
        }
    }
}

/// Ground truth of one object in one view.
#[derive(Debug, Clone, PartialEq)]
pub struct ObjectAnnotation {
    /// Value of the object in the instance mask (1-based; NOCS meta `inst_id`).
    pub instance_id: u8,
    /// Family.
    pub family: Family,
    /// NOCS class id, `None` for distractors (class 0 in meta files).
    pub category_id: Option<u32>,
    /// Model name (meta files, `obj_models`).
    pub model_name: String,
    /// NOCS → camera: `X = s R C + t` (the NOCS `sRT`).
    pub pose: Sim3,
    /// Canonical box extent (unit diagonal): NOCS `scales`/`size`.
    pub nocs_extent: Vector3<f64>,
    /// Whether the object is symmetric about y in this view (mugs: handle hidden).
    pub symmetric: bool,
    /// Mugs: whether the handle is visible in this view (true for every other family, as
    /// the NOCS annotations do).
    pub handle_visible: bool,
    /// Visible pixels (in the instance mask).
    pub visible_pixels: usize,
    /// Pixels the object would cover without occluders.
    pub silhouette_pixels: usize,
    /// Visible-mask bounding box `[y1, x1, y2, x2]`, exclusive end (NOCS `extract_bboxes`);
    /// `None` when the object is not visible.
    pub bbox: Option<[u32; 4]>,
}

impl ObjectAnnotation {
    /// The metric per-axis size (m): `s · extent`.
    pub fn metric_size(&self) -> Vector3<f64> {
        self.nocs_extent * self.pose.scale
    }

    /// Fraction of the silhouette that is visible.
    pub fn visibility(&self) -> f64 {
        if self.silhouette_pixels == 0 {
            0.0
        } else {
            self.visible_pixels as f64 / self.silhouette_pixels as f64
        }
    }
}

/// One rendered view with everything a real dataset frame provides.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    /// Image size.
    pub size: ImageSize,
    /// Intrinsics of this view.
    pub intrinsics: Intrinsics,
    /// Camera-from-world extrinsics (world = the target object's table frame).
    pub camera_from_world: Se3,
    /// 8-bit RGB, row-major.
    pub rgb: Vec<[u8; 3]>,
    /// Metric depth (m), 0 = no depth.
    pub depth: Vec<f32>,
    /// Instance ids, 255 = background.
    pub mask: Vec<u8>,
    /// NOCS coordinates in [−0.5, 0.5]³ where `mask` is an object, zeros elsewhere.
    pub nocs: Vec<[f32; 3]>,
    /// Per-object ground truth, target first.
    pub objects: Vec<ObjectAnnotation>,
}

/// S views of the same object instance.
#[derive(Debug, Clone, PartialEq)]
pub struct MultiViewSample {
    /// The instance models, target first, then distractors.
    pub models: Vec<ObjectModel>,
    /// NOCS → world pose of each model.
    pub world_poses: Vec<Sim3>,
    /// The views.
    pub views: Vec<Frame>,
}

impl MultiViewSample {
    /// Rigid motion from camera `from` to camera `to`: `T_to · T_from⁻¹` (the relative pose of
    /// the static scene between the two views).
    pub fn relative_pose(&self, from: usize, to: usize) -> Se3 {
        self.views[to].camera_from_world * self.views[from].camera_from_world.inverse()
    }

    /// The point map of view `k` in the first camera's frame: its back-projected depth moved
    /// by the relative pose, `None` where there is no depth.
    pub fn point_map_in_first_camera(&self, k: usize) -> Vec<Option<Vector3<f64>>> {
        let frame = &self.views[k];
        let to_first = self.relative_pose(k, 0);
        let w = frame.size.width;
        frame
            .depth
            .iter()
            .enumerate()
            .map(|(i, &z)| {
                (z > 0.0).then(|| {
                    to_first.apply(&frame.intrinsics.unproject(
                        (i % w) as f64,
                        (i / w) as f64,
                        z as f64,
                    ))
                })
            })
            .collect()
    }
}

fn look_at(eye: Vector3<f64>, target: Vector3<f64>, up: Vector3<f64>) -> Se3 {
    let forward = (target - eye).normalize();
    let right = forward.cross(&up).normalize();
    let down = forward.cross(&right);
    let rotation = Matrix3::from_rows(&[right.transpose(), down.transpose(), forward.transpose()]);
    Se3::new(rotation, -(rotation * eye))
}

fn grey(rng: &mut ChaCha8Rng, lo: f32, hi: f32) -> [f32; 3] {
    let g = rng.random_range(lo..hi);
    let tint = [
        rng.random_range(-0.05f32..0.05),
        rng.random_range(-0.05f32..0.05),
        rng.random_range(-0.05f32..0.05),
    ];
    [g + tint[0], g + tint[1], g + tint[2]]
}

fn normal_sample(rng: &mut ChaCha8Rng) -> f64 {
    // Box–Muller; rand 0.9's core has no normal distribution.
    let u1: f64 = rng.random_range(f64::EPSILON..1.0);
    let u2: f64 = rng.random_range(0.0..1.0);
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// Generates one multi-view sample deterministically from `seed`.
///
/// World frame: y up (the table normal), origin at the target object's centre. The target
/// stands on the table with a random yaw; distractor boxes stand around it; every camera looks
/// at the target from a random elevation, azimuth and distance.
pub fn generate_sample(config: &SynthConfig, seed: u64) -> MultiViewSample {
    assert!(config.views > 0, "a sample needs at least one view");
    assert!(!config.families.is_empty(), "no object family to draw from");
    assert!(
        config.distractors < 250,
        "at most 249 distractors fit the 8-bit instance mask"
    );
    // Every draw comes from this one stream, in a fixed order: the scene is a function of the
    // seed (the sensor effects draw from their own stream, `apply_sensor`).
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let family = draw_family(config, &mut rng);
    let (models, world_poses, table_y) = place_objects(config, family, &mut rng);
    let shared_fov = rng.random_range(config.fov_deg.0..=config.fov_deg.1);
    let table_colours = [grey(&mut rng, 0.3, 0.6), grey(&mut rng, 0.3, 0.6)];
    let table_cell = rng.random_range(0.03..0.12);
    let backdrop = Backdrop {
        stripe: rng.random_range(16..64),
        colours: [grey(&mut rng, 0.1, 0.9), grey(&mut rng, 0.1, 0.9)],
    };
    let mut views = Vec::with_capacity(config.views);
    let mut first_azimuth = None;
    for view in 0..config.views {
        let camera = draw_camera(
            config,
            shared_fov,
            models[0].scale,
            &mut first_azimuth,
            &mut rng,
        );
        let camera_from_world = camera.camera_from_world;
        let camera_poses: Vec<Sim3> = world_poses
            .iter()
            .map(|p| camera_from_world.to_sim3() * *p)
            .collect();
        let objects: Vec<RenderObject<'_>> = models
            .iter()
            .zip(&camera_poses)
            .enumerate()
            .map(|(k, (model, pose))| RenderObject {
                model,
                pose: *pose,
                instance_id: (k + 1) as u8,
            })
            .collect();
        let table = config.table.then(|| {
            let up = Vector3::y();
            let normal = camera_from_world.rotation * up;
            let origin = camera_from_world.apply(&Vector3::new(0.0, table_y, 0.0));
            TablePlane {
                normal,
                offset: normal.dot(&origin),
                axes: [
                    camera_from_world.rotation * Vector3::x(),
                    camera_from_world.rotation * Vector3::z(),
                ],
                origin,
                cell: table_cell,
                colours: table_colours,
                max_depth: 3.0,
            }
        });
        let out = render(
            &objects,
            &camera.intrinsics,
            config.size,
            &camera.light,
            table.as_ref(),
            &backdrop,
        );
        let annotations = annotate(&models, &camera_poses, &out, config.size.width);
        let (depth, rgb) = apply_sensor(
            &config.sensor,
            seed,
            view,
            out.depth,
            out.rgb,
            &out.view_cosine,
        );
        views.push(Frame {
            size: config.size,
            intrinsics: camera.intrinsics,
            camera_from_world,
            rgb,
            depth,
            mask: out.instance,
            nocs: out.nocs,
            objects: annotations,
        });
    }
    MultiViewSample {
        models,
        world_poses,
        views,
    }
}

/// The target's family: by `config.family_weights` when it has one weight per family, else
/// uniform.
fn draw_family(config: &SynthConfig, rng: &mut ChaCha8Rng) -> Family {
    if config.family_weights.len() == config.families.len() {
        let total: f64 = config.family_weights.iter().sum();
        let mut x = rng.random::<f64>() * total;
        let at = config
            .family_weights
            .iter()
            .position(|w| {
                x -= w;
                x <= 0.0
            })
            .unwrap_or(config.families.len() - 1);
        config.families[at]
    } else {
        config.families[rng.random_range(0..config.families.len())]
    }
}

/// The target (model 0, at the world origin with a random yaw, its bottom on the table) and
/// the distractor boxes around it: models, world poses and the table's height.
fn place_objects(
    config: &SynthConfig,
    family: Family,
    rng: &mut ChaCha8Rng,
) -> (Vec<ObjectModel>, Vec<Sim3>, f64) {
    let target = sample_model(family, rng);
    // Canonical y is up; NOCS y points up as well, while world y is up: the object's canonical
    // frame maps to world by a yaw about y. Its bottom touches the table.
    let half_height = target.extent.y * target.scale / 2.0;
    let table_y = -half_height;
    let mut models = vec![target];
    let mut world_poses = vec![Sim3::new(
        rotation_about_y(rng.random_range(0.0..std::f64::consts::TAU)),
        Vector3::zeros(),
        models[0].scale,
    )];
    for _ in 0..config.distractors {
        let m = sample_model(Family::Box, rng);
        let ring = models[0].scale * rng.random_range(0.7..1.4) + m.scale * 0.5;
        let a = rng.random_range(0.0..std::f64::consts::TAU);
        let y = table_y + m.extent.y * m.scale / 2.0;
        world_poses.push(Sim3::new(
            rotation_about_y(rng.random_range(0.0..std::f64::consts::TAU)),
            Vector3::new(ring * a.cos(), y, ring * a.sin()),
            m.scale,
        ));
        models.push(m);
    }
    (models, world_poses, table_y)
}

/// One view's camera and light.
struct ViewCamera {
    intrinsics: Intrinsics,
    camera_from_world: Se3,
    light: Light,
}

/// A camera looking at the target (of scale `target_scale`): intrinsics (the shared field of
/// view unless `per_view_intrinsics`), elevation, azimuth (within `view_turn_deg` of the first
/// view's when set), distance and a light fixed to it.
fn draw_camera(
    config: &SynthConfig,
    shared_fov: f64,
    target_scale: f64,
    first_azimuth: &mut Option<f64>,
    rng: &mut ChaCha8Rng,
) -> ViewCamera {
    let per_view = config.per_view_intrinsics;
    let fov = if per_view {
        rng.random_range(config.fov_deg.0..=config.fov_deg.1)
    } else {
        shared_fov
    };
    let (h, w) = (config.size.height as f64, config.size.width as f64);
    let fx = (w / 2.0) / (fov.to_radians() / 2.0).tan();
    let fy = fx
        * if per_view {
            rng.random_range(0.97..1.03)
        } else {
            1.0
        };
    let cx = w / 2.0
        + if per_view {
            rng.random_range(-0.02..0.02) * w
        } else {
            0.0
        };
    let cy = h / 2.0
        + if per_view {
            rng.random_range(-0.02..0.02) * h
        } else {
            0.0
        };
    let intrinsics = Intrinsics::new(fx, fy, cx, cy).expect("generated intrinsics are valid");
    let elevation = rng
        .random_range(config.elevation_deg.0..=config.elevation_deg.1)
        .to_radians();
    let azimuth = match (config.view_turn_deg, *first_azimuth) {
        (Some(turn), Some(first)) if turn > 0.0 => {
            first + rng.random_range(-turn..=turn).to_radians()
        }
        (Some(_), Some(first)) => first,
        _ => rng.random_range(0.0..std::f64::consts::TAU),
    };
    first_azimuth.get_or_insert(azimuth);
    let distance =
        target_scale * rng.random_range(config.distance_factor.0..=config.distance_factor.1);
    let eye = distance
        * Vector3::new(
            elevation.cos() * azimuth.cos(),
            elevation.sin(),
            elevation.cos() * azimuth.sin(),
        );
    let jitter = target_scale
        * 0.05
        * Vector3::new(
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
        );
    let camera_from_world = look_at(eye, jitter, Vector3::y());
    let direction = (camera_from_world.rotation
        * Vector3::new(
            rng.random_range(-1.0..1.0),
            rng.random_range(0.3..1.0),
            rng.random_range(-1.0..1.0),
        ))
    .normalize();
    let light = Light {
        direction,
        ambient: rng.random_range(0.25..0.45),
        diffuse: rng.random_range(0.5..0.8),
    };
    ViewCamera {
        intrinsics,
        camera_from_world,
        light,
    }
}

/// The sensor effects on a rendered view (depth holes at grazing angles, depth noise, colour
/// jitter), drawn from a stream of their own so the scene is the same with or without them;
/// returns the depth and the 8-bit colours.
fn apply_sensor(
    sensor: &SensorEffects,
    seed: u64,
    view: usize,
    mut depth: Vec<f32>,
    mut rgb: Vec<[f32; 3]>,
    view_cosine: &[f32],
) -> (Vec<f32>, Vec<[u8; 3]>) {
    let mut noise = ChaCha8Rng::seed_from_u64(
        seed.wrapping_mul(0x9E37_79B9_7F4A_7C15)
            .wrapping_add(view as u64 + 1),
    );
    for (z, cosine) in depth.iter_mut().zip(view_cosine) {
        if *z > 0.0 {
            if sensor.grazing_cosine > 0.0 && (*cosine as f64) < sensor.grazing_cosine {
                *z = 0.0;
            } else if sensor.depth_noise_at_1m > 0.0 {
                let d = *z as f64;
                *z = (d + sensor.depth_noise_at_1m * d * d * normal_sample(&mut noise)).max(0.0)
                    as f32;
            }
        }
    }
    if sensor.colour_jitter > 0.0 {
        let gain = 1.0 + noise.random_range(-sensor.colour_jitter..=sensor.colour_jitter) as f32;
        let bias = noise.random_range(-sensor.colour_jitter..=sensor.colour_jitter) as f32 * 0.2;
        for c in &mut rgb {
            *c = c.map(|v| v * gain + bias);
        }
    }
    let rgb = rgb
        .iter()
        .map(|c| c.map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8))
        .collect();
    (depth, rgb)
}

/// Every object's annotation in one view: pose, visible pixels, box, handle visibility and
/// the symmetry that follows from it, from one pass over the instance mask.
fn annotate(
    models: &[ObjectModel],
    camera_poses: &[Sim3],
    out: &RenderOutput,
    width: usize,
) -> Vec<ObjectAnnotation> {
    #[derive(Clone, Copy)]
    struct Stats {
        count: usize,
        handle: usize,
        bbox: [u32; 4],
    }
    let mut stats = vec![
        Stats {
            count: 0,
            handle: 0,
            bbox: [u32::MAX, u32::MAX, 0, 0]
        };
        models.len()
    ];
    for (i, &m) in out.instance.iter().enumerate() {
        let Some(st) = (m as usize).checked_sub(1).and_then(|k| stats.get_mut(k)) else {
            continue;
        };
        st.count += 1;
        if models[m as usize - 1].handle_part == Some(out.part[i]) {
            st.handle += 1;
        }
        let (u, v) = ((i % width) as u32, (i / width) as u32);
        st.bbox = [
            st.bbox[0].min(v),
            st.bbox[1].min(u),
            st.bbox[2].max(v + 1),
            st.bbox[3].max(u + 1),
        ];
    }
    models
        .iter()
        .zip(camera_poses)
        .zip(&stats)
        .enumerate()
        .map(|(k, ((model, pose), st))| {
            let handle_visible =
                model.handle_part.is_none() || st.handle >= (st.count / 100).max(4);
            let symmetric = match model.family.symmetry() {
                Symmetry::ContinuousY => true,
                Symmetry::ContinuousYUnlessHandleVisible => !handle_visible,
                Symmetry::None => false,
            };
            ObjectAnnotation {
                instance_id: (k + 1) as u8,
                family: model.family,
                category_id: model.family.category_id(),
                model_name: model.name.clone(),
                pose: *pose,
                nocs_extent: model.extent,
                symmetric,
                handle_visible,
                visible_pixels: st.count,
                silhouette_pixels: out.silhouette_pixels[k],
                bbox: (st.count > 0).then_some(st.bbox),
            }
        })
        .collect()
}
