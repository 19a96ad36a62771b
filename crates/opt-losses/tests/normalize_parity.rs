//! `normalize_vggt_ground_truth` against every `vggt_normalize_gt*` case of fixtures/opt-losses.

use opt_fixtures::{Case, assert_close, cases_with_prefix, values};
use opt_losses::normalize_vggt_ground_truth;

#[test]
fn normalisation_matches_every_case() {
    for Case { name, meta, io } in cases_with_prefix("opt-losses", "vggt_normalize_gt") {
        let scale = meta["args"]["scale_by_points"]
            .as_bool()
            .expect("scale_by_points");
        let tol = &meta["tolerance_float32_port"]["float_outputs"];
        let (atol, rtol) = (
            tol["atol"].as_f64().unwrap() as f32,
            tol["rtol"].as_f64().unwrap() as f32,
        );
        let device = opt_fixtures::device();
        let out = normalize_vggt_ground_truth(
            io.tensor("in.extrinsics", &device),
            io.tensor("in.cam_points", &device),
            io.tensor("in.world_points", &device),
            io.tensor("in.depths", &device),
            io.bool_tensor("in.point_masks", &device),
            scale,
        );
        assert_close(
            &format!("{name} extrinsics"),
            &values(out.extrinsics),
            &io.f32("out.new_extrinsics"),
            atol,
            rtol,
        );
        assert_close(
            &format!("{name} cam_points"),
            &values(out.cam_points),
            &io.f32("out.new_cam_points"),
            atol,
            rtol,
        );
        assert_close(
            &format!("{name} world_points"),
            &values(out.world_points),
            &io.f32("out.new_world_points"),
            atol,
            rtol,
        );
        assert_close(
            &format!("{name} depths"),
            &values(out.depths),
            &io.f32("out.new_depths"),
            atol,
            rtol,
        );
    }
}
