//! `rotation_6d_to_matrix` against OPT-Pose's `Ortho6d2Mat` (fixtures/opt-heads/ortho6d2mat.*).

use burn::tensor::Tensor;
use opt_fixtures::{TensorFile, assert_close, folder, json, values};
use opt_geometry::batched::rotation_6d_to_matrix;

#[test]
fn ortho6d2mat_matches_the_reference() {
    let dir = folder("opt-heads");
    let io = TensorFile::open(&dir.join("ortho6d2mat.io.safetensors"));
    let meta = json(&dir.join("ortho6d2mat.json"));
    let atol = meta["tolerance"]["atol"].as_f64().expect("tolerance.atol") as f32;
    let rtol = meta["tolerance"]["rtol"].as_f64().expect("tolerance.rtol") as f32;
    let device = opt_fixtures::device();
    let a: Tensor<2> = io.tensor("in.x_raw", &device);
    let b: Tensor<2> = io.tensor("in.y_raw", &device);
    let r = rotation_6d_to_matrix(Tensor::cat(vec![a, b], 1));
    assert_eq!(r.dims().to_vec(), io.shape("out.matrix"));
    assert_close(
        "ortho6d2mat out.matrix",
        &values(r),
        &io.f32("out.matrix"),
        atol,
        rtol,
    );
}
