//! The synthetic generator's ground truth is exact and deterministic.

use nalgebra::Vector3;
use opt_data::synth::{
    BACKGROUND, Family, SensorEffects, SynthConfig, generate_sample, write_nocs_scene,
};
use opt_geometry::{ImageSize, geodesic_angle, umeyama_sim3};

fn small_config() -> SynthConfig {
    SynthConfig {
        size: ImageSize::new(120, 160),
        views: 3,
        ..SynthConfig::default()
    }
}

#[test]
fn umeyama_on_rendered_depth_and_nocs_recovers_the_pose() {
    let config = small_config();
    let mut fitted = 0;
    for seed in 0..12 {
        let sample = generate_sample(&config, seed);
        for frame in &sample.views {
            for object in &frame.objects {
                let w = frame.size.width;
                let (mut src, mut dst) = (Vec::new(), Vec::new());
                for (i, &m) in frame.mask.iter().enumerate() {
                    if m == object.instance_id && frame.depth[i] > 0.0 {
                        let c = frame.nocs[i];
                        src.push(Vector3::new(c[0] as f64, c[1] as f64, c[2] as f64));
                        dst.push(frame.intrinsics.unproject(
                            (i % w) as f64,
                            (i / w) as f64,
                            frame.depth[i] as f64,
                        ));
                    }
                }
                if src.len() < 50 {
                    continue; // too little of it is visible to tell anything
                }
                let fit =
                    umeyama_sim3(&src, &dst, None).unwrap_or_else(|e| panic!("seed {seed}: {e}"));
                let angle = geodesic_angle(&fit.rotation, &object.pose.rotation).to_degrees();
                let shift = (fit.translation - object.pose.translation).norm();
                assert!(
                    angle < 0.1,
                    "seed {seed} {:?}: rotation error {angle}°",
                    object.family
                );
                assert!(
                    shift < 1e-3,
                    "seed {seed} {:?}: translation error {shift} m",
                    object.family
                );
                assert!(
                    (fit.scale / object.pose.scale - 1.0).abs() < 1e-3,
                    "seed {seed}: scale"
                );
                fitted += 1;
            }
        }
    }
    assert!(
        fitted >= 30,
        "only {fitted} objects were visible enough to check"
    );
}

#[test]
fn mask_depth_and_nocs_agree_pixel_for_pixel() {
    let sample = generate_sample(&small_config(), 7);
    for frame in &sample.views {
        let w = frame.size.width;
        for (i, &m) in frame.mask.iter().enumerate() {
            if m == BACKGROUND {
                assert_eq!(frame.nocs[i], [0.0; 3], "background pixel {i} has NOCS");
                continue;
            }
            let object = frame
                .objects
                .iter()
                .find(|o| o.instance_id == m)
                .expect("mask id has an annotation");
            let c = frame.nocs[i];
            assert!(
                c.iter().all(|v| v.abs() <= 0.5 + 1e-6),
                "NOCS outside the unit box: {c:?}"
            );
            let z = frame.depth[i] as f64;
            assert!(z > 0.0, "object pixel {i} without depth");
            let x = object
                .pose
                .apply(&Vector3::new(c[0] as f64, c[1] as f64, c[2] as f64));
            assert!(
                (x.z - z).abs() < 1e-4 * z,
                "pixel {i}: depth {z} vs NOCS-implied {}",
                x.z
            );
            let (u, v) = frame
                .intrinsics
                .project(&x)
                .expect("in front of the camera");
            assert!(
                (u - (i % w) as f64).abs() < 1e-2 && (v - (i / w) as f64).abs() < 1e-2,
                "pixel {i} reprojects to ({u}, {v})"
            );
        }
        let visible: usize = frame.objects.iter().map(|o| o.visible_pixels).sum();
        assert_eq!(
            visible,
            frame.mask.iter().filter(|&&m| m != BACKGROUND).count()
        );
        for o in &frame.objects {
            assert!(o.visible_pixels <= o.silhouette_pixels);
        }
    }
}

#[test]
fn relative_poses_and_point_maps_are_consistent() {
    let sample = generate_sample(&small_config(), 3);
    let target = &sample.views[0].objects[0];
    for k in 1..sample.views.len() {
        let rel = sample.relative_pose(0, k);
        let moved = rel.to_sim3() * target.pose;
        let theirs = sample.views[k].objects[0].pose;
        assert!(geodesic_angle(&moved.rotation, &theirs.rotation) < 1e-9);
        assert!((moved.translation - theirs.translation).norm() < 1e-9);
        // A view's point map in the first camera lands on the object where both see it.
        let points = sample.point_map_in_first_camera(k);
        let frame = &sample.views[k];
        let first_pose = target.pose;
        for (i, p) in points.iter().enumerate() {
            if frame.mask[i] == 1 {
                let c = frame.nocs[i];
                let expected =
                    first_pose.apply(&Vector3::new(c[0] as f64, c[1] as f64, c[2] as f64));
                assert!((p.expect("object pixels have depth") - expected).norm() < 1e-4);
            }
        }
    }
}

#[test]
fn the_same_seed_gives_byte_identical_files() {
    let config = small_config();
    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    for dir in [a.path(), b.path()] {
        for scene in 0..2 {
            write_nocs_scene(
                dir,
                "train",
                scene,
                &generate_sample(&config, 100 + scene as u64),
            )
            .unwrap();
        }
    }
    let mut files = 0;
    for entry in walk(a.path()) {
        let rel = entry.strip_prefix(a.path()).unwrap();
        let same = std::fs::read(&entry).unwrap() == std::fs::read(b.path().join(rel)).unwrap();
        assert!(
            same,
            "{} differs between two runs with the same seed",
            rel.display()
        );
        files += 1;
    }
    // 2 scenes × 3 views × 6 files + the model extents.
    assert!(files >= 36, "{files} files");
    let other = generate_sample(&config, 999);
    assert!(
        other != generate_sample(&config, 100),
        "different seeds gave the same sample"
    );
}

#[test]
fn sensor_effects_only_touch_depth_and_colour() {
    let clean = generate_sample(&small_config(), 5);
    let noisy_config = SynthConfig {
        sensor: SensorEffects {
            depth_noise_at_1m: 0.002,
            grazing_cosine: 0.2,
            colour_jitter: 0.1,
        },
        ..small_config()
    };
    let noisy = generate_sample(&noisy_config, 5);
    for (a, b) in clean.views.iter().zip(&noisy.views) {
        assert!(a.mask == b.mask, "sensor effects changed the mask");
        assert!(a.nocs == b.nocs, "sensor effects changed the NOCS map");
        assert!(a.depth != b.depth, "depth noise left the depth unchanged");
        let holes = b
            .depth
            .iter()
            .zip(&a.depth)
            .filter(|(n, c)| **n == 0.0 && **c > 0.0)
            .count();
        assert!(holes > 0, "no grazing-angle holes");
    }
}

#[test]
fn mugs_are_symmetric_only_without_a_visible_handle() {
    let config = SynthConfig {
        families: vec![Family::Mug],
        views: 8,
        ..small_config()
    };
    let sample = generate_sample(&config, 11);
    let flags: Vec<(bool, bool)> = sample
        .views
        .iter()
        .map(|f| (f.objects[0].handle_visible, f.objects[0].symmetric))
        .collect();
    assert!(flags.iter().all(|(h, s)| h != s), "{flags:?}");
    assert!(
        flags.iter().any(|(h, _)| *h),
        "the handle is never visible in 8 views: {flags:?}"
    );
}

fn walk(dir: &std::path::Path) -> Vec<std::path::PathBuf> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            out.extend(walk(&path));
        } else {
            out.push(path);
        }
    }
    out.sort();
    out
}

fn read_png(path: &std::path::Path) -> (png::OutputInfo, Vec<u8>) {
    let decoder = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(path).unwrap()));
    let mut reader = decoder.read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf).unwrap();
    buf.truncate(info.buffer_size());
    (info, buf)
}

#[test]
fn written_files_decode_to_the_in_memory_frame() {
    let config = small_config();
    let sample = generate_sample(&config, 21);
    let dir = tempfile::tempdir().unwrap();
    let scene = write_nocs_scene(dir.path(), "test", 0, &sample).unwrap();
    for (f, frame) in sample.views.iter().enumerate() {
        let path = |suffix: &str| scene.join(format!("{f:04}_{suffix}"));
        let (info, mask) = read_png(&path("mask.png"));
        assert_eq!(
            (info.width as usize, info.height as usize),
            (frame.size.width, frame.size.height)
        );
        assert!(mask == frame.mask, "mask.png differs from the mask");
        let (info, depth) = read_png(&path("depth.png"));
        assert_eq!(info.bit_depth, png::BitDepth::Sixteen);
        for (i, pair) in depth.chunks_exact(2).enumerate() {
            let mm = u16::from_be_bytes([pair[0], pair[1]]);
            assert_eq!(
                mm,
                (frame.depth[i] * 1000.0).round() as u16,
                "depth pixel {i}"
            );
        }
        // The NOCS reference decode: c = rgb / 255, z = 1 − c_b, nocs = c − 0.5.
        let (_, coord) = read_png(&path("coord.png"));
        for (i, px) in coord.chunks_exact(3).enumerate() {
            if frame.mask[i] == BACKGROUND {
                assert_eq!(px, [0, 0, 0]);
                continue;
            }
            let decoded = [
                px[0] as f32 / 255.0 - 0.5,
                px[1] as f32 / 255.0 - 0.5,
                (1.0 - px[2] as f32 / 255.0) - 0.5,
            ];
            for (d, c) in decoded.iter().zip(frame.nocs[i]) {
                assert!((d - c).abs() <= 0.5 / 255.0 + 1e-6, "coord pixel {i}");
            }
        }
        let meta = std::fs::read_to_string(path("meta.txt")).unwrap();
        let lines: Vec<&str> = meta.lines().collect();
        assert_eq!(lines.len(), frame.objects.len());
        for (line, o) in lines.iter().zip(&frame.objects) {
            assert_eq!(
                *line,
                format!(
                    "{} {} {}",
                    o.instance_id,
                    o.category_id.unwrap_or(0),
                    o.model_name
                )
            );
        }
    }
    for model in &sample.models {
        let text = std::fs::read_to_string(
            dir.path()
                .join("obj_models/test")
                .join(format!("{}.txt", model.name)),
        )
        .unwrap();
        let extents: Vec<f64> = text
            .split_whitespace()
            .map(|v| v.parse().unwrap())
            .collect();
        let norm = (extents.iter().map(|e| e * e).sum::<f64>()).sqrt();
        assert!(
            (norm - model.scale).abs() < 1e-9,
            "metric extents of {} have norm {norm}, scale {}",
            model.name,
            model.scale
        );
    }
}

#[test]
fn family_weights_set_how_often_each_family_is_drawn() {
    let count = |weights: Vec<f64>| {
        let config = SynthConfig {
            size: ImageSize::new(24, 32),
            views: 1,
            distractors: 0,
            family_weights: weights,
            ..SynthConfig::default()
        };
        let mut cameras = 0;
        for seed in 0..60 {
            let sample = generate_sample(&config, seed);
            let families: Vec<Family> = sample.views[0].objects.iter().map(|o| o.family).collect();
            assert_eq!(families.len(), 1, "the target alone is in view");
            if families[0] == Family::Camera {
                cameras += 1;
            }
        }
        cameras
    };
    // Only cameras; then none; uniform draws some.
    assert_eq!(count(vec![0.0, 0.0, 1.0, 0.0, 0.0, 0.0]), 60);
    assert_eq!(count(vec![1.0, 1.0, 0.0, 1.0, 1.0, 1.0]), 0);
    let uniform = count(Vec::new());
    assert!(uniform > 0 && uniform < 60, "{uniform}");
}

#[test]
fn views_turn_at_most_view_turn_deg_from_the_first() {
    // The camera centre's azimuth about the world's vertical (y) axis, in degrees.
    let azimuth = |frame: &opt_data::synth::Frame| {
        let pose = frame.camera_from_world;
        let centre = -(pose.rotation.transpose() * pose.translation);
        centre.z.atan2(centre.x).to_degrees()
    };
    let wrapped = |d: f64| (d + 540.0).rem_euclid(360.0) - 180.0;
    let mut widest: f64 = 0.0;
    for (turn, seeds) in [(20.0, 0..16), (0.0, 0..4)] {
        let config = SynthConfig {
            views: 4,
            view_turn_deg: Some(turn),
            ..small_config()
        };
        for seed in seeds {
            let sample = generate_sample(&config, seed);
            let first = azimuth(&sample.views[0]);
            for frame in &sample.views[1..] {
                let d = wrapped(azimuth(frame) - first).abs();
                assert!(
                    d <= turn + 1e-6,
                    "seed {seed}: a view turned {d}° (at most {turn}°)"
                );
                widest = widest.max(d);
            }
        }
    }
    // The turns are drawn, not all zero.
    assert!(widest > 5.0, "{widest}");
    // Without the bound the views' azimuths are independent: some pair turns far more.
    let free = SynthConfig {
        views: 4,
        ..small_config()
    };
    let far = (0..16)
        .flat_map(|seed| {
            let sample = generate_sample(&free, seed);
            let first = azimuth(&sample.views[0]);
            sample.views[1..]
                .iter()
                .map(|f| wrapped(azimuth(f) - first).abs())
                .collect::<Vec<_>>()
        })
        .fold(0.0, f64::max);
    assert!(far > 90.0, "{far}");
}
