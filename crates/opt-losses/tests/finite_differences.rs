//! Finite-difference checks of the analytic gradients of the losses, at points away from every
//! branch switch (smooth-L1 thresholds, candidate minima, clamps).

use burn::tensor::{Device, Tensor, TensorData};
use opt_geometry::SymmetryCodes;
use opt_losses::{
    InfoNceConfig, NocsLossConfig, PoseLossConfig, PoseTarget, RegressionLossConfig,
    RotationDistance, nocs_loss, pose_loss, positive_mask, regression_loss, supervised_infonce,
};

/// Deterministic pseudo-random numbers in `[-1, 1)`.
fn noise(n: usize, seed: u64) -> Vec<f32> {
    let mut state = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    (0..n)
        .map(|_| {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((state >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect()
}

/// Compares the autodiff gradient of `f` at `x0` with central differences (step `h`, in f64
/// bookkeeping of f32 evaluations).
fn check(what: &str, x0: &[f32], f: impl Fn(Tensor<1>) -> Tensor<1>, h: f32, tol: f32) {
    let device = Device::flex().autodiff();
    let x =
        Tensor::<1>::from_data(TensorData::new(x0.to_vec(), [x0.len()]), &device).require_grad();
    let grads = f(x.clone()).backward();
    let analytic = x
        .grad(&grads)
        .expect("gradient")
        .into_data()
        .try_to_vec::<f32>()
        .unwrap();
    let plain = Device::flex();
    let eval = |v: Vec<f32>| {
        f(Tensor::<1>::from_data(
            TensorData::new(v, [x0.len()]),
            &plain,
        ))
        .into_scalar::<f32>() as f64
    };
    let scale = analytic
        .iter()
        .fold(0.0f32, |m, g| m.max(g.abs()))
        .max(1e-3);
    for i in 0..x0.len() {
        let mut up = x0.to_vec();
        let mut down = x0.to_vec();
        up[i] += h;
        down[i] -= h;
        let fd = ((eval(up) - eval(down)) / (2.0 * h as f64)) as f32;
        assert!(
            (fd - analytic[i]).abs() <= tol * scale,
            "{what}: entry {i}: finite difference {fd} vs analytic {} (scale {scale})",
            analytic[i]
        );
    }
}

fn rotation(axis: [f32; 3], angle: f32) -> [f32; 9] {
    let n = (axis[0] * axis[0] + axis[1] * axis[1] + axis[2] * axis[2]).sqrt();
    let [x, y, z] = axis.map(|a| a / n);
    let (s, c) = angle.sin_cos();
    let t = 1.0 - c;
    [
        t * x * x + c,
        t * x * y - s * z,
        t * x * z + s * y,
        t * x * y + s * z,
        t * y * y + c,
        t * y * z - s * x,
        t * x * z - s * y,
        t * y * z + s * x,
        t * z * z + c,
    ]
}

#[test]
fn pose_loss_gradient() {
    // Rotation entries of two objects (asymmetric and four-fold about y), then translations and
    // sizes; the GT is fixed.
    let r_pred: Vec<f32> = [
        rotation([0.2, 1.0, 0.1], 0.9),
        rotation([1.0, 0.3, 0.0], 0.5),
    ]
    .concat();
    let r_gt: Vec<f32> = [
        rotation([0.0, 1.0, 0.0], 0.2),
        rotation([0.5, 0.1, 1.0], 1.2),
    ]
    .concat();
    let t = noise(6, 1);
    let size: Vec<f32> = noise(6, 2).iter().map(|v| 0.3 + 0.1 * v).collect();
    let x0 = [r_pred, t, size].concat();
    let codes = [
        SymmetryCodes::from_codes([0, 0, 0]).unwrap(),
        SymmetryCodes::from_codes([0, 2, 0]).unwrap(),
    ];
    for distance in [RotationDistance::Geodesic, RotationDistance::Frobenius] {
        let config = PoseLossConfig::new()
            .with_rotation_distance(distance)
            .with_soft_min_temperature(0.0)
            .with_multi_view_aggregation(false);
        let gt_r = r_gt.clone();
        check(
            &format!("pose {distance:?}"),
            &x0,
            |x| {
                let device = x.device();
                let rot = x.clone().narrow(0, 0, 18).reshape([2, 1, 3, 3]);
                let tr = x.clone().narrow(0, 18, 6).reshape([2, 1, 3]);
                let sz = x.narrow(0, 24, 6).reshape([2, 1, 3]);
                let r =
                    Tensor::<4>::from_data(TensorData::new(gt_r.clone(), [2, 1, 3, 3]), &device);
                let t_gt = Tensor::<4>::from_floats(
                    [[[[0.1], [0.0], [0.8]]], [[[-0.2], [0.1], [1.1]]]],
                    &device,
                );
                let ext = Tensor::cat(vec![r, t_gt], 3);
                let sizes =
                    Tensor::<3>::from_floats([[[0.2, 0.3, 0.25]], [[0.3, 0.3, 0.1]]], &device);
                let target = PoseTarget {
                    abs_extrinsics: ext,
                    sizes,
                    avg_scale: None,
                    symmetry: Some(&codes),
                };
                pose_loss(rot, tr, sz, target, &config).total
            },
            1e-3,
            2e-3,
        );
    }
}

#[test]
fn nocs_loss_gradient() {
    let pred: Vec<f32> = noise(2 * 5 * 3, 3).iter().map(|v| 0.4 * v).collect();
    let gt: Vec<f32> = noise(2 * 5 * 3, 4).iter().map(|v| 0.4 * v).collect();
    for code in [[0, 0, 0], [0, 1, 0], [0, 2, 0], [1, 1, 0]] {
        let codes = [SymmetryCodes::from_codes(code).unwrap()];
        let gt = gt.clone();
        check(
            &format!("nocs {code:?}"),
            &pred,
            |x| {
                let device = x.device();
                let g = Tensor::<4>::from_data(TensorData::new(gt.clone(), [1, 2, 5, 3]), &device);
                nocs_loss(
                    x.reshape([1, 2, 5, 3]),
                    g,
                    Some(&codes),
                    &NocsLossConfig::new(),
                )
                .reg
            },
            1e-4,
            5e-3,
        );
    }
}

#[test]
fn regression_loss_gradient() {
    let (h, w) = (4, 5);
    let pred: Vec<f32> = noise(h * w * 3, 5).iter().map(|v| 1.0 + 0.3 * v).collect();
    let conf: Vec<f32> = noise(h * w, 6).iter().map(|v| 1.5 + 0.4 * v).collect();
    let gt: Vec<f32> = noise(h * w * 3, 7).iter().map(|v| 1.0 + 0.3 * v).collect();
    let mask: Vec<f32> = (0..h * w)
        .map(|i| if i % 7 == 3 { 0.0 } else { 1.0 })
        .collect();
    let x0 = [pred, conf].concat();
    check(
        "point regression",
        &x0,
        |x| {
            let device = x.device();
            let p = x.clone().narrow(0, 0, h * w * 3).reshape([1, 1, h, w, 3]);
            let c = x.narrow(0, h * w * 3, h * w).reshape([1, 1, h, w]);
            let g = Tensor::<5>::from_data(TensorData::new(gt.clone(), [1, 1, h, w, 3]), &device);
            let m = Tensor::<4>::from_data(TensorData::new(mask.clone(), [1, 1, h, w]), &device)
                .greater_elem(0.5);
            regression_loss(p, g, m, c, &RegressionLossConfig::new()).sum()
        },
        1e-3,
        5e-3,
    );
}

#[test]
fn infonce_gradient() {
    let (n, d) = (6, 4);
    let z = noise(n * d, 8);
    let ids = [1, 1, 2, 2, 3, 4];
    let mask = positive_mask(n, Some(&ids), None);
    check(
        "infonce",
        &z,
        |x| supervised_infonce(x.reshape([n, d]), &mask, None, &InfoNceConfig::new()),
        1e-3,
        5e-3,
    );
}
