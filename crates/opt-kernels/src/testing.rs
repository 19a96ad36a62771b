//! Helpers shared by the kernels' unit tests.

use burn::tensor::Tensor;

/// The bit patterns of `t`'s float32 elements, in row-major order: what "equal to Burn's to the
/// bit" compares.
pub(crate) fn bits<const D: usize>(t: Tensor<D>) -> Vec<u32> {
    t.into_data()
        .try_to_vec::<f32>()
        .expect("float32")
        .iter()
        .map(|v| v.to_bits())
        .collect()
}

/// The bits of a layer's output `y` and of the gradients of its input `x`, weight `w` and bias
/// `b` (when there is one) under the loss `Σ y·g`.
pub(crate) fn output_and_gradient_bits<const D: usize, const W: usize>(
    y: Tensor<D>,
    g: Tensor<D>,
    x: &Tensor<D>,
    w: &Tensor<W>,
    b: Option<&Tensor<1>>,
) -> Vec<Vec<u32>> {
    let grads = (y.clone() * g).sum().backward();
    let mut out = vec![
        bits(y.inner()),
        bits(x.grad(&grads).expect("x grad")),
        bits(w.grad(&grads).expect("w grad")),
    ];
    if let Some(b) = b {
        out.push(bits(b.grad(&grads).expect("b grad")));
    }
    out
}
