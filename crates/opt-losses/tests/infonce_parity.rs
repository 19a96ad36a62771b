//! `supervised_infonce` and `positive_mask` against every `infonce_log*` case of
//! fixtures/opt-losses (the MultitaskLoss case, with its instance-variance term, comes with the
//! combined objective).

use burn::tensor::{Device, Tensor};
use opt_fixtures::{TensorFile, Values, assert_close, cases, json, values};
use opt_losses::{
    InfoNceConfig, PositiveMode, anchors_with_positives, positive_mask, supervised_infonce,
};

fn flatten(v: &serde_json::Value, out: &mut Vec<String>) {
    match v {
        serde_json::Value::Array(items) => items.iter().for_each(|i| flatten(i, out)),
        serde_json::Value::String(s) => out.push(s.clone()),
        other => out.push(other.to_string()),
    }
}

fn bools(io: &TensorFile, key: &str) -> Vec<bool> {
    match &io.tensors[key].values {
        Values::Bool(v) => v.clone(),
        other => panic!("{key} is not bool: {other:?}"),
    }
}

#[test]
fn infonce_matches_every_case() {
    let found: Vec<_> = cases("opt-losses", ".json")
        .into_iter()
        .filter(|(n, _)| n.starts_with("infonce_log"))
        .collect();
    assert!(found.len() >= 2, "expected logsum and logavg cases");
    for (name, json_path) in found {
        let meta = json(&json_path);
        let io = TensorFile::open(&json_path.with_file_name(format!("{name}.io.safetensors")));
        let args = &meta["args"];
        let mode = match args["positive_mode"].as_str().expect("positive_mode") {
            "logsum" => PositiveMode::LogSum,
            "logavg" => PositiveMode::LogAvg,
            other => panic!("{name}: mode {other}"),
        };
        let config = InfoNceConfig::new()
            .with_temperature(args["temperature"].as_f64().expect("temperature"))
            .with_eps(args["eps"].as_f64().expect("eps"))
            .with_mode(mode);
        let shape = io.shape("in.z_obj");
        let n: usize = shape[..shape.len() - 1].iter().product();
        let d = shape[shape.len() - 1];
        let mut names = Vec::new();
        flatten(&args["category_name"], &mut names);
        let ids = io.has("in.seq_id").then(|| io.i64("in.seq_id"));
        let mask = positive_mask(n, ids.as_deref(), Some(&names));
        assert_eq!(mask, bools(&io, "out.pos_mask"), "{name}: positive mask");
        assert_eq!(
            anchors_with_positives(&mask, n),
            bools(&io, "out.valid_rows"),
            "{name}: valid rows"
        );

        let device = Device::flex().autodiff();
        let z = Tensor::<2>::from_data(
            burn::tensor::TensorData::new(io.f32("in.z_obj"), [n, d]),
            &device,
        )
        .require_grad();
        let w = io
            .has("in.pos_weights")
            .then(|| io.tensor::<2>("in.pos_weights", &device).require_grad());
        let loss = supervised_infonce(z.clone(), &mask, w.clone(), &config);
        assert_close(
            &format!("{name} out.loss"),
            &values(loss.clone()),
            &io.f32("out.loss"),
            1e-6,
            1e-5,
        );
        let grads = loss.backward();
        let mut got = vec![("grad.z_obj", z.grad(&grads).map(values))];
        if let Some(w) = &w {
            got.push(("grad.pos_weights", w.grad(&grads).map(values)));
        }
        for (key, g) in got {
            if !io.has(key) {
                continue;
            }
            let want = io.f32(key);
            let g = g.unwrap_or_else(|| vec![0.0; want.len()]);
            let scale = want.iter().fold(0.0f32, |m, v| m.max(v.abs())).max(1e-8);
            assert_close(&format!("{name} {key}"), &g, &want, 1e-4 * scale, 0.0);
        }
    }
}
