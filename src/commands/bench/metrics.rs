//! The evaluation protocols on random inputs: NOCS mAP, Omni6DPose, BOP VSD/MSSD/MSPD and the
//! reference-RANSAC relative pose.

use std::time::Instant;

use anyhow::{Context, Result};
use clap::Args;
use nalgebra::{Matrix3, Matrix4, Vector3};
use opt_eval::nocs::{ImageResult, IouVariant, Protocol, evaluate};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::geometry::random_rotation;

#[derive(Args, Debug)]
pub struct MetricsBenchArgs {
    /// NOCS result images (5 objects each, 6 classes).
    #[arg(long, default_value_t = 200)]
    images: usize,
    /// Omni6DPose matched pairs.
    #[arg(long, default_value_t = 500)]
    pairs: usize,
    /// BOP pose pairs scored with VSD on a 640×480 query.
    #[arg(long, default_value_t = 20)]
    bop_pairs: usize,
    /// Object pixels per view of the RANSAC relative pose.
    #[arg(long, default_value_t = 4000)]
    ransac_points: usize,
}

pub(super) fn metrics(args: MetricsBenchArgs) -> Result<()> {
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    nocs_map(args.images, &mut rng)?;
    omni6dpose(args.pairs, &mut rng)?;
    bop(args.bop_pairs, &mut rng)?;
    relative_ransac(args.ransac_points, &mut rng)
}

/// NOCS mAP: `count` images of 5 GT objects, predictions a few degrees and centimetres off.
fn nocs_map(count: usize, rng: &mut ChaCha8Rng) -> Result<()> {
    let images: Vec<ImageResult> = (0..count)
        .map(|i| {
            let mut r = ImageResult {
                image_path: format!("image_{i}"),
                ..ImageResult::default()
            };
            for k in 0..5 {
                let class = 1 + ((i + k) % 6) as u32;
                let rot = random_rotation(rng, std::f64::consts::PI);
                let size = Vector3::new(
                    rng.random_range(0.3..0.7),
                    rng.random_range(0.3..0.7),
                    rng.random_range(0.3..0.7),
                );
                let s = rng.random_range(0.1..0.3);
                let t = Vector3::new(
                    rng.random_range(-0.3..0.3),
                    rng.random_range(-0.2..0.2),
                    rng.random_range(0.5..1.2),
                );
                let rt = |rot: Matrix3<f64>, t: Vector3<f64>| {
                    let mut m = Matrix4::identity();
                    m.fixed_view_mut::<3, 3>(0, 0).copy_from(&(rot * s));
                    m.fixed_view_mut::<3, 1>(0, 3).copy_from(&t);
                    m
                };
                let noise = random_rotation(rng, 0.15);
                r.gt_class_ids.push(class);
                r.gt_rts.push(rt(rot, t));
                r.gt_scales.push(size);
                r.gt_handle_visibility.push(true);
                r.pred_class_ids.push(class);
                r.pred_scores.push(rng.random_range(0.5..1.0));
                r.pred_rts.push(rt(noise * rot, t + Vector3::repeat(0.01)));
                r.pred_scales.push(size * 1.05);
            }
            r
        })
        .collect();
    let start = Instant::now();
    let report = evaluate(&images, &Protocol::nocs(), IouVariant::Corrected)
        .context("--images must be at least 1")?;
    let nocs_s = start.elapsed().as_secs_f64();
    let figures: std::collections::BTreeMap<String, f64> = report.figures().into_iter().collect();
    println!(
        "NOCS mAP: {} images × 5 objects in {:.3} s ({:.2} ms/image); IoU50 {:.1}, 10deg5cm {:.1}",
        count,
        nocs_s,
        1e3 * nocs_s / count.max(1) as f64,
        figures.get("iou50").copied().unwrap_or(f64::NAN),
        figures.get("10deg5cm").copied().unwrap_or(f64::NAN)
    );
    Ok(())
}

/// Omni6DPose: calibrated rotation + exact oriented-box IoU per pair.
fn omni6dpose(count: usize, rng: &mut ChaCha8Rng) -> Result<()> {
    let symmetries = [[0, 0, 0], [0, 1, 0], [3, 3, 3], [0, 3, 0], [2, 2, 2]];
    let pairs: Vec<opt_eval::omni6dpose::MatchedPair> = (0..count)
        .map(|i| {
            let rot = random_rotation(rng, std::f64::consts::PI);
            let t = Vector3::new(0.0, 0.0, rng.random_range(0.5..1.2));
            let size = Vector3::new(0.1, 0.15, 0.08);
            opt_eval::omni6dpose::MatchedPair {
                class: format!("class_{}", i % 5),
                symmetry: opt_geometry::SymmetryCodes::from_codes(symmetries[i % 5])
                    .expect("codes"),
                gt: (rot, t, size),
                pred: (random_rotation(rng, 0.2) * rot, t, size * 1.1),
                score: None,
            }
        })
        .collect();
    let start = Instant::now();
    let omni = opt_eval::omni6dpose::evaluate(&pairs).context("--pairs must be at least 1")?;
    let omni_s = start.elapsed().as_secs_f64();
    println!(
        "Omni6DPose: {} pairs in {:.3} s ({:.2} ms/pair); mean IoU {:.1}",
        count,
        omni_s,
        1e3 * omni_s / count.max(1) as f64,
        100.0 * omni.mean.iou_mean
    );
    Ok(())
}

/// BOP: a 2 000-vertex sphere-like model, VSD renders both poses at 640×480.
fn bop(pairs: usize, rng: &mut ChaCha8Rng) -> Result<()> {
    let (w, h) = (640, 480);
    let k = opt_geometry::Intrinsics::new(600.0, 600.0, 320.0, 240.0)?;
    let (rings, segments) = (40, 50);
    let mut vertices = Vec::new();
    for a in 0..rings {
        for b in 0..segments {
            let (th, ph) = (
                std::f64::consts::PI * (a as f64 + 0.5) / rings as f64,
                2.0 * std::f64::consts::PI * b as f64 / segments as f64,
            );
            vertices.push(Vector3::new(
                60.0 * th.sin() * ph.cos(),
                40.0 * th.cos(),
                50.0 * th.sin() * ph.sin(),
            ));
        }
    }
    let mut faces = Vec::new();
    for a in 0..rings - 1 {
        for b in 0..segments {
            let (i, j) = (a * segments + b, a * segments + (b + 1) % segments);
            let (i2, j2) = (i + segments, j + segments);
            faces.push([i as u32, j as u32, j2 as u32]);
            faces.push([i as u32, j2 as u32, i2 as u32]);
        }
    }
    let info = opt_data::formats::ModelInfo::of_vertices(&vertices);
    let model = opt_data::formats::ObjectModel {
        vertices,
        faces,
        info,
    };
    let gt: opt_eval::bop::Pose = (Matrix3::identity(), Vector3::new(0.0, 0.0, 700.0));
    let depth = opt_eval::bop::render_depth(&model.vertices, &model.faces, &gt, &k, w, h);
    let start = Instant::now();
    let mut ar = 0.0;
    for _ in 0..pairs {
        let est = (
            random_rotation(rng, 0.3),
            gt.1 + Vector3::new(rng.random_range(-10.0..10.0), 0.0, 0.0),
        );
        let pair = opt_eval::bop::RelativePair {
            obj_id: 1,
            est,
            gt,
            intrinsics: k,
            image_size: (w, h),
            depth: Some(depth.clone()),
        };
        ar += opt_eval::bop::score_pair(&pair, &model, opt_eval::bop::ORYON_SYM_STEP)
            .ar()
            .unwrap_or(0.0);
    }
    let bop_s = start.elapsed().as_secs_f64();
    println!(
        "BOP (VSD, MSSD, MSPD, ADD(S)) at {w}×{h}, {}-vertex model: {} pairs in {:.3} s ({:.1} ms/pair); AR {:.1}",
        model.vertices.len(),
        pairs,
        bop_s,
        1e3 * bop_s / pairs.max(1) as f64,
        100.0 * ar / pairs.max(1) as f64
    );
    Ok(())
}

/// The reference's RANSAC two-step relative pose on dense object pixels.
fn relative_ransac(n: usize, rng: &mut ChaCha8Rng) -> Result<()> {
    let cloud = |rng: &mut ChaCha8Rng| -> Vec<Vector3<f64>> {
        (0..n)
            .map(|_| {
                Vector3::new(
                    rng.random_range(-0.1..0.1),
                    rng.random_range(-0.1..0.1),
                    rng.random_range(0.6..0.8),
                )
            })
            .collect()
    };
    let (a, q) = (cloud(rng), cloud(rng));
    let motion = opt_geometry::Se3::new(random_rotation(rng, 0.5), Vector3::new(0.05, 0.0, 0.1));
    let dq: Vec<_> = q.iter().map(|p| motion.apply(p)).collect();
    // Point maps at VGGT-like scale with a little noise, and every third point an outlier, so
    // RANSAC runs all its hypotheses as on a real prediction.
    let pm = |p: &Vector3<f64>, rng: &mut ChaCha8Rng| {
        let outlier = rng.random_range(0..3) == 0;
        p * 0.5
            + Vector3::new(rng.random_range(-1e-3..1e-3), 0.0, 0.0)
            + if outlier {
                Vector3::new(0.1, -0.2, 0.15)
            } else {
                Vector3::zeros()
            }
    };
    let pm_a: Vec<_> = a.iter().map(|p| pm(p, rng)).collect();
    // The query pixels' point map lives in the anchor frame, like the anchor's.
    let pm_q: Vec<_> = q.iter().map(|p| pm(p, rng)).collect();
    let conf = vec![1.0; n];
    let start = Instant::now();
    let fit = opt_geometry::two_step_relative_pose_ransac(
        opt_geometry::ViewCorrespondences {
            point_map: &pm_a,
            depth_points: &a,
            weights: Some(&conf),
        },
        opt_geometry::ViewCorrespondences {
            point_map: &pm_q,
            depth_points: &dq,
            weights: Some(&conf),
        },
        &opt_geometry::RelativeRansac::default(),
    )?;
    let ransac_s = start.elapsed().as_secs_f64();
    println!(
        "relative pose (two-step, reference RANSAC, 300 hypotheses × 2): {n} pixels per view in {:.1} ms; rotation error {:.3}°",
        1e3 * ransac_s,
        opt_geometry::geodesic_angle(&fit.relative.rotation, &motion.rotation).to_degrees()
    );
    Ok(())
}
