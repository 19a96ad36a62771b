//! The combined training objective (reference: `MultitaskLoss.forward`): every head's loss,
//! weighted and summed, with every term reported under the reference's key names.
//!
//! The head multipliers live in [`ObjectiveConfig`]; the keypoint, reconstruction and InfoNCE
//! terms carry their weights in their own configs (as the reference's config dicts do), so their
//! already-weighted totals are added as they are.

use burn::config::Config;
use burn::tensor::Tensor;

use crate::absolute_scale::AbsoluteScaleLoss;
use crate::camera::CameraLoss;
use crate::infonce::InfoNceTerms;
use crate::keypoint::KeypointLoss;
use crate::nocs::NocsLoss;
use crate::pose::PoseLoss;
use crate::reconstruction::ReconstructionLoss;
use crate::regression::RegressionLoss;

/// Head multipliers of the objective (HouseCat6D config, docs/design.md §5).
#[derive(Config, Debug)]
pub struct ObjectiveConfig {
    /// Camera loss.
    #[config(default = 5.0)]
    pub camera: f64,
    /// Depth loss (`conf + reg + grad`).
    #[config(default = 1.0)]
    pub depth: f64,
    /// Point-map loss (`conf + reg + grad`).
    #[config(default = 1.0)]
    pub point: f64,
    /// NOCS loss.
    #[config(default = 2.0)]
    pub nocs: f64,
    /// Absolute pose loss.
    #[config(default = 1.0)]
    pub pose: f64,
    /// Absolute (RGB-D) scale loss.
    #[config(default = 1.0)]
    pub absolute_scale: f64,
    /// Relative (RGB) log-scale loss.
    #[config(default = 1.0)]
    pub relative_scale: f64,
}

/// The objective of one step: the weighted sum of the terms added so far and every term by
/// name (`loss_*`), plus host-side diagnostics (`stat_*`).
#[derive(Debug, Clone, Default)]
pub struct Objective {
    total: Option<Tensor<1>>,
    terms: Vec<(String, Tensor<1>)>,
    stats: Vec<(String, f32)>,
}

impl Objective {
    /// An objective with no terms yet.
    pub fn new() -> Self {
        Self::default()
    }

    /// Records `value` under `name` and adds `weight · value` to the total.
    pub fn add(&mut self, name: &str, value: Tensor<1>, weight: f64) {
        let weighted = value.clone() * weight;
        self.total = Some(match self.total.take() {
            None => weighted,
            Some(t) => t + weighted,
        });
        self.terms.push((name.to_string(), value));
    }

    /// Records `value` under `name` without adding it to the total (a sub-term).
    pub fn record(&mut self, name: &str, value: Tensor<1>) {
        self.terms.push((name.to_string(), value));
    }

    /// Records a host-side diagnostic.
    pub fn stat(&mut self, name: &str, value: f32) {
        self.stats.push((name.to_string(), value));
    }

    /// The camera loss ×`config.camera` (`loss_camera`; sub-terms `loss_T`, `loss_R`, `loss_FL`).
    pub fn camera(&mut self, loss: CameraLoss, config: &ObjectiveConfig) {
        self.add("loss_camera", loss.total, config.camera);
        self.record("loss_T", loss.translation);
        self.record("loss_R", loss.rotation);
        self.record("loss_FL", loss.focal);
    }

    fn regression(&mut self, head: &str, loss: RegressionLoss, weight: f64) {
        let sum = loss.sum();
        self.record(&format!("loss_conf_{head}"), loss.conf);
        self.record(&format!("loss_reg_{head}"), loss.reg);
        self.record(&format!("loss_grad_{head}"), loss.grad);
        self.add(&format!("loss_{head}_total"), sum, weight);
        self.stat(
            &format!("stat_{head}_valid_pixels"),
            loss.valid_pixels as f32,
        );
    }

    /// The depth loss ×`config.depth` (`loss_{conf,reg,grad}_depth`, `loss_depth_total`).
    pub fn depth(&mut self, loss: RegressionLoss, config: &ObjectiveConfig) {
        self.regression("depth", loss, config.depth);
    }

    /// The point-map loss ×`config.point` (`loss_{conf,reg,grad}_point`, `loss_point_total`).
    pub fn point(&mut self, loss: RegressionLoss, config: &ObjectiveConfig) {
        self.regression("point", loss, config.point);
    }

    /// The NOCS loss ×`config.nocs` (`loss_reg_nocs`, `loss_nocs_total`).
    pub fn nocs(&mut self, loss: NocsLoss, config: &ObjectiveConfig) {
        self.record("loss_reg_nocs", loss.reg.clone());
        self.add("loss_nocs_total", loss.reg, config.nocs);
    }

    /// The keypoint regularisers, already weighted (`loss_diversity`, `loss_cd`,
    /// `loss_keypoint_total`).
    pub fn keypoints(&mut self, loss: KeypointLoss) {
        self.record("loss_diversity", loss.diversity);
        self.record("loss_cd", loss.coverage);
        self.add("loss_keypoint_total", loss.total, 1.0);
    }

    /// The pose loss ×`config.pose` (`loss_abs_pose`; `loss_pose_{R,t,s}`).
    pub fn pose(&mut self, loss: PoseLoss, config: &ObjectiveConfig) {
        self.add("loss_abs_pose", loss.total, config.pose);
        self.record("loss_pose_R", loss.rotation);
        self.record("loss_pose_t", loss.translation);
        self.record("loss_pose_s", loss.size);
    }

    /// The reconstruction loss, already weighted (`loss_recon`, `loss_delta`, `loss_recon_total`).
    pub fn reconstruction(&mut self, loss: ReconstructionLoss) {
        self.record("loss_recon", loss.chamfer);
        self.record("loss_delta", loss.delta);
        self.add("loss_recon_total", loss.total, 1.0);
    }

    /// The absolute scale loss ×`config.absolute_scale` (`loss_absolute_scale`;
    /// `loss_abs_translation`, `loss_abs_size`).
    pub fn absolute_scale(&mut self, loss: AbsoluteScaleLoss, config: &ObjectiveConfig) {
        self.add("loss_absolute_scale", loss.total, config.absolute_scale);
        self.record("loss_abs_translation", loss.translation);
        self.record("loss_abs_size", loss.size);
    }

    /// The relative log-scale loss ×`config.relative_scale` (`loss_rel_scale`).
    pub fn relative_scale(&mut self, loss: Tensor<1>, config: &ObjectiveConfig) {
        self.add("loss_rel_scale", loss, config.relative_scale);
    }

    /// The InfoNCE block, already weighted (`loss_infonce`, `loss_instance_consistency`,
    /// `stat_infonce_*`).
    pub fn infonce(&mut self, terms: InfoNceTerms) {
        self.record("loss_infonce", terms.infonce);
        if let Some(instance) = terms.instance {
            self.record("loss_instance_consistency", instance);
        }
        self.add("loss_infonce_total", terms.weighted, 1.0);
        let s = terms.stats;
        self.stat("stat_infonce_pos_count", s.pos_count);
        self.stat("stat_infonce_pos_sim", s.pos_sim);
        self.stat("stat_infonce_neg_sim", s.neg_sim);
        self.stat("stat_infonce_gap", s.gap);
        self.stat("stat_infonce_anchors", s.anchors as f32);
    }

    /// The objective to back-propagate, `[1]`; `None` before any term was added.
    pub fn total(&self) -> Option<Tensor<1>> {
        self.total.clone()
    }

    /// Every recorded term, in the order added.
    pub fn terms(&self) -> &[(String, Tensor<1>)] {
        &self.terms
    }

    /// The term recorded under `name`.
    pub fn term(&self, name: &str) -> Option<&Tensor<1>> {
        self.terms.iter().find(|(n, _)| n == name).map(|(_, t)| t)
    }

    /// Host values of every term, every diagnostic and `objective`, for logging. Reads each
    /// tensor back from its device.
    pub fn scalars(&self) -> Vec<(String, f32)> {
        let mut out: Vec<(String, f32)> = self
            .terms
            .iter()
            .map(|(n, t)| (n.clone(), t.clone().into_scalar::<f32>()))
            .collect();
        out.extend(self.stats.iter().cloned());
        if let Some(total) = &self.total {
            out.push(("objective".to_string(), total.clone().into_scalar::<f32>()));
        }
        out
    }

    /// Whether the total is finite (NaN/∞ means the step must be skipped); `true` when empty.
    pub fn is_finite(&self) -> bool {
        self.total
            .as_ref()
            .is_none_or(|t| t.clone().into_scalar::<f32>().is_finite())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Device;

    #[test]
    fn weights_sum_and_names() {
        let device = Device::flex();
        let one = |v: f32| Tensor::<1>::from_floats([v], &device);
        let mut objective = Objective::new();
        assert!(objective.total().is_none());
        objective.pose(
            PoseLoss {
                total: one(0.5),
                rotation: one(0.2),
                translation: one(0.6),
                size: one(0.4),
            },
            &ObjectiveConfig::new().with_pose(2.0),
        );
        objective.relative_scale(one(0.25), &ObjectiveConfig::new());
        let total = objective.total().unwrap().into_scalar::<f32>();
        assert!((total - (2.0 * 0.5 + 0.25)).abs() < 1e-6);
        let scalars = objective.scalars();
        let names: Vec<&str> = scalars.iter().map(|(n, _)| n.as_str()).collect();
        assert_eq!(
            names,
            [
                "loss_abs_pose",
                "loss_pose_R",
                "loss_pose_t",
                "loss_pose_s",
                "loss_rel_scale",
                "objective"
            ]
        );
        assert!(objective.is_finite());
        objective.add("broken", one(f32::NAN), 1.0);
        assert!(!objective.is_finite());
    }
}
