//! Supervised InfoNCE over object embeddings (reference: `supcon_infonce` and
//! `build_pos_mask_from_batch`).

use burn::config::Config;
use burn::tensor::{Int, Tensor, TensorData};

use crate::sanitize::check_and_fix_inf_nan;
use crate::util::{bool_mask, index_tensor, logsumexp_rows};
use opt_kernels::reduce::Reductions;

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
    let z = z.clone() / z.square().sum_over(1).sqrt().clamp_min(1e-12);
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
    (numerator - denominator.select(0, rows)).mean_all().neg()
}

/// Settings of the InfoNCE block of the combined objective (HouseCat6D: weight 1.0, τ 0.1,
/// log-average positives, instance-consistency weight 0.05).
#[derive(Config, Debug)]
pub struct InfoNceBlockConfig {
    /// Weight of the InfoNCE term in the objective.
    #[config(default = 1.0)]
    pub weight: f64,
    /// Weight of the instance-consistency (variance) term; 0 disables it.
    #[config(default = 0.05)]
    pub instance_weight: f64,
    /// The contrastive loss itself.
    #[config(default = "InfoNceConfig::new().with_mode(PositiveMode::LogAvg)")]
    pub infonce: InfoNceConfig,
}

/// Latents of every device of a data-parallel step, concatenated in device order, for the
/// contrastive term over the global batch.
///
/// `z` `[N_total, D]` holds this device's rows **with** their graph (rows `local`) and the other
/// devices' rows detached, as the reference's all-gather builds it; `seq_ids` and `categories`
/// cover all `N_total` rows (each used only when its length matches, as in the reference; no
/// categories means every row is its own category).
#[derive(Debug, Clone)]
pub struct GatheredLatents {
    /// All rows, local ones differentiable.
    pub z: Tensor<2>,
    /// This device's rows within `z`.
    pub local: std::ops::Range<usize>,
    /// Instance ids of all rows.
    pub seq_ids: Option<Vec<i64>>,
    /// Category names of all rows.
    pub categories: Option<Vec<String>>,
}

/// Diagnostics of the contrastive term (no gradient): NaN where undefined.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InfoNceStats {
    /// Mean number of positives per anchor row.
    pub pos_count: f32,
    /// Mean cosine similarity of positive pairs.
    pub pos_sim: f32,
    /// Mean cosine similarity of negative pairs (off-diagonal, not positive).
    pub neg_sim: f32,
    /// `pos_sim − neg_sim`.
    pub gap: f32,
    /// Anchor rows with at least one positive — the rows the loss averages over; 0 means the
    /// term is a constant 0 for this batch.
    pub anchors: usize,
}

/// The terms of [`infonce_block`].
#[derive(Debug, Clone)]
pub struct InfoNceTerms {
    /// `check_and_fix_inf_nan(InfoNCE)` (`loss_infonce`), `[1]`.
    pub infonce: Tensor<1>,
    /// `check_and_fix_inf_nan(instance variance)` (`loss_instance_consistency`), when the
    /// instance ids are known and the weight is positive.
    pub instance: Option<Tensor<1>>,
    /// `weight·infonce + instance_weight·instance`.
    pub weighted: Tensor<1>,
    /// Diagnostics.
    pub stats: InfoNceStats,
}

/// Mean over instances seen more than once of the mean squared distance of their (normalised)
/// embeddings `z` `[N, D]` to the instance centroid (`instance_variance_loss`); 0 when no
/// instance repeats.
pub fn instance_variance_loss(z: Tensor<2>, seq_ids: &[i64]) -> Tensor<1> {
    let [n, d] = z.dims();
    assert_eq!(seq_ids.len(), n, "one instance id per embedding");
    let device = z.device();
    let mut groups: std::collections::BTreeMap<i64, Vec<usize>> = Default::default();
    for (i, id) in seq_ids.iter().enumerate() {
        groups.entry(*id).or_default().push(i);
    }
    let mut total: Option<Tensor<1>> = None;
    let mut count = 0usize;
    for rows in groups.values().filter(|r| r.len() > 1) {
        let zi = z.clone().select(0, index_tensor(rows, &device));
        let mu = zi.clone().mean_over(0).expand([rows.len(), d]);
        let term = (zi - mu).square().sum_over(1).mean_all();
        total = Some(match total {
            None => term,
            Some(t) => t + term,
        });
        count += 1;
    }
    match total {
        None => Tensor::zeros([1], &device),
        Some(t) => t / count.max(1) as f64,
    }
}

fn l2_normalise(z: Tensor<2>) -> Tensor<2> {
    let norm = z.clone().square().sum_over(1).sqrt().clamp_min(1e-12);
    z / norm
}

fn mean_or_nan(values: impl Iterator<Item = f32>) -> f32 {
    let (sum, n) = values.fold((0.0f64, 0usize), |(s, n), v| (s + v as f64, n + 1));
    if n == 0 {
        f32::NAN
    } else {
        (sum / n as f64) as f32
    }
}

/// The block's diagnostics over the `[N, D]` latents `z_all`: positives per anchor, the mean
/// cosine similarity of positive and of negative pairs, and the anchors with a positive.
fn similarity_stats(z_all: Tensor<2>, positives: &[bool], anchors: &[bool]) -> InfoNceStats {
    let n = z_all.dims()[0];
    let sim = {
        let zn = l2_normalise(z_all.detach());
        zn.clone().matmul(zn.transpose())
    };
    let sim = sim
        .into_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .expect("similarities");
    let anchor_rows: Vec<usize> = (0..n).filter(|&i| anchors[i]).collect();
    let pos_count = mean_or_nan(
        anchor_rows
            .iter()
            .map(|&i| positives[i * n..(i + 1) * n].iter().filter(|p| **p).count() as f32),
    );
    let pos_sim = mean_or_nan((0..n * n).filter(|&k| positives[k]).map(|k| sim[k]));
    let neg_sim = mean_or_nan(
        (0..n * n)
            .filter(|&k| anchors[k / n] && k / n != k % n && !positives[k])
            .map(|k| sim[k]),
    );
    InfoNceStats {
        pos_count,
        pos_sim,
        neg_sim,
        gap: pos_sim - neg_sim,
        anchors: anchors_with_positives(positives, n)
            .iter()
            .filter(|a| **a)
            .count(),
    }
}

/// The InfoNCE block of the reference's `MultitaskLoss` for object embeddings `z_obj`
/// `[B, S, D]`: positives from `seq_ids` (`B·S` entries; any other length is ignored) or
/// `categories` (`B·S`, or `B` repeated over the views), the supervised InfoNCE over the local
/// batch — or, with `gathered`, over every device's latents with only this device's rows as
/// anchors — and the instance-consistency term on the local, L2-normalised embeddings
/// (`seq_ids` of length `B` are repeated over the views for it).
pub fn infonce_block(
    z_obj: Tensor<3>,
    seq_ids: Option<&[i64]>,
    categories: Option<&[String]>,
    gathered: Option<GatheredLatents>,
    config: &InfoNceBlockConfig,
) -> InfoNceTerms {
    let [b, s, d] = z_obj.dims();
    let n_local = b * s;
    let z_local = z_obj.reshape([n_local, d]);
    let (z_all, positives, anchors) = match gathered {
        None => {
            let mask = positive_mask(n_local, seq_ids, categories);
            (z_local.clone(), mask, vec![true; n_local])
        }
        Some(g) => {
            let n = g.z.dims()[0];
            assert!(
                g.local.end <= n && g.local.len() == n_local,
                "local rows of the gathered latents"
            );
            let names = g
                .categories
                .clone()
                .filter(|c| c.len() == n)
                .unwrap_or_else(|| (0..n).map(|i| format!("sample_{i}")).collect());
            let mut mask = positive_mask(n, g.seq_ids.as_deref(), Some(&names));
            let anchors: Vec<bool> = (0..n).map(|i| g.local.contains(&i)).collect();
            for i in 0..n {
                if !anchors[i] {
                    mask[i * n..(i + 1) * n].iter_mut().for_each(|p| *p = false);
                }
            }
            (g.z, mask, anchors)
        }
    };
    let infonce = check_and_fix_inf_nan(supervised_infonce(
        z_all.clone(),
        &positives,
        None,
        &config.infonce,
    ));

    let stats = similarity_stats(z_all, &positives, &anchors);
    let instance_ids: Option<Vec<i64>> = seq_ids.and_then(|ids| {
        if ids.len() == b && s > 1 {
            Some(
                ids.iter()
                    .flat_map(|id| std::iter::repeat_n(*id, s))
                    .collect(),
            )
        } else if ids.len() == n_local {
            Some(ids.to_vec())
        } else {
            None
        }
    });
    let instance = (config.instance_weight > 0.0)
        .then_some(instance_ids)
        .flatten()
        .map(|ids| check_and_fix_inf_nan(instance_variance_loss(l2_normalise(z_local), &ids)));
    let mut weighted = infonce.clone() * config.weight;
    if let Some(inst) = &instance {
        weighted = weighted + inst.clone() * config.instance_weight;
    }
    InfoNceTerms {
        infonce,
        instance,
        weighted,
        stats,
    }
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

    /// The paper's formula, one scalar at a time: for each anchor i with positives P(i),
    /// `−log(Σ_{p∈P(i)} e^{s_ip/τ} / Σ_{a≠i} e^{s_ia/τ})`, averaged over anchors with positives.
    fn scalar_infonce(z: &[Vec<f64>], positives: &[bool], tau: f64) -> f64 {
        let n = z.len();
        let unit: Vec<Vec<f64>> = z
            .iter()
            .map(|v| {
                let norm = v.iter().map(|x| x * x).sum::<f64>().sqrt();
                v.iter().map(|x| x / norm).collect()
            })
            .collect();
        let sim =
            |i: usize, j: usize| -> f64 { unit[i].iter().zip(&unit[j]).map(|(a, b)| a * b).sum() };
        let (mut total, mut count) = (0.0, 0);
        for i in 0..n {
            let pos: f64 = (0..n)
                .filter(|&j| positives[i * n + j])
                .map(|j| (sim(i, j) / tau).exp())
                .sum();
            if pos == 0.0 {
                continue;
            }
            let all: f64 = (0..n)
                .filter(|&j| j != i)
                .map(|j| (sim(i, j) / tau).exp())
                .sum();
            total += -(pos / all).ln();
            count += 1;
        }
        total / count as f64
    }

    #[test]
    fn matches_a_scalar_implementation_on_random_inputs() {
        let device = Device::flex();
        let mut state = 12345u64;
        let mut next = || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((state >> 40) as f64 / (1u64 << 24) as f64) * 2.0 - 1.0
        };
        for trial in 0..5 {
            let (n, d) = (8, 6);
            let z: Vec<Vec<f64>> = (0..n).map(|_| (0..d).map(|_| next()).collect()).collect();
            let ids: Vec<i64> = (0..n as i64).map(|i| (i + trial) % 3).collect();
            let names: Vec<String> = (0..n)
                .map(|i| {
                    if i % 4 == 0 {
                        "mug".into()
                    } else {
                        format!("c{i}")
                    }
                })
                .collect();
            let mask = positive_mask(n, Some(&ids), Some(&names));
            let flat: Vec<f32> = z.iter().flatten().map(|v| *v as f32).collect();
            let zt = Tensor::<2>::from_data(TensorData::new(flat, [n, d]), &device);
            for tau in [0.1, 0.5] {
                let config = InfoNceConfig::new().with_temperature(tau);
                let got = supervised_infonce(zt.clone(), &mask, None, &config).into_scalar::<f32>()
                    as f64;
                let want = scalar_infonce(&z, &mask, tau);
                assert!(
                    (got - want).abs() < 1e-4 * want.abs().max(1.0),
                    "trial {trial} τ {tau}: {got} vs {want}"
                );
            }
        }
    }
}
