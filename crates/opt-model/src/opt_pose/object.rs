//! Stage 4: the object branch on the fused point features — keypoints, visual–geometric fusion,
//! cross-frame attention, the object embedding `z_obj`, NOCS, the pose/size head and the
//! reconstructor.

use burn::tensor::Tensor;
use rand_chacha::ChaCha8Rng;

use super::augmentation::Augmentation;
use super::{BranchPoints, ObjectPrediction, OptPose, OptPoseInput, PointFeatures, Reconstruction};
use crate::object::{gather_pixels, pool_over_views};

impl OptPose {
    /// The object branch (stage 4 of [`OptPose::forward`]) on the earlier stages' `points` and
    /// `features`; of `input` it reads only the dense NOCS map (for the keypoint NOCS target).
    /// `augment` is the training augmentations' RNG: with it the pose head and the
    /// reconstructor read the keypoints under the reference's random pose perturbation, whose
    /// effect on their outputs is then undone.
    pub fn object_prediction(
        &self,
        input: &OptPoseInput,
        points: &BranchPoints,
        features: &PointFeatures,
        augment: Option<&mut ChaCha8Rng>,
    ) -> ObjectPrediction {
        let [b, s, k, _] = points.colors.dims();
        let (bs, m, d) = (b * s, self.num_keypoints, self.feature_width());
        let detected = self.keypoint_detector.forward(
            features.rgb_local.clone(),
            features.pts_local.clone(),
            points.centred.clone(),
        );
        let fusion_blocks = self.visual_geo_fusion.forward_blocks(
            detected.features.clone(),
            detected.positions.clone().detach(),
            detected.fused.clone(),
            points.centred.clone(),
        );
        let mut fused = fusion_blocks.last().cloned().expect("the fusion's output");
        if let Some(attn) = &self.cross_frame_attn {
            fused = attn.forward(fused, b, s, false);
        }
        let z_obj_per_frame = self.obj_encoder.forward(fused.clone());
        let z = match self.cross_frame_z_obj {
            true => pool_over_views(z_obj_per_frame.clone(), b, s, false),
            false => z_obj_per_frame.clone(),
        };
        let predictor = &self.nocs_head.nocs_predictor;
        let nocs_logits = predictor.logits(fused.clone(), Some(z.clone()));
        let nocs = predictor
            .nocs_from_logits(nocs_logits.clone())
            .reshape([b, s, m, 3]);
        let z_obj = z.reshape([b, s, d]);
        let keypoints_centred = detected.positions.clone().reshape([b, s, m, 3]);
        let keypoint_features = fused.reshape([b, s, m, d]);
        let heat_map = detected.heatmap.clone().reshape([b, s, m, k]);

        let device = keypoints_centred.device();
        let augmentation =
            augment.map(|rng| Augmentation::draw(b, s, self.pose_head.multi_view(), rng, &device));
        let (keypoints_in, center_in) = match &augmentation {
            Some(a) => (
                a.apply(keypoints_centred.clone()),
                a.apply(points.center_pm.clone()),
            ),
            None => (keypoints_centred.clone(), points.center_pm.clone()),
        };
        let mut pose = self.pose_head.forward(
            nocs.clone(),
            keypoints_in.clone(),
            keypoint_features.clone(),
            Some(center_in),
            Some(z_obj.clone()),
        );
        if let Some(a) = &augmentation {
            pose = a.undo(pose);
        }
        let reconstruction = self.reconstruct(
            keypoints_in.reshape([bs, m, 3]).swap_dims(1, 2),
            keypoint_features
                .clone()
                .reshape([bs, m, d])
                .swap_dims(1, 2),
            points.center_pm.clone(),
            augmentation.as_ref(),
        );
        let kpt_nocs_gt = input.nocs_map.as_ref().map(|map| {
            let dense = gather_pixels(map.clone(), points.choose.clone()).reshape([bs, k, 3]);
            heat_map
                .clone()
                .detach()
                .reshape([bs, m, k])
                .matmul(dense)
                .reshape([b, s, m, 3])
        });
        ObjectPrediction {
            keypoints: keypoints_centred.clone() + points.center_pm.clone().expand([b, s, m, 3]),
            detected,
            fusion_blocks,
            z_obj_per_frame,
            z_obj,
            heat_map,
            keypoints_centred,
            keypoint_features,
            nocs_logits,
            nocs,
            kpt_nocs_gt,
            pose,
            reconstruction,
        }
    }

    /// The reconstructor on keypoint positions `[N, 3, M]` and features `[N, D, M]`, its points
    /// carried back to frame 0's camera: the augmentation undone, the centre `[B, S, 1, 3]`
    /// added.
    fn reconstruct(
        &self,
        keypoints_in: Tensor<3>,
        features_in: Tensor<3>,
        center: Tensor<4>,
        augmentation: Option<&Augmentation>,
    ) -> Reconstruction {
        let [b, s, _, _] = center.dims();
        let bs = b * s;
        let (centred, delta) = self
            .reconstructor
            .forward(keypoints_in.clone(), features_in.clone());
        let n = centred.dims()[2];
        let mut points = centred.clone().swap_dims(1, 2); // [N, M·P, 3]
        if let Some(a) = augmentation {
            points = a.undo_points(points);
        }
        let points = points + center.reshape([bs, 1, 3]).expand([bs, n, 3]);
        Reconstruction {
            keypoints_in,
            features_in,
            centred,
            model: points.swap_dims(1, 2).reshape([b, s, 3, n]),
            delta: delta.reshape([b, s, n, 3]),
        }
    }
}
