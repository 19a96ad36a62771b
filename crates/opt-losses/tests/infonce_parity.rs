//! `supervised_infonce` and `positive_mask` against every `infonce_log*` case of
//! fixtures/opt-losses, and `infonce_block` (the MultitaskLoss InfoNCE block with its
//! instance-consistency term and statistics) against every `infonce_multitask*` case.

use burn::tensor::Tensor;
use opt_fixtures::{
    Case, TensorFile, Values, assert_close, assert_grad_close, cases_with_prefix, values,
};
use opt_losses::{
    GatheredLatents, InfoNceBlockConfig, InfoNceConfig, PositiveMode, anchors_with_positives,
    infonce_block, positive_mask, supervised_infonce,
};

fn mode_of(name: &str, s: &str) -> PositiveMode {
    match s {
        "logsum" => PositiveMode::LogSum,
        "logavg" => PositiveMode::LogAvg,
        other => panic!("{name}: mode {other}"),
    }
}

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
        let mode = mode_of(
            &name,
            args["positive_mode"].as_str().expect("positive_mode"),
        );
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

        let device = opt_fixtures::device().autodiff();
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

#[test]
fn infonce_block_matches_every_multitask_case() {
    let cases = cases_with_prefix("opt-losses", "infonce_multitask");
    assert!(!cases.is_empty());
    for Case { name, meta, io } in cases {
        let args = &meta["args"];
        let cfg = &args["infonce_cfg"];
        let num = |k: &str| cfg[k].as_f64().unwrap_or_else(|| panic!("{name}: no {k}"));
        let config = InfoNceBlockConfig::new()
            .with_weight(num("weight"))
            .with_instance_weight(num("instance_weight"))
            .with_infonce(
                InfoNceConfig::new()
                    .with_temperature(num("temperature"))
                    .with_mode(mode_of(&name, cfg["positive_mode"].as_str().expect("mode"))),
            );
        let mut names = Vec::new();
        flatten(&args["category_name"], &mut names);
        let ids = io.has("in.seq_id").then(|| io.i64("in.seq_id"));
        let device = opt_fixtures::device().autodiff();
        let run = || {
            let z: Tensor<3> = io.tensor("in.z_obj", &device).require_grad();
            let terms = infonce_block(z.clone(), ids.as_deref(), Some(&names), None, &config);
            (terms, z)
        };
        let (terms, _) = run();
        let stats = terms.stats;
        let instance = terms.instance.clone().expect("instance term");
        for (key, got) in [
            ("loss_infonce", values(terms.infonce.clone())),
            ("loss_instance_consistency", values(instance)),
            ("objective", values(terms.weighted.clone())),
            ("stat_infonce_pos_count", vec![stats.pos_count]),
            ("stat_infonce_pos_sim", vec![stats.pos_sim]),
            ("stat_infonce_neg_sim", vec![stats.neg_sim]),
            ("stat_infonce_gap", vec![stats.gap]),
        ] {
            assert_close(
                &format!("{name} out.{key}"),
                &got,
                &io.f32(&format!("out.{key}")),
                1e-6,
                1e-5,
            );
        }
        for (prefix, pick) in [
            ("grad", 0),
            ("grad_loss_infonce", 1),
            ("grad_loss_instance_consistency", 2),
        ] {
            let (terms, z) = run();
            let target = [
                terms.weighted,
                terms.infonce,
                terms.instance.expect("instance"),
            ][pick]
                .clone();
            let grads = target.backward();
            let key = format!("{prefix}.z_obj");
            assert_grad_close(
                &format!("{name} {key}"),
                z.grad(&grads).map(values),
                &io.f32(&key),
            );
        }

        // The same batch split over two "devices": each one's gathered loss, with its rows as
        // anchors, averages (weighted by anchor rows with positives) to the single-device loss.
        let z: Tensor<3> = io.tensor("in.z_obj", &device);
        let [b, s, d] = z.dims();
        let flat = z.clone().reshape([b * s, d]);
        let split = s; // first object on device 0, the rest on device 1
        let rows = b * s;
        let per_row_names: Vec<String> = names
            .iter()
            .flat_map(|n| std::iter::repeat_n(n.clone(), s))
            .collect();
        let all_ids = ids.clone().expect("seq ids");
        let mut weighted_sum = 0.0f64;
        let mut anchors_total = 0usize;
        let full_mask = positive_mask(rows, Some(&all_ids), Some(&per_row_names));
        let full_rows = anchors_with_positives(&full_mask, rows);
        for local in [0..split, split..rows] {
            let local_z = flat.clone().narrow(0, local.start, local.len());
            let mut parts = Vec::new();
            if local.start > 0 {
                parts.push(flat.clone().narrow(0, 0, local.start).detach());
            }
            parts.push(local_z.clone());
            if local.end < rows {
                parts.push(flat.clone().narrow(0, local.end, rows - local.end).detach());
            }
            let gathered = GatheredLatents {
                z: Tensor::cat(parts, 0),
                local: local.clone(),
                seq_ids: Some(all_ids.clone()),
                categories: Some(per_row_names.clone()),
            };
            let z3 = local_z.reshape([1, local.len(), d]);
            let local_ids = all_ids[local.clone()].to_vec();
            let t = infonce_block(z3, Some(&local_ids), None, Some(gathered), &config);
            let anchors = full_rows[local.clone()].iter().filter(|v| **v).count();
            weighted_sum += t.infonce.into_scalar::<f32>() as f64 * anchors as f64;
            anchors_total += anchors;
        }
        let combined = (weighted_sum / anchors_total as f64) as f32;
        let single = io.f32("out.loss_infonce")[0];
        assert!(
            (combined - single).abs() < 1e-5 * opt_fixtures::tolerance_factor(),
            "{name}: gathered {combined} vs single {single}"
        );
    }
}
