//! What the geometry stage's depth AbsRel can reach on object-centred crops (docs/experiments.md,
//! "The geometry stage's depth"): every crop is resized so the object fills it, which hides how
//! far each view's camera stands, and VGGT's normalisation (one scale per sample) keeps those
//! distances in the depth it is scored against. The "equal-distance" predictor has every view's
//! exact shape but all views at the sample's common median depth: its AbsRel is the cost of the
//! hidden distances alone.
//!
//! A diagnostic on the shipped stage-1 validation scenes, run by hand (release, a few seconds):
//!
//! ```text
//! cargo test -p opt-train --release --test depth_distance_bound -- --ignored --nocapture
//! ```

use burn::data::dataloader::batcher::Batcher;
use burn::tensor::{Device, Tensor};
use opt_data::pipeline::OptPoseBatcher;
use opt_train::geometry_metrics::{DepthAccuracy, normalised_ground_truth};
use opt_train::{TrainConfig, run_data};

fn median(mut v: Vec<f32>) -> f32 {
    v.sort_by(f32::total_cmp);
    v[v.len() / 2]
}

#[test]
#[ignore = "a diagnostic of the shipped validation scenes (release, by hand)"]
fn the_hidden_view_distances_alone_cost_the_depth_abs_rel() {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../configs/pretrain-geometry.toml");
    let cfg = TrainConfig::from_file(&path, &[]).unwrap();
    let data = run_data(&cfg, &|_, _| {
        panic!("the stage-1 config has no dataset on disk")
    })
    .unwrap();
    let val = data.validation().expect("validation scenes");
    let device = Device::flex();
    let (mut equal_distance, mut constant) = (DepthAccuracy::new(), DepthAccuracy::new());
    for i in 0..val.len() {
        let batch = OptPoseBatcher.batch(vec![val.get(i, 0).unwrap()], &device);
        let (norm, valid) = normalised_ground_truth(&batch);
        let gt = norm.depths;
        let [b, s, h, w] = gt.dims();
        let g: Vec<f32> = gt
            .clone()
            .into_data()
            .convert::<f32>()
            .try_to_vec()
            .unwrap();
        let v: Vec<bool> = valid.clone().into_data().try_to_vec().unwrap();
        let common = median((0..g.len()).filter(|&j| v[j]).map(|j| g[j]).collect());
        let mut pred = g.clone();
        for view in 0..s {
            let pixels = view * h * w..(view + 1) * h * w;
            let own = median(pixels.clone().filter(|&j| v[j]).map(|j| g[j]).collect());
            for j in pixels {
                pred[j] *= common / own;
            }
        }
        let pred = Tensor::<1>::from_floats(pred.as_slice(), &device).reshape([b, s, h, w]);
        equal_distance.add(pred, gt.clone(), valid.clone(), batch.masks.clone());
        constant.add(gt.ones_like() * common, gt, valid, batch.masks.clone());
    }
    let summary = |a: &DepthAccuracy| -> std::collections::BTreeMap<String, f64> {
        a.summary().into_iter().collect()
    };
    let (e, c) = (summary(&equal_distance), summary(&constant));
    println!("equal-distance predictor: {e:?}");
    println!("constant depth: {c:?}");
    // Exact shapes: nothing is left once each view's scale is granted.
    assert!(e["depth_abs_rel_view_aligned"] < 1e-6, "{e:?}");
    // The hidden distances cost a large share of the constant's error.
    assert!(e["depth_abs_rel"] > 0.3 * c["depth_abs_rel"], "{e:?} {c:?}");
}
