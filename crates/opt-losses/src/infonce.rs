//! Supervised InfoNCE over object embeddings (reference: `supcon_infonce` and
//! `build_pos_mask_from_batch`).

use burn::config::Config;
use burn::tensor::{Int, Tensor, TensorData};

use crate::util::{bool_mask, logsumexp_rows};

/// How the positives of a row are reduced.
#[derive(Config, Debug, Copy, PartialEq, Eq)]
pub enum PositiveMode {
    /// `logsumexp` over the positives (weights, if any, enter as `log(max(w, eps))`).
    LogSum,
    /// The reference's "log-average": `logsumexp(logits + log(w + eps))` over the positives —
    /// not divided by the positive count, so without weights it equals `LogSum` up to ~1e-8.
    LogAvg,
}

/// Settings of [`supervised_infonce`] (HouseCat6D config: τ 0.1, log-average).
#[derive(Config, Debug)]
pub struct InfoNceConfig {
    /// Temperature τ.
    #[config(default = 0.1)]
    pub temperature: f64,
    /// Floor inside the logarithm of the positive weights.
    #[config(default = 1e-8)]
    pub eps: f64,
    /// Positive reduction.
    #[config(default = "PositiveMode::LogSum")]
    pub mode: PositiveMode,
}

/// The positive pairs of `n` embeddings (row-major `n × n`, diagonal false): same instance
/// (`seq_ids`, used only when it has exactly `n` entries) or same category. `categories` of
/// another length `L` dividing `n` are repeated element-wise (`n/L` times each); any other length
/// gives no category positives — the reference's behaviour.
pub fn positive_mask(
    n: usize,
    seq_ids: Option<&[i64]>,
    categories: Option<&[String]>,
) -> Vec<bool> {
    let mut mask = vec![false; n * n];
    if let Some(ids) = seq_ids.filter(|ids| ids.len() == n) {
        for i in 0..n {
            for j in 0..n {
                mask[i * n + j] |= i != j && ids[i] == ids[j];
            }
        }
    }
    if let Some(names) = categories.filter(|c| !c.is_empty() && n.is_multiple_of(c.len())) {
        let repeat = n / names.len();
        let name = |i: usize| &names[i / repeat];
        for i in 0..n {
            for j in 0..n {
                mask[i * n + j] |= i != j && name(i) == name(j);
            }
        }
    }
    mask
}

/// Rows of a positive mask that have at least one positive (the anchors that count).
pub fn anchors_with_positives(mask: &[bool], n: usize) -> Vec<bool> {
    (0..n)
        .map(|i| mask[i * n..(i + 1) * n].iter().any(|p| *p))
        .collect()
}

/// Supervised InfoNCE of embeddings `z` `[N, D]` with a positive mask (`N × N`, from
/// [`positive_mask`]) and optional positive weights `[N, N]`:
/// `z` L2-normalised, `logits = z zᵀ/τ` minus each row's max, denominator = logsumexp over
/// `j ≠ i` (positives included), numerator per [`PositiveMode`]; the loss is
/// `−mean(num − den)` over the rows that have a positive. With none, a constant 0 (`[1]`) that is
/// not connected to `z`.
pub fn supervised_infonce(
    z: Tensor<2>,
    positives: &[bool],
    weights: Option<Tensor<2>>,
    config: &InfoNceConfig,
) -> Tensor<1> {
    let [n, _] = z.dims();
    assert_eq!(positives.len(), n * n, "the positive mask must be N × N");
    let device = z.device();
    let valid: Vec<i64> = anchors_with_positives(positives, n)
        .iter()
        .enumerate()
        .filter(|(_, v)| **v)
        .map(|(i, _)| i as i64)
        .collect();
    if valid.is_empty() {
        return Tensor::zeros([1], &device);
    }
    let z = z.clone() / z.square().sum_dim(1).sqrt().clamp_min(1e-12);
    let logits = z.clone().matmul(z.transpose()) / config.temperature;
    let logits = logits.clone() - logits.max_dim(1);
    let not_pos_flags: Vec<bool> = positives.iter().map(|p| !p).collect();
    let self_flags: Vec<bool> = (0..n * n).map(|k| k / n == k % n).collect();
    let pos = bool_mask(positives, [n, n], &device);
    let not_pos = bool_mask(&not_pos_flags, [n, n], &device);
    let denominator = logsumexp_rows(
        logits.clone(),
        Some(bool_mask(&self_flags, [n, n], &device)),
    );
    let pos_logits = match (config.mode, weights) {
        (PositiveMode::LogSum, None) => logits,
        (PositiveMode::LogSum, Some(w)) => {
            let w = w.clamp_min(0.0).mask_fill(not_pos.clone(), 0.0);
            logits + w.clamp_min(config.eps).log()
        }
        (PositiveMode::LogAvg, w) => {
            let w = match w {
                None => pos.clone().float(),
                Some(w) => w.clamp(0.0, 1.0) * pos.clone().float(),
            };
            logits + (w + config.eps).log()
        }
    };
    let rows = Tensor::<1, Int>::from_data(TensorData::new(valid.clone(), [valid.len()]), &device);
    let numerator = logsumexp_rows(
        pos_logits.select(0, rows.clone()),
        Some(not_pos.select(0, rows.clone())),
    );
    (numerator - denominator.select(0, rows)).mean().neg()
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Device;

    #[test]
    fn positives_combine_instances_and_repeated_categories() {
        let names: Vec<String> = ["mug", "can"].iter().map(|s| s.to_string()).collect();
        // 4 embeddings, categories repeated twice each: [mug, mug, can, can]; ids pair 1 and 2.
        let m = positive_mask(4, Some(&[7, 8, 8, 9]), Some(&names));
        let expect = [
            [false, true, false, false],
            [true, false, true, false],
            [false, true, false, true],
            [false, false, true, false],
        ];
        for i in 0..4 {
            for j in 0..4 {
                assert_eq!(m[i * 4 + j], expect[i][j], "({i}, {j})");
            }
        }
        let none = positive_mask(3, Some(&[1, 2]), Some(&names));
        assert!(
            none.iter().all(|p| !p),
            "wrong-length ids and names give no positives"
        );
    }

    #[test]
    fn two_identical_positives_and_no_positive_rows() {
        let device = Device::flex();
        // Rows 0 and 1 are positives of each other and identical; row 2 is orthogonal.
        let z = Tensor::<2>::from_floats([[1.0, 0.0], [1.0, 0.0], [0.0, 1.0]], &device);
        let mut mask = vec![false; 9];
        mask[1] = true;
        mask[3] = true;
        let loss =
            supervised_infonce(z.clone(), &mask, None, &InfoNceConfig::new()).into_scalar::<f32>();
        // Row 0: logits (10, 10, 0) − 10 → (0, 0, −10); num = 0, den = log(1 + e^−10).
        let expected = (1.0f64 + (-10.0f64).exp()).ln() as f32;
        assert!((loss - expected).abs() < 1e-6, "{loss} vs {expected}");
        let empty = supervised_infonce(z, &[false; 9], None, &InfoNceConfig::new());
        assert_eq!(empty.into_scalar::<f32>(), 0.0);
    }
}
