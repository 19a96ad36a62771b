//! Separable resampling weights shared by the model (position-embedding interpolation) and the
//! image preprocessing.

/// Keys' cubic kernel with `a = −0.5`, PyTorch's antialias filter (`aa_filter`).
pub fn cubic_aa(x: f64) -> f64 {
    let a = -0.5;
    let x = x.abs();
    if x < 1.0 {
        ((a + 2.0) * x - (a + 3.0)) * x * x + 1.0
    } else if x < 2.0 {
        ((a * x - 5.0 * a) * x + 8.0 * a) * x - 4.0 * a
    } else {
        0.0
    }
}

/// The `[output, input]` weight matrix of antialiased bicubic resampling along one axis
/// (`_compute_indices_min_size_weights_aa` of ATen): output pixel `i` is centred at
/// `scale·(i + ½)` with `scale = input/output`; when downsampling the kernel is stretched by
/// `scale`; weights are normalised to sum to one.
pub fn bicubic_aa_weights(input: usize, output: usize) -> Vec<f64> {
    let scale = input as f64 / output as f64;
    let support = if scale >= 1.0 { 2.0 * scale } else { 2.0 };
    let inv_scale = if scale >= 1.0 { 1.0 / scale } else { 1.0 };
    let mut weights = vec![0.0; output * input];
    for i in 0..output {
        let center = scale * (i as f64 + 0.5);
        // `static_cast<int64_t>` truncates towards zero.
        let xmin = ((center - support + 0.5) as i64).max(0) as usize;
        let xmax = ((center + support + 0.5) as i64).min(input as i64) as usize;
        let row = &mut weights[i * input..(i + 1) * input];
        let mut total = 0.0;
        for (j, slot) in row.iter_mut().enumerate().take(xmax).skip(xmin) {
            *slot = cubic_aa((j as f64 - center + 0.5) * inv_scale);
            total += *slot;
        }
        if total != 0.0 {
            row[xmin..xmax].iter_mut().for_each(|w| *w /= total);
        }
    }
    weights
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_size_is_the_identity() {
        let w = bicubic_aa_weights(7, 7);
        for i in 0..7 {
            for j in 0..7 {
                assert!((w[i * 7 + j] - if i == j { 1.0 } else { 0.0 }).abs() < 1e-12);
            }
        }
    }

    #[test]
    fn rows_sum_to_one_and_stay_in_the_support() {
        for (input, output) in [(37, 8), (37, 11), (37, 50), (5, 2)] {
            let w = bicubic_aa_weights(input, output);
            let scale = input as f64 / output as f64;
            for i in 0..output {
                let row = &w[i * input..(i + 1) * input];
                assert!((row.iter().sum::<f64>() - 1.0).abs() < 1e-12);
                let center = scale * (i as f64 + 0.5);
                for (j, v) in row.iter().enumerate() {
                    if *v != 0.0 {
                        assert!((j as f64 + 0.5 - center).abs() <= 2.0 * scale.max(1.0) + 0.5);
                    }
                }
            }
        }
    }

    #[test]
    fn halving_by_two_matches_a_hand_computation() {
        // 4 → 2: scale 2, support 4; output 0 is centred at 1.0 and sees inputs 0..3 at
        // distances (j + 0.5 − 1) / 2 = −0.25, 0.25, 0.75, 1.25.
        let w = bicubic_aa_weights(4, 2);
        let k: Vec<f64> = [-0.25, 0.25, 0.75, 1.25]
            .iter()
            .map(|x| cubic_aa(*x))
            .collect();
        let total: f64 = k.iter().sum();
        for j in 0..4 {
            assert!((w[j] - k[j] / total).abs() < 1e-12);
        }
    }
}
