//! A tiny OPT-Pose forward and backward on a rendered multi-view synthetic scene, with the
//! paper's losses against the scene's ground truth: every term is finite, the objective has a
//! gradient, and it reaches the object branch.

use burn::tensor::{Device, Int, Tensor, TensorData};
use opt_data::synth::{SynthConfig, generate_sample};
use opt_geometry::{ImageSize, SymmetryCodes};
use opt_losses::{
    KeypointLossConfig, NocsLossConfig, Objective, ObjectiveConfig, PoseLossConfig, PoseTarget,
    ReconstructionLossConfig, RegressionLossConfig, depth_loss, keypoint_losses, nocs_loss,
    normalize_vggt_ground_truth, pose_loss, reconstruction_loss,
};
use opt_model::opt_pose::{ForwardMode, OptPoseConfig, OptPoseInput};

const SIZE: usize = 56;

#[test]
fn forward_backward_on_a_synthetic_two_view_scene() {
    let config = SynthConfig {
        size: ImageSize::new(SIZE, SIZE),
        views: 2,
        distractors: 0,
        ..SynthConfig::default()
    };
    let sample = generate_sample(&config, 7);
    let (b, s, hw) = (1usize, sample.views.len(), SIZE * SIZE);
    let device = Device::flex().autodiff();

    let mut rgb = Vec::new();
    let mut mask = Vec::new();
    let mut depth = Vec::new();
    let mut nocs = Vec::new();
    let mut ext = Vec::new();
    let mut abs_ext = Vec::new();
    let mut sizes = Vec::new();
    for f in &sample.views {
        for c in 0..3 {
            rgb.extend(f.rgb.iter().map(|p| p[c] as f32 / 255.0));
        }
        let target = f.objects[0].instance_id;
        mask.extend(
            f.mask
                .iter()
                .map(|m| if *m == target { 1.0f32 } else { 0.0 }),
        );
        depth.extend(f.depth.iter().copied());
        nocs.extend(f.nocs.iter().flatten().copied());
        let e = f.camera_from_world;
        for r in 0..3 {
            for c in 0..3 {
                ext.push(e.rotation[(r, c)] as f32);
            }
            ext.push(e.translation[r] as f32);
        }
        let pose = f.objects[0].pose;
        for r in 0..3 {
            for c in 0..3 {
                abs_ext.push(pose.rotation[(r, c)] as f32);
            }
            abs_ext.push(pose.translation[r] as f32);
        }
        sizes.extend(f.objects[0].metric_size().iter().map(|v| *v as f32));
    }
    let t =
        |v: Vec<f32>, shape: Vec<usize>| Tensor::<4>::from_data(TensorData::new(v, shape), &device);
    let images = Tensor::<5>::from_data(TensorData::new(rgb, [b, s, 3, SIZE, SIZE]), &device);
    let masks = t(mask.clone(), vec![b, s, SIZE, SIZE]);
    let depths = t(depth.clone(), vec![b, s, SIZE, SIZE]);
    let nocs_map = Tensor::<5>::from_data(TensorData::new(nocs, [b, s, SIZE, SIZE, 3]), &device);

    // VGGT's ground-truth normalisation gives the scale of the normalised frame.
    let mut cam = Vec::with_capacity(b * s * hw * 3);
    let mut world = Vec::with_capacity(b * s * hw * 3);
    for f in &sample.views {
        let inv = f.camera_from_world.inverse();
        for (i, &z) in f.depth.iter().enumerate() {
            let p = f
                .intrinsics
                .unproject((i % SIZE) as f64, (i / SIZE) as f64, z as f64);
            let q = inv.apply(&p);
            cam.extend([p.x as f32, p.y as f32, p.z as f32]);
            world.extend([q.x as f32, q.y as f32, q.z as f32]);
        }
    }
    let valid = depths.clone().greater_elem(0.0);
    let norm = normalize_vggt_ground_truth(
        t(ext, vec![b, s, 3, 4]),
        Tensor::from_data(TensorData::new(cam, [b, s, SIZE, SIZE, 3]), &device),
        Tensor::from_data(TensorData::new(world, [b, s, SIZE, SIZE, 3]), &device),
        depths.clone(),
        valid.clone(),
        true,
    );

    let mut input = OptPoseInput::new(images);
    input.masks = Some(masks);
    input.num_points = 64;
    input.sensor_depth = Some(depths);
    input.nocs_map = Some(nocs_map);
    let model = OptPoseConfig::tiny().init(&device);
    let out = model.forward(input, ForwardMode::Train { seed: 1 });

    let symmetry: Vec<SymmetryCodes> = sample
        .views
        .iter()
        .map(|f| {
            if f.objects[0].symmetric {
                SymmetryCodes::CONTINUOUS_Y
            } else {
                SymmetryCodes::NONE
            }
        })
        .collect();
    let cfg = ObjectiveConfig::new();
    let mut objective = Objective::new();
    objective.depth(
        depth_loss(
            out.geometry.depth.clone(),
            out.geometry.depth_conf.clone(),
            norm.depths.clone(),
            valid,
            &RegressionLossConfig::new(),
        ),
        &cfg,
    );
    objective.nocs(
        nocs_loss(
            out.object.nocs.clone(),
            out.object.kpt_nocs_gt.clone().expect("dense NOCS given"),
            Some(&symmetry),
            &NocsLossConfig::new(),
        ),
        &cfg,
    );
    let points_c = out.points.points_pm.clone()
        - out
            .points
            .center_pm
            .clone()
            .expand(out.points.points_pm.dims());
    objective.keypoints(keypoint_losses(
        out.object.keypoints_centred.clone(),
        points_c,
        Tensor::<3>::from_data(TensorData::new(sizes.clone(), [b, s, 3]), &device),
        &KeypointLossConfig::new(),
    ));
    objective.reconstruction(reconstruction_loss(
        out.object.reconstruction.model.clone(),
        out.object.reconstruction.delta.clone(),
        out.points.points_pm.clone(),
        &ReconstructionLossConfig::new(),
    ));
    objective.pose(
        pose_loss(
            out.object.pose.rotation.clone(),
            out.object.pose.translation.clone(),
            out.object.pose.size.clone(),
            PoseTarget {
                abs_extrinsics: t(abs_ext, vec![b, s, 3, 4]),
                sizes: Tensor::<3>::from_data(TensorData::new(sizes, [b, s, 3]), &device),
                avg_scale: Some(norm.scale.clone()),
                symmetry: Some(&symmetry),
            },
            &PoseLossConfig::new(),
        ),
        &cfg,
    );
    assert!(objective.is_finite(), "{:?}", objective.scalars());
    for (name, value) in objective.scalars() {
        assert!(value.is_finite(), "{name} = {value}");
    }
    let total = objective.total().expect("terms");
    let grads = total.backward();
    let g = model
        .pose_head
        .translation_estimator
        .l_4
        .weight
        .val()
        .grad(&grads)
        .expect("the pose head gets a gradient");
    let g = g.abs().sum().into_scalar::<f32>();
    assert!(g.is_finite() && g > 0.0, "pose head gradient {g}");
    let choose: Tensor<3, Int> = out.points.choose;
    assert_eq!(choose.dims(), [b, s, 64]);
}
