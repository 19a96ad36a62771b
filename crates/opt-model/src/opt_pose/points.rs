//! Stage 2: the K pixels of every frame and their points — point-map, depth, colour, normal —
//! and the object-branch points centred on one centre.

use burn::tensor::Tensor;
use opt_geometry::batched::{depth_to_camera_points, normals_from_camera_points};
use opt_kernels::reduce::Reductions;

use super::{BranchPoints, OptPose, OptPoseInput, PointSource};
use crate::object::{gather_pixels, sample_indices};
use crate::vggt::VggtOutput;

impl OptPose {
    /// The input's pixels (or K drawn from the masks — the whole image without them — from
    /// `seed`) and their points: point map, predicted-depth points and normals, colours, and the
    /// object-branch points ([`PointSource`]) with their centre.
    ///
    /// # Panics
    /// If `point_source = sensor_depth` and the input has no sensor depth or intrinsics.
    pub fn branch_points(
        &self,
        input: &OptPoseInput,
        geometry: &VggtOutput,
        seed: u64,
    ) -> BranchPoints {
        let [b, s, _, h, w] = input.images.dims();
        let device = input.images.device();
        let choose = match (&input.choose, &input.masks) {
            (Some(c), _) => c.clone(),
            (None, Some(m)) => sample_indices(m.clone(), input.num_points, seed),
            (None, None) => {
                sample_indices(Tensor::ones([b, s, h, w], &device), input.num_points, seed)
            }
        };
        let k = choose.dims()[2];
        let camera_points_dense = depth_to_camera_points(
            geometry.depth.clone().reshape([b, s, h, w]),
            geometry.intrinsics.clone(),
        );
        let normals_dense = normals_from_camera_points(camera_points_dense.clone());
        let normals = gather_pixels(normals_dense.clone(), choose.clone());
        let points_cam = gather_pixels(camera_points_dense.clone(), choose.clone());
        let colors = gather_pixels(
            input.images.clone().permute([0, 1, 3, 4, 2]),
            choose.clone(),
        );
        let points_pm = gather_pixels(geometry.world_points.clone(), choose.clone());
        let branch_points = match self.point_source {
            PointSource::PointMap => points_pm.clone(),
            PointSource::SensorDepth => {
                let sensor = input
                    .sensor_depth
                    .clone()
                    .expect("point_source = sensor_depth needs sensor depth in the input");
                let known = input
                    .intrinsics
                    .clone()
                    .expect("point_source = sensor_depth needs the intrinsics in the input");
                gather_pixels(depth_to_camera_points(sensor, known), choose.clone())
            }
        };
        let center_pm = match self.point_source {
            PointSource::PointMap => branch_points
                .clone()
                .mean_over(2)
                .mean_over(1)
                .expand([b, s, 1, 3]),
            PointSource::SensorDepth => branch_points.clone().mean_over(2),
        };
        let centred = (branch_points.clone() - center_pm.clone().expand([b, s, k, 3]))
            .detach()
            .clamp(-self.point_clamp, self.point_clamp)
            .reshape([b * s, k, 3]);
        BranchPoints {
            choose,
            camera_points_dense,
            normals_dense,
            points_pm,
            points_cam,
            colors,
            normals,
            branch_points,
            center_pm,
            centred,
        }
    }
}
