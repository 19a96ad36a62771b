//! VOC all-point average precision, as NOCS's `compute_ap_from_matches_scores` computes it.

use thiserror::Error;

/// Inputs the AP is not defined for.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum ApError {
    /// No ground-truth instance: recall is undefined.
    #[error("average precision needs at least one ground-truth instance")]
    NoGroundTruth,
    /// One match flag per prediction is needed.
    #[error("{matches} match flags for {scores} scores")]
    LengthMismatch { matches: usize, scores: usize },
    /// A NaN score cannot be ranked.
    #[error("prediction {0} has a NaN score")]
    NanScore(usize),
}

/// VOC all-point AP of a ranked detection list.
///
/// `matched[i]`: whether prediction `i` was matched to a ground truth; `scores[i]` its score;
/// `num_gt`: ground-truth instances of the class. Predictions are ranked by score, descending
/// (ties in reverse input order, as NumPy's `argsort()[::-1]` leaves them); then
/// precision = cumsum(TP) / rank and recall = cumsum(TP) / #GT — recall rounded to `f32` as the
/// reference's `astype(np.float32)` does —, padded with 0 at both ends (recall with 0 and 1),
/// precision made monotone from the right, and AP = Σ (rᵢ − rᵢ₋₁) · pᵢ where recall changes.
pub fn voc_average_precision(
    matched: &[bool],
    scores: &[f64],
    num_gt: usize,
) -> Result<f64, ApError> {
    if matched.len() != scores.len() {
        return Err(ApError::LengthMismatch {
            matches: matched.len(),
            scores: scores.len(),
        });
    }
    if num_gt == 0 {
        return Err(ApError::NoGroundTruth);
    }
    if let Some(i) = scores.iter().position(|s| s.is_nan()) {
        return Err(ApError::NanScore(i));
    }
    let mut order: Vec<usize> = (0..scores.len()).collect();
    order.sort_by(|&a, &b| scores[a].total_cmp(&scores[b])); // stable ascending
    order.reverse();

    let n = order.len();
    let mut precision = Vec::with_capacity(n + 2);
    let mut recall = Vec::with_capacity(n + 2);
    precision.push(0.0);
    recall.push(0.0);
    let mut tp = 0usize;
    for (rank, &i) in order.iter().enumerate() {
        tp += matched[i] as usize;
        precision.push(tp as f64 / (rank + 1) as f64);
        recall.push((tp as f32 / num_gt as f32) as f64);
    }
    precision.push(0.0);
    recall.push(1.0);
    for i in (0..precision.len() - 1).rev() {
        precision[i] = precision[i].max(precision[i + 1]);
    }
    Ok((1..recall.len())
        .filter(|&i| recall[i - 1] != recall[i])
        .map(|i| (recall[i] - recall[i - 1]) * precision[i])
        .sum())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn perfect_detector_has_ap_one() {
        let ap = voc_average_precision(&[true, true, true], &[0.9, 0.8, 0.7], 3).unwrap();
        assert!((ap - 1.0).abs() < 1e-12);
    }

    #[test]
    fn hand_computed_case() {
        // Ranked: TP, FP, TP with 4 GT. precision 1, 1/2, 2/3; recall 1/4, 1/4, 1/2.
        // Monotone precision: [1, 1, 2/3, 2/3, 0] over recall [0, .25, .25, .5, 1].
        // AP = 0.25 · 1 + 0.25 · 2/3 + 0.5 · 0 = 0.41667.
        let ap = voc_average_precision(&[true, false, true], &[0.9, 0.8, 0.7], 4).unwrap();
        assert!((ap - (0.25 + 0.25 * 2.0 / 3.0)).abs() < 1e-7, "{ap}");
        // The order of the inputs does not matter, only their scores.
        let ap2 = voc_average_precision(&[true, true, false], &[0.7, 0.9, 0.8], 4).unwrap();
        assert_eq!(ap, ap2);
    }

    #[test]
    fn no_detections_and_no_matches_give_zero() {
        assert_eq!(voc_average_precision(&[], &[], 2).unwrap(), 0.0);
        assert_eq!(
            voc_average_precision(&[false, false], &[0.5, 0.4], 2).unwrap(),
            0.0
        );
    }

    #[test]
    fn undefined_inputs_are_errors() {
        assert_eq!(
            voc_average_precision(&[true], &[0.5], 0),
            Err(ApError::NoGroundTruth)
        );
        assert!(voc_average_precision(&[true], &[], 1).is_err());
        assert_eq!(
            voc_average_precision(&[true], &[f64::NAN], 1),
            Err(ApError::NanScore(0))
        );
    }
}
