//! The whole OPT-Pose forward against the reference `OPT.forward` (`fixtures/opt-pose-*/`,
//! README there): the reference model at tiny widths (Sonata included), random weights, every
//! random choice pinned, two calls — the evaluation script's (no masks, relative-scale head on)
//! and the trainer's (masks and crop boxes, relative-scale head off). Every size comes from the
//! fixture's `config.json`; every case folder `opt-pose-*` with an `io.safetensors` runs.

use std::collections::BTreeSet;
use std::path::Path;

use burn::tensor::{Device, Tensor, TensorData};
use opt_fixtures::{TensorFile, Values, json, values};
use opt_model::checkpoint::LoadMode;
use opt_model::object::{
    AbsoluteScaleHeadConfig, NocsPredictorConfig, PointNet2MsgConfig, PoseHeadConfig,
    ReconstructorConfig, RelScaleHeadConfig,
};
use opt_model::opt_pose::{
    ForwardMode, GeometricEncoderKind, OptPose, OptPoseConfig, OptPoseInput, OptPoseOutput,
    POINTNET_RADII, PointSource,
};
use opt_model::sonata::{PointLookup, SerializationOrder, SonataChoices, SonataConfig};
use opt_model::vggt::VggtConfig;

fn uint(v: &serde_json::Value, key: &str) -> usize {
    v[key]
        .as_u64()
        .unwrap_or_else(|| panic!("config.json: '{key}' is not an integer")) as usize
}

fn uints(v: &serde_json::Value, key: &str) -> Vec<usize> {
    v[key]
        .as_array()
        .unwrap_or_else(|| panic!("config.json: '{key}' is not a list"))
        .iter()
        .map(|x| x.as_u64().expect("an integer") as usize)
        .collect()
}

fn uint4(v: &serde_json::Value, key: &str) -> [usize; 4] {
    uints(v, key).try_into().expect("four entries")
}

fn lists(v: &serde_json::Value, key: &str) -> Vec<Vec<usize>> {
    v[key]
        .as_array()
        .unwrap_or_else(|| panic!("config.json: '{key}' is not a list"))
        .iter()
        .map(|l| {
            l.as_array()
                .expect("a list")
                .iter()
                .map(|x| x.as_u64().expect("an integer") as usize)
                .collect()
        })
        .collect()
}

/// The model the fixture's constructor arguments build.
fn config_of(meta: &serde_json::Value, weights: &TensorFile) -> OptPoseConfig {
    let c = &meta["opt_constructor_kwargs"];
    for (key, want) in [
        ("enable_camera", true),
        ("enable_point", true),
        ("enable_depth", true),
        ("enable_nocs", true),
        ("enable_pose", true),
        ("enable_metric_scale", true),
        ("use_film_conditioning", true),
    ] {
        assert_eq!(
            c[key].as_bool(),
            Some(want),
            "config.json: unsupported {key}"
        );
    }
    assert_eq!(
        c["pose_head_type"], "mlp",
        "config.json: unsupported pose_head_type"
    );
    let agg = &c["aggregator_kwargs"];
    let dino = &agg["patch_embed_kwargs"];
    let cam = &c["camera_head_kwargs"];
    let dpt = &c["dpt_kwargs"];
    let nocs = &c["nocs_kwargs"];
    let d = uint(c, "d_model");
    let vggt = VggtConfig {
        img_size: uint(c, "img_size"),
        patch_size: uint(c, "patch_size"),
        embed_dim: uint(c, "embed_dim"),
        depth: uint(agg, "depth"),
        num_heads: uint(agg, "num_heads"),
        num_register_tokens: weights.shape("aggregator.register_token")[2],
        dino_depth: uint(dino, "depth"),
        dino_num_heads: uint(dino, "num_heads"),
        camera_trunk_depth: uint(cam, "trunk_depth"),
        camera_num_heads: uint(cam, "num_heads"),
        camera_iterations: meta["io"]
            .as_object()
            .unwrap()
            .keys()
            .filter(|k| k.starts_with("out.pose_enc_list."))
            .count(),
        dpt_features: uint(dpt, "features"),
        dpt_out_channels: uint4(dpt, "out_channels"),
        dpt_layer_idx: uint4(dpt, "intermediate_layer_idx"),
    };
    let pose = &c["pose_head_kwargs"];
    let recon = &c["recon_kwargs"];
    let abs = &c["abs_scale_kwargs"];
    let pn2 = &abs["pn2_kwargs"];
    let s = &meta["sonata_config"];
    let radii: Vec<Vec<f64>> = POINTNET_RADII.iter().map(|r| r.to_vec()).collect();
    let sonata = SonataConfig::new(
        s["order"]
            .as_array()
            .unwrap()
            .iter()
            .map(|o| o.as_str().unwrap().parse::<SerializationOrder>().unwrap())
            .collect(),
        uints(s, "stride"),
        uints(s, "enc_depths"),
        uints(s, "enc_channels"),
        uints(s, "enc_num_head"),
        uints(s, "enc_patch_size"),
    )
    .with_mlp_ratio(s["mlp_ratio"].as_f64().unwrap())
    .with_qkv_bias(s["qkv_bias"].as_bool().unwrap())
    .with_mask_token(s["mask_token"].as_bool().unwrap());
    assert_eq!(sonata.out_channels(), uint(c, "sonata_dim"));
    let mut config = OptPoseConfig::tiny();
    config.vggt = vggt;
    config.num_keypoints = uint(c, "kpt_num");
    config.feature_dim = d;
    config.visual_features = uint(nocs, "features");
    config.visual_out_channels = Some(uint4(nocs, "out_channels"));
    config.visual_layer_idx = Some(uint4(nocs, "intermediate_layer_idx"));
    config.geometric_encoder = GeometricEncoderKind::Sonata;
    config.sonata = sonata;
    config.sonata_point_lookup = PointLookup::Reference;
    config.fusion_k = uints(c, "K_list");
    config.cross_frame_attention = c["cross_frame_nocs_attn"].as_bool().unwrap();
    config.cross_frame_z_obj = c["cross_frame_z_obj"].as_bool().unwrap();
    config.nocs =
        NocsPredictorConfig::new(d, uint(nocs, "d_obj")).with_hidden(uint(nocs, "hidden"));
    config.pose = PoseHeadConfig::new(d, uint(pose, "d_obj"))
        .with_pts_hidden(uint(pose, "pts_hidden"))
        .with_pts_out(uint(pose, "pts_out"))
        .with_pose_hidden(uint(pose, "pose_hidden"))
        .with_pose_local(uint(pose, "pose_local"))
        .with_pose_global(uint(pose, "pose_global"))
        .with_film_hidden(uint(pose, "film_hidden"))
        .with_est_hidden(uints(pose, "est_hidden"))
        .with_multi_view_aggregation(c["multi_view_pose_aggregation"].as_bool().unwrap());
    config.reconstructor = ReconstructorConfig::new(d)
        .with_pos_enc_hidden(uints(recon, "pos_enc_hidden"))
        .with_decoder_hidden(uint(recon, "decoder_hidden"));
    config.absolute_scale = Some(
        AbsoluteScaleHeadConfig::new(
            d,
            d / 2,
            PointNet2MsgConfig::new(radii, 3 + d / 2)
                .with_npoints(uints(pn2, "npoints"))
                .with_nsamples(uints(pn2, "nsamples"))
                .with_sa_mlps(lists(pn2, "sa_mlps"))
                .with_fp_mlps(lists(pn2, "fp_mlps")),
        )
        .with_z_proj_dim(uint(abs, "zproj_dim"))
        .with_mlp_hidden(uints(abs, "head_hidden")),
    );
    assert_eq!(
        uint(abs, "pn_out"),
        lists(pn2, "fp_mlps")[0].last().copied().unwrap()
    );
    config.relative_scale = c["enable_rel_scale"].as_bool().unwrap().then(|| {
        RelScaleHeadConfig::new(d, uint(nocs, "features"))
            .with_hidden_dim(uint(&c["rel_scale_kwargs"], "hidden_dim"))
    });
    config.point_source = PointSource::PointMap;
    config.validate().expect("the fixture's sizes fit together");
    config
}

fn float<const D: usize>(io: &TensorFile, key: &str, device: &Device) -> Tensor<D> {
    io.tensor::<D>(key, device)
}

fn uint8_as_float<const D: usize>(io: &TensorFile, key: &str, device: &Device) -> Tensor<D> {
    let stored = &io.tensors[key];
    let v: Vec<f32> = match &stored.values {
        Values::I64(v) => v.iter().map(|&x| x as f32).collect(),
        Values::I32(v) => v.iter().map(|&x| x as f32).collect(),
        Values::U8(v) => v.iter().map(|&x| f32::from(x)).collect(),
        Values::Bool(v) => v.iter().map(|&x| f32::from(u8::from(x))).collect(),
        Values::F32(v) => v.clone(),
        other => panic!("{key}: {other:?}"),
    };
    Tensor::from_data(TensorData::new(v, stored.shape.clone()), device)
}

fn pins(io: &TensorFile, prefix: &str) -> SonataChoices {
    let perm = io.i64(&format!("{prefix}pin.sonata.order_perm"));
    let n = io.shape(&format!("{prefix}pin.sonata.order_perm"))[1];
    SonataChoices {
        picks: io
            .i64(&format!("{prefix}pin.sonata.gridsample_select"))
            .iter()
            .map(|&i| i as usize)
            .collect(),
        order_perms: perm
            .chunks(n)
            .map(|r| r.iter().map(|&i| i as usize).collect())
            .collect(),
    }
}

/// Compares outputs, collecting every mismatch (so one run shows them all).
struct Report<'a> {
    io: &'a TensorFile,
    case: String,
    atol: f32,
    rtol: f32,
    checked: BTreeSet<String>,
    failures: Vec<String>,
}

impl Report<'_> {
    fn check<const D: usize>(&mut self, key: &str, got: Tensor<D>) {
        let shape = got.dims().to_vec();
        self.check_flat(key, &shape, values(got));
    }

    /// `got` in row-major order with the given shape.
    fn check_flat(&mut self, key: &str, shape: &[usize], got: Vec<f32>) {
        self.checked.insert(key.to_string());
        let want_shape = self.io.shape(key);
        if shape != want_shape.as_slice() {
            self.failures
                .push(format!("{key}: shape {shape:?}, reference {want_shape:?}"));
            return;
        }
        let want = self.io.f32(key);
        let mut worst: Option<(usize, f32)> = None;
        for (i, (g, w)) in got.iter().zip(&want).enumerate() {
            let bad = if w.is_nan() || g.is_nan() {
                w.is_nan() != g.is_nan()
            } else {
                (g - w).abs() > self.atol + self.rtol * w.abs()
            };
            if bad {
                let d = (g - w).abs();
                if worst.is_none_or(|(_, e)| d > e || d.is_nan()) {
                    worst = Some((i, d));
                }
            }
        }
        if let Some((i, _)) = worst {
            let max = got
                .iter()
                .zip(&want)
                .map(|(g, w)| (g - w).abs())
                .filter(|d| d.is_finite())
                .fold(0f32, f32::max);
            self.failures.push(format!(
                "{key}: entry {i} is {} but the reference has {} (max |diff| {max:.3e})",
                got[i], want[i]
            ));
        }
    }

    /// Host values whose shape is the reference's when their count is.
    fn values(&mut self, key: &str, got: Vec<f32>) {
        let mut shape = self.io.shape(key);
        if got.len() != shape.iter().product::<usize>() {
            shape = vec![got.len()];
        }
        self.check_flat(key, &shape, got);
    }

    fn ints(&mut self, key: &str, got: Vec<i64>) {
        self.checked.insert(key.to_string());
        let want = self.io.i64(key);
        if got != want {
            let first = got.iter().zip(&want).position(|(g, w)| g != w);
            self.failures.push(format!(
                "{key}: {} integers, reference {}; first difference at {first:?}",
                got.len(),
                want.len()
            ));
        }
    }

    fn check_bool<const D: usize>(&mut self, key: &str, got: Tensor<D, burn::tensor::Bool>) {
        self.checked.insert(key.to_string());
        let got: Vec<bool> = got
            .into_data()
            .convert::<bool>()
            .try_to_vec::<bool>()
            .unwrap();
        let Values::Bool(want) = &self.io.tensors[key].values else {
            panic!("{key} is not bool")
        };
        if &got != want {
            self.failures
                .push(format!("{key}: {got:?}, reference {want:?}"));
        }
    }

    fn finish(self) {
        println!("{}: {} tensors compared", self.case, self.checked.len());
        assert!(
            self.failures.is_empty(),
            "{}: {} of {} tensors differ from the reference:\n  {}",
            self.case,
            self.failures.len(),
            self.checked.len(),
            self.failures.join("\n  ")
        );
    }
}

fn check_outputs(r: &mut Report<'_>, p: &str, out: &OptPoseOutput) {
    let key = |k: &str| format!("{p}{k}");
    for (i, enc) in out.geometry.pose_enc.iter().enumerate() {
        r.check(&key(&format!("out.pose_enc_list.{i}")), enc.clone());
    }
    r.check(
        &key("out.pose_enc"),
        out.geometry.pose_enc_projection.clone(),
    );
    if r.io.has(&key("out.intrinsics_enc_gt")) {
        r.check(
            &key("out.intrinsics_enc_gt"),
            out.geometry.pose_enc_projection.clone().narrow(2, 7, 2),
        );
    }
    r.check(&key("out.depth"), out.geometry.depth.clone());
    r.check(&key("out.depth_conf"), out.geometry.depth_conf.clone());
    r.check(&key("out.world_points"), out.geometry.world_points.clone());
    r.check(
        &key("out.world_points_conf"),
        out.geometry.world_points_conf.clone(),
    );
    r.check(&key("out.color"), out.points.colors.clone());
    r.check(&key("out.normal"), out.points.normals.clone());
    r.check(&key("out.pts_3d_cam"), out.points.points_cam.clone());
    r.check(&key("out.pts_3d_pm"), out.points.points_pm.clone());
    // The predicted-depth points' centre per frame (returned by the reference, unused).
    let [b, s, k, _] = out.points.points_cam.dims();
    let center = out.points.points_cam.clone().mean_dim(2);
    r.check(&key("out.center"), center.clone());
    r.check(
        &key("out.pts_3d_cam_c"),
        out.points.points_cam.clone() - center.expand([b, s, k, 3]),
    );
    r.check(&key("out.center_pm"), out.points.center_pm.clone());
    r.check(
        &key("out.pts_3d_pm_c"),
        out.points.points_pm.clone() - out.points.center_pm.clone().expand([b, s, k, 3]),
    );
    r.check(&key("out.visual_feats"), out.features.visual_feats.clone());
    r.check(&key("out.heat_map"), out.object.heat_map.clone());
    r.check(&key("out.pred_kpt_3d"), out.object.keypoints.clone());
    r.check(&key("out.z_obj"), out.object.z_obj.clone());
    r.check(&key("out.nocs"), out.object.nocs.clone());
    if let Some(gt) = &out.object.kpt_nocs_gt {
        r.check(&key("out.kpt_nocs_gt"), gt.clone());
    }
    r.check(
        &key("out.abs_pose.rotation"),
        out.object.pose.rotation.clone(),
    );
    r.check(
        &key("out.abs_pose.translation"),
        out.object.pose.translation.clone(),
    );
    r.check(&key("out.abs_pose.size"), out.object.pose.size.clone());
    r.check(&key("out.abs_pose.scale"), out.object.pose.scale.clone());
    r.check(
        &key("out.abs_pose.transform_4x4"),
        out.object.pose.transform.clone(),
    );
    r.check(
        &key("out.recon_model"),
        out.object.reconstruction.model.clone(),
    );
    r.check(
        &key("out.recon_delta"),
        out.object.reconstruction.delta.clone(),
    );
    if let Some(abs) = &out.absolute_scale {
        r.check(&key("out.abs_translation"), abs.translation.clone());
        r.check(&key("out.abs_size"), abs.size.clone());
        r.check_bool(&key("out.abs_valid_mask"), abs.valid.clone());
    }
    if let Some((rts, scales)) = out.test_script_poses() {
        r.check(&key("post.pred_RTs"), rts);
        r.check(&key("post.pred_scales"), scales);
    }
    if let Some(abs) = &out.absolute_scale {
        r.check(&key("out.derived_scale"), abs.derived_scale.clone());
    }
    if let Some(rel) = &out.relative_scale {
        r.check(&key("out.log_avg_scale_per_frame"), rel.log_scale.clone());
        r.check(&key("out.avg_scale_rgb"), rel.log_scale.clone().exp());
        r.check(&key("out.avg_scale_rgb_confidence"), rel.confidence.clone());
    }
}

fn flat3<T: Copy>(v: &[[T; 3]]) -> Vec<T> {
    v.iter().flatten().copied().collect()
}

fn as_i64(v: &[usize]) -> Vec<i64> {
    v.iter().map(|&x| x as i64).collect()
}

/// The stored intermediates (`mid.*`), where this port has them.
fn check_intermediates(r: &mut Report<'_>, p: &str, model: &OptPose, out: &OptPoseOutput) {
    let key = |k: &str| format!("{p}{k}");
    let [b, s, k, _] = out.points.points_pm.dims();
    let bs = b * s;
    let (points, features, object) = (&out.points, &out.features, &out.object);
    let [_, _, m, d] = object.keypoint_features.dims();
    for (i, tok) in out.geometry.aggregated_tokens.iter().enumerate() {
        let name = key(&format!("mid.agg.tokens.{i}"));
        if r.io.has(&name) {
            r.check(&name, tok.clone());
        }
    }
    let has = |r: &Report<'_>, k: &str| r.io.has(k);
    if has(r, &key("mid.cam_pts_dense")) {
        r.check(
            &key("mid.cam_pts_dense"),
            points.camera_points_dense.clone(),
        );
        r.check(&key("mid.normals_dense"), points.normals_dense.clone());
        r.check(&key("mid.rgb_local"), features.rgb_local.clone());
        r.check(&key("mid.pts_local"), features.pts_local.clone());
    }
    let c_geo = features.geometric.dims()[1];
    r.check(
        &key("mid.sonata_feat"),
        features
            .geometric
            .clone()
            .swap_dims(1, 2)
            .reshape([b, s, k, c_geo]),
    );
    let sonata = features.sonata.as_ref().expect("a Sonata model");
    r.ints(
        &key("mid.sonata.collated.inverse"),
        as_i64(&sonata.sampled.inverse_local),
    );
    if has(r, &key("mid.kpt.feature_xframe")) {
        r.check(
            &key("mid.kpt.feature_xframe"),
            object.keypoint_features.clone().reshape([bs, m, d]),
        );
    }
    if let Some(abs) = &out.absolute_scale {
        r.check(&key("mid.abs.pts_3d_sensor"), abs.sensor_points.clone());
    }
    if !p.is_empty() {
        return; // call B stores only the entries above
    }
    r.check(
        "mid.sonata_feat_if_inverse_had_offsets",
        sonata
            .point_features(PointLookup::PerFrame)
            .reshape([b, s, k, c_geo]),
    );
    r.check("mid.sonata.in_coord_raw", points.centred.clone());
    r.check(
        "mid.sonata.in_color_raw",
        out.points.colors.clone().reshape([bs, k, 3]),
    );
    r.check(
        "mid.sonata.in_normal_raw",
        out.points.normals.clone().reshape([bs, k, 3]),
    );
    let sm = &sonata.sampled;
    r.values("mid.sonata.center_shift", flat3(&sm.shift));
    r.values("mid.sonata.coord_centered", flat3(&sm.centered));
    r.ints("mid.sonata.grid_coord_point", flat3(&sm.grid_coord_point));
    r.ints(
        "mid.sonata.fnv_hash_as_i64",
        sm.hash.iter().map(|&h| h as i64).collect(),
    );
    r.ints("mid.sonata.inverse_local", as_i64(&sm.inverse_local));
    r.values("mid.sonata.collated.coord", flat3(&sm.coord));
    r.ints("mid.sonata.collated.grid_coord", flat3(&sm.grid_coord));
    r.values("mid.sonata.collated.color", flat3(&sm.color));
    r.values("mid.sonata.collated.feat", sm.features());
    r.ints("mid.sonata.collated.offset", as_i64(&sm.offsets));
    r.check("mid.sonata.embedding_out", sonata.embedding.clone());
    for (i, stage) in sonata.stages.iter().enumerate() {
        let l = &stage.layout;
        let sk = |k: &str| format!("mid.sonata.stage{i}.{k}");
        r.check(&sk("feat"), stage.out.clone());
        r.ints(&sk("grid_coord"), flat3(&l.grid_coord));
        r.ints(&sk("batch"), as_i64(&l.batch));
        r.ints(&sk("offset"), as_i64(&l.offsets));
        r.ints(
            &sk("serialized_order"),
            as_i64(&l.serialization.serialized_order.concat()),
        );
        r.ints(
            &sk("serialized_code"),
            l.serialization.serialized_code.concat(),
        );
        if let Some(inv) = &l.pooling_inverse {
            r.ints(&sk("pooling_inverse"), as_i64(inv));
        }
    }
    r.check("mid.sonata.upcast_voxel", sonata.voxel_features.clone());
    r.check("mid.kpt.query_refined", object.detected.queries.clone());
    r.check("mid.kpt.feature_initial", object.detected.features.clone());
    r.check("mid.kpt.kpt_3d_flat", object.detected.positions.clone());
    r.check("mid.kpt.fused_local", object.detected.fused.clone());
    r.check("mid.kpt.pts_3d_reshaped", points.centred.clone());
    for (i, f) in object.fusion_blocks.iter().enumerate() {
        r.check(&format!("mid.fusion.block{i}_out"), f.clone());
    }
    r.check(
        "mid.kpt.feature_fused",
        object.fusion_blocks.last().expect("fusion blocks").clone(),
    );
    r.check("mid.z_obj_per_frame", object.z_obj_per_frame.clone());
    r.check("mid.nocs.z_obj_in", object.z_obj.clone().reshape([bs, d]));
    r.check("mid.nocs.logits", object.nocs_logits.clone());
    if let Some(rel) = &out.relative_scale {
        r.check("mid.rel.z_obj", rel.z_obj.clone());
        r.check("mid.rel.visual_global", rel.visual_global.clone());
        r.check("mid.rel.visual_roi", rel.visual_roi.clone());
        r.check("mid.rel.meta", rel.metadata.clone());
    }
    if let Some(abs) = &out.absolute_scale {
        r.check("mid.abs.pts_centered", abs.centred.clone());
        r.check("mid.abs.rgb_features", abs.visual.clone());
        r.check("mid.abs.z_obj", abs.z_obj.clone());
        r.check("mid.abs.head_t", abs.head_translation.clone());
        r.check("mid.abs.head_s", abs.head_size.clone());
        // The head's PointNet++ on these inputs: its input, output and every selection.
        let input = Tensor::cat(
            vec![abs.centred.clone(), abs.centred.clone(), abs.visual.clone()],
            2,
        );
        r.check("mid.abs.pn2_input", input.clone());
        let head = model.absolute_scale_head.as_ref().unwrap();
        let (features, sel) = head.pn2msg.forward_with_selections(abs.centred.clone(), {
            let c = input.dims()[2];
            input.narrow(2, 3, c - 3).swap_dims(1, 2)
        });
        r.check("mid.abs.pn2_features", features);
        for (i, fps) in sel.fps.iter().enumerate() {
            r.ints(&format!("mid.abs.pn2.sa{i}.fps_idx"), as_i64(fps));
        }
        for (i, scales) in sel.balls.iter().enumerate() {
            for (j, ball) in scales.iter().enumerate() {
                r.ints(
                    &format!("mid.abs.pn2.sa{i}.scale{j}.ball_idx"),
                    as_i64(ball),
                );
            }
        }
        for (i, nn) in sel.three_nn.iter().enumerate() {
            r.ints(&format!("mid.abs.pn2.fp{i}.three_nn_idx"), as_i64(nn));
        }
    }
    r.check("mid.pose.r6", out.object.pose.r6.clone());
    let frame0 = |x: Tensor<3>| {
        let c = x.dims()[2];
        x.narrow(1, 0, 1).reshape([b, c])
    };
    r.check(
        "mid.pose.t_raw",
        frame0(out.object.pose.translation.clone())
            - frame0(out.points.center_pm.clone().reshape([b, s, 3])),
    );
    r.check("mid.pose.s_vec", frame0(out.object.pose.size.clone()));
    r.check(
        "mid.recon.kpt_3d_in",
        object.reconstruction.keypoints_in.clone(),
    );
    r.check(
        "mid.recon.kpt_feature_in",
        object.reconstruction.features_in.clone(),
    );
    r.check(
        "mid.recon.model_before_center",
        object.reconstruction.centred.clone(),
    );
}

fn run_case(dir: &Path) {
    let case = dir.file_name().unwrap().to_string_lossy().to_string();
    let meta = json(&dir.join("config.json"));
    let io = TensorFile::open(&dir.join("io.safetensors"));
    let weights = TensorFile::open(&dir.join("weights.safetensors"));
    let device = opt_fixtures::device();
    let config = config_of(&meta, &weights);
    let mut model: OptPose = config.init(&device);
    model
        .load_reference(&dir.join("weights.safetensors"), LoadMode::Strict)
        .unwrap_or_else(|e| panic!("{case}: {e}"));
    let tol = &meta["tolerance"];
    let factor = opt_fixtures::tolerance_factor();
    let mut report = Report {
        io: &io,
        case: case.clone(),
        atol: tol["atol"].as_f64().unwrap() as f32 * factor,
        rtol: tol["rtol"].as_f64().unwrap() as f32 * factor,
        checked: BTreeSet::new(),
        failures: Vec::new(),
    };

    let base_input = || {
        let mut input = OptPoseInput::new(float::<5>(&io, "in.images", &device));
        input.choose = Some(io.int_tensor::<3>("in.choose_indices", &device));
        input.sensor_depth = Some(float::<4>(&io, "in.depth_sensor", &device));
        input.intrinsics = Some(float::<4>(&io, "in.intrinsics", &device));
        input.nocs_map = Some(float::<5>(&io, "in.nocs_gt", &device));
        input
    };
    // Call A: the evaluation script's.
    let mut input = base_input();
    input.sonata_choices = Some(pins(&io, ""));
    let out = model.forward(input, ForwardMode::Eval { seed: 0 });
    check_outputs(&mut report, "", &out);
    check_intermediates(&mut report, "", &model, &out);

    // Call B: the trainer's, without the relative-scale head.
    model.rel_scale_head = None;
    let mut input = base_input();
    input.masks = Some(uint8_as_float::<4>(&io, "in.masks", &device));
    input.crop_boxes = Some(float::<3>(&io, "in.crop_boxes", &device));
    input.sonata_choices = Some(pins(&io, "b."));
    let out = model.forward(input, ForwardMode::Eval { seed: 0 });
    check_outputs(&mut report, "b.", &out);
    check_intermediates(&mut report, "b.", &model, &out);

    // Every stored tensor is an input, a pin, compared, or one of these, each covered by its
    // module's own fixture: the DINOv2 internals (vggt-tiny), the three-NN distances (the
    // selections above are compared; opt-heads/pointnet2_ops has the distances).
    let covered_elsewhere = [
        "mid.agg.patch_embed_in",
        "mid.agg.patch_embed_prenorm",
        "mid.agg.patch_tokens",
        "mid.agg.pos_embed_interp",
        "b.mid.agg.patch_embed_in",
    ];
    let unchecked: Vec<&String> = io
        .tensors
        .keys()
        .filter(|k| {
            !(k.starts_with("in.")
                || k.starts_with("pin.")
                || k.starts_with("b.pin.")
                || report.checked.contains(*k)
                || covered_elsewhere.contains(&k.as_str())
                || (k.contains(".three_nn_dist2")))
        })
        .collect();
    assert!(unchecked.is_empty(), "{case}: not compared: {unchecked:?}");
    report.finish();
}

#[test]
fn opt_pose_matches_the_reference_end_to_end() {
    for dir in opt_fixtures::case_folders("opt-pose-") {
        run_case(&dir);
    }
}
