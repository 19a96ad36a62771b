//! `supervised_infonce` and `positive_mask` against every `infonce_log*` case of
//! fixtures/opt-losses (the MultitaskLoss case, with its instance-variance term, comes with the
//! combined objective).

use burn::tensor::{Device, Tensor};
use opt_fixtures::{
    Case, TensorFile, Values, assert_close, assert_grad_close, cases_with_prefix, values,
};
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
    for Case { name, meta, io } in cases_with_prefix("opt-losses", "infonce_log") {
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
            assert_grad_close(&format!("{name} {key}"), g, &io.f32(key));
        }
    }
}
