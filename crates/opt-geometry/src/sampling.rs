//! Pixel sampling: K pixel indices of an object mask, as the reference data loaders draw
//! `choose_indices` (without replacement when the mask has at least K pixels, with replacement
//! otherwise) — the one rule the data pipeline, the model's sampler and `opt infer` share.

use rand::Rng;
use rand::seq::{IndexedRandom, index::sample};

/// K flat pixel indices (`row·W + col`) of a mask (row-major, `true` = object). An empty mask
/// falls back to the whole image, so a frame always yields K valid indices.
pub fn sample_mask_pixels<R: Rng>(mask: &[bool], k: usize, rng: &mut R) -> Vec<usize> {
    let object: Vec<usize> = (0..mask.len()).filter(|&i| mask[i]).collect();
    let pool: Vec<usize> = if object.is_empty() {
        (0..mask.len()).collect()
    } else {
        object
    };
    if pool.len() >= k {
        sample(rng, pool.len(), k)
            .into_iter()
            .map(|i| pool[i])
            .collect()
    } else {
        (0..k)
            .map(|_| *pool.choose(rng).expect("a non-empty pool"))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn samples_come_from_the_mask_with_replacement_only_when_small() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut mask = vec![false; 100];
        for i in [3, 17, 42, 77, 91, 95] {
            mask[i] = true;
        }
        let few = sample_mask_pixels(&mask, 4, &mut rng);
        assert!(few.iter().all(|i| mask[*i]));
        let mut sorted = few.clone();
        sorted.dedup();
        assert_eq!(sorted.len(), 4, "no repeats when the mask is large enough");
        let many = sample_mask_pixels(&mask, 20, &mut rng);
        assert_eq!(many.len(), 20);
        assert!(many.iter().all(|i| mask[*i]));
        let empty = sample_mask_pixels(&[false; 10], 3, &mut rng);
        assert!(empty.iter().all(|i| *i < 10));
    }
}
