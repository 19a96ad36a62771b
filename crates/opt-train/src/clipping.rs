//! Per-module gradient clipping: the gradients of each module group are scaled so that their
//! joint L2 norm is at most `max_norm` (PyTorch's `clip_grad_norm_` applied to each group's
//! parameters, as the reference training loop does per module). Burn's
//! `GradientClippingConfig::Norm` clips every tensor on its own, which is not the same.

use std::collections::HashMap;

use burn::module::{Module, ModuleVisitor, Param, ParamId};
use burn::optim::GradientsParams;
use burn::tensor::Tensor;

/// The clipping groups of a model: each parameter belongs to the first pattern (a regular
/// expression on its module path, e.g. `^aggregator`) that matches it, with that pattern's
/// maximal norm, else to the group of its top-level module with the default maximal norm.
#[derive(Debug, Clone)]
pub struct ClipGroups {
    names: Vec<String>,
    max_norms: Vec<f64>,
    of_param: HashMap<ParamId, usize>,
}

impl ClipGroups {
    /// Groups the parameters of `model` by `modules` (pattern, maximal norm); the rest is
    /// clipped per top-level module at `default_max_norm`. A maximal norm of 0 disables clipping
    /// of that group. A pattern that is not a valid regular expression is an error naming it.
    pub fn new<M: Module>(
        model: &M,
        modules: &[(String, f64)],
        default_max_norm: f64,
    ) -> Result<Self, String> {
        let patterns: Vec<String> = modules.iter().map(|(p, _)| p.clone()).collect();
        let regexes = patterns
            .iter()
            .map(|p| regex::Regex::new(p).map_err(|e| format!("optim.clip '{p}': {e}")))
            .collect::<Result<Vec<_>, _>>()?;
        struct Assign<'a> {
            path: Vec<String>,
            regexes: &'a [regex::Regex],
            patterns: &'a [String],
            names: Vec<String>,
            of_param: HashMap<ParamId, usize>,
        }
        impl ModuleVisitor for Assign<'_> {
            fn enter_module(&mut self, name: &str, _container: &str) {
                self.path.push(name.to_string());
            }
            fn exit_module(&mut self, _name: &str, _container: &str) {
                self.path.pop();
            }
            fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
                let path = self.path.join(".");
                let name = match self.regexes.iter().position(|r| r.is_match(&path)) {
                    Some(i) => self.patterns[i].clone(),
                    None => self.path.first().cloned().unwrap_or_default(),
                };
                let index = match self.names.iter().position(|n| *n == name) {
                    Some(i) => i,
                    None => {
                        self.names.push(name);
                        self.names.len() - 1
                    }
                };
                self.of_param.insert(param.id, index);
            }
        }
        let mut assign = Assign {
            path: Vec::new(),
            regexes: &regexes,
            patterns: &patterns,
            names: Vec::new(),
            of_param: HashMap::new(),
        };
        model.visit(&mut assign);
        let max_norms = assign
            .names
            .iter()
            .map(|n| {
                modules
                    .iter()
                    .find(|(p, _)| p == n)
                    .map_or(default_max_norm, |(_, m)| *m)
            })
            .collect();
        Ok(Self {
            names: assign.names,
            max_norms,
            of_param: assign.of_param,
        })
    }

    /// Group names, in the order of [`ClipGroups::clip`]'s norms.
    pub fn names(&self) -> &[String] {
        &self.names
    }

    /// Maximal norm of each group.
    pub fn max_norms(&self) -> &[f64] {
        &self.max_norms
    }

    /// Clips the gradients held in `grads` (one container per optimizer group; a clipping group
    /// may span several) so that each group's joint norm is at most its maximal norm. Returns
    /// every group's norm before clipping (NaN/∞ when a gradient is).
    pub fn clip<M: Module>(&self, model: &M, grads: &mut [&mut GradientsParams]) -> Vec<f64> {
        struct SumSquares<'a> {
            groups: &'a ClipGroups,
            grads: &'a [&'a mut GradientsParams],
            sums: Vec<f64>,
        }
        impl ModuleVisitor for SumSquares<'_> {
            fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
                let Some(&group) = self.groups.of_param.get(&param.id) else {
                    return;
                };
                for container in self.grads.iter() {
                    if let Some(g) = container.get::<D>(param.id) {
                        self.sums[group] += g.square().sum().into_scalar::<f32>() as f64;
                    }
                }
            }
        }
        let mut sums = SumSquares {
            groups: self,
            grads,
            sums: vec![0.0; self.names.len()],
        };
        model.visit(&mut sums);
        let norms: Vec<f64> = sums.sums.iter().map(|s| s.sqrt()).collect();
        let factors: Vec<Option<f64>> = norms
            .iter()
            .zip(&self.max_norms)
            .map(|(&n, &max)| (max > 0.0 && n.is_finite() && n > max).then(|| max / (n + 1e-6)))
            .collect();
        if factors.iter().all(Option::is_none) {
            return norms;
        }
        struct Scale<'a, 'b> {
            groups: &'a ClipGroups,
            grads: &'a mut [&'b mut GradientsParams],
            factors: &'a [Option<f64>],
        }
        impl ModuleVisitor for Scale<'_, '_> {
            fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
                let Some(factor) = self
                    .groups
                    .of_param
                    .get(&param.id)
                    .and_then(|&g| self.factors[g])
                else {
                    return;
                };
                for container in self.grads.iter_mut() {
                    if let Some(g) = container.remove::<D>(param.id) {
                        container.register(param.id, g * factor);
                    }
                }
            }
        }
        model.visit(&mut Scale {
            groups: self,
            grads,
            factors: &factors,
        });
        norms
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::nn::{Linear, LinearConfig};
    use burn::tensor::{Device, Distribution};

    #[derive(Module, Debug)]
    struct TwoLayers {
        first: Linear,
        second: Linear,
    }

    fn grad_norm(model: &TwoLayers, grads: &GradientsParams, layer: &Linear) -> f64 {
        let _ = model;
        let w = grads.get::<2>(layer.weight.id).unwrap();
        let b = grads.get::<1>(layer.bias.as_ref().unwrap().id).unwrap();
        (w.square().sum().into_scalar::<f32>() as f64
            + b.square().sum().into_scalar::<f32>() as f64)
            .sqrt()
    }

    #[test]
    fn each_module_is_clipped_to_its_own_norm() {
        let device = Device::flex().autodiff();
        let model = TwoLayers {
            first: LinearConfig::new(4, 3).init(&device),
            second: LinearConfig::new(3, 2).init(&device),
        };
        let x = Tensor::<2>::random([5, 4], Distribution::Normal(0.0, 10.0), &device);
        let y = model.second.forward(model.first.forward(x));
        let loss = y.square().sum() * 100.0;
        let mut grads = GradientsParams::from_grads(loss.backward(), &model);
        let groups = ClipGroups::new(&model, &[], 0.0).unwrap();
        assert_eq!(groups.names(), ["first", "second"]);
        let before = [
            grad_norm(&model, &grads, &model.first),
            grad_norm(&model, &grads, &model.second),
        ];
        let max = before[0].min(before[1]) * 0.5;
        assert_eq!(
            groups.clip(&model, &mut [&mut grads]),
            before,
            "0 = no clipping"
        );
        let groups = ClipGroups::new(&model, &[], max).unwrap();
        let norms = groups.clip(&model, &mut [&mut grads]);
        for (n, b) in norms.iter().zip(before) {
            assert!((n - b).abs() <= 1e-6 * b, "{n} vs {b}");
        }
        for layer in [&model.first, &model.second] {
            let after = grad_norm(&model, &grads, layer);
            assert!((after - max).abs() < 1e-4 * max, "{after} vs {max}");
        }
        // Patterns merge modules; a group under the limit is left alone.
        let joint =
            ClipGroups::new(&model, &[("^(first|second)".to_string(), 10.0 * max)], max).unwrap();
        assert_eq!(joint.names().len(), 1);
        assert_eq!(joint.max_norms(), [10.0 * max]);
        let norms = joint.clip(&model, &mut [&mut grads]);
        assert!((norms[0] - 2f64.sqrt() * max).abs() < 1e-3 * max);
        let after = grad_norm(&model, &grads, &model.first);
        assert!((after - max).abs() < 1e-4 * max);
        assert!(ClipGroups::new(&model, &[("(".to_string(), 1.0)], 1.0).is_err());
    }
}
