//! Gathering whole rows: `out[b, k, :] = values[b, indices[b, k], :]`.

use burn::tensor::{Int, Tensor};

/// `values` `[B, N, C]`, `indices` `[B, K]` (each in `0..N`; one outside is clamped into it) →
/// `[B, K, C]`.
///
/// One `select` of contiguous rows over the flattened `[B·N, C]` instead of a `gather` whose
/// index tensor is expanded to `[B, K, C]`: C times fewer indices to read, rows copied whole.
/// The backward adds each row's gradient into its source row in the order of `k`, as `gather`'s
/// scatter-add does, so the gradients are the same to the bit.
pub fn gather_rows(values: Tensor<3>, indices: Tensor<2, Int>) -> Tensor<3> {
    let [b, n, c] = values.dims();
    let k = indices.dims()[1];
    let device = values.device();
    if b == 0 || n == 0 || k == 0 {
        return values.gather(1, indices.unsqueeze_dim::<3>(2).expand([b, k, c]));
    }
    let offsets = Tensor::<1, Int>::arange(0..b as i64, &device)
        .mul_scalar(n as i64)
        .reshape([b, 1]);
    let flat = (indices.clamp(0, n as i64 - 1) + offsets).reshape([b * k]);
    values
        .reshape([b * n, c])
        .select(0, flat)
        .reshape([b, k, c])
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::{Device, Distribution, TensorData};

    fn expanded_gather(values: Tensor<3>, indices: Tensor<2, Int>) -> Tensor<3> {
        let [b, _, c] = values.dims();
        let k = indices.dims()[1];
        values.gather(1, indices.unsqueeze_dim::<3>(2).expand([b, k, c]))
    }

    #[test]
    fn equals_the_expanded_gather_with_its_gradient_to_the_bit() {
        let device = Device::flex().autodiff();
        let host = Device::flex();
        let v0 = Tensor::<3>::random([3, 7, 5], Distribution::Normal(0.0, 1.0), &host);
        // Repeated indices: their gradients add up.
        let idx: Vec<i64> = vec![0, 6, 3, 3, 1, 2, 2, 2, 5, 4, 6, 0, 1, 1, 6];
        let idx = TensorData::new(idx, [3, 5]);
        let run = |ours: bool| {
            let v = Tensor::<3>::from_data(v0.to_data(), &device).require_grad();
            let i = Tensor::<2, Int>::from_data(idx.clone(), &device);
            let out = if ours {
                gather_rows(v.clone(), i)
            } else {
                expanded_gather(v.clone(), i)
            };
            let w: Vec<f32> = (0..75).map(|i| ((i * 7 % 11) as f32) * 0.3 - 1.4).collect();
            let w = Tensor::<3>::from_data(TensorData::new(w, [3, 5, 5]), &device);
            let grads = (out.clone() * w).sum().backward();
            (
                out.into_data(),
                v.grad(&grads).expect("gradient").into_data(),
            )
        };
        let ((o1, g1), (o2, g2)) = (run(true), run(false));
        assert_eq!(o1, o2);
        assert_eq!(g1, g2);
    }

    #[test]
    fn an_index_out_of_range_stays_in_its_batch_element() {
        let device = Device::flex();
        let v = Tensor::<3>::from_data(
            TensorData::new((0..12).map(|x| x as f32).collect::<Vec<_>>(), [2, 3, 2]),
            &device,
        );
        let i = Tensor::<2, Int>::from_data(TensorData::new(vec![5i64, 0], [2, 1]), &device);
        let got = gather_rows(v, i).into_data().try_to_vec::<f32>().unwrap();
        assert_eq!(got, vec![4.0, 5.0, 6.0, 7.0]);
    }
}
