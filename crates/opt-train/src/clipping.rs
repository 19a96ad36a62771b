//! Per-module gradient clipping as the reference's `GradientClipper` does it: each configured
//! group collects the parameters whose module path matches its pattern (the reference tests
//! `module_name in name`; a regular expression with no anchor does the same), and the groups are
//! clipped one after the other with `clip_grad_norm_`, so a parameter in two groups (`point`
//! also matches `keypoint_detector`) is clipped by both. Parameters no group matches (the
//! reference refuses to start) are clipped with their top-level module at the default norm.
//! Burn's `GradientClippingConfig::Norm` clips every tensor on its own, which is not the same.

use std::collections::{HashMap, HashSet};

use burn::module::{Module, ModuleVisitor, Param, ParamId};
use burn::optim::GradientsParams;
use burn::tensor::Tensor;
use opt_model::opt_pose::reference_module_path;

/// Every float parameter of `model`: id, dotted module path as the reference names it
/// ([`reference_module_path`]: `aggregator.…`, not `vggt.aggregator.…`) and shape, in visiting
/// order.
fn parameters<M: Module>(model: &M) -> Vec<(ParamId, String, Vec<usize>)> {
    struct Parameters {
        path: Vec<String>,
        out: Vec<(ParamId, String, Vec<usize>)>,
    }
    impl ModuleVisitor for Parameters {
        fn enter_module(&mut self, name: &str, _container: &str) {
            self.path.push(name.to_string());
        }
        fn exit_module(&mut self, _name: &str, _container: &str) {
            self.path.pop();
        }
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            let path = self.path.join(".");
            let path = reference_module_path(&path).to_string();
            self.out.push((param.id, path, param.lazy_shape().to_vec()));
        }
    }
    let mut v = Parameters {
        path: Vec::new(),
        out: Vec::new(),
    };
    model.visit(&mut v);
    v.out
}

/// Every float parameter of `model` with its module path (`pose_head.rot_mlp.0.weight`'s
/// module part, as the reference names it), in visiting order.
pub(crate) fn param_paths<M: Module>(model: &M) -> Vec<(ParamId, String)> {
    parameters(model)
        .into_iter()
        .map(|(id, path, _)| (id, path))
        .collect()
}

/// Module path and shape of every float parameter of `model`, by parameter id.
pub(crate) fn param_shapes<M: Module>(model: &M) -> HashMap<u64, (String, Vec<usize>)> {
    parameters(model)
        .into_iter()
        .map(|(id, path, shape)| (id.val(), (path, shape)))
        .collect()
}

/// The clipping groups of a model, in the order they are applied: the configured patterns,
/// then one group per top-level module holding the parameters no pattern matched.
#[derive(Debug, Clone)]
pub struct ClipGroups {
    names: Vec<String>,
    max_norms: Vec<f64>,
    members: Vec<HashSet<ParamId>>,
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
        let regexes = modules
            .iter()
            .map(|(p, _)| regex::Regex::new(p).map_err(|e| format!("optim.clip '{p}': {e}")))
            .collect::<Result<Vec<_>, _>>()?;
        let mut groups = ClipGroups {
            names: modules.iter().map(|(p, _)| p.clone()).collect(),
            max_norms: modules.iter().map(|(_, m)| *m).collect(),
            members: vec![HashSet::new(); modules.len()],
        };
        for (id, path) in param_paths(model) {
            let mut matched = false;
            for (i, r) in regexes.iter().enumerate() {
                if r.is_match(&path) {
                    groups.members[i].insert(id);
                    matched = true;
                }
            }
            if matched {
                continue;
            }
            let top = path.split('.').next().unwrap_or_default().to_string();
            let fallback = regexes.len()
                + match groups.names[regexes.len()..].iter().position(|n| *n == top) {
                    Some(i) => i,
                    None => {
                        groups.names.push(top);
                        groups.max_norms.push(default_max_norm);
                        groups.members.push(HashSet::new());
                        groups.names.len() - 1 - regexes.len()
                    }
                };
            groups.members[fallback].insert(id);
        }
        Ok(groups)
    }

    /// Group names (patterns, then top-level modules), in the order of [`ClipGroups::clip`]'s
    /// norms.
    pub fn names(&self) -> &[String] {
        &self.names
    }

    /// Maximal norm of each group.
    pub fn max_norms(&self) -> &[f64] {
        &self.max_norms
    }

    /// Clips the gradients held in `grads` (one container per optimizer group; a clipping group
    /// may span several), group after group, so that each group's joint norm is at most its
    /// maximal norm. Returns every group's norm before its clipping (NaN/∞ when a gradient
    /// is); a group without gradients (frozen) has norm 0.
    pub fn clip<M: Module>(&self, model: &M, grads: &mut [&mut GradientsParams]) -> Vec<f64> {
        struct SumSquares<'a> {
            members: &'a HashSet<ParamId>,
            grads: &'a [&'a mut GradientsParams],
            sum: Option<Tensor<1>>,
        }
        impl ModuleVisitor for SumSquares<'_> {
            fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
                if !self.members.contains(&param.id) {
                    return;
                }
                for container in self.grads.iter() {
                    if let Some(g) = container.get::<D>(param.id) {
                        let s = g.square().sum();
                        self.sum = Some(match self.sum.take() {
                            Some(acc) => acc + s,
                            None => s,
                        });
                    }
                }
            }
        }
        struct Scale<'a, 'b> {
            members: &'a HashSet<ParamId>,
            grads: &'a mut [&'b mut GradientsParams],
            factor: f64,
        }
        impl ModuleVisitor for Scale<'_, '_> {
            fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
                if !self.members.contains(&param.id) {
                    return;
                }
                for container in self.grads.iter_mut() {
                    if let Some(g) = container.remove::<D>(param.id) {
                        container.register(param.id, g * self.factor);
                    }
                }
            }
        }
        let mut norms = Vec::with_capacity(self.names.len());
        for (members, &max) in self.members.iter().zip(&self.max_norms) {
            let mut sum = SumSquares {
                members,
                grads,
                sum: None,
            };
            model.visit(&mut sum);
            // One device→host read per group.
            let norm = sum
                .sum
                .map_or(0.0, |s| (s.into_scalar::<f32>() as f64).sqrt());
            norms.push(norm);
            if max > 0.0 && norm.is_finite() && norm > max {
                model.visit(&mut Scale {
                    members,
                    grads,
                    factor: max / (norm + 1e-6),
                });
            }
        }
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
        let unclipped = groups.clip(&model, &mut [&mut grads]);
        for (n, b) in unclipped.iter().zip(before) {
            assert!((n - b).abs() <= 1e-5 * b, "0 = no clipping: {n} vs {b}");
        }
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
        // Overlapping groups apply in order, as the reference's substring matches do: `first`
        // (at max/2) and then `first|second` (at max/2) clip `first` twice.
        let overlapping = ClipGroups::new(
            &model,
            &[
                ("first".to_string(), 0.5 * max),
                ("first|second".to_string(), 0.5 * max),
            ],
            0.0,
        )
        .unwrap();
        assert_eq!(overlapping.names().len(), 2, "no fallback group is left");
        let norms = overlapping.clip(&model, &mut [&mut grads]);
        assert!((norms[0] - max).abs() < 1e-3 * max);
        let joint_before = (0.25 * max * max + max * max).sqrt();
        assert!((norms[1] - joint_before).abs() < 1e-3 * max, "{norms:?}");
        let first = grad_norm(&model, &grads, &model.first);
        let second = grad_norm(&model, &grads, &model.second);
        assert!((first.hypot(second) - 0.5 * max).abs() < 1e-3 * max);
        assert!(first < second, "first was scaled twice");
        assert!(ClipGroups::new(&model, &[("(".to_string(), 1.0)], 1.0).is_err());
    }

    /// OPT-Pose's clipping groups are its top-level modules as the reference names them: VGGT's
    /// four modules each on their own (not one `vggt` group), patterns matched against
    /// `aggregator.…` paths.
    #[test]
    fn opt_pose_groups_have_the_reference_module_names() {
        let model = opt_model::opt_pose::OptPoseConfig::tiny().init(&Device::flex());
        let groups = ClipGroups::new(&model, &[("^camera_head".into(), 0.5)], 1.0).unwrap();
        let names = groups.names();
        assert_eq!(names[0], "^camera_head");
        assert!(!groups.members[0].is_empty(), "the pattern matched nothing");
        for module in ["aggregator", "depth_head", "point_head", "nocs_head"] {
            assert!(names.iter().any(|n| n == module), "{module}: {names:?}");
        }
        assert!(
            !names.iter().any(|n| n == "vggt" || n == "camera_head"),
            "{names:?}"
        );
    }
}
