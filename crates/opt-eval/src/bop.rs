//! Relative-pose metrics of the BOP toolkit (`pose_error.py`, `misc.py`, `visibility.py`) as
//! the relative-pose protocol uses them (docs/evaluation.md; Oryon `utils/evaluator.py`): MSSD, MSPD and
//! VSD with their recall grids and AR, and ADD(-S)-0.1d. Units as BOP: millimetres and pixels.

use nalgebra::{Matrix3, Rotation3, Unit, Vector3};
use opt_data::formats::ModelInfo;
pub use opt_data::formats::ObjectModel;
use opt_geometry::Intrinsics;

/// A symmetry transformation of a model: `x ↦ R x + t` (mm).
pub type SymmetryTransform = (Matrix3<f64>, Vector3<f64>);

/// The model's symmetry transformations (bop_toolkit `get_symmetry_transformations`): the
/// identity and the discrete ones, each combined with the continuous ones discretised so that
/// the vertex farthest from the axis moves at most `max_sym_disc_step` of the diameter per
/// step (`ceil(π / step)` rotations; BOP uses 0.01).
pub fn symmetry_transformations(
    info: &ModelInfo,
    max_sym_disc_step: f64,
) -> Vec<SymmetryTransform> {
    let mut discrete: Vec<SymmetryTransform> = vec![(Matrix3::identity(), Vector3::zeros())];
    for m in &info.symmetries_discrete {
        discrete.push((
            m.fixed_view::<3, 3>(0, 0).into_owned(),
            Vector3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]),
        ));
    }
    let mut continuous = Vec::new();
    for (axis, offset) in &info.symmetries_continuous {
        let steps = (std::f64::consts::PI / max_sym_disc_step).ceil() as usize;
        let step = 2.0 * std::f64::consts::PI / steps as f64;
        for i in 0..steps {
            let r = Rotation3::from_axis_angle(&Unit::new_normalize(*axis), i as f64 * step)
                .into_inner();
            continuous.push((r, -(r * offset) + offset));
        }
    }
    if continuous.is_empty() {
        return discrete;
    }
    let mut out = Vec::with_capacity(discrete.len() * continuous.len());
    for (rd, td) in &discrete {
        for (rc, tc) in &continuous {
            out.push((rc * rd, rc * td + tc));
        }
    }
    out
}

fn transform(points: &[Vector3<f64>], r: &Matrix3<f64>, t: &Vector3<f64>) -> Vec<Vector3<f64>> {
    points.iter().map(|p| r * p + t).collect()
}

/// A rigid pose: rotation and translation (mm).
pub type Pose = (Matrix3<f64>, Vector3<f64>);

/// Maximum Symmetry-Aware Surface Distance (mm).
pub fn mssd(est: &Pose, gt: &Pose, points: &[Vector3<f64>], syms: &[SymmetryTransform]) -> f64 {
    let e = transform(points, &est.0, &est.1);
    syms.iter()
        .map(|(rs, ts)| {
            let (r, t) = (gt.0 * rs, gt.0 * ts + gt.1);
            e.iter()
                .zip(transform(points, &r, &t))
                .map(|(a, b)| (a - b).norm())
                .fold(0.0, f64::max)
        })
        .fold(f64::INFINITY, f64::min)
}

fn project(k: &Intrinsics, p: &Vector3<f64>) -> (f64, f64) {
    (k.fx * p.x / p.z + k.cx, k.fy * p.y / p.z + k.cy)
}

/// Maximum Symmetry-Aware Projection Distance (px).
pub fn mspd(
    est: &Pose,
    gt: &Pose,
    k: &Intrinsics,
    points: &[Vector3<f64>],
    syms: &[SymmetryTransform],
) -> f64 {
    let e: Vec<(f64, f64)> = transform(points, &est.0, &est.1)
        .iter()
        .map(|p| project(k, p))
        .collect();
    syms.iter()
        .map(|(rs, ts)| {
            let (r, t) = (gt.0 * rs, gt.0 * ts + gt.1);
            e.iter()
                .zip(transform(points, &r, &t).iter().map(|p| project(k, p)))
                .map(|(a, b)| (a.0 - b.0).hypot(a.1 - b.1))
                .fold(0.0, f64::max)
        })
        .fold(f64::INFINITY, f64::min)
}

/// ADD: mean distance of corresponding model points.
pub fn add(est: &Pose, gt: &Pose, points: &[Vector3<f64>]) -> f64 {
    let e = transform(points, &est.0, &est.1);
    let g = transform(points, &gt.0, &gt.1);
    e.iter().zip(&g).map(|(a, b)| (a - b).norm()).sum::<f64>() / points.len() as f64
}

/// ADD-S (ADI): mean distance from each GT-posed point to the nearest estimate-posed point.
pub fn adi(est: &Pose, gt: &Pose, points: &[Vector3<f64>]) -> f64 {
    let e = transform(points, &est.0, &est.1);
    let tree = KdTree::new(&e);
    transform(points, &gt.0, &gt.1)
        .iter()
        .map(|p| tree.nearest(p))
        .sum::<f64>()
        / points.len() as f64
}

/// Oryon's ADD(-S)-0.1d test: ADD-S for a model with any symmetry, ADD otherwise, at most
/// 0.1 × the largest extent of the model. Oryon's ADD-S measures from each estimate-posed
/// point to the nearest GT-posed one (the reverse of [`adi`]).
pub fn add_s_within(est: &Pose, gt: &Pose, model: &ObjectModel) -> bool {
    let info = &model.info;
    let symmetric = !info.symmetries_discrete.is_empty() || !info.symmetries_continuous.is_empty();
    let e = if symmetric {
        let g = transform(&model.vertices, &gt.0, &gt.1);
        let tree = KdTree::new(&g);
        transform(&model.vertices, &est.0, &est.1)
            .iter()
            .map(|p| tree.nearest(p))
            .sum::<f64>()
            / model.vertices.len().max(1) as f64
    } else {
        add(est, gt, &model.vertices)
    };
    e <= 0.1 * info.size.max()
}

/// A static 3-D k-d tree for nearest-neighbour distances.
pub(crate) struct KdTree<'a> {
    points: &'a [Vector3<f64>],
    order: Vec<usize>,
}

impl<'a> KdTree<'a> {
    pub(crate) fn new(points: &'a [Vector3<f64>]) -> Self {
        let mut order: Vec<usize> = (0..points.len()).collect();
        fn build(points: &[Vector3<f64>], idx: &mut [usize], depth: usize) {
            if idx.len() <= 1 {
                return;
            }
            let axis = depth % 3;
            let mid = idx.len() / 2;
            idx.select_nth_unstable_by(mid, |&a, &b| points[a][axis].total_cmp(&points[b][axis]));
            let (left, right) = idx.split_at_mut(mid);
            build(points, left, depth + 1);
            build(points, &mut right[1..], depth + 1);
        }
        build(points, &mut order, 0);
        Self { points, order }
    }

    pub(crate) fn nearest(&self, q: &Vector3<f64>) -> f64 {
        fn search(t: &KdTree, idx: &[usize], depth: usize, q: &Vector3<f64>, best: &mut f64) {
            if idx.is_empty() {
                return;
            }
            let mid = idx.len() / 2;
            let p = &t.points[idx[mid]];
            *best = best.min((p - q).norm_squared());
            let axis = depth % 3;
            let d = q[axis] - p[axis];
            let (near, far) = if d < 0.0 {
                (&idx[..mid], &idx[mid + 1..])
            } else {
                (&idx[mid + 1..], &idx[..mid])
            };
            search(t, near, depth + 1, q, best);
            if d * d < *best {
                search(t, far, depth + 1, q, best);
            }
        }
        let mut best = f64::INFINITY;
        search(self, &self.order, 0, q, &mut best);
        best.sqrt()
    }
}

/// Depth (mm) of a mesh posed by `pose`, rendered with `k` into `width × height`; 0 where the
/// model is not seen. Pixel (u, v) samples the ray through (u, v) (BOP's projection).
pub fn render_depth(
    vertices: &[Vector3<f64>],
    faces: &[[u32; 3]],
    pose: &Pose,
    k: &Intrinsics,
    width: usize,
    height: usize,
) -> Vec<f64> {
    let mut depth = vec![f64::INFINITY; width * height];
    let cam: Vec<Vector3<f64>> = transform(vertices, &pose.0, &pose.1);
    for f in faces {
        let [a, b, c] = f.map(|i| cam[i as usize]);
        if a.z <= 0.0 || b.z <= 0.0 || c.z <= 0.0 {
            continue;
        }
        let (pa, pb, pc) = (project(k, &a), project(k, &b), project(k, &c));
        let area = (pb.0 - pa.0) * (pc.1 - pa.1) - (pb.1 - pa.1) * (pc.0 - pa.0);
        if area.abs() < 1e-12 {
            continue;
        }
        let (x0, x1) = (
            pa.0.min(pb.0).min(pc.0).ceil().max(0.0) as usize,
            pa.0.max(pb.0).max(pc.0).floor().min(width as f64 - 1.0),
        );
        let (y0, y1) = (
            pa.1.min(pb.1).min(pc.1).ceil().max(0.0) as usize,
            pa.1.max(pb.1).max(pc.1).floor().min(height as f64 - 1.0),
        );
        if x1 < 0.0 || y1 < 0.0 {
            continue;
        }
        for v in y0..=y1 as usize {
            for u in x0..=x1 as usize {
                let (x, y) = (u as f64, v as f64);
                let w0 = ((pb.0 - x) * (pc.1 - y) - (pb.1 - y) * (pc.0 - x)) / area;
                let w1 = ((pc.0 - x) * (pa.1 - y) - (pc.1 - y) * (pa.0 - x)) / area;
                let w2 = 1.0 - w0 - w1;
                if w0 < 0.0 || w1 < 0.0 || w2 < 0.0 {
                    continue;
                }
                // Perspective-correct depth: 1/z is affine in the image.
                let z = 1.0 / (w0 / a.z + w1 / b.z + w2 / c.z);
                let o = v * width + u;
                if z < depth[o] {
                    depth[o] = z;
                }
            }
        }
    }
    depth
        .into_iter()
        .map(|d| if d.is_finite() { d } else { 0.0 })
        .collect()
}

/// Distance from the camera centre of every pixel's point (`depth_im_to_dist_im_fast`).
fn distance_image(depth: &[f64], k: &Intrinsics, width: usize) -> Vec<f64> {
    depth
        .iter()
        .enumerate()
        .map(|(i, &d)| {
            let (u, v) = ((i % width) as f64, (i / width) as f64);
            let (x, y) = ((u - k.cx) / k.fx * d, (v - k.cy) / k.fy * d);
            (x * x + y * y + d * d).sqrt()
        })
        .collect()
}

/// A scene's depth image as [`vsd`] compares renderings with.
#[derive(Debug, Clone, Copy)]
pub struct SceneDepth<'a> {
    /// Depth, row-major `[height × width]`, millimetres (0 = none).
    pub depth: &'a [f64],
    /// The camera.
    pub intrinsics: &'a Intrinsics,
    /// Image width, pixels.
    pub width: usize,
    /// Image height, pixels.
    pub height: usize,
}

/// Visible Surface Discrepancy (`vsd`, step cost, BOP19 visibility) for each τ against the
/// `scene`'s depth; δ the visibility tolerance (mm; 15), τ relative to the
/// diameter when `diameter` is given.
pub fn vsd(
    est: &Pose,
    gt: &Pose,
    mesh: (&[Vector3<f64>], &[[u32; 3]]),
    scene: &SceneDepth<'_>,
    delta: f64,
    taus: &[f64],
    diameter: Option<f64>,
) -> Vec<f64> {
    let (k, width) = (scene.intrinsics, scene.width);
    let render = |p: &Pose| render_depth(mesh.0, mesh.1, p, k, width, scene.height);
    let dist_test = distance_image(scene.depth, k, width);
    let dist_gt = distance_image(&render(gt), k, width);
    let dist_est = distance_image(&render(est), k, width);
    // BOP19: visible where the model is in front of the scene (within δ) or the scene depth is
    // missing.
    let visible = |model: f64, test: f64| {
        model > 0.0 && ((model as f32 - test as f32) as f64 <= delta || test == 0.0)
    };
    let mut union = 0usize;
    let mut inter = Vec::new();
    for i in 0..dist_test.len() {
        let vg = visible(dist_gt[i], dist_test[i]);
        let ve = visible(dist_est[i], dist_test[i]) || (vg && dist_est[i] > 0.0);
        if vg || ve {
            union += 1;
        }
        if vg && ve {
            let d = (dist_gt[i] - dist_est[i]).abs();
            inter.push(diameter.map_or(d, |dm| d / dm));
        }
    }
    if union == 0 {
        return vec![1.0; taus.len()];
    }
    let complement = union - inter.len();
    taus.iter()
        .map(|&tau| {
            let costs = inter.iter().filter(|&&d| d >= tau).count();
            (costs + complement) as f64 / union as f64
        })
        .collect()
}

/// `np.arange(0.05, 0.51, 0.05)`: the ten fractions 0.05 … 0.5 of MSSD and VSD.
pub fn recall_fractions() -> Vec<f64> {
    (0..10).map(|i| 0.05 + 0.05 * i as f64).collect()
}

/// Per-pair recalls of the relative-pose protocol (docs/evaluation.md): MSSD over {0.05…0.5}·diameter,
/// MSPD over {5…50} px × 640 / width, VSD errors (τ ∈ {0.05…0.5}) against {0.05…0.5}, all
/// strict; AR their mean; ADD(-S) ≤ 0.1·d (ADD-S for symmetric objects).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PairRecalls {
    /// Mean MSSD recall.
    pub mssd: f64,
    /// Mean MSPD recall.
    pub mspd: f64,
    /// Mean VSD recall, when the scene depth was given.
    pub vsd: Option<f64>,
    /// ADD(-S)-0.1d success.
    pub add_s: bool,
}

impl PairRecalls {
    /// AR = (VSD + MSSD + MSPD) / 3 (needs VSD).
    pub fn ar(&self) -> Option<f64> {
        self.vsd.map(|v| (v + self.mssd + self.mspd) / 3.0)
    }
}

/// MSSD / MSPD recalls of one pair.
pub fn mssd_mspd_recalls(
    mssd_mm: f64,
    mspd_px: f64,
    diameter: f64,
    image_width: usize,
) -> (f64, f64) {
    let f = recall_fractions();
    let mssd = f.iter().filter(|&&x| mssd_mm < x * diameter).count() as f64 / f.len() as f64;
    let scale = 640.0 / image_width as f64;
    let mspd = (1..=10)
        .filter(|&i| mspd_px < 5.0 * i as f64 * scale)
        .count() as f64
        / 10.0;
    (mssd, mspd)
}

/// Mean VSD recall of one pair from its per-τ errors.
pub fn vsd_recall(errors: &[f64]) -> f64 {
    let f = recall_fractions();
    let hits: usize = errors
        .iter()
        .map(|e| f.iter().filter(|&&x| *e < x).count())
        .sum();
    hits as f64 / (errors.len() * f.len()) as f64
}

/// One anchor/query pair to score: the object's model, the estimated and GT query poses (the
/// estimate is `pred_rel · gt_anchor`), the query camera and, for VSD, its depth image.
#[derive(Debug, Clone)]
pub struct RelativePair {
    /// Object id (a key of the models folder).
    pub obj_id: u32,
    /// Estimated query pose (object → camera, mm).
    pub est: Pose,
    /// GT query pose.
    pub gt: Pose,
    /// Query camera.
    pub intrinsics: Intrinsics,
    /// Query image size.
    pub image_size: (usize, usize),
    /// Query depth (mm, 0 = none), row-major, for VSD.
    pub depth: Option<Vec<f64>>,
}

/// bop_toolkit's default discretisation step of continuous symmetries.
pub const BOP_SYM_STEP: f64 = 0.01;

/// The step Oryon's evaluation uses (`get_obj_data`: `max_sym_disc_step=0.05`).
pub const ORYON_SYM_STEP: f64 = 0.05;

/// Scores of one pair, continuous symmetries discretised with `max_sym_disc_step`
/// ([`BOP_SYM_STEP`] or [`ORYON_SYM_STEP`]).
pub fn score_pair(pair: &RelativePair, model: &ObjectModel, max_sym_disc_step: f64) -> PairRecalls {
    let syms = symmetry_transformations(&model.info, max_sym_disc_step);
    let mssd_mm = mssd(&pair.est, &pair.gt, &model.vertices, &syms);
    let mspd_px = mspd(
        &pair.est,
        &pair.gt,
        &pair.intrinsics,
        &model.vertices,
        &syms,
    );
    let (mssd_r, mspd_r) =
        mssd_mspd_recalls(mssd_mm, mspd_px, model.info.diameter, pair.image_size.0);
    let vsd_r = pair.depth.as_ref().map(|depth| {
        let errors = vsd(
            &pair.est,
            &pair.gt,
            (&model.vertices, &model.faces),
            &SceneDepth {
                depth,
                intrinsics: &pair.intrinsics,
                width: pair.image_size.0,
                height: pair.image_size.1,
            },
            15.0,
            &recall_fractions(),
            Some(model.info.diameter),
        );
        vsd_recall(&errors)
    });
    PairRecalls {
        mssd: mssd_r,
        mspd: mspd_r,
        vsd: vsd_r,
        add_s: add_s_within(&pair.est, &pair.gt, model),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cube_mesh(side: f64) -> (Vec<Vector3<f64>>, Vec<[u32; 3]>) {
        let m = opt_data::synth::Mesh::cuboid(Vector3::repeat(side));
        (m.positions, m.triangles)
    }

    fn info(continuous: Vec<(Vector3<f64>, Vector3<f64>)>) -> ModelInfo {
        ModelInfo {
            diameter: 100.0,
            min: Vector3::new(-50.0, -50.0, -50.0),
            size: Vector3::new(100.0, 100.0, 100.0),
            symmetries_discrete: Vec::new(),
            symmetries_continuous: continuous,
        }
    }

    #[test]
    fn symmetric_errors_vanish_for_symmetric_turns() {
        let (v, _) = cube_mesh(100.0);
        let gt: Pose = (Matrix3::identity(), Vector3::new(0.0, 0.0, 500.0));
        let turn = Rotation3::from_axis_angle(&Vector3::z_axis(), 0.7).into_inner();
        let est: Pose = (turn, gt.1);
        let plain = symmetry_transformations(&info(vec![]), 0.01);
        assert_eq!(plain.len(), 1);
        assert!(mssd(&est, &gt, &v, &plain) > 10.0);
        let cyl = symmetry_transformations(&info(vec![(Vector3::z(), Vector3::zeros())]), 0.01);
        assert_eq!(cyl.len(), 315, "ceil(π / 0.01)");
        assert!(mssd(&est, &gt, &v, &cyl) < 0.02 * 100.0 * 0.71);
        let k = Intrinsics::new(600.0, 600.0, 320.0, 240.0).unwrap();
        assert!(mspd(&est, &gt, &k, &v, &cyl) < 2.0);
        // A 1 cm shift: MSSD 10 mm, ADD 10 mm, ADD-S ≤ 10 mm.
        let shifted: Pose = (gt.0, gt.1 + Vector3::new(10.0, 0.0, 0.0));
        assert!((mssd(&shifted, &gt, &v, &plain) - 10.0).abs() < 1e-9);
        assert!((add(&shifted, &gt, &v) - 10.0).abs() < 1e-9);
        assert!(adi(&shifted, &gt, &v) <= 10.0 + 1e-9);
        assert!(adi(&est, &gt, &v) <= add(&est, &gt, &v) + 1e-12);
    }

    #[test]
    fn kd_tree_matches_brute_force() {
        let pts: Vec<Vector3<f64>> = (0..500)
            .map(|i| {
                let f = i as f64;
                Vector3::new(
                    (f * 1.7).sin() * 30.0,
                    (f * 0.9).cos() * 20.0,
                    (f * 0.37).sin() * 10.0,
                )
            })
            .collect();
        let tree = KdTree::new(&pts);
        for j in 0..50 {
            let q = Vector3::new(j as f64 - 25.0, (j as f64 * 0.3).sin() * 15.0, 2.0);
            let brute = pts
                .iter()
                .map(|p| (p - q).norm())
                .fold(f64::INFINITY, f64::min);
            assert!((tree.nearest(&q) - brute).abs() < 1e-12);
        }
    }

    #[test]
    fn vsd_is_zero_for_the_true_pose_and_one_far_from_it() {
        let (v, f) = cube_mesh(100.0);
        let k = Intrinsics::new(600.0, 600.0, 80.0, 60.0).unwrap();
        let (w, h) = (160, 120);
        let gt: Pose = (Matrix3::identity(), Vector3::new(0.0, 0.0, 800.0));
        let depth = render_depth(&v, &f, &gt, &k, w, h);
        // The front face at z = 750 covers ±(50/750·600) = ±40 px around the centre.
        assert!((depth[60 * w + 80] - 750.0).abs() < 1e-9);
        assert_eq!(depth[0], 0.0);
        let covered = depth.iter().filter(|&&d| d > 0.0).count();
        assert!(
            (covered as f64 - 81.0 * 81.0).abs() <= 2.0 * 81.0,
            "{covered}"
        );
        let taus = recall_fractions();
        let scene = SceneDepth {
            depth: &depth,
            intrinsics: &k,
            width: w,
            height: h,
        };
        let errors = vsd(&gt, &gt, (&v, &f), &scene, 15.0, &taus, Some(100.0));
        assert!(errors.iter().all(|e| *e == 0.0));
        assert_eq!(vsd_recall(&errors), 1.0);
        let far: Pose = (gt.0, gt.1 + Vector3::new(400.0, 0.0, 0.0));
        let errors = vsd(&far, &gt, (&v, &f), &scene, 15.0, &taus, Some(100.0));
        assert!(errors.iter().all(|e| *e == 1.0), "{errors:?}");
        assert_eq!(vsd_recall(&errors), 0.0);
    }

    #[test]
    fn recalls_use_strict_thresholds_and_the_640_px_rule() {
        let (mssd_r, mspd_r) = mssd_mspd_recalls(10.0, 5.0, 100.0, 640);
        // MSSD 10 mm < {15, 20, …, 50} mm: 8 of 10; MSPD 5 px < {10, …, 50}: 9 of 10.
        assert!((mssd_r - 0.8).abs() < 1e-12 && (mspd_r - 0.9).abs() < 1e-12);
        let (_, mspd_wide) = mssd_mspd_recalls(10.0, 5.0, 100.0, 1280);
        assert!(
            (mspd_wide - 0.8).abs() < 1e-12,
            "thresholds halve at 1280 px"
        );
        let r = PairRecalls {
            mssd: 0.8,
            mspd: 0.9,
            vsd: Some(0.7),
            add_s: true,
        };
        assert!((r.ar().unwrap() - 0.8).abs() < 1e-12);
    }
}
