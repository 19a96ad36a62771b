//! The whole OPT-Pose forward against the reference `OPT.forward` (`fixtures/opt-pose-*/`,
//! README there): the reference model at tiny widths (Sonata included), random weights, every
//! random choice pinned, two calls — the evaluation script's (no masks, relative-scale head on)
//! and the trainer's (masks and crop boxes, relative-scale head off). Every size comes from the
//! fixture's `config.json`; every case folder `opt-pose-*` with an `io.safetensors` runs.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use burn::tensor::{Device, Tensor, TensorData};
use opt_fixtures::{TensorFile, Values, json, root, values};
use opt_model::checkpoint::LoadMode;
use opt_model::object::{
    AbsoluteScaleHeadConfig, NocsPredictorConfig, PointNet2MsgConfig, PoseHeadConfig,
    ReconstructorConfig, RelScaleHeadConfig,
};
use opt_model::opt_pose::{
    ForwardMode, GeometricEncoderKind, OptPose, OptPoseConfig, OptPoseInput, OptPoseOutput,
    POINTNET_RADII, PointSource, SonataPins,
};
use opt_model::sonata::{PointLookup, SerializationOrder, SonataConfig};
use opt_model::vggt::VggtConfig;

fn case_folders() -> Vec<PathBuf> {
    let root = root();
    let mut found: Vec<PathBuf> = std::fs::read_dir(&root)
        .unwrap_or_else(|e| panic!("cannot list {}: {e}", root.display()))
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.is_dir()
                && p.file_name()
                    .and_then(|n| n.to_str())
                    .is_some_and(|n| n.starts_with("opt-pose-"))
                && p.join("io.safetensors").is_file()
        })
        .collect();
    found.sort();
    assert!(
        !found.is_empty(),
        "no opt-pose-* case in {}",
        root.display()
    );
    found
}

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
    assert_eq!(uint4(nocs, "out_channels"), vggt.dpt_out_channels);
    assert_eq!(uint4(nocs, "intermediate_layer_idx"), vggt.dpt_layer_idx);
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

fn pins(io: &TensorFile, prefix: &str) -> SonataPins {
    let perm = io.i64(&format!("{prefix}pin.sonata.order_perm"));
    let n = io.shape(&format!("{prefix}pin.sonata.order_perm"))[1];
    SonataPins {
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
        self.checked.insert(key.to_string());
        let want_shape = self.io.shape(key);
        if got.dims().to_vec() != want_shape {
            self.failures.push(format!(
                "{key}: shape {:?}, reference {want_shape:?}",
                got.dims()
            ));
            return;
        }
        let got = values(got);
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

    fn check_bool<const D: usize>(&mut self, key: &str, got: Tensor<D, burn::tensor::Bool>) {
        self.checked.insert(key.to_string());
        let got: Vec<bool> = got.into_data().try_to_vec::<bool>().unwrap();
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
    for (i, enc) in out.pose_enc.iter().enumerate() {
        r.check(&key(&format!("out.pose_enc_list.{i}")), enc.clone());
    }
    r.check(&key("out.pose_enc"), out.pose_enc_projection.clone());
    if r.io.has(&key("out.intrinsics_enc_gt")) {
        r.check(
            &key("out.intrinsics_enc_gt"),
            out.pose_enc_projection.clone().narrow(2, 7, 2),
        );
    }
    r.check(&key("out.depth"), out.depth.clone());
    r.check(&key("out.depth_conf"), out.depth_conf.clone());
    r.check(&key("out.world_points"), out.world_points.clone());
    r.check(&key("out.world_points_conf"), out.world_points_conf.clone());
    r.check(&key("out.color"), out.colors.clone());
    r.check(&key("out.normal"), out.normals.clone());
    r.check(&key("out.pts_3d_cam"), out.points_cam.clone());
    r.check(&key("out.pts_3d_pm"), out.points_pm.clone());
    // The predicted-depth points' centre per frame (returned by the reference, unused).
    let [b, s, k, _] = out.points_cam.dims();
    let center = out.points_cam.clone().mean_dim(2);
    r.check(&key("out.center"), center.clone());
    r.check(
        &key("out.pts_3d_cam_c"),
        out.points_cam.clone() - center.expand([b, s, k, 3]),
    );
    r.check(&key("out.center_pm"), out.center_pm.clone());
    r.check(
        &key("out.pts_3d_pm_c"),
        out.points_pm.clone() - out.center_pm.clone().expand([b, s, k, 3]),
    );
    r.check(&key("out.visual_feats"), out.visual_feats.clone());
    r.check(&key("out.heat_map"), out.heat_map.clone());
    r.check(&key("out.pred_kpt_3d"), out.keypoints.clone());
    r.check(&key("out.z_obj"), out.z_obj.clone());
    r.check(&key("out.nocs"), out.nocs.clone());
    if let Some(gt) = &out.kpt_nocs_gt {
        r.check(&key("out.kpt_nocs_gt"), gt.clone());
    }
    r.check(&key("out.abs_pose.rotation"), out.pose.rotation.clone());
    r.check(
        &key("out.abs_pose.translation"),
        out.pose.translation.clone(),
    );
    r.check(&key("out.abs_pose.size"), out.pose.size.clone());
    r.check(&key("out.abs_pose.scale"), out.pose.scale.clone());
    r.check(
        &key("out.abs_pose.transform_4x4"),
        out.pose.transform.clone(),
    );
    r.check(&key("out.recon_model"), out.recon_model.clone());
    r.check(&key("out.recon_delta"), out.recon_delta.clone());
    if let Some(t) = &out.abs_translation {
        r.check(&key("out.abs_translation"), t.clone());
    }
    if let Some(sz) = &out.abs_size {
        r.check(&key("out.abs_size"), sz.clone());
    }
    if let Some(v) = &out.abs_valid {
        r.check_bool(&key("out.abs_valid_mask"), v.clone());
    }
    if let Some((rts, scales)) = out.test_script_poses() {
        r.check(&key("post.pred_RTs"), rts);
        r.check(&key("post.pred_scales"), scales);
    }
    if let Some(d) = &out.derived_scale {
        r.check(&key("out.derived_scale"), d.clone());
    }
    if let Some(l) = &out.log_scale_rgb {
        r.check(&key("out.log_avg_scale_per_frame"), l.clone());
        r.check(&key("out.avg_scale_rgb"), l.clone().exp());
    }
    if let Some(c) = &out.scale_confidence {
        r.check(&key("out.avg_scale_rgb_confidence"), c.clone());
    }
}

fn run_case(dir: &Path) {
    let case = dir.file_name().unwrap().to_string_lossy().to_string();
    let meta = json(&dir.join("config.json"));
    let io = TensorFile::open(&dir.join("io.safetensors"));
    let weights = TensorFile::open(&dir.join("weights.safetensors"));
    let device = Device::flex();
    let config = config_of(&meta, &weights);
    let mut model: OptPose = config.init(&device);
    model
        .load_reference(&dir.join("weights.safetensors"), LoadMode::Strict)
        .unwrap_or_else(|e| panic!("{case}: {e}"));
    let tol = &meta["tolerance"];
    let mut report = Report {
        io: &io,
        case: case.clone(),
        atol: tol["atol"].as_f64().unwrap() as f32,
        rtol: tol["rtol"].as_f64().unwrap() as f32,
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
    input.sonata_pins = Some(pins(&io, ""));
    let out = model.forward(input, ForwardMode::Eval { seed: 0 });
    check_outputs(&mut report, "", &out);

    // Call B: the trainer's, without the relative-scale head.
    model.rel_scale_head = None;
    let mut input = base_input();
    input.masks = Some(uint8_as_float::<4>(&io, "in.masks", &device));
    input.crop_boxes = Some(float::<3>(&io, "in.crop_boxes", &device));
    input.sonata_pins = Some(pins(&io, "b."));
    let out = model.forward(input, ForwardMode::Eval { seed: 0 });
    check_outputs(&mut report, "b.", &out);
    report.finish();
}

#[test]
fn opt_pose_matches_the_reference_end_to_end() {
    for dir in case_folders() {
        run_case(&dir);
    }
}
