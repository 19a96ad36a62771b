//! PointNet++ with multi-scale grouping (reference: `geo_models/modules.py :: PointNet2MSG` and
//! `geo_models/pointnet2/*`, as in AG-Pose), the geometric point encoder of the object branch.
//!
//! The reference runs four CUDA kernels; here they are host functions that reproduce the
//! kernels' exact semantics (float32 arithmetic in the kernels' order, the skip of points within
//! √1e-3 of the origin in furthest point sampling, its thread-layout tie rule, ball-query
//! padding with the first hit). The selections carry no gradient in the reference either; the
//! gathers that use them are tensor operations, so gradients reach the points and features.

use burn::config::Config;
use burn::module::Module;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{BatchNorm, BatchNormConfig};
use burn::tensor::{Device, Int, Tensor, TensorData};
use opt_kernels::reduce::Reductions;
use opt_kernels::relu;

/// Most threads of the reference's FPS kernel block (`TOTAL_THREADS` in `cuda_utils.h`).
const FPS_MAX_THREADS: usize = 512;

/// The reference's `opt_n_threads`: `2^⌊log2 n⌋`, at most 512, at least 1.
fn fps_threads(n: usize) -> usize {
    if n == 0 {
        return 1;
    }
    let pow = usize::BITS - 1 - n.leading_zeros();
    (1usize << pow).clamp(1, FPS_MAX_THREADS)
}

/// Furthest point sampling of one cloud (`xyz` row-major `[N, 3]`) to `m` indices, exactly as
/// `furthest_point_sampling_kernel`: index 0 first; running minimum distances start at 1e10;
/// points with `x² + y² + z² ≤ 1e-3` are never picked (nor updated); the next sample is the
/// arg-max found by the kernel's per-thread scan and tree reduction (ties go to the earlier
/// slot of the reduction, not necessarily the lowest index).
pub fn furthest_point_sample(xyz: &[f32], m: usize) -> Vec<usize> {
    let n = xyz.len() / 3;
    if m == 0 {
        return Vec::new();
    }
    let threads = fps_threads(n);
    let mut temp = vec![1e10f32; n];
    let mut idx = Vec::with_capacity(m);
    let mut old = 0usize;
    idx.push(old);
    let mut best = vec![0f32; threads];
    let mut best_i = vec![0usize; threads];
    for _ in 1..m {
        let (x1, y1, z1) = (xyz[old * 3], xyz[old * 3 + 1], xyz[old * 3 + 2]);
        for t in 0..threads {
            let (mut b, mut bi) = (-1f32, 0usize);
            let mut k = t;
            while k < n {
                let (x2, y2, z2) = (xyz[k * 3], xyz[k * 3 + 1], xyz[k * 3 + 2]);
                let mag = x2 * x2 + y2 * y2 + z2 * z2;
                if mag > 1e-3 {
                    let d = (x2 - x1) * (x2 - x1) + (y2 - y1) * (y2 - y1) + (z2 - z1) * (z2 - z1);
                    let d2 = d.min(temp[k]);
                    temp[k] = d2;
                    if d2 > b {
                        b = d2;
                        bi = k;
                    }
                }
                k += threads;
            }
            best[t] = b;
            best_i[t] = bi;
        }
        let mut stride = threads / 2;
        while stride >= 1 {
            for t in 0..stride {
                let (v1, v2) = (best[t], best[t + stride]);
                if v2 > v1 {
                    best_i[t] = best_i[t + stride];
                }
                best[t] = v1.max(v2);
            }
            stride /= 2;
        }
        old = best_i[0];
        idx.push(old);
    }
    idx
}

/// Ball query of one cloud, exactly as `query_ball_point_kernel`: for every centre of
/// `new_xyz` (`[M, 3]`) the first `nsample` indices of `xyz` (`[N, 3]`) in index order with
/// `d² < r²` (strict, `r²` in float32); the first hit fills every slot first, so short lists
/// repeat it; no hit gives all zeros. Returns `[M · nsample]`.
pub fn ball_query(radius: f32, nsample: usize, xyz: &[f32], new_xyz: &[f32]) -> Vec<usize> {
    let n = xyz.len() / 3;
    let m = new_xyz.len() / 3;
    let r2 = radius * radius;
    let mut idx = vec![0usize; m * nsample];
    for j in 0..m {
        let (nx, ny, nz) = (new_xyz[j * 3], new_xyz[j * 3 + 1], new_xyz[j * 3 + 2]);
        let mut cnt = 0;
        let mut k = 0;
        while k < n && cnt < nsample {
            let (x, y, z) = (xyz[k * 3], xyz[k * 3 + 1], xyz[k * 3 + 2]);
            let d2 = (nx - x) * (nx - x) + (ny - y) * (ny - y) + (nz - z) * (nz - z);
            if d2 < r2 {
                if cnt == 0 {
                    idx[j * nsample..(j + 1) * nsample]
                        .iter_mut()
                        .for_each(|v| *v = k);
                }
                idx[j * nsample + cnt] = k;
                cnt += 1;
            }
            k += 1;
        }
    }
    idx
}

/// The three nearest `known` points (`[M, 3]`) of every `unknown` point (`[N, 3]`), exactly as
/// `three_nn_kernel`: squared distances, strict `<` (earlier index wins ties), missing
/// neighbours at +∞ with index 0. Returns (`d²` `[N·3]`, indices `[N·3]`).
pub fn three_nn(unknown: &[f32], known: &[f32]) -> (Vec<f32>, Vec<usize>) {
    let n = unknown.len() / 3;
    let m = known.len() / 3;
    let mut dist = Vec::with_capacity(n * 3);
    let mut index = Vec::with_capacity(n * 3);
    for j in 0..n {
        let (ux, uy, uz) = (unknown[j * 3], unknown[j * 3 + 1], unknown[j * 3 + 2]);
        // The kernel starts at 1e40 in double precision, which is +∞ once stored as float.
        let mut best = [f32::INFINITY; 3];
        let mut besti = [0usize; 3];
        for k in 0..m {
            let (x, y, z) = (known[k * 3], known[k * 3 + 1], known[k * 3 + 2]);
            let d = (ux - x) * (ux - x) + (uy - y) * (uy - y) + (uz - z) * (uz - z);
            if d < best[0] {
                best = [d, best[0], best[1]];
                besti = [k, besti[0], besti[1]];
            } else if d < best[1] {
                best = [best[0], d, best[1]];
                besti = [besti[0], k, besti[1]];
            } else if d < best[2] {
                best[2] = d;
                besti[2] = k;
            }
        }
        dist.extend(best);
        index.extend(besti);
    }
    (dist, index)
}

/// Inverse-distance weights of the feature propagation: `w = (1/(d + 1e-8)) / Σ`, with
/// `d = sqrt(d²)` of [`three_nn`].
pub fn interpolation_weights(dist2: &[f32]) -> Vec<f32> {
    dist2
        .chunks(3)
        .flat_map(|d| {
            let r: Vec<f32> = d.iter().map(|v| 1.0 / (v.sqrt() + 1e-8)).collect();
            let norm = r[0] + r[1] + r[2];
            r.into_iter().map(move |v| v / norm)
        })
        .collect()
}

/// `values` `[B, N, C]` at per-batch indices (`[B · L]`) → `[B, L, C]`.
fn gather_rows(values: Tensor<3>, indices: &[usize], per_batch: usize) -> Tensor<3> {
    let b = values.dims()[0];
    let device = values.device();
    let idx: Vec<i64> = indices.iter().map(|i| *i as i64).collect();
    let idx = Tensor::<2, Int>::from_data(TensorData::new(idx, [b, per_batch]), &device);
    crate::layers::gather_rows(values, idx)
}

/// `Conv2d(1×1, no bias) → BatchNorm2d → ReLU` layers (the reference's `SharedMLP`, keys
/// `mlp.0`/`mlp.1`, `mlp.3`/`mlp.4`, …).
#[derive(Module, Debug)]
pub struct SharedMlp {
    /// Layers in order.
    pub layers: Vec<ConvBnRelu>,
}

/// One layer of a [`SharedMlp`].
#[derive(Module, Debug)]
pub struct ConvBnRelu {
    /// 1×1 convolution without bias.
    pub conv: Conv2d,
    /// Batch norm.
    pub bn: BatchNorm,
}

impl SharedMlp {
    fn new(widths: &[usize], device: &Device) -> Self {
        Self {
            layers: widths
                .windows(2)
                .map(|w| ConvBnRelu {
                    conv: Conv2dConfig::new([w[0], w[1]], [1, 1])
                        .with_bias(false)
                        .init(device),
                    bn: BatchNormConfig::new(w[1]).init(device),
                })
                .collect(),
        }
    }

    /// `[B, C, H, W] → [B, C', H, W]`.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        self.layers.iter().fold(x, |x, l| {
            relu(l.bn.forward(crate::layers::conv2d(&l.conv, x)))
        })
    }
}

/// One set-abstraction level with multi-scale grouping.
#[derive(Module, Debug)]
pub struct SetAbstractionMsg {
    /// One shared MLP per scale.
    pub mlps: Vec<SharedMlp>,
    npoint: usize,
    radii: Vec<f64>,
    nsamples: Vec<usize>,
}

/// One feature-propagation level.
#[derive(Module, Debug)]
pub struct FeaturePropagation {
    /// Shared MLP on `[interpolated, skip]`.
    pub mlp: SharedMlp,
}

/// Configuration of a [`PointNet2Msg`] (defaults: AG-Pose / the reference's literals).
#[derive(Config, Debug)]
pub struct PointNet2MsgConfig {
    /// Ball radii per level, two scales each (metres; OPT: `[[0.01, 0.02], [0.02, 0.04],
    /// [0.04, 0.08], [0.08, 0.16]]`).
    pub radii: Vec<Vec<f64>>,
    /// Input feature channels (besides xyz).
    pub dim_in: usize,
    /// Centres per level.
    #[config(default = "vec![512, 256, 128, 64]")]
    pub npoints: Vec<usize>,
    /// Neighbours per ball, per scale (same at every level).
    #[config(default = "vec![16, 32]")]
    pub nsamples: Vec<usize>,
    /// MLP widths per level (both scales; input = channels + 3).
    #[config(
        default = "vec![vec![16, 16, 32], vec![32, 32, 64], vec![64, 64, 128], vec![128, 128, 256]]"
    )]
    pub sa_mlps: Vec<Vec<usize>>,
    /// MLP widths of the feature-propagation levels 0..3.
    #[config(default = "vec![vec![256, 256], vec![256, 256], vec![256, 256], vec![512, 512]]")]
    pub fp_mlps: Vec<Vec<usize>>,
}

/// PointNet++ MSG: four set-abstraction levels and four feature-propagation levels back to the
/// input points.
#[derive(Module, Debug)]
pub struct PointNet2Msg {
    /// Set abstraction, level 0 first.
    pub sa_modules: Vec<SetAbstractionMsg>,
    /// Feature propagation; `fp_modules[l]` brings level l+1 back to level l.
    pub fp_modules: Vec<FeaturePropagation>,
}

impl PointNet2MsgConfig {
    /// Builds the module.
    ///
    /// # Panics
    /// If the per-level lists disagree in length.
    pub fn init(&self, device: &Device) -> PointNet2Msg {
        let levels = self.npoints.len();
        assert!(
            self.radii.len() == levels
                && self.sa_mlps.len() == levels
                && self.fp_mlps.len() == levels,
            "PointNet2MSG: {levels} levels of npoints but {} radii, {} sa_mlps, {} fp_mlps",
            self.radii.len(),
            self.sa_mlps.len(),
            self.fp_mlps.len()
        );
        let mut c_in = self.dim_in;
        let mut c_out = Vec::new();
        let mut sa_modules = Vec::new();
        for l in 0..levels {
            let mut widths = vec![c_in + 3];
            widths.extend(&self.sa_mlps[l]);
            let scales = self.radii[l].len();
            sa_modules.push(SetAbstractionMsg {
                mlps: (0..scales)
                    .map(|_| SharedMlp::new(&widths, device))
                    .collect(),
                npoint: self.npoints[l],
                radii: self.radii[l].clone(),
                nsamples: self.nsamples.clone(),
            });
            c_in = scales * self.sa_mlps[l].last().copied().unwrap_or(0);
            c_out.push(c_in);
        }
        let fp_modules = (0..levels)
            .map(|k| {
                let pre = if k + 1 < levels {
                    *self.fp_mlps[k + 1].last().expect("fp widths")
                } else {
                    c_out[levels - 1]
                };
                let skip = if k == 0 { self.dim_in } else { c_out[k - 1] };
                let mut widths = vec![pre + skip];
                widths.extend(&self.fp_mlps[k]);
                FeaturePropagation {
                    mlp: SharedMlp::new(&widths, device),
                }
            })
            .collect();
        PointNet2Msg {
            sa_modules,
            fp_modules,
        }
    }
}

/// Host copy of a float tensor.
fn host(t: &Tensor<3>) -> Vec<f32> {
    opt_kernels::host::values_f32(t.clone().detach())
}

/// A geometric point encoder of the object branch: per-point features from positions and
/// per-point attributes. PointNet++ MSG implements it here; the paper's Sonata would be a
/// second implementation behind the same interface.
pub trait GeometricEncoder {
    /// Channels of the per-point output.
    fn out_channels(&self) -> usize;

    /// `xyz` `[B, N, 3]` and `features` `[B, C_in, N]` → `[B, out_channels, N]`.
    fn encode(&self, xyz: Tensor<3>, features: Tensor<3>) -> Tensor<3>;
}

impl GeometricEncoder for PointNet2Msg {
    fn out_channels(&self) -> usize {
        self.fp_modules
            .first()
            .and_then(|fp| fp.mlp.layers.last())
            .map(|l| l.bn.gamma.dims()[0])
            .unwrap_or(0)
    }

    fn encode(&self, xyz: Tensor<3>, features: Tensor<3>) -> Tensor<3> {
        self.forward(xyz, features)
    }
}

/// The discrete selections of one forward pass (for inspection and the parity test).
#[derive(Debug, Clone, Default)]
pub struct PointNet2Selections {
    /// FPS indices per level, `[B · npoint]`.
    pub fps: Vec<Vec<usize>>,
    /// Ball-query indices per level and scale, `[B · npoint · nsample]`.
    pub balls: Vec<Vec<Vec<usize>>>,
    /// Three-NN indices per propagation level (0 = input points), `[B · n · 3]`.
    pub three_nn: Vec<Vec<usize>>,
}

impl PointNet2Msg {
    /// Per-point features `[B, fp_mlps[0].last, N]` of `xyz` `[B, N, 3]` with `features`
    /// `[B, dim_in, N]`.
    pub fn forward(&self, xyz: Tensor<3>, features: Tensor<3>) -> Tensor<3> {
        self.forward_with_selections(xyz, features).0
    }

    /// As [`Self::forward`], also returning the FPS, ball-query and three-NN indices.
    pub fn forward_with_selections(
        &self,
        xyz: Tensor<3>,
        features: Tensor<3>,
    ) -> (Tensor<3>, PointNet2Selections) {
        let [b, n, _] = xyz.dims();
        let mut sel = PointNet2Selections::default();
        let mut level_xyz = vec![xyz];
        let mut level_host = vec![host(&level_xyz[0])];
        let mut level_n = vec![n];
        let mut level_feat = vec![features];
        for sa in &self.sa_modules {
            let cur_n = *level_n.last().expect("level");
            let cur_host = level_host.last().expect("level").clone();
            let np = sa.npoint;
            let fps: Vec<usize> = (0..b)
                .flat_map(|i| {
                    furthest_point_sample(&cur_host[i * cur_n * 3..(i + 1) * cur_n * 3], np)
                })
                .collect();
            let new_xyz = gather_rows(level_xyz.last().expect("level").clone(), &fps, np);
            let new_host: Vec<f32> = (0..b)
                .flat_map(|i| {
                    let src = &cur_host[i * cur_n * 3..(i + 1) * cur_n * 3];
                    fps[i * np..(i + 1) * np]
                        .iter()
                        .flat_map(move |&k| src[k * 3..k * 3 + 3].to_vec())
                        .collect::<Vec<f32>>()
                })
                .collect();
            let feats_t = level_feat.last().expect("level").clone().swap_dims(1, 2); // [B, N, C]
            let mut scale_out = Vec::new();
            let mut balls = Vec::new();
            for (s, mlp) in sa.mlps.iter().enumerate() {
                let ns = sa.nsamples[s];
                let radius = sa.radii[s] as f32;
                let idx: Vec<usize> = (0..b)
                    .flat_map(|i| {
                        ball_query(
                            radius,
                            ns,
                            &cur_host[i * cur_n * 3..(i + 1) * cur_n * 3],
                            &new_host[i * np * 3..(i + 1) * np * 3],
                        )
                    })
                    .collect();
                let gx = gather_rows(level_xyz.last().expect("level").clone(), &idx, np * ns)
                    .reshape([b, np, ns, 3])
                    - new_xyz.clone().unsqueeze_dim::<4>(2).expand([b, np, ns, 3]);
                let c = feats_t.dims()[2];
                let gf = gather_rows(feats_t.clone(), &idx, np * ns).reshape([b, np, ns, c]);
                let grouped = Tensor::cat(vec![gx, gf], 3).permute([0, 3, 1, 2]); // [B, 3+C, np, ns]
                let out = mlp.forward(grouped).max_over(3); // [B, C', np, 1]
                let [_, co, _, _] = out.dims();
                scale_out.push(out.reshape([b, co, np]));
                balls.push(idx);
            }
            sel.fps.push(fps);
            sel.balls.push(balls);
            level_xyz.push(new_xyz);
            level_host.push(new_host);
            level_n.push(np);
            level_feat.push(Tensor::cat(scale_out, 1));
        }
        let levels = self.fp_modules.len();
        let mut nn_rev = Vec::new();
        for l in (0..levels).rev() {
            let (nu, nk) = (level_n[l], level_n[l + 1]);
            let (mut idx, mut w) = (Vec::new(), Vec::new());
            for i in 0..b {
                let (d2, id) = three_nn(
                    &level_host[l][i * nu * 3..(i + 1) * nu * 3],
                    &level_host[l + 1][i * nk * 3..(i + 1) * nk * 3],
                );
                w.extend(interpolation_weights(&d2));
                idx.extend(id);
            }
            let known = level_feat[l + 1].clone().swap_dims(1, 2); // [B, nk, C]
            let c = known.dims()[2];
            let device = known.device();
            let gathered = gather_rows(known, &idx, nu * 3).reshape([b, nu, 3, c]);
            let weights = Tensor::<4>::from_data(TensorData::new(w, [b, nu, 3, 1]), &device);
            let f = gathered * weights.expand([b, nu, 3, c]);
            let interp =
                (f.clone().narrow(2, 0, 1) + f.clone().narrow(2, 1, 1) + f.narrow(2, 2, 1))
                    .reshape([b, nu, c])
                    .swap_dims(1, 2);
            let input = Tensor::cat(vec![interp, level_feat[l].clone()], 1).unsqueeze_dim::<4>(3);
            let out = self.fp_modules[l].mlp.forward(input);
            let [_, co, _, _] = out.dims();
            level_feat[l] = out.reshape([b, co, nu]);
            nn_rev.push(idx);
        }
        nn_rev.reverse();
        sel.three_nn = nn_rev;
        (level_feat.swap_remove(0), sel)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fps_skips_points_near_the_origin_and_spreads_out() {
        // Point 1 sits at the origin (skipped); the farthest from point 0 is point 3.
        let xyz = [0.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.6, 0.0, 0.0, -0.5, 0.0, 0.0];
        assert_eq!(furthest_point_sample(&xyz, 3), vec![0, 3, 2]);
    }

    #[test]
    fn ball_query_pads_with_the_first_hit_and_three_nn_orders() {
        let xyz = [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.05, 0.0, 0.0];
        let idx = ball_query(0.1, 4, &xyz, &[0.0, 0.0, 0.0, 5.0, 5.0, 5.0]);
        assert_eq!(idx, vec![0, 2, 0, 0, 0, 0, 0, 0]);
        let (d2, id) = three_nn(&[0.9, 0.0, 0.0], &xyz);
        assert_eq!(id, vec![1, 2, 0]);
        assert!((d2[0] - 0.01).abs() < 1e-6);
        let w = interpolation_weights(&d2);
        assert!((w.iter().sum::<f32>() - 1.0).abs() < 1e-6 && w[0] > w[1]);
    }
}
