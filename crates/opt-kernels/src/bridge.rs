//! Where a tensor lives, and the conversions between Burn's dispatch tensors and the flex
//! primitives the kernels work on.

use std::cell::Cell;

use burn::tensor::Tensor;
use burn_autodiff::Autodiff;
use burn_autodiff::checkpoint::strategy::CheckpointStrategy;
use burn_autodiff::ops::NodeGuard;
use burn_backend::{Bytes, DType, Shape};
use burn_dispatch::{
    BackendTensor, DispatchAutodiffContext, DispatchKindConversion, DispatchTensor,
    DispatchTensorKind, GradientCheckpointingStrategy,
};
use burn_flex::{Flex, FlexTensor, Layout};

/// The execution path of a set of float tensors.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Route {
    /// All on flex without autodiff, float32.
    Flex,
    /// All on flex under autodiff with no gradient checkpointing, float32.
    FlexAutodiff,
    /// All on flex under autodiff with balanced checkpointing, float32.
    FlexAutodiffBalanced,
    /// Anything else (another backend, another dtype, a mix): use Burn's own ops.
    Other,
}

/// Route of one tensor.
pub(crate) fn route<const D: usize>(t: &Tensor<D>) -> Route {
    if t.dtype() != burn::tensor::DType::F32 {
        return Route::Other;
    }
    let dispatch = t.clone().into_dispatch();
    match (dispatch.kind, dispatch.autodiff) {
        (DispatchTensorKind::Flex(BackendTensor::Float(_)), DispatchAutodiffContext::Disabled) => {
            Route::Flex
        }
        (DispatchTensorKind::Autodiff(inner), DispatchAutodiffContext::Enabled(strategy)) => {
            match (*inner, strategy) {
                (
                    DispatchTensorKind::Flex(BackendTensor::Autodiff(_)),
                    GradientCheckpointingStrategy::Disabled,
                ) => Route::FlexAutodiff,
                (
                    DispatchTensorKind::Flex(BackendTensor::Autodiff(_)),
                    GradientCheckpointingStrategy::Balanced,
                ) => Route::FlexAutodiffBalanced,
                _ => Route::Other,
            }
        }
        _ => Route::Other,
    }
}

thread_local! {
    /// Kernel calls on this thread that fell back to Burn's op over operands on different routes.
    static MIXED_ROUTES: Cell<u64> = const { Cell::new(0) };
}

/// The common route of tensors of any rank (given by their routes), or [`Route::Other`].
///
/// Operands on different routes, one of them on flex (an input on the autodiff device beside
/// weights without it, say), take Burn's op: correct, but slower by the whole kernel; each such
/// call is counted for [`mixed_route_fallbacks`].
pub(crate) fn common_route(routes: &[Route]) -> Route {
    match routes.split_first() {
        Some((&first, rest)) if rest.iter().all(|&r| r == first) => first,
        _ => {
            if routes.iter().any(|&r| r != Route::Other) {
                MIXED_ROUTES.with(|n| n.set(n.get() + 1));
            }
            Route::Other
        }
    }
}

/// How many kernel calls made on this thread so far ran Burn's op because their operands were on
/// different routes (a mix of flex with and without autodiff, or of flex and another device or
/// type). A program that keeps each layer's operands on one device makes none; the trainer's
/// tests check that its steps and validations do.
pub fn mixed_route_fallbacks() -> u64 {
    MIXED_ROUTES.with(Cell::get)
}

/// The flex primitive and the graph node of a tensor already routed to flex autodiff with the
/// checkpointing strategy `C`.
pub(crate) fn autodiff_parts<C, const D: usize>(t: Tensor<D>) -> (FlexTensor, NodeGuard)
where
    C: CheckpointStrategy,
    DispatchTensor: DispatchKindConversion<Autodiff<Flex, C>>,
{
    t.try_into_primitive::<Autodiff<Flex, C>>()
        .expect("the route was checked to be flex autodiff")
        .into_parts()
}

/// The common route of a layer's input, weight (or scale) and optional bias.
pub(crate) fn layer_route<const D: usize, const W: usize>(
    x: &Tensor<D>,
    weight: &Tensor<W>,
    bias: Option<&Tensor<1>>,
) -> Route {
    let mut routes = vec![route(x), route(weight)];
    routes.extend(bias.map(route));
    common_route(&routes)
}

/// A layer's operands under flex autodiff, each as its primitive and graph node.
pub(crate) struct LayerParts {
    pub(crate) x: (FlexTensor, NodeGuard),
    pub(crate) weight: (FlexTensor, NodeGuard),
    pub(crate) bias: (FlexTensor, NodeGuard),
    /// Whether a bias was given: a missing one is a constant zero, which takes no gradient.
    pub(crate) has_bias: bool,
}

/// [`autodiff_parts`] of a layer's input, weight and bias (`bias_len` zeros when there is none).
pub(crate) fn layer_parts<C, const D: usize, const W: usize>(
    x: Tensor<D>,
    weight: Tensor<W>,
    bias: Option<Tensor<1>>,
    bias_len: usize,
) -> LayerParts
where
    C: CheckpointStrategy,
    DispatchTensor: DispatchKindConversion<Autodiff<Flex, C>>,
{
    let has_bias = bias.is_some();
    let bias = bias.unwrap_or_else(|| Tensor::zeros([bias_len], &weight.device()));
    LayerParts {
        x: autodiff_parts::<C, D>(x),
        weight: autodiff_parts::<C, W>(weight),
        bias: autodiff_parts::<C, 1>(bias),
        has_bias,
    }
}

/// The flex primitive of a tensor already routed [`Route::Flex`].
pub(crate) fn flex<const D: usize>(t: Tensor<D>) -> FlexTensor {
    t.try_into_primitive::<Flex>()
        .expect("the route was checked to be flex")
}

/// A flex tensor back into a Burn tensor.
pub(crate) fn from_flex<const D: usize>(t: FlexTensor) -> Tensor<D> {
    Tensor::from_primitive::<Flex>(t)
}

/// The f32 elements of a flex tensor in row-major order, copied only when it is not contiguous.
pub(crate) fn contiguous(t: &FlexTensor) -> FlexTensor {
    t.to_contiguous()
}

/// Row-major f32 view of a contiguous tensor.
pub(crate) fn values(t: &FlexTensor) -> &[f32] {
    t.as_slice::<f32>()
        .expect("a contiguous float32 flex tensor")
}

/// A new contiguous f32 flex tensor.
pub(crate) fn new_tensor(values: Vec<f32>, shape: Shape) -> FlexTensor {
    debug_assert_eq!(values.len(), shape.num_elements());
    FlexTensor::new(
        Bytes::from_elems(values),
        Layout::contiguous(shape),
        DType::F32,
    )
}

/// A buffer that parallel tasks fill at disjoint places, through a raw pointer.
#[derive(Clone, Copy)]
pub(crate) struct SharedOut {
    ptr: *mut f32,
    len: usize,
}

// SAFETY: every user writes index sets disjoint from the other tasks' (each call site says why),
// within `len` (checked), while the buffer outlives the tasks (it is borrowed by `new`'s caller).
unsafe impl Send for SharedOut {}
unsafe impl Sync for SharedOut {}

impl SharedOut {
    /// Shares `buf` for the duration of a parallel loop.
    pub(crate) fn new(buf: &mut [f32]) -> Self {
        SharedOut {
            ptr: buf.as_mut_ptr(),
            len: buf.len(),
        }
    }

    /// Pointer to element `offset`; the caller keeps to `[offset, offset + n)` with
    /// `offset + n <= len` and to elements no other task touches.
    pub(crate) fn at(&self, offset: usize) -> *mut f32 {
        assert!(
            offset <= self.len,
            "offset {offset} past a buffer of {}",
            self.len
        );
        self.ptr.wrapping_add(offset)
    }

    /// Copies `values` to `[offset, offset + values.len())`, which no other task writes.
    pub(crate) fn write(&self, offset: usize, values: &[f32]) {
        assert!(
            offset + values.len() <= self.len,
            "write past the end of a shared buffer"
        );
        // SAFETY: in bounds (checked above); disjointness is the caller's contract.
        unsafe {
            std::ptr::copy_nonoverlapping(values.as_ptr(), self.ptr.add(offset), values.len())
        };
    }

    /// Length of the shared buffer.
    pub(crate) fn len(&self) -> usize {
        self.len
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::{Device, Distribution};

    #[test]
    fn a_layer_over_two_routes_is_counted() {
        let plain = Device::flex();
        let x = Tensor::<2>::random([3, 4], Distribution::Normal(0.0, 1.0), &plain);
        let w = Tensor::<2>::random([4, 5], Distribution::Normal(0.0, 1.0), &plain);
        let before = mixed_route_fallbacks();
        let _ = crate::linear(x.clone(), w.clone(), None);
        assert_eq!(mixed_route_fallbacks(), before, "one route");
        let on_autodiff = Tensor::<2>::from_data(x.to_data(), &plain.autodiff());
        let _ = crate::linear(on_autodiff, w, None);
        assert_eq!(mixed_route_fallbacks(), before + 1, "two routes");
    }
}
