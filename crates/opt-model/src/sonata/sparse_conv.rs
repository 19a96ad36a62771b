//! The submanifold sparse 3×3×3 convolution of Sonata's conditional positional encoding
//! (spconv `SubMConv3d`): outputs at the input's active voxels only, each summing the kernel
//! taps over the active neighbours of the same frame.
//!
//! No dense voxel grid: a neighbour table of the active voxels (built once per stage on the
//! host, [`super::StageLayout::neighbours`]) drives one gather of the `27` neighbour rows per
//! voxel and one matmul with the flattened kernel — differentiable by construction.

use burn::config::Config;
use burn::module::{Module, Param};
use burn::tensor::{Device, Distribution, Int, Tensor, TensorData};

use super::structure::KERNEL_VOLUME;

/// Configuration of a [`SubMConv3d`].
#[derive(Config, Debug)]
pub struct SubMConv3dConfig {
    /// Input channels.
    pub channels_in: usize,
    /// Output channels.
    pub channels_out: usize,
    /// Whether the convolution has a bias (Sonata: yes).
    #[config(default = true)]
    pub bias: bool,
}

/// A 3×3×3 submanifold convolution. Weight in spconv's KRSC layout `[C_out, 3, 3, 3, C_in]`:
/// `out[p] = bias + Σ_{a,b,c} W[:, a, b, c, :] · x[p + (a−1, b−1, c−1)]`, the kernel axes
/// following the grid coordinate's (x, y, z).
#[derive(Module, Debug)]
pub struct SubMConv3d {
    /// `[C_out, 3, 3, 3, C_in]`.
    pub weight: Param<Tensor<5>>,
    /// `[C_out]`.
    pub bias: Option<Param<Tensor<1>>>,
}

impl SubMConv3dConfig {
    /// Builds the module (the reference's init: weights N(0, 0.02²), zero bias).
    pub fn init(&self, device: &Device) -> SubMConv3d {
        SubMConv3d {
            weight: Param::from_tensor(Tensor::random(
                [self.channels_out, 3, 3, 3, self.channels_in],
                Distribution::Normal(0.0, 0.02),
                device,
            )),
            bias: self
                .bias
                .then(|| Param::from_tensor(Tensor::zeros([self.channels_out], device))),
        }
    }
}

/// A stage's neighbour table on the device: `[N · 27]` row indices into the features with one
/// zero row appended (index `N` = no neighbour).
#[derive(Debug, Clone)]
pub struct NeighbourTable {
    index: Tensor<1, Int>,
    sites: usize,
}

impl NeighbourTable {
    /// From the host table of [`super::StageLayout::neighbours`] for `sites` voxels.
    pub fn new(table: &[usize], sites: usize, device: &Device) -> Self {
        assert_eq!(
            table.len(),
            sites * KERNEL_VOLUME,
            "a neighbour table has 27 entries per voxel"
        );
        let data: Vec<i64> = table.iter().map(|&i| i as i64).collect();
        Self {
            index: Tensor::from_data(TensorData::new(data, [table.len()]), device),
            sites,
        }
    }

    /// Number of active voxels.
    pub fn sites(&self) -> usize {
        self.sites
    }
}

impl SubMConv3d {
    /// Channels in and out.
    pub fn channels(&self) -> (usize, usize) {
        let [c_out, _, _, _, c_in] = self.weight.dims();
        (c_in, c_out)
    }

    /// Features `[N, C_in]` at the active voxels → `[N, C_out]`.
    pub fn forward(&self, x: Tensor<2>, neighbours: &NeighbourTable) -> Tensor<2> {
        let [n, c_in] = x.dims();
        assert_eq!(
            n,
            neighbours.sites(),
            "features and neighbour table disagree"
        );
        let (_, c_out) = self.channels();
        let padded = Tensor::cat(vec![x.clone(), x.zeros_like().narrow(0, 0, 1)], 0);
        let gathered = padded
            .select(0, neighbours.index.clone())
            .reshape([n, KERNEL_VOLUME * c_in]);
        let kernel = self
            .weight
            .val()
            .reshape([c_out, KERNEL_VOLUME * c_in])
            .transpose();
        opt_kernels::linear(gathered, kernel, self.bias.as_ref().map(|b| b.val()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sonata::structure::StageLayout;

    fn layout(grid: Vec<[i64; 3]>, batch: Vec<usize>) -> StageLayout {
        StageLayout::for_test(grid, batch)
    }

    /// A dense 3-D convolution (padding 1) of the scattered features, read back at the active
    /// voxels: what the submanifold convolution must equal.
    fn dense_reference(conv: &SubMConv3d, x: &[f32], grid: &[[i64; 3]], c_in: usize) -> Vec<f32> {
        let w = conv.weight.val().into_data().try_to_vec::<f32>().unwrap();
        let b = conv
            .bias
            .as_ref()
            .map(|b| b.val().into_data().try_to_vec::<f32>().unwrap());
        let (_, c_out) = conv.channels();
        let side = grid.iter().flatten().copied().max().unwrap() as usize + 1;
        let at = |g: [i64; 3]| -> Option<usize> {
            if g.iter().any(|&v| v < 0 || v as usize >= side) {
                return None;
            }
            grid.iter().position(|q| *q == g)
        };
        let mut out = vec![0f32; grid.len() * c_out];
        for (p, g) in grid.iter().enumerate() {
            for o in 0..c_out {
                let mut acc = b.as_ref().map_or(0.0, |b| b[o]);
                for a in 0..3 {
                    for bb in 0..3 {
                        for c in 0..3 {
                            let q = [g[0] + a - 1, g[1] + bb - 1, g[2] + c - 1];
                            if let Some(src) = at(q) {
                                for i in 0..c_in {
                                    let wi = (((o * 3 + a as usize) * 3 + bb as usize) * 3
                                        + c as usize)
                                        * c_in
                                        + i;
                                    acc += w[wi] * x[src * c_in + i];
                                }
                            }
                        }
                    }
                }
                out[p * c_out + o] = acc;
            }
        }
        out
    }

    #[test]
    fn equals_a_dense_convolution_at_the_active_sites() {
        let device = Device::flex();
        let grid = vec![
            [0, 0, 0],
            [1, 0, 0],
            [1, 1, 0],
            [2, 2, 2],
            [0, 1, 1],
            [3, 2, 1],
            [2, 1, 1],
        ];
        let (c_in, c_out) = (3, 4);
        let conv = SubMConv3d {
            weight: Param::from_tensor(Tensor::random(
                [c_out, 3, 3, 3, c_in],
                Distribution::Normal(0.0, 1.0),
                &device,
            )),
            bias: Some(Param::from_tensor(Tensor::random(
                [c_out],
                Distribution::Normal(0.0, 1.0),
                &device,
            ))),
        };
        let l = layout(grid.clone(), vec![0; grid.len()]);
        let table = NeighbourTable::new(&l.neighbours(), l.len(), &device);
        let x = Tensor::<2>::random([grid.len(), c_in], Distribution::Normal(0.0, 1.0), &device);
        let xs = x.clone().into_data().try_to_vec::<f32>().unwrap();
        let got = conv
            .forward(x, &table)
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        let want = dense_reference(&conv, &xs, &grid, c_in);
        for (g, w) in got.iter().zip(&want) {
            assert!((g - w).abs() < 1e-4, "{g} vs {w}");
        }
    }

    #[test]
    fn frames_do_not_see_each_other() {
        let device = Device::flex();
        let conv = SubMConv3dConfig::new(2, 2).init(&device);
        let alone = layout(vec![[0, 0, 0]], vec![0]);
        let both = layout(vec![[0, 0, 0], [1, 0, 0]], vec![0, 1]);
        let x = Tensor::<2>::random([2, 2], Distribution::Normal(0.0, 1.0), &device);
        let a = conv.forward(
            x.clone().narrow(0, 0, 1),
            &NeighbourTable::new(&alone.neighbours(), 1, &device),
        );
        let b = conv
            .forward(x, &NeighbourTable::new(&both.neighbours(), 2, &device))
            .narrow(0, 0, 1);
        let d = (a - b).abs().max().into_scalar::<f32>();
        assert!(d < 1e-6, "{d}");
    }

    #[test]
    fn gradients_match_finite_differences() {
        let device = Device::flex().autodiff();
        let grid = vec![[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 1]];
        let l = layout(grid.clone(), vec![0; 4]);
        let table = NeighbourTable::new(&l.neighbours(), 4, &device);
        let conv = SubMConv3dConfig::new(2, 3).init(&device);
        let conv = SubMConv3d {
            weight: Param::from_tensor(Tensor::random(
                [3, 3, 3, 3, 2],
                Distribution::Normal(0.0, 1.0),
                &device,
            )),
            ..conv
        };
        let x0 = Tensor::<2>::random([4, 2], Distribution::Normal(0.0, 1.0), &device);
        let loss = |x: Tensor<2>, conv: &SubMConv3d| {
            let y = conv.forward(x, &table);
            (y.clone() * y).sum()
        };
        let x = x0.clone().require_grad();
        let grads = loss(x.clone(), &conv).backward();
        let gx = x
            .grad(&grads)
            .unwrap()
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        let gw = conv
            .weight
            .val()
            .grad(&grads)
            .unwrap()
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        let xs = x0.clone().into_data().try_to_vec::<f32>().unwrap();
        let eps = 1e-2f32;
        for i in 0..xs.len() {
            let bump = |s: f32| {
                let mut v = xs.clone();
                v[i] += s;
                let t = Tensor::<2>::from_data(TensorData::new(v, [4, 2]), &device);
                loss(t, &conv.clone().no_grad()).into_scalar::<f32>()
            };
            let fd = (bump(eps) - bump(-eps)) / (2.0 * eps);
            assert!(
                (fd - gx[i]).abs() < 2e-2 * (1.0 + fd.abs()),
                "d/dx[{i}]: {fd} vs {}",
                gx[i]
            );
        }
        // Two taps of the weight: the centre and one off-centre.
        let w0 = conv.weight.val().into_data().try_to_vec::<f32>().unwrap();
        for wi in [13 * 2, 22 * 2 + 1] {
            let bump = |s: f32| {
                let mut w = w0.clone();
                w[wi] += s;
                let c = SubMConv3d {
                    weight: Param::from_tensor(Tensor::from_data(
                        TensorData::new(w, [3, 3, 3, 3, 2]),
                        &device,
                    )),
                    bias: conv.bias.clone(),
                };
                loss(x0.clone(), &c).into_scalar::<f32>()
            };
            let fd = (bump(eps) - bump(-eps)) / (2.0 * eps);
            assert!(
                (fd - gw[wi]).abs() < 2e-2 * (1.0 + fd.abs()),
                "d/dW[{wi}]: {fd} vs {}",
                gw[wi]
            );
        }
    }
}
