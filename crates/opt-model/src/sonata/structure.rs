//! The host-side structure of one encoder stage (`sonata.structure.Point` at a stage): the
//! active voxels, their serialization, the attention's patch padding, the sparse
//! convolution's neighbour table, and — for a pooled stage — the clusters of the parent's
//! voxels.

use std::collections::BTreeMap;

use rustc_hash::FxHashMap;

use super::SonataError;
use super::serialization::{Serialization, SerializationOrder, serialize};

/// Kernel offsets of the 3×3×3 submanifold convolution, in the weight's `(a, b, c)` order: offset
/// `a·9 + b·3 + c` reads the voxel at `p + (a−1, b−1, c−1)` (axes as the grid coordinate's x, y, z).
pub const KERNEL_VOLUME: usize = 27;

/// One stage's voxels and everything the blocks index with.
#[derive(Debug, Clone, PartialEq)]
pub struct StageLayout {
    /// Grid coordinate of every voxel `[N]`.
    pub grid_coord: Vec<[i64; 3]>,
    /// Frame index of every voxel `[N]`.
    pub batch: Vec<usize>,
    /// Cumulative voxel counts per frame `[F]`.
    pub offsets: Vec<usize>,
    /// Voxel coordinates (the mean of the merged voxels' below stage 0) `[N]`.
    pub coord: Vec<[f32; 3]>,
    /// Voxel colours (idem) `[N]`.
    pub color: Vec<[f32; 3]>,
    /// The serialization of this stage.
    pub serialization: Serialization,
    /// Attention window K: `min(smallest voxel count of a frame, enc_patch_size)` (the
    /// reference's path without flash attention).
    pub patch_size: usize,
    /// Padded position → voxel position (serialized), `[N']`, N' a multiple of K per frame.
    pub pad: Vec<usize>,
    /// Voxel position → padded position `[N]`.
    pub unpad: Vec<usize>,
    /// Start of every window in the padded sequence, and its end (flash attention's
    /// `cu_seqlens`; informational here).
    pub cu_seqlens: Vec<usize>,
    /// For a pooled stage: the cluster (voxel of this stage) of every parent voxel.
    pub pooling_inverse: Option<Vec<usize>>,
}

impl StageLayout {
    /// Number of voxels N.
    pub fn len(&self) -> usize {
        self.grid_coord.len()
    }

    /// Whether the stage has no voxel.
    pub fn is_empty(&self) -> bool {
        self.grid_coord.is_empty()
    }

    /// Builds a stage from its voxels: serializes them along `orders` permuted by `perm`,
    /// and pads the serialized sequence into windows of at most `max_patch` voxels.
    pub fn new(
        grid_coord: Vec<[i64; 3]>,
        batch: Vec<usize>,
        coord: Vec<[f32; 3]>,
        color: Vec<[f32; 3]>,
        orders: &[SerializationOrder],
        perm: &[usize],
        max_patch: usize,
    ) -> Result<Self, SonataError> {
        let offsets = batch_to_offsets(&batch)?;
        let serialization = serialize(&grid_coord, &batch, orders, perm)?;
        let counts = offsets_to_counts(&offsets);
        let smallest = counts.iter().copied().min().unwrap_or(0);
        let patch_size = smallest.min(max_patch);
        if patch_size == 0 {
            return Err(SonataError::EmptyStage);
        }
        let (pad, unpad, cu_seqlens) = padding(&counts, patch_size);
        Ok(Self {
            grid_coord,
            batch,
            offsets,
            coord,
            color,
            serialization,
            patch_size,
            pad,
            unpad,
            cu_seqlens,
            pooling_inverse: None,
        })
    }

    /// A stage of voxels with zero coordinates and colours, the four orders unpermuted and
    /// windows of at most 16 (unit tests of this module and its users).
    #[cfg(test)]
    pub(crate) fn for_test(grid: Vec<[i64; 3]>, batch: Vec<usize>) -> Self {
        let n = grid.len();
        Self::new(
            grid,
            batch,
            vec![[0.0; 3]; n],
            vec![[0.0; 3]; n],
            &SerializationOrder::ALL,
            &[0, 1, 2, 3],
            16,
        )
        .expect("a valid test stage")
    }

    /// Voxel counts per frame.
    pub fn counts(&self) -> Vec<usize> {
        offsets_to_counts(&self.offsets)
    }

    /// For serialization row `row`: the voxel read at every padded position
    /// (`serialized_order[row][pad]`) and the padded position every voxel's output is read back
    /// from (`unpad[serialized_inverse[row]]`).
    pub fn attention_indices(&self, row: usize) -> (Vec<usize>, Vec<usize>) {
        let order = &self.serialization.serialized_order[row];
        let inverse = &self.serialization.serialized_inverse[row];
        (
            self.pad.iter().map(|&p| order[p]).collect(),
            inverse.iter().map(|&i| self.unpad[i]).collect(),
        )
    }

    /// The submanifold neighbour table `[N · 27]`: for every voxel and kernel offset, the
    /// neighbouring voxel of the same frame, or `N` where there is none.
    pub fn neighbours(&self) -> Vec<usize> {
        let n = self.len();
        // Fx, not SipHash: 27 lookups per voxel per stage, of keys no adversary chooses.
        let sites: FxHashMap<(usize, [i64; 3]), usize> = self
            .grid_coord
            .iter()
            .zip(&self.batch)
            .enumerate()
            .map(|(i, (g, &b))| ((b, *g), i))
            .collect();
        let mut table = Vec::with_capacity(n * KERNEL_VOLUME);
        for (g, &b) in self.grid_coord.iter().zip(&self.batch) {
            for a in -1..=1i64 {
                for bb in -1..=1i64 {
                    for c in -1..=1i64 {
                        let q = [g[0] + a, g[1] + bb, g[2] + c];
                        table.push(sites.get(&(b, q)).copied().unwrap_or(n));
                    }
                }
            }
        }
        table
    }

    /// Grid pooling by `stride` (`GridPooling`): voxels whose `grid_coord / stride` and frame
    /// agree merge into one cluster; clusters sorted by (frame, x, y, z). Returns the pooled
    /// voxels' grid coordinates, frames, mean coordinates and colours, the cluster of every
    /// voxel of this stage (`pooling_inverse`) and every cluster's members in ascending order.
    pub fn pool(&self, stride: usize) -> Pooled {
        let s = stride as i64;
        let mut clusters: BTreeMap<(usize, [i64; 3]), Vec<usize>> = BTreeMap::new();
        for (i, (g, &b)) in self.grid_coord.iter().zip(&self.batch).enumerate() {
            clusters
                .entry((b, g.map(|v| v.div_euclid(s))))
                .or_default()
                .push(i);
        }
        let mut pooled = Pooled {
            grid_coord: Vec::with_capacity(clusters.len()),
            batch: Vec::with_capacity(clusters.len()),
            coord: Vec::with_capacity(clusters.len()),
            color: Vec::with_capacity(clusters.len()),
            inverse: vec![0; self.len()],
            members: Vec::with_capacity(clusters.len()),
        };
        let mean = |rows: &[[f32; 3]], members: &[usize]| {
            let mut sum = [0f32; 3];
            for &m in members {
                for a in 0..3 {
                    sum[a] += rows[m][a];
                }
            }
            sum.map(|v| v / members.len() as f32)
        };
        for (c, ((b, g), members)) in clusters.into_iter().enumerate() {
            for &m in &members {
                pooled.inverse[m] = c;
            }
            pooled.grid_coord.push(g);
            pooled.batch.push(b);
            pooled.coord.push(mean(&self.coord, &members));
            pooled.color.push(mean(&self.color, &members));
            pooled.members.push(members);
        }
        pooled
    }
}

/// What [`StageLayout::pool`] returns.
#[derive(Debug, Clone, PartialEq)]
pub struct Pooled {
    pub grid_coord: Vec<[i64; 3]>,
    pub batch: Vec<usize>,
    pub coord: Vec<[f32; 3]>,
    pub color: Vec<[f32; 3]>,
    /// Cluster of every parent voxel.
    pub inverse: Vec<usize>,
    /// Parent voxels of every cluster, ascending.
    pub members: Vec<Vec<usize>>,
}

impl Pooled {
    /// The members table `[clusters · width]` for a segment max, each row padded with the
    /// cluster's first member (which leaves the max unchanged), and its width.
    pub fn padded_members(&self) -> (Vec<usize>, usize) {
        let width = self.members.iter().map(Vec::len).max().unwrap_or(1);
        let mut table = Vec::with_capacity(self.members.len() * width);
        for m in &self.members {
            table.extend_from_slice(m);
            table.extend(std::iter::repeat_n(m[0], width - m.len()));
        }
        (table, width)
    }
}

/// Frame indices (non-decreasing, every frame present) → cumulative counts.
fn batch_to_offsets(batch: &[usize]) -> Result<Vec<usize>, SonataError> {
    if batch.windows(2).any(|w| w[1] < w[0]) {
        return Err(SonataError::UnsortedBatch);
    }
    let frames = batch.last().map_or(0, |b| b + 1);
    let mut counts = vec![0usize; frames];
    for &b in batch {
        counts[b] += 1;
    }
    if let Some(f) = counts.iter().position(|&c| c == 0) {
        return Err(SonataError::EmptyFrame { frame: f });
    }
    Ok(counts
        .iter()
        .scan(0, |acc, &c| {
            *acc += c;
            Some(*acc)
        })
        .collect())
}

fn offsets_to_counts(offsets: &[usize]) -> Vec<usize> {
    let mut prev = 0;
    offsets
        .iter()
        .map(|&o| {
            let c = o - prev;
            prev = o;
            c
        })
        .collect()
}

/// `SerializedAttention.get_padding_and_inverse`: every frame's serialized sequence is padded
/// to a multiple of `k` (only when it is longer than `k`) by repeating the slots of the window
/// before the last; returns `(pad, unpad, cu_seqlens)`.
pub fn padding(counts: &[usize], k: usize) -> (Vec<usize>, Vec<usize>, Vec<usize>) {
    let padded: Vec<usize> = counts
        .iter()
        .map(|&c| if c > k { c.div_ceil(k) * k } else { c })
        .collect();
    let total_padded: usize = padded.iter().sum();
    let total: usize = counts.iter().sum();
    let mut pad: Vec<usize> = (0..total_padded).collect();
    let mut unpad: Vec<usize> = (0..total).collect();
    let mut cu_seqlens = Vec::new();
    let (mut off, mut off_pad) = (0usize, 0usize);
    for (&c, &cp) in counts.iter().zip(&padded) {
        let end_pad = off_pad + cp;
        for u in &mut unpad[off..off + c] {
            *u += off_pad - off;
        }
        if c != cp {
            let r = c % k;
            let dst = end_pad - k + r;
            let src = end_pad - 2 * k + r;
            for j in 0..(end_pad - dst) {
                pad[dst + j] = pad[src + j];
            }
        }
        for p in &mut pad[off_pad..end_pad] {
            *p -= off_pad - off;
        }
        cu_seqlens.extend((off_pad..end_pad).step_by(k));
        off += c;
        off_pad = end_pad;
    }
    cu_seqlens.push(off_pad);
    (pad, unpad, cu_seqlens)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn padding_repeats_the_previous_window_and_unpad_skips_the_copies() {
        // Frame 0: 5 voxels, K = 2 → padded to 6, slot 5 copies slot 3. Frame 1: 2 voxels.
        let (pad, unpad, cu) = padding(&[5, 2], 2);
        assert_eq!(pad, vec![0, 1, 2, 3, 4, 3, 5, 6]);
        assert_eq!(unpad, vec![0, 1, 2, 3, 4, 6, 7]);
        assert_eq!(cu, vec![0, 2, 4, 6, 8]);
        for (i, &u) in unpad.iter().enumerate() {
            assert_eq!(pad[u], i);
        }
    }

    fn layout(grid: Vec<[i64; 3]>, batch: Vec<usize>) -> StageLayout {
        StageLayout::for_test(grid, batch)
    }

    #[test]
    fn neighbours_stay_within_a_frame() {
        let l = layout(vec![[0, 0, 0], [1, 0, 0], [0, 0, 0]], vec![0, 0, 1]);
        let t = l.neighbours();
        let centre = 13; // offset (0, 0, 0)
        assert_eq!(t[centre], 0);
        assert_eq!(t[KERNEL_VOLUME + centre], 1);
        assert_eq!(t[2 * KERNEL_VOLUME + centre], 2);
        // Voxel 0's +x neighbour (a = 2, b = 1, c = 1) is voxel 1; voxel 2 has none.
        assert_eq!(t[2 * 9 + 3 + 1], 1);
        assert_eq!(t[2 * KERNEL_VOLUME + 2 * 9 + 3 + 1], 3);
        assert_eq!(l.patch_size, 1);
    }

    #[test]
    fn pooling_merges_by_frame_and_halved_coordinates() {
        let l = layout(
            vec![[0, 0, 0], [1, 1, 1], [2, 0, 0], [0, 0, 0]],
            vec![0, 0, 0, 1],
        );
        let p = l.pool(2);
        assert_eq!(p.grid_coord, vec![[0, 0, 0], [1, 0, 0], [0, 0, 0]]);
        assert_eq!(p.batch, vec![0, 0, 1]);
        assert_eq!(p.inverse, vec![0, 0, 1, 2]);
        let (table, width) = p.padded_members();
        assert_eq!(width, 2);
        assert_eq!(table, vec![0, 1, 2, 2, 3, 3]);
    }
}
