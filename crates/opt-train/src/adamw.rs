//! The trainer's optimizer: Burn's `AdamW` — its state, its records, its numbers to the bit —
//! with each parameter's update made in one pass on flex (`opt_kernels::adamw`) instead of
//! Burn's fifteen tensor ops, and Burn's own step on every other device.

use burn::optim::{
    AdamW, AdamWConfig, AdamWState, AdaptiveMomentumState, LearningRate, ModuleOptimizer, Optimizer,
};
use burn::tensor::{Device, Tensor};
use opt_kernels::adamw::{AdamWStep, adamw_step};

/// First-moment decay (Burn's and the reference's default).
const BETA_1: f32 = 0.9;
/// Second-moment decay.
const BETA_2: f32 = 0.999;
/// Added to the second moment's square root: Burn's default, which every documented run used
/// (PyTorch's AdamW, and so the reference's, adds 1e-8).
const EPSILON: f32 = 1e-5;

/// AdamW with decoupled weight decay `weight_decay`, as Burn's `AdamWConfig::new()
/// .with_weight_decay(weight_decay).init()`: the same updates and checkpoint records.
pub fn adamw(weight_decay: f32) -> ModuleOptimizer {
    let burn = config(weight_decay).build();
    ModuleOptimizer::from(OnePassAdamW { burn, weight_decay })
}

/// Burn's `AdamW` with this module's constants.
fn config(weight_decay: f32) -> AdamWConfig {
    AdamWConfig::new()
        .with_beta_1(BETA_1)
        .with_beta_2(BETA_2)
        .with_epsilon(EPSILON)
        .with_weight_decay(weight_decay)
}

/// Burn's `AdamW` with the one-pass update where it applies.
#[derive(Clone)]
struct OnePassAdamW {
    burn: AdamW,
    weight_decay: f32,
}

impl Optimizer for OnePassAdamW {
    type State<const D: usize> = AdamWState<D>;

    fn step<const D: usize>(
        &self,
        lr: LearningRate,
        tensor: Tensor<D>,
        grad: Tensor<D>,
        state: Option<Self::State<D>>,
    ) -> (Tensor<D>, Option<Self::State<D>>) {
        let time = state.as_ref().map_or(1, |s| s.momentum.time + 1);
        let step = AdamWStep {
            lr,
            beta_1: BETA_1,
            beta_2: BETA_2,
            epsilon: EPSILON,
            weight_decay: self.weight_decay,
            time: i32::try_from(time).unwrap_or(i32::MAX),
        };
        let moments = state
            .as_ref()
            .filter(|s| s.momentum.max_moment_2.is_none())
            .map(|s| (&s.momentum.moment_1, &s.momentum.moment_2));
        // An AMSGrad state (never made here) goes to Burn's step.
        if (state.is_none() || moments.is_some())
            && let Some(u) = adamw_step(&step, &tensor, &grad, moments)
        {
            let momentum = AdaptiveMomentumState::new(time, u.moment_1, u.moment_2);
            return (u.param, Some(AdamWState::new(momentum)));
        }
        self.burn.step(lr, tensor, grad, state)
    }

    fn to_device<const D: usize>(state: Self::State<D>, device: &Device) -> Self::State<D> {
        AdamW::to_device(state, device)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;

    fn bits<const D: usize>(t: &Tensor<D>) -> Vec<u32> {
        t.to_data()
            .try_to_vec::<f32>()
            .unwrap()
            .iter()
            .map(|v| v.to_bits())
            .collect()
    }

    #[test]
    fn equals_burns_adamw_to_the_bit() {
        let device = Device::flex();
        for (decay, shape) in [(0.0f32, [3, 5]), (0.05, [64, 700]), (1e-4, [1, 1])] {
            let burn = config(decay).build();
            let ours = OnePassAdamW {
                burn: burn.clone(),
                weight_decay: decay,
            };
            let mut p_ours = Tensor::<2>::random(shape, Distribution::Normal(0.0, 1.0), &device);
            let mut p_burn = p_ours.clone();
            let (mut s_ours, mut s_burn) = (None, None);
            for (i, lr) in [1e-3, 5e-4, 2e-3, 1e-5].into_iter().enumerate() {
                let g = Tensor::<2>::random(
                    shape,
                    Distribution::Normal(0.0, 0.1 * (i + 1) as f64),
                    &device,
                );
                // The one-pass update runs here (not Burn's step behind it).
                let step = AdamWStep {
                    lr,
                    beta_1: BETA_1,
                    beta_2: BETA_2,
                    epsilon: EPSILON,
                    weight_decay: decay,
                    time: i as i32 + 1,
                };
                let moments = s_ours
                    .as_ref()
                    .map(|s: &AdamWState<2>| (&s.momentum.moment_1, &s.momentum.moment_2));
                assert!(adamw_step(&step, &p_ours, &g, moments).is_some());
                (p_ours, s_ours) = ours.step(lr, p_ours, g.clone(), s_ours);
                (p_burn, s_burn) = burn.step(lr, p_burn, g, s_burn);
                assert_eq!(
                    bits(&p_ours),
                    bits(&p_burn),
                    "param, decay {decay}, step {i}"
                );
                let (a, b) = (
                    &s_ours.as_ref().unwrap().momentum,
                    &s_burn.as_ref().unwrap().momentum,
                );
                assert_eq!(a.time, b.time);
                assert_eq!(bits(&a.moment_1), bits(&b.moment_1), "moment 1, step {i}");
                assert_eq!(bits(&a.moment_2), bits(&b.moment_2), "moment 2, step {i}");
            }
        }
    }
}
