//! One AdamW update of a parameter tensor in one pass, with the roundings of Burn's `AdamW`.
//!
//! Burn's `AdamW::step` is fifteen tensor ops per parameter (moments, bias corrections,
//! the square root, the decay, the update), each a pass and an allocation; a model of hundreds
//! of small tensors spends its optimizer time in their dispatch. Here each element goes through
//! the same float32 operations in the same order — every one a single IEEE rounding, as flex
//! makes them — so the parameters and both moments are Burn's to the bit.

use std::mem::MaybeUninit;

use burn::tensor::Tensor;
use rayon::prelude::*;

use crate::bridge::{self, Route};

/// Elements per parallel chunk (below this a tensor is updated on one thread).
const CHUNK: usize = 1 << 15;

/// AdamW's constants for one step (`time` counts steps from 1, the bias corrections' exponent).
#[derive(Clone, Copy, Debug)]
pub struct AdamWStep {
    /// Learning rate of this step.
    pub lr: f64,
    /// Decay of the first moment.
    pub beta_1: f32,
    /// Decay of the second moment.
    pub beta_2: f32,
    /// Added to the second moment's square root.
    pub epsilon: f32,
    /// Decoupled weight decay (times `lr`).
    pub weight_decay: f32,
    /// This step's number, 1 for the first.
    pub time: i32,
}

/// A parameter and its two moments after one step.
pub struct AdamWUpdate<const D: usize> {
    /// The updated parameter.
    pub param: Tensor<D>,
    /// The first moment.
    pub moment_1: Tensor<D>,
    /// The second moment.
    pub moment_2: Tensor<D>,
}

/// One AdamW step of `param` with `grad` and the moments of the steps before (`None` at the
/// first step), as Burn's `AdamW` (no AMSGrad, no cautious decay) computes it. `None` when any
/// tensor is not a float32 flex tensor without autodiff or the shapes differ: the caller then
/// runs Burn's `AdamW`.
pub fn adamw_step<const D: usize>(
    step: &AdamWStep,
    param: &Tensor<D>,
    grad: &Tensor<D>,
    moments: Option<(&Tensor<D>, &Tensor<D>)>,
) -> Option<AdamWUpdate<D>> {
    let mut routes = vec![bridge::route(param), bridge::route(grad)];
    if let Some((m1, m2)) = moments {
        routes.extend([bridge::route(m1), bridge::route(m2)]);
        if m1.shape() != param.shape() || m2.shape() != param.shape() {
            return None;
        }
    }
    if bridge::common_route(&routes) != Route::Flex || grad.shape() != param.shape() {
        return None;
    }
    let flex = |t: &Tensor<D>| bridge::contiguous(&bridge::flex(t.clone()));
    let (p, g) = (flex(param), flex(grad));
    let m = moments.map(|(m1, m2)| (flex(m1), flex(m2)));
    let n = bridge::values(&p).len();
    // Every element is written below: no zero-fill first.
    let (mut new_p, mut new_m1, mut new_m2) = (
        Vec::with_capacity(n),
        Vec::with_capacity(n),
        Vec::with_capacity(n),
    );
    let c = Constants::new(step);
    let moments = m
        .as_ref()
        .map(|(a, b)| (bridge::values(a), bridge::values(b)));
    let outputs = new_p.spare_capacity_mut()[..n]
        .par_chunks_mut(CHUNK)
        .zip(new_m1.spare_capacity_mut()[..n].par_chunks_mut(CHUNK))
        .zip(new_m2.spare_capacity_mut()[..n].par_chunks_mut(CHUNK))
        .enumerate();
    outputs.for_each(|(i, ((p_out, m1_out), m2_out))| {
        let range = i * CHUNK..i * CHUNK + p_out.len();
        let inputs = Inputs {
            param: &bridge::values(&p)[range.clone()],
            grad: &bridge::values(&g)[range.clone()],
            moments: moments.map(|(a, b)| (&a[range.clone()], &b[range.clone()])),
        };
        c.update(inputs, p_out, m1_out, m2_out);
    });
    // SAFETY: the chunks cover [0, n) of each vector's capacity, and `update` writes every
    // element of its chunks.
    unsafe {
        new_p.set_len(n);
        new_m1.set_len(n);
        new_m2.set_len(n);
    }
    let shape = param.shape();
    let tensor = |v: Vec<f32>| bridge::from_flex::<D>(bridge::new_tensor(v, shape.clone()));
    Some(AdamWUpdate {
        param: tensor(new_p),
        moment_1: tensor(new_m1),
        moment_2: tensor(new_m2),
    })
}

/// The float32 scalars of one step, rounded as Burn rounds them (a scalar op takes its `f64`
/// operand `as f32`).
struct Constants {
    beta_1: f32,
    beta_2: f32,
    factor_1: f32,
    factor_2: f32,
    correction_1: f32,
    correction_2: f32,
    epsilon: f32,
    /// `1 − lr·weight_decay`, or `None` when the decay is zero (Burn skips the multiply).
    decay: Option<f32>,
    lr: f32,
}

impl Constants {
    fn new(s: &AdamWStep) -> Self {
        let decay_rate = s.lr * s.weight_decay as f64;
        Constants {
            beta_1: s.beta_1,
            beta_2: s.beta_2,
            factor_1: 1.0 - s.beta_1,
            factor_2: 1.0 - s.beta_2,
            correction_1: 1.0 - s.beta_1.powi(s.time),
            correction_2: 1.0 - s.beta_2.powi(s.time),
            epsilon: s.epsilon,
            decay: (decay_rate != 0.0).then_some((1.0 - decay_rate) as f32),
            lr: s.lr as f32,
        }
    }

    /// One chunk of the update, each line one op of Burn's `AdamW::step`; writes every element
    /// of the three outputs (each as long as the inputs).
    fn update(
        &self,
        x: Inputs<'_>,
        p_out: &mut [MaybeUninit<f32>],
        m1_out: &mut [MaybeUninit<f32>],
        m2_out: &mut [MaybeUninit<f32>],
    ) {
        let n = p_out.len();
        assert!(x.param.len() == n && x.grad.len() == n && m1_out.len() == n && m2_out.len() == n);
        for i in 0..n {
            let g = x.grad[i];
            let (m1, m2) = match x.moments {
                Some((m1, m2)) => (
                    m1[i] * self.beta_1 + g * self.factor_1,
                    m2[i] * self.beta_2 + (g * g) * self.factor_2,
                ),
                None => (g * self.factor_1, (g * g) * self.factor_2),
            };
            let delta = (m1 / self.correction_1) / ((m2 / self.correction_2).sqrt() + self.epsilon);
            let decayed = match self.decay {
                Some(d) => x.param[i] * d,
                None => x.param[i],
            };
            p_out[i].write(decayed - delta * self.lr);
            m1_out[i].write(m1);
            m2_out[i].write(m2);
        }
    }
}

/// One chunk's inputs.
struct Inputs<'a> {
    param: &'a [f32],
    grad: &'a [f32],
    moments: Option<(&'a [f32], &'a [f32])>,
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::{Device, Distribution};

    #[test]
    fn declines_tensors_off_flex_or_of_other_shapes() {
        let device = Device::flex();
        let p = Tensor::<2>::random([3, 4], Distribution::Default, &device);
        let g = Tensor::<1>::random([12], Distribution::Default, &device).reshape([4, 3]);
        let step = AdamWStep {
            lr: 1e-3,
            beta_1: 0.9,
            beta_2: 0.999,
            epsilon: 1e-5,
            weight_decay: 0.0,
            time: 1,
        };
        assert!(adamw_step(&step, &p, &g, None).is_none(), "shapes differ");
        let ad = Device::flex().autodiff();
        let pa = Tensor::<2>::random([3, 4], Distribution::Default, &ad);
        assert!(
            adamw_step(&step, &pa, &pa.clone(), None).is_none(),
            "autodiff"
        );
    }
}
