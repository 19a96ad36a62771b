//! The kernels' routes on the backend under test (`OPT_DEVICE`, flex by default; CI runs this on
//! wgpu too): what every other backend runs instead of a flex kernel gives the flex kernel's
//! values and gradients, and the reductions avoid burn-cubecl's strided-view bug.

use burn::tensor::{Device, Distribution, Tensor};
use opt_kernels::{interpolate, reduce};

fn host<const D: usize>(t: &Tensor<D>) -> Vec<f32> {
    t.to_data().try_to_vec::<f32>().unwrap()
}

fn worst(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .fold(0.0f32, |m, (p, q)| m.max((p - q).abs()))
}

/// A `[1, 2, 3, 128]` view of `[2, 128, 3]` values (swapped, then unsqueezed: strides only).
fn strided_view(device: &Device) -> Tensor<4> {
    Device::flex().seed(3);
    let x = Tensor::<3>::random([2, 128, 3], Distribution::Normal(0.0, 1.0), &Device::flex());
    Tensor::<3>::from_data(x.into_data(), device)
        .swap_dims(1, 2)
        .unsqueeze_dim::<4>(0)
}

#[test]
fn reductions_of_a_strided_view_are_right() {
    let device = opt_fixtures::device();
    let view = strided_view(&device);
    let values = host(&view);
    let want = values.iter().sum::<f32>() / values.len() as f32;
    let got = reduce::mean(view.clone()).into_scalar::<f32>();
    assert!((got - want).abs() < 1e-6, "mean {got} against {want}");
    assert_eq!(host(&reduce::mean_dim(view.clone(), 0)), values);
    assert_eq!(host(&reduce::sum_dim(view.clone(), 0)), values);
    let rows: Vec<f32> = values.chunks(128).map(|c| c.iter().sum::<f32>()).collect();
    assert!(worst(&host(&reduce::sum_dim(view.clone(), 3)), &rows) < 1e-4);
    let means: Vec<f32> = rows.iter().map(|s| s / 128.0).collect();
    assert!(worst(&host(&reduce::mean_dim(view, 3)), &means) < 1e-6);
}

#[test]
fn bilinear_resizing_gives_the_flex_kernels_values_and_gradients() {
    let device = opt_fixtures::device().autodiff();
    let flex = Device::flex().autodiff();
    let tolerance = 1e-5 * opt_fixtures::tolerance_factor();
    for (size, out, align) in [([5, 7], [10, 14], true), ([7, 5], [3, 11], false)] {
        Device::flex().seed(1);
        let x0 = Tensor::<4>::random(
            [2, 3, size[0], size[1]],
            Distribution::Default,
            &Device::flex(),
        );
        let w0 = Tensor::<4>::random(
            [2, 3, out[0], out[1]],
            Distribution::Default,
            &Device::flex(),
        );
        let run = |d: &Device| {
            let x = Tensor::<4>::from_data(x0.to_data(), d).require_grad();
            let w = Tensor::<4>::from_data(w0.to_data(), d);
            let y = interpolate::bilinear(x.clone(), out, align);
            let values = host(&y);
            let grads = (y * w).sum().backward();
            (values, host(&x.grad(&grads).unwrap()))
        };
        let (got, want) = (run(&device), run(&flex));
        let (dv, dg) = (worst(&got.0, &want.0), worst(&got.1, &want.1));
        assert!(
            dv <= tolerance && dg <= tolerance,
            "{size:?} -> {out:?} (align {align}) on {}: values {dv:.2e}, gradients {dg:.2e}",
            opt_fixtures::backend()
        );
    }
}

/// `(relative L2 distance, whether any value differs)` of `a` from `b`.
fn relative(a: &[f32], b: &[f32]) -> (f32, bool) {
    assert_eq!(a.len(), b.len());
    let (mut d, mut n) = (0.0f64, 0.0f64);
    for (p, q) in a.iter().zip(b) {
        d += f64::from(p - q).powi(2);
        n += f64::from(*q).powi(2);
    }
    ((d / n.max(1e-30)).sqrt() as f32, a != b)
}

/// The routed products under float16 autocast against float32 on the device under test: values
/// and gradients within float16's round-off, every result and gradient float32. On a device
/// without float16 arithmetic (flex) autocast is refused, which is what that device must do.
#[test]
fn float16_autocast_products_follow_float32_with_float32_gradients() {
    use burn::tensor::{DType, FloatDType};
    use opt_kernels::autocast;
    let device = opt_fixtures::device().autodiff();
    if let Err(e) = autocast::check(&device, FloatDType::F16) {
        assert_eq!(opt_fixtures::backend(), "flex", "{e}");
        return;
    }
    let draw = |shape: [usize; 4], seed: u64| {
        Device::flex().seed(seed);
        let t = Tensor::<4>::random(shape, Distribution::Normal(0.0, 1.0), &Device::flex());
        Tensor::<4>::from_data(t.into_data(), &device).require_grad()
    };
    // One graph through all three routed ops: a linear layer, attention over its output and a
    // 3×3 convolution of the result.
    let run = |half: bool| {
        let x = draw([1, 2, 16, 8], 1);
        let w = draw([1, 1, 8, 8], 2);
        let conv_w = draw([4, 2, 3, 3], 3);
        let compute = half.then_some(FloatDType::F16);
        let y = autocast::with(compute, || {
            let h = opt_kernels::linear(x.clone(), w.clone().reshape([8, 8]), None);
            let a = opt_kernels::attention(h.clone(), h.clone(), h);
            opt_kernels::conv2d(a, conv_w.clone(), None, [1, 1], [1, 1])
        });
        assert_eq!(y.dtype(), DType::F32);
        let grads = (y.clone() * y.clone()).sum().backward();
        let g = |t: &Tensor<4>| {
            let g = t.grad(&grads).expect("a gradient");
            assert_eq!(g.dtype(), DType::F32);
            host(&g)
        };
        (host(&y), g(&x), g(&w), g(&conv_w))
    };
    let (full, half) = (run(false), run(true));
    for (name, a, b) in [
        ("output", &half.0, &full.0),
        ("input gradient", &half.1, &full.1),
        ("linear weight gradient", &half.2, &full.2),
        ("convolution weight gradient", &half.3, &full.3),
    ] {
        let (rel, differs) = relative(a, b);
        eprintln!("float16 {name}: relative L2 {rel:.2e} from float32");
        // 11-bit significands through three products and the attention's float16 softmax:
        // measured on llvmpipe 1.6e-3 (output) to 7.4e-3 (input gradient).
        assert!(rel < 2e-2, "{name}: {rel}");
        assert!(
            differs,
            "{name}: identical to float32, so autocast did not engage"
        );
    }
}

/// At inference the attention gives the explicit softmax's values on every backend: the flex
/// kernel there, burn-cubecl's flash kernel on a CubeCL backend (which must take these shapes:
/// a sequence that is no multiple of a tile, two head widths).
#[test]
fn attention_at_inference_is_the_softmax_attention() {
    let device = opt_fixtures::device();
    #[cfg(any(feature = "wgpu", feature = "vulkan", feature = "cuda"))]
    let cubecl = matches!(device.as_dispatch(), burn_dispatch::DispatchDevice::Cube(_));
    #[cfg(not(any(feature = "wgpu", feature = "vulkan", feature = "cuda")))]
    let cubecl = false;
    for [b, h, n, d] in [[1, 2, 21, 16], [2, 3, 37, 32]] {
        Device::flex().seed(5);
        let draw = || {
            let t = Tensor::<4>::random(
                [b, h, n, d],
                Distribution::Normal(0.0, 1.0),
                &Device::flex(),
            );
            Tensor::<4>::from_data(t.into_data(), &device)
        };
        let (q, k, v) = (draw(), draw(), draw());
        let scores = q.clone().matmul(k.clone().swap_dims(2, 3)) / (d as f64).sqrt();
        let expected = host(&burn::tensor::activation::softmax(scores, 3).matmul(v.clone()));
        let got = host(&opt_kernels::attention(q.clone(), k.clone(), v.clone()));
        let err = worst(&got, &expected);
        eprintln!("attention at inference, [{b}, {h}, {n}, {d}]: worst difference {err:.1e}");
        assert!(err < 1e-5, "[{b}, {h}, {n}, {d}]: {err}");
        if cubecl {
            let flash = opt_kernels::attention::flash(&q, &k, &v)
                .unwrap_or_else(|| panic!("no flash attention for [{b}, {h}, {n}, {d}]"));
            assert_eq!(host(&flash), got, "the inference route is the flash kernel");
        }
    }
}
