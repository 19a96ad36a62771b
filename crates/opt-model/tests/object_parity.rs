//! The object-branch modules against every case of fixtures/opt-heads (README there): each
//! module is built from the case's `constructor`, loads the case's weights under their
//! reference key names (strict: every parameter provided, every tensor used), and reproduces
//! every `out.*` / `debug.*` tensor within the case's tolerance.

use burn::store::ModuleSnapshot;
use burn::tensor::Tensor;
use opt_fixtures::{Case, assert_close, cases_with_prefix, folder, values};
use opt_model::checkpoint::{LoadMode, import_checkpoint};
use opt_model::object::*;
use serde_json::Value;

fn usize_of(v: &Value, key: &str) -> usize {
    v[key]
        .as_u64()
        .unwrap_or_else(|| panic!("constructor has no integer {key}")) as usize
}

fn usizes(v: &Value, key: &str) -> Vec<usize> {
    v[key]
        .as_array()
        .unwrap_or_else(|| panic!("constructor has no list {key}"))
        .iter()
        .map(|x| x.as_u64().expect("integer") as usize)
        .collect()
}

/// Loads the case's weights (reference keys, module prefix stripped) strictly into `module`.
fn load<M: ModuleSnapshot>(module: &mut M, case: &Case) {
    let prefix = case.meta["prefix"].as_str().expect("prefix");
    let path = folder("opt-heads").join(format!("{}.weights.safetensors", case.name));
    let mut renames = vec![(format!("^{}", prefix.replace('.', r"\.")), String::new())];
    renames.extend(object_renames());
    let pairs: Vec<(&str, &str)> = renames
        .iter()
        .map(|(a, b)| (a.as_str(), b.as_str()))
        .collect();
    let report = import_checkpoint(module, &path, &pairs, &[], LoadMode::Strict)
        .unwrap_or_else(|e| panic!("{}: {e}", case.name));
    assert!(report.applied > 0, "{}: nothing loaded", case.name);
}

/// The case's tolerance; the folder README's `1e-5 + 1e-5·|x|` where the case states none.
fn tol(case: &Case) -> (f32, f32) {
    let t = &case.meta["tolerance"];
    let get = |k: &str| t[k].as_f64().unwrap_or(1e-5) as f32;
    (get("atol"), get("rtol"))
}

fn check<const D: usize>(case: &Case, key: &str, got: Tensor<D>) {
    let (atol, rtol) = tol(case);
    assert_eq!(
        got.dims().to_vec(),
        case.io.shape(key),
        "{} {key}: shape",
        case.name
    );
    assert_close(
        &format!("{} {key}", case.name),
        &values(got),
        &case.io.f32(key),
        atol,
        rtol,
    );
}

#[test]
fn keypoint_detector_matches_the_reference() {
    for case in cases_with_prefix("opt-heads", "keypoint_detector") {
        let c = &case.meta["constructor"];
        let device = opt_fixtures::device();
        let mut det = KeypointDetectorConfig::new(usize_of(c, "kpt_num"), usize_of(c, "query_dim"))
            .init(&device);
        load(&mut det, &case);
        let io = &case.io;
        let out = det.forward(
            io.tensor("in.rgb_local", &device),
            io.tensor("in.pts_local", &device),
            io.tensor("in.pts_3d", &device),
        );
        check(&case, "out.batch_kpt_query", out.queries);
        check(&case, "out.heatmap", out.heatmap);
        check(&case, "out.fused_local", out.fused);
        check(&case, "out.kpt_3d", out.positions);
        check(&case, "out.kpt_feature", out.features);
    }
}

#[test]
fn visual_geo_fusion_matches_the_reference() {
    for case in cases_with_prefix("opt-heads", "visual_geo_fusion") {
        let c = &case.meta["constructor"];
        let device = opt_fixtures::device();
        let mut fusion =
            VisualGeoFusionConfig::new(usizes(c, "K_list"), usize_of(c, "d_model")).init(&device);
        load(&mut fusion, &case);
        let io = &case.io;
        let kpt_3d: Tensor<3> = io.tensor("in.kpt_3d", &device);
        let pts: Tensor<3> = io.tensor("in.pts", &device);
        let pts_feature: Tensor<3> = io.tensor("in.pts_feature", &device);
        let mut f: Tensor<3> = io.tensor("in.kpt_feature", &device);
        for (i, block) in fusion.fusion_blocks.iter().enumerate() {
            let key = format!("debug.block{i}_knn_idx");
            let k = io.shape(&key)[2];
            let idx = knn_indices(kpt_3d.clone(), pts.clone(), k);
            let got: Vec<i64> = idx
                .into_data()
                .convert::<i64>()
                .try_into_vec::<i64>()
                .unwrap();
            assert_eq!(got, io.i64(&key), "{} {key}", case.name);
            f = block.forward(f, kpt_3d.clone(), pts_feature.clone(), pts.clone());
            check(&case, &format!("debug.block{i}_out"), f.clone());
        }
        let out = fusion.forward(
            io.tensor("in.kpt_feature", &device),
            kpt_3d,
            pts_feature,
            pts,
        );
        check(&case, "out.kpt_feature", out);
    }
}

#[test]
fn cross_frame_attention_matches_the_reference() {
    for case in cases_with_prefix("opt-heads", "cross_frame_attn") {
        let c = &case.meta["constructor"];
        let device = opt_fixtures::device();
        let mut attn = CrossFrameAttentionConfig::new(usize_of(c, "dim"))
            .with_num_heads(usize_of(c, "num_heads"))
            .with_num_layers(usize_of(c, "num_layers"))
            .init(&device);
        load(&mut attn, &case);
        let sizes = &case.meta["sizes"];
        let (b, s) = (usize_of(sizes, "B"), usize_of(sizes, "S"));
        let x: Tensor<3> = case.io.tensor("in.x", &device);
        let d = x.dims()[2];
        check(&case, "debug.frame_emb", frame_encoding(s, d, &device));
        check(&case, "out.x", attn.forward(x.clone(), b, s, false));
        check(&case, "out.x_causal", attn.forward(x, b, s, true));
    }
}

#[test]
fn object_embedding_matches_the_reference() {
    for case in cases_with_prefix("opt-heads", "obj_encoder") {
        let c = &case.meta["constructor"];
        let device = opt_fixtures::device();
        let mut head = ObjectEmbeddingHeadConfig::new(usize_of(c, "dim"))
            .with_num_heads(usize_of(c, "num_heads"))
            .init(&device);
        load(&mut head, &case);
        let sizes = &case.meta["sizes"];
        let (b, s) = (usize_of(sizes, "B"), usize_of(sizes, "S"));
        let x: Tensor<3> = case.io.tensor("in.kpt_features", &device);
        let z = head.forward(x.clone());
        check(&case, "debug.z_mean", x.mean_dim(1).squeeze_dim::<2>(1));
        check(&case, "out.z_obj", z.clone());
        check(
            &case,
            "out.z_obj_pooled",
            pool_over_views(z.clone(), b, s, false),
        );
        check(
            &case,
            "out.z_obj_pooled_causal",
            pool_over_views(z, b, s, true),
        );
    }
}

#[test]
fn nocs_predictor_matches_the_reference() {
    for case in cases_with_prefix("opt-heads", "nocs_predictor") {
        let c = &case.meta["constructor"];
        let device = opt_fixtures::device();
        let mut head = NocsPredictorConfig::new(usize_of(c, "features"), usize_of(c, "d_obj"))
            .with_bins(usize_of(c, "bins_num"))
            .with_hidden(usize_of(c, "hidden"))
            .with_use_self_attn(c["use_self_attn"].as_bool().expect("use_self_attn"))
            .with_use_film(c["use_film_conditioning"].as_bool().expect("film"))
            .init(&device);
        let computed = values(head.bins_center.val());
        load(&mut head, &case);
        let loaded = values(head.bins_center.val());
        assert_close(
            &format!("{} bins_center formula", case.name),
            &computed,
            &loaded,
            0.0,
            0.0,
        );
        let io = &case.io;
        let f: Tensor<3> = io.tensor("in.kpt_features", &device);
        let z: Tensor<2> = io.tensor("in.z_obj", &device);
        check(
            &case,
            "debug.logits",
            head.logits(f.clone(), Some(z.clone())),
        );
        check(&case, "out.kpt_nocs", head.forward(f, Some(z)));
    }
}

#[test]
fn pose_head_matches_the_reference_in_every_mode() {
    for case in cases_with_prefix("opt-heads", "pose_head") {
        let c = &case.meta["constructor"];
        let device = opt_fixtures::device();
        let config = |mv: bool| {
            PoseHeadConfig::new(usize_of(c, "features"), usize_of(c, "d_obj"))
                .with_pts_hidden(usize_of(c, "pts_hidden"))
                .with_pts_out(usize_of(c, "pts_out"))
                .with_pose_hidden(usize_of(c, "pose_hidden"))
                .with_pose_local(usize_of(c, "pose_local"))
                .with_pose_global(usize_of(c, "pose_global"))
                .with_film_hidden(usize_of(c, "film_hidden"))
                .with_est_hidden(usizes(c, "est_hidden"))
                .with_multi_view_aggregation(mv)
        };
        let io = &case.io;
        let input = |k: &str| io.tensor::<4>(k, &device);
        for (mode, mv, with_z) in [
            ("sv", false, true),
            ("mv", true, true),
            ("sv_noz", false, false),
        ] {
            let mut head = config(mv).init(&device);
            load(&mut head, &case);
            let (center, z) = if with_z {
                (
                    Some(input("in.center")),
                    Some(io.tensor::<3>("in.z_obj", &device)),
                )
            } else {
                (None, None)
            };
            let pose = head.forward(
                input("in.kpt_nocs"),
                input("in.kpt_3d"),
                input("in.kpt_feat"),
                center,
                z,
            );
            check(&case, &format!("debug.{mode}.r6"), pose.r6);
            check(&case, &format!("out.{mode}.scale"), pose.scale);
            check(&case, &format!("out.{mode}.size"), pose.size);
            check(&case, &format!("out.{mode}.rotation"), pose.rotation);
            check(&case, &format!("out.{mode}.translation"), pose.translation);
            check(&case, &format!("out.{mode}.transform_4x4"), pose.transform);
        }
    }
}

#[test]
fn reconstructor_matches_the_reference() {
    for case in cases_with_prefix("opt-heads", "reconstructor") {
        let c = &case.meta["constructor"];
        let device = opt_fixtures::device();
        let mut head = ReconstructorConfig::new(usize_of(c, "ndim"))
            .with_pts_per_kpt(usize_of(c, "pts_per_kpt"))
            .with_pos_enc_hidden(usizes(c, "pos_enc_hidden"))
            .with_decoder_hidden(usize_of(c, "decoder_hidden"))
            .init(&device);
        load(&mut head, &case);
        let (model, delta) = head.forward(
            case.io.tensor("in.kpt_3d", &device),
            case.io.tensor("in.kpt_feature", &device),
        );
        check(&case, "out.recon_model", model);
        check(&case, "out.recon_delta", delta);
    }
}

#[test]
fn rel_scale_head_matches_the_reference() {
    for case in cases_with_prefix("opt-heads", "rel_scale_head") {
        let c = &case.meta["constructor"];
        let device = opt_fixtures::device();
        let mut head = RelScaleHeadConfig::new(usize_of(c, "z_obj_dim"), usize_of(c, "visual_dim"))
            .with_meta_dim(usize_of(c, "meta_dim"))
            .with_hidden_dim(usize_of(c, "hidden_dim"))
            .with_dropout(c["dropout"].as_f64().expect("dropout"))
            .init(&device);
        load(&mut head, &case);
        let t = |k: &str| case.io.tensor::<3>(k, &device);
        let (log_scale, confidence) = head.forward(
            t("in.z_obj"),
            t("in.visual_feats"),
            t("in.roi_feats"),
            t("in.meta_feats"),
        );
        check(&case, "out.log_scale", log_scale);
        check(&case, "out.confidence", confidence);
    }
}

fn as_usize(v: Vec<i64>) -> Vec<usize> {
    v.into_iter().map(|x| x as usize).collect()
}

/// Rows `[b]` of a `[B, N, 3]` host array.
fn batch_rows(all: &[f32], b: usize, n: usize) -> &[f32] {
    &all[b * n * 3..(b + 1) * n * 3]
}

#[test]
fn pointnet2_ops_match_the_cuda_semantics() {
    for case in cases_with_prefix("opt-heads", "pointnet2_ops") {
        let io = &case.io;
        for group in ["fps", "fps_exhaust", "fps_ties"] {
            let shape = io.shape(&format!("{group}.xyz"));
            let (b, n) = (shape[0], shape[1]);
            let xyz = io.f32(&format!("{group}.xyz"));
            let m = io.i64(&format!("{group}.npoint"))[0] as usize;
            let got: Vec<usize> = (0..b)
                .flat_map(|i| furthest_point_sample(batch_rows(&xyz, i, n), m))
                .collect();
            assert_eq!(
                got,
                as_usize(io.i64(&format!("{group}.idx"))),
                "{} {group}",
                case.name
            );
        }
        let shape = io.shape("fps.xyz");
        let (b, n) = (shape[0], shape[1]);
        let xyz = io.f32("fps.xyz");
        let new_xyz = io.f32("ball_query.new_xyz");
        let m = io.shape("ball_query.new_xyz")[1];
        let radius = io.f32("ball_query.radius")[0];
        let ns = io.i64("ball_query.nsample")[0] as usize;
        let got: Vec<usize> = (0..b)
            .flat_map(|i| {
                ball_query(
                    radius,
                    ns,
                    batch_rows(&xyz, i, n),
                    batch_rows(&new_xyz, i, m),
                )
            })
            .collect();
        assert_eq!(
            got,
            as_usize(io.i64("ball_query.idx")),
            "{} ball_query",
            case.name
        );

        let unknown = io.f32("three_nn.unknown");
        let nu = io.shape("three_nn.unknown")[1];
        let (mut d2, mut idx, mut w) = (Vec::new(), Vec::new(), Vec::new());
        for i in 0..b {
            let (d, id) = three_nn(batch_rows(&unknown, i, nu), batch_rows(&new_xyz, i, m));
            w.extend(interpolation_weights(&d));
            d2.extend(d);
            idx.extend(id);
        }
        assert_eq!(
            idx,
            as_usize(io.i64("three_nn.idx")),
            "{} three_nn",
            case.name
        );
        let (atol, rtol) = tol(&case);
        assert_close(
            &format!("{} three_nn.dist2", case.name),
            &d2,
            &io.f32("three_nn.dist2"),
            atol,
            rtol,
        );
        assert_close(
            &format!("{} three_nn.weight", case.name),
            &w,
            &io.f32("three_nn.weight"),
            atol,
            rtol,
        );

        // The gathers: group_points and three_interpolate on the stored indices and weights.
        let device = opt_fixtures::device();
        let fps_xyz: Tensor<3> = io.tensor("fps.xyz", &device);
        let fps_idx = io.int_tensor::<2>("fps.idx", &device);
        let [bf, mf] = fps_idx.dims();
        let picked = gather_points(fps_xyz, fps_idx.reshape([bf, mf, 1]))
            .reshape([bf, mf, 3])
            .swap_dims(1, 2);
        check(&case, "gather.out", picked);
        let feats: Tensor<3> = io.tensor("group.features", &device); // [B, C, N]
        let ball = io.int_tensor::<3>("ball_query.idx", &device);
        let grouped = gather_points(feats.swap_dims(1, 2), ball).permute([0, 3, 1, 2]);
        check(&case, "group.out", grouped);
        let known: Tensor<3> = io.tensor("three_interpolate.features", &device); // [B, C, m]
        let nn = io.int_tensor::<3>("three_nn.idx", &device);
        let weight: Tensor<3> = io.tensor("three_nn.weight", &device);
        let g = gather_points(known.swap_dims(1, 2), nn); // [B, n, 3, C]
        let [bb, nn_, _, cc] = g.dims();
        let f = g * weight.unsqueeze_dim::<4>(3).expand([bb, nn_, 3, cc]);
        let interp = (f.clone().narrow(2, 0, 1) + f.clone().narrow(2, 1, 1) + f.narrow(2, 2, 1))
            .reshape([bb, nn_, cc])
            .swap_dims(1, 2);
        check(&case, "three_interpolate.out", interp);
    }
}

#[test]
fn pointnet2_msg_matches_the_reference() {
    for case in cases_with_prefix("opt-heads", "pointnet2_msg") {
        let c = &case.meta["constructor"];
        let radii: Vec<Vec<f64>> = c["radii_list"]
            .as_array()
            .expect("radii_list")
            .iter()
            .map(|l| {
                l.as_array()
                    .expect("radii")
                    .iter()
                    .map(|r| r.as_f64().expect("radius"))
                    .collect()
            })
            .collect();
        let lists = |key: &str| -> Vec<Vec<usize>> {
            c[key]
                .as_array()
                .unwrap_or_else(|| panic!("{key}"))
                .iter()
                .map(|l| {
                    l.as_array()
                        .expect("list")
                        .iter()
                        .map(|v| v.as_u64().expect("int") as usize)
                        .collect()
                })
                .collect()
        };
        let device = opt_fixtures::device();
        let mut net = PointNet2MsgConfig::new(radii, usize_of(c, "dim_in"))
            .with_npoints(usizes(c, "npoints"))
            .with_nsamples(usizes(c, "nsamples"))
            .with_sa_mlps(lists("sa_mlps"))
            .with_fp_mlps(lists("fp_mlps"))
            .init(&device);
        load(&mut net, &case);
        let pc: Tensor<3> = case.io.tensor("in.pointcloud", &device);
        let [_, _, ch] = pc.dims();
        let xyz = pc.clone().narrow(2, 0, 3);
        let feats = pc.narrow(2, 3, ch - 3).swap_dims(1, 2);
        let (out, sel) = net.forward_with_selections(xyz, feats);
        for (l, fps) in sel.fps.iter().enumerate() {
            assert_eq!(
                fps,
                &as_usize(case.io.i64(&format!("debug.sa{l}.fps_idx"))),
                "{} sa{l} fps",
                case.name
            );
            for (s, ball) in sel.balls[l].iter().enumerate() {
                let key = format!("debug.sa{l}.scale{s}.ball_idx");
                assert_eq!(ball, &as_usize(case.io.i64(&key)), "{} {key}", case.name);
            }
        }
        for (l, nn) in sel.three_nn.iter().enumerate() {
            let key = format!("debug.fp{l}.three_nn_idx");
            assert_eq!(nn, &as_usize(case.io.i64(&key)), "{} {key}", case.name);
        }
        check(&case, "out.features", out);
    }
}
