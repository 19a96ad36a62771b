//! Stage 3: visual features (the feature-only DPT gathered at the pixels) and geometric
//! features (PointNet++ or Sonata on the centred points, colours and normals), each projected to
//! D/2.

use burn::module::Module;
use burn::tensor::{Device, Tensor};

use super::{BranchPoints, OptPose, OptPoseConfig, OptPoseInput, PointFeatures};
use crate::layers::conv1d;
use crate::object::GeometricEncoder;
use crate::sonata::{
    FrameCloud, OrderShuffle, PointLookup, Sonata, SonataChoices, SonataOutput, VoxelPick,
};
use crate::vggt::VggtOutput;

impl OptPose {
    /// Visual and geometric features at the sampled pixels; Sonata's random choices come from
    /// the input or from `seed`.
    pub fn point_features(
        &self,
        input: &OptPoseInput,
        geometry: &VggtOutput,
        points: &BranchPoints,
        seed: u64,
    ) -> PointFeatures {
        let [b, s, k, _] = points.colors.dims();
        let [_, _, _, h, w] = input.images.dims();
        let bs = b * s;
        let visual_feats = self.nocs_head.visual_extractor.features(
            &geometry.aggregated_tokens,
            (h, w),
            geometry.patch_start_idx,
        );
        let c_vis = visual_feats.dims()[2];
        let idx = points
            .choose
            .clone()
            .clamp(0, (h * w - 1) as i64)
            .reshape([bs, 1, k])
            .expand([bs, c_vis, k]);
        let rgb_local = conv1d(
            &self.visual_projector_0,
            visual_feats
                .clone()
                .reshape([bs, c_vis, h * w])
                .gather(2, idx),
        );
        let colors = points.colors.clone().reshape([bs, k, 3]);
        let normals = points.normals.clone().reshape([bs, k, 3]);
        let (geometric, sonata) = match (&self.geometric_encoder, &self.sonata_backbone) {
            (Some(pointnet), _) => {
                let channels = Tensor::cat(vec![colors, normals], 2).swap_dims(1, 2);
                (pointnet.encode(points.centred.clone(), channels), None)
            }
            (None, Some(sonata)) => {
                let (f, out) = sonata.encode(
                    points.centred.clone(),
                    colors,
                    normals,
                    input.sonata_choices.as_ref(),
                    seed,
                );
                (f, Some(out))
            }
            (None, None) => unreachable!("OptPose is built with one geometric encoder"),
        };
        let pts_local = conv1d(&self.pts_projector, geometric.clone());
        PointFeatures {
            visual_feats,
            rgb_local,
            geometric,
            sonata,
            pts_local,
        }
    }
}

/// OPT-Pose's `SonataBackbone`: the encoder (`model`) and how its features reach the points.
#[derive(Module, Debug)]
pub struct SonataBackbone {
    /// `sonata_backbone.model`.
    pub model: Sonata,
    #[module(skip)]
    point_lookup: PointLookup,
}

impl SonataBackbone {
    /// The model's Sonata encoder and point lookup.
    pub(super) fn new(config: &OptPoseConfig, device: &Device) -> Self {
        Self {
            model: config.sonata.init(device),
            point_lookup: config.sonata_point_lookup,
        }
    }

    /// Per-frame points `[F, K, 3]` (metres, the object branch's centred points), colours in
    /// [0, 1] and normals `[F, K, 3]` → point features `[F, C, K]`, and the encoder's whole
    /// output. Host transform (no gradient
    /// reaches the inputs, as in the reference's NumPy transform), then the encoder.
    ///
    /// # Panics
    /// If a point is not finite or the cloud exceeds the serialization's range (a diverged point
    /// map); the message names the frame and point.
    pub fn encode(
        &self,
        points: Tensor<3>,
        colors: Tensor<3>,
        normals: Tensor<3>,
        choices: Option<&SonataChoices>,
        seed: u64,
    ) -> (Tensor<3>, SonataOutput) {
        let [f, k, _] = points.dims();
        let host = |t: Tensor<3>| -> Vec<[f32; 3]> {
            opt_kernels::host::values_f32(t)
                .chunks_exact(3)
                .map(|c| [c[0], c[1], c[2]])
                .collect()
        };
        let (p, c, n) = (host(points), host(colors), host(normals));
        let frames: Vec<FrameCloud> = (0..f)
            .map(|i| FrameCloud {
                coord: p[i * k..(i + 1) * k].to_vec(),
                color: c[i * k..(i + 1) * k].to_vec(),
                normal: n[i * k..(i + 1) * k].to_vec(),
            })
            .collect();
        let (pick, shuffle) = match choices {
            Some(choices) => choices.as_given(),
            None => (
                VoxelPick::Seeded(seed ^ 0x50_4E_41_54_41),
                OrderShuffle::Seeded(seed ^ 0x0_5E_41_A1),
            ),
        };
        let out = self
            .model
            .forward(&frames, pick, shuffle, false)
            .unwrap_or_else(|e| panic!("{e}"));
        let c_out = out.voxel_features.dims()[1];
        let features = out
            .point_features(self.point_lookup)
            .reshape([f, k, c_out])
            .swap_dims(1, 2);
        (features, out)
    }
}
