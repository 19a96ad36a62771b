//! The 3-D boxes of the NOCS protocol: the IoU of two placed boxes (the legacy per-corner
//! variant and the corrected one), its maximum over rotations about y for the symmetric
//! classes, and the rotation and translation errors of two sRTs.

use nalgebra::{Matrix3, Matrix4, Vector3, Vector4};
use opt_data::categories::CategoryTable;

use crate::pose_error::{rotation_error_deg, translation_error_cm};

/// How the 3-D IoU is computed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum IouVariant {
    /// The published numbers: min/max over the three coordinates of each corner (NOCS issue 47).
    Legacy,
    /// Axis-aligned boxes around the transformed corners (CATRE, LaPose `--real_iou`).
    Corrected,
}

impl IouVariant {
    /// `legacy` or `corrected`, as reports name it.
    pub fn name(self) -> &'static str {
        match self {
            IouVariant::Legacy => "legacy",
            IouVariant::Corrected => "corrected",
        }
    }
}

/// The 8 corners `±size/2` in the reference's order (`get_3d_bbox`).
fn box_corners(size: &Vector3<f64>) -> [Vector3<f64>; 8] {
    let (x, y, z) = (size.x / 2.0, size.y / 2.0, size.z / 2.0);
    [
        Vector3::new(x, y, z),
        Vector3::new(x, y, -z),
        Vector3::new(-x, y, z),
        Vector3::new(-x, y, -z),
        Vector3::new(x, -y, z),
        Vector3::new(x, -y, -z),
        Vector3::new(-x, -y, z),
        Vector3::new(-x, -y, -z),
    ]
}

fn transform(rt: &Matrix4<f64>, p: &Vector3<f64>) -> Vector3<f64> {
    let h = rt * Vector4::new(p.x, p.y, p.z, 1.0);
    Vector3::new(h.x / h.w, h.y / h.w, h.z / h.w)
}

/// Min and max "extent" vectors of a transformed box: per axis (3 values, corrected) or per
/// corner (8 values, legacy).
fn extents(rt: &Matrix4<f64>, size: &Vector3<f64>, variant: IouVariant) -> (Vec<f64>, Vec<f64>) {
    let corners: Vec<Vector3<f64>> = box_corners(size).iter().map(|c| transform(rt, c)).collect();
    match variant {
        IouVariant::Legacy => corners.iter().map(|c| (c.min(), c.max())).unzip(),
        IouVariant::Corrected => (0..3)
            .map(|a| {
                let v = corners.iter().map(|c| c[a]);
                (
                    v.clone().fold(f64::INFINITY, f64::min),
                    v.fold(f64::NEG_INFINITY, f64::max),
                )
            })
            .unzip(),
    }
}

/// IoU of two boxes (size in NOCS units, placed by sRT) without symmetry.
pub fn box_iou(
    rt_1: &Matrix4<f64>,
    size_1: &Vector3<f64>,
    rt_2: &Matrix4<f64>,
    size_2: &Vector3<f64>,
    variant: IouVariant,
) -> f64 {
    let (min_1, max_1) = extents(rt_1, size_1, variant);
    let (min_2, max_2) = extents(rt_2, size_2, variant);
    let mut overlap = Vec::with_capacity(min_1.len());
    for k in 0..min_1.len() {
        overlap.push(max_1[k].min(max_2[k]) - min_1[k].max(min_2[k]));
    }
    let intersection = if overlap.iter().any(|&o| o < 0.0) {
        0.0
    } else {
        overlap.iter().product::<f64>()
    };
    let volume = |lo: &[f64], hi: &[f64]| lo.iter().zip(hi).map(|(l, h)| h - l).product::<f64>();
    intersection / (volume(&min_1, &max_1) + volume(&min_2, &max_2) - intersection)
}

/// Rotation about y by `theta` as a 4×4.
fn y_rotation(theta: f64) -> Matrix4<f64> {
    let (s, c) = theta.sin_cos();
    Matrix4::new(
        c, 0.0, s, 0.0, //
        0.0, 1.0, 0.0, 0.0, //
        -s, 0.0, c, 0.0, //
        0.0, 0.0, 0.0, 1.0,
    )
}

/// One object's box as [`symmetric_box_iou`] compares them: its sRT, its unit-box size and its
/// class id.
#[derive(Debug, Clone, Copy)]
pub struct ClassBox<'a> {
    /// Scaled rotation and translation (object → camera).
    pub rt: &'a Matrix4<f64>,
    /// Box size in the object's frame, before the sRT's scale.
    pub size: &'a Vector3<f64>,
    /// Class id.
    pub class: u32,
}

/// The reference's `compute_3d_iou_new(pred, gt, …)`: for symmetric cases (same class,
/// symmetric about y — the mug only with its handle hidden) the maximum over 20 rotations of
/// the prediction about its y axis.
pub fn symmetric_box_iou(
    pred: ClassBox<'_>,
    gt: ClassBox<'_>,
    handle_visible: bool,
    categories: &CategoryTable,
    variant: IouVariant,
) -> f64 {
    let (pred_rt, pred_size) = (pred.rt, pred.size);
    let (gt_rt, gt_size) = (gt.rt, gt.size);
    if pred.class == gt.class && categories.is_y_symmetric(pred.class, handle_visible) {
        let n = 20;
        (0..n)
            .map(|i| {
                let rotated =
                    pred_rt * y_rotation(2.0 * std::f64::consts::PI * i as f64 / n as f64);
                box_iou(&rotated, pred_size, gt_rt, gt_size, variant)
            })
            .fold(0.0, f64::max)
    } else {
        box_iou(pred_rt, pred_size, gt_rt, gt_size, variant)
    }
}

/// Rotation (degrees, symmetry decided by the GT class) and translation (cm) errors of sRTs:
/// R = sR / ∛det(sR).
pub fn rt_errors(
    pred_rt: &Matrix4<f64>,
    gt_rt: &Matrix4<f64>,
    gt_class: u32,
    handle_visible: bool,
    categories: &CategoryTable,
) -> (f64, f64) {
    let rotation = |m: &Matrix4<f64>| {
        let sr: Matrix3<f64> = m.fixed_view::<3, 3>(0, 0).into();
        sr / sr.determinant().cbrt()
    };
    let translation = |m: &Matrix4<f64>| Vector3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]);
    let y_symmetric = categories.is_y_symmetric(gt_class, handle_visible);
    (
        rotation_error_deg(&rotation(pred_rt), &rotation(gt_rt), y_symmetric),
        translation_error_cm(&translation(pred_rt), &translation(gt_rt)),
    )
}

#[cfg(test)]
pub(super) mod tests {
    use super::*;
    use nalgebra::Rotation3;

    pub(crate) fn srt(rotation: Matrix3<f64>, scale: f64, t: [f64; 3]) -> Matrix4<f64> {
        let mut m = Matrix4::identity();
        m.fixed_view_mut::<3, 3>(0, 0)
            .copy_from(&(rotation * scale));
        m[(0, 3)] = t[0];
        m[(1, 3)] = t[1];
        m[(2, 3)] = t[2];
        m
    }

    fn cube() -> Vector3<f64> {
        Vector3::new(0.2, 0.2, 0.2)
    }

    #[test]
    fn identical_boxes_overlap_fully() {
        let rt = srt(
            Rotation3::from_euler_angles(0.3, -0.2, 0.9).into(),
            0.7,
            [0.1, -0.05, 0.8],
        );
        let size = Vector3::new(0.3, 0.5, 0.2);
        for v in [IouVariant::Legacy, IouVariant::Corrected] {
            assert!((box_iou(&rt, &size, &rt, &size, v) - 1.0).abs() < 1e-12);
        }
    }

    #[test]
    fn legacy_iou_differs_from_the_corrected_one_as_the_bug_predicts() {
        // Two 0.2 m cubes 1 m in front of the camera, 5 cm apart along x.
        let a = srt(Matrix3::identity(), 1.0, [0.0, 0.0, 1.0]);
        let b = srt(Matrix3::identity(), 1.0, [0.05, 0.0, 1.0]);
        // Axis-aligned: 0.15·0.2·0.2 / (2·0.008 − 0.006).
        let corrected = box_iou(&a, &cube(), &b, &cube(), IouVariant::Corrected);
        assert!((corrected - 0.6).abs() < 1e-12, "{corrected}");
        // Per corner, max = z and min = min(x, y): the 8 extents of the first box are
        // [1, .8, 1.2, 1, 1.2, 1, 1.2, 1] (product 1.3824); the second's and the overlap's are
        // [1, .8, 1.15, .95, 1.2, 1, 1.2, 1] (product 1.25856).
        let legacy = box_iou(&a, &cube(), &b, &cube(), IouVariant::Legacy);
        assert!((legacy - 1.25856 / 1.3824).abs() < 1e-12, "{legacy}");
    }

    #[test]
    fn symmetric_classes_take_the_best_rotation_about_y() {
        let nocs = opt_data::categories::NOCS;
        let size = Vector3::new(0.2, 0.5, 0.1);
        let gt = srt(Matrix3::identity(), 1.0, [0.0, 0.0, 1.0]);
        let quarter: Matrix3<f64> =
            Rotation3::from_axis_angle(&Vector3::y_axis(), 0.5 * std::f64::consts::PI).into();
        let pred = srt(quarter, 1.0, [0.0, 0.0, 1.0]);
        let v = IouVariant::Corrected;
        let plain = box_iou(&pred, &size, &gt, &size, v);
        assert!(plain < 0.6, "{plain}");
        let bottle = nocs.by_name("bottle").unwrap().id;
        let camera = nocs.by_name("camera").unwrap().id;
        let mug = nocs.by_name("mug").unwrap().id;
        let boxed = |rt, class| ClassBox {
            rt,
            size: &size,
            class,
        };
        let sym = |class, handle| {
            symmetric_box_iou(boxed(&pred, class), boxed(&gt, class), handle, &nocs, v)
        };
        assert!(
            (sym(bottle, true) - 1.0).abs() < 1e-9,
            "step 5 of 20 is a quarter turn"
        );
        assert_eq!(sym(camera, true), plain);
        assert_eq!(
            sym(mug, true),
            plain,
            "a mug with a visible handle is not symmetric"
        );
        assert!((sym(mug, false) - 1.0).abs() < 1e-9);
        // Different classes are never symmetric.
        let mixed = symmetric_box_iou(boxed(&pred, bottle), boxed(&gt, camera), true, &nocs, v);
        assert_eq!(mixed, plain);
    }

    #[test]
    fn pose_errors_normalise_the_scale_and_follow_the_gt_symmetry() {
        let nocs = opt_data::categories::NOCS;
        let gt = srt(
            Rotation3::from_euler_angles(0.1, 0.2, 0.3).into(),
            0.3,
            [0.0, 0.0, 1.0],
        );
        let about_z: Matrix3<f64> =
            Rotation3::from_axis_angle(&Vector3::z_axis(), 10f64.to_radians()).into();
        let about_y: Matrix3<f64> =
            Rotation3::from_axis_angle(&Vector3::y_axis(), 40f64.to_radians()).into();
        let r_gt: Matrix3<f64> = gt.fixed_view::<3, 3>(0, 0) / 0.3;
        let pred_z = srt(r_gt * about_z, 0.25, [0.03, 0.0, 1.0]);
        let pred_y = srt(r_gt * about_y, 0.25, [0.0, 0.0, 1.0]);
        let camera = nocs.by_name("camera").unwrap().id;
        let can = nocs.by_name("can").unwrap().id;
        let (deg, cm) = rt_errors(&pred_z, &gt, camera, true, &nocs);
        assert!(
            (deg - 10.0).abs() < 1e-9 && (cm - 3.0).abs() < 1e-9,
            "{deg} {cm}"
        );
        let (deg, _) = rt_errors(&pred_y, &gt, can, true, &nocs);
        assert!(deg.abs() < 1e-6, "a can turned about its axis: {deg}");
        let (deg, _) = rt_errors(&pred_y, &gt, camera, true, &nocs);
        assert!((deg - 40.0).abs() < 1e-9);
    }
}
