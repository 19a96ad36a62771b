//! Pixel sampling of the object branch: K pixel indices per frame from the object mask, as the
//! reference data loaders draw `choose_indices` (without replacement when the mask has at least
//! K pixels, with replacement otherwise), and the gathers of point-map points, colours and
//! normals at those pixels.

use burn::tensor::{Int, Tensor, TensorData};
pub use opt_geometry::sampling::sample_mask_pixels;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// Indices `[B, S, K]` for masks `[B, S, H, W]` (> 0.5 = object), deterministic by `seed`.
pub fn sample_indices(masks: Tensor<4>, k: usize, seed: u64) -> Tensor<3, Int> {
    let [b, s, h, w] = masks.dims();
    let device = masks.device();
    let values = masks
        .into_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .expect("mask values");
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut out = Vec::with_capacity(b * s * k);
    for frame in values.chunks(h * w) {
        let flags: Vec<bool> = frame.iter().map(|v| *v > 0.5).collect();
        out.extend(
            sample_mask_pixels(&flags, k, &mut rng)
                .into_iter()
                .map(|i| i as i64),
        );
    }
    Tensor::from_data(TensorData::new(out, [b, s, k]), &device)
}

/// Values of a per-pixel map `[B, S, H, W, C]` at indices `[B, S, K]` (clamped to the image,
/// as the reference's gathers) → `[B, S, K, C]`.
pub fn gather_pixels(map: Tensor<5>, indices: Tensor<3, Int>) -> Tensor<4> {
    let [b, s, h, w, c] = map.dims();
    let k = indices.dims()[2];
    let rows =
        crate::layers::gather_rows(map.reshape([b * s, h * w, c]), indices.reshape([b * s, k]));
    rows.reshape([b, s, k, c])
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Device;

    #[test]
    fn gathers_pixels_and_is_deterministic() {
        let device = Device::flex();
        let masks = Tensor::<4>::ones([1, 2, 3, 4], &device);
        let a = sample_indices(masks.clone(), 5, 9).into_data();
        let b = sample_indices(masks, 5, 9).into_data();
        assert_eq!(a, b);
        let map: Vec<f32> = (0..24).map(|v| v as f32).collect();
        let map = Tensor::<5>::from_data(TensorData::new(map, [1, 2, 3, 4, 1]), &device);
        let idx =
            Tensor::<3, Int>::from_data(TensorData::new(vec![0i64, 11, 5, 20], [1, 2, 2]), &device);
        let got = gather_pixels(map, idx)
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        assert_eq!(got, vec![0.0, 11.0, 17.0, 23.0]);
    }
}
