//! The object-branch modules against every case of fixtures/opt-heads (README there): each
//! module is built from the case's `constructor`, loads the case's weights under their
//! reference key names (strict: every parameter provided, every tensor used), and reproduces
//! every `out.*` / `debug.*` tensor within the case's tolerance.

use burn::store::ModuleSnapshot;
use burn::tensor::{Device, Tensor};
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

fn tol(case: &Case) -> (f32, f32) {
    let t = &case.meta["tolerance"];
    (
        t["atol"].as_f64().expect("atol") as f32,
        t["rtol"].as_f64().expect("rtol") as f32,
    )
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
        let device = Device::flex();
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
        let device = Device::flex();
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
        let device = Device::flex();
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
        let device = Device::flex();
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
        let device = Device::flex();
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
        let device = Device::flex();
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
        let device = Device::flex();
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
        let device = Device::flex();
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
