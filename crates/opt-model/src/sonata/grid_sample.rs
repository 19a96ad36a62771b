//! Sonata's input transform as OPT-Pose applies it to each frame before the encoder
//! (`sonata.transform.default()` with a 4 mm grid, then `sonata.data.collate_fn`):
//!
//! 1. CenterShift(apply_z): subtract `[(x_min+x_max)/2, (y_min+y_max)/2, z_min]` (the bounding
//!    box, not the mean), in float32;
//! 2. GridSample: `floor(coord / grid_size)` with the division in float64, minus the frame's
//!    minimum; voxels keyed by the FNV-1a-64 hash of the three grid coordinates and ordered by
//!    the unsigned hash; one representative point per voxel (the reference draws it at random,
//!    also at inference: here a seeded RNG, or picks given by the caller);
//! 3. NormalizeColor: colour ÷ 255 — applied by OPT-Pose to colours already in [0, 1], a
//!    reference quirk kept here;
//! 4. the 9-channel feature `[coord, colour, normal]` and the collation of all frames into one
//!    batch (voxel offsets, frame index per voxel).
//!
//! All of it is integer and bookkeeping work on the host; no gradient flows through it (the
//! reference runs it in NumPy).

use std::collections::BTreeMap;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::SonataError;

/// OPT-Pose's GridSample voxel size, metres (`sonata/transform.py :: default()` as OPT-Pose
/// vendors it; upstream Sonata uses 0.02).
pub const GRID_SIZE: f64 = 0.004;

/// Input channels of the encoder: coord (3), colour (3), normal (3).
pub const INPUT_CHANNELS: usize = 9;

const FNV_OFFSET_BASIS: u64 = 14_695_981_039_346_656_037;
const FNV_PRIME: u64 = 1_099_511_628_211;

/// One frame's raw points as OPT-Pose hands them to Sonata: coordinates (metres), colours (in
/// [0, 1]) and unit normals, one entry per point.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct FrameCloud {
    pub coord: Vec<[f32; 3]>,
    pub color: Vec<[f32; 3]>,
    pub normal: Vec<[f32; 3]>,
}

impl FrameCloud {
    /// Number of points.
    pub fn len(&self) -> usize {
        self.coord.len()
    }

    /// Whether the frame has no point.
    pub fn is_empty(&self) -> bool {
        self.coord.is_empty()
    }
}

/// How each voxel's representative point is chosen.
#[derive(Debug, Clone, Copy)]
pub enum VoxelPick<'a> {
    /// Uniformly among the voxel's points, from a RNG seeded with this value (the reference
    /// uses `np.random`, train mode, also at inference).
    Seeded(u64),
    /// Given: for every voxel (frames concatenated, voxels of a frame in ascending hash order),
    /// the frame-local index of its point — how a fixture pins the reference's draw.
    Given(&'a [usize]),
}

/// FNV-1a-64 of three non-negative grid coordinates (`GridSample.fnv_hash_vec`).
pub fn fnv_hash(grid: [i64; 3]) -> u64 {
    grid.iter().fold(FNV_OFFSET_BASIS, |h, &g| {
        h.wrapping_mul(FNV_PRIME) ^ (g as u64)
    })
}

/// The transformed and collated batch: the per-point bookkeeping of the transform and the
/// per-voxel network input.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct GridSampled {
    /// CenterShift of every frame `[F]`.
    pub shift: Vec<[f32; 3]>,
    /// Raw coordinate minus the frame's shift, every point `[ΣK]` (frames concatenated).
    pub centered: Vec<[f32; 3]>,
    /// `floor(centered / grid_size)` minus the frame's minimum, every point `[ΣK]`.
    pub grid_coord_point: Vec<[i64; 3]>,
    /// The per-frame minimum that was subtracted `[F]`.
    pub grid_min: Vec<[i64; 3]>,
    /// FNV-1a-64 hash of every point's grid coordinate `[ΣK]`.
    pub hash: Vec<u64>,
    /// Cumulative raw point counts `[F]`.
    pub point_offsets: Vec<usize>,
    /// For every voxel, the frame-local index of the point that represents it `[Nv]`.
    pub select_local: Vec<usize>,
    /// Every point's voxel, counted within its own frame `[ΣK]` — what `collate_fn`
    /// concatenates (no per-frame offset).
    pub inverse_local: Vec<usize>,
    /// Every point's voxel in the batch (frame offset added) `[ΣK]`.
    pub inverse_global: Vec<usize>,
    /// Voxel coordinate: its point's centred coordinate `[Nv]`.
    pub coord: Vec<[f32; 3]>,
    /// Voxel grid coordinate `[Nv]`.
    pub grid_coord: Vec<[i64; 3]>,
    /// Voxel colour: its point's colour ÷ 255 `[Nv]`.
    pub color: Vec<[f32; 3]>,
    /// Voxel normal: its point's normal `[Nv]`.
    pub normal: Vec<[f32; 3]>,
    /// Cumulative voxel counts per frame `[F]`.
    pub offsets: Vec<usize>,
    /// Frame index of every voxel `[Nv]`.
    pub batch: Vec<usize>,
}

impl GridSampled {
    /// Number of voxels.
    pub fn num_voxels(&self) -> usize {
        self.coord.len()
    }

    /// The network input `[Nv, 9]` row-major: `[coord, colour, normal]`.
    pub fn features(&self) -> Vec<f32> {
        let mut out = Vec::with_capacity(self.num_voxels() * INPUT_CHANNELS);
        for v in 0..self.num_voxels() {
            out.extend_from_slice(&self.coord[v]);
            out.extend_from_slice(&self.color[v]);
            out.extend_from_slice(&self.normal[v]);
        }
        out
    }
}

/// An empty frame, mismatched lengths or a non-finite coordinate is an error naming frame `f`.
fn check_frame(f: usize, frame: &FrameCloud) -> Result<(), SonataError> {
    let n = frame.len();
    if n == 0 {
        return Err(SonataError::EmptyFrame { frame: f });
    }
    if frame.color.len() != n || frame.normal.len() != n {
        return Err(SonataError::FrameLengths {
            frame: f,
            coord: n,
            color: frame.color.len(),
            normal: frame.normal.len(),
        });
    }
    match frame
        .coord
        .iter()
        .position(|c| c.iter().any(|v| !v.is_finite()))
    {
        Some(p) => Err(SonataError::NonFinite { frame: f, point: p }),
        None => Ok(()),
    }
}

/// A frame's points centred and on the grid.
struct Voxelized {
    /// `CenterShift`'s shift: the box centre in x and y, the minimum in z.
    shift: [f32; 3],
    /// The points minus the shift.
    centered: Vec<[f32; 3]>,
    /// The minimum raw grid coordinate, subtracted from `grid`.
    min: [i64; 3],
    /// Each point's grid coordinate, from 0.
    grid: Vec<[i64; 3]>,
}

/// `CenterShift(apply_z=True)` then `GridSample`'s grid coordinates of frame `f`; a cloud too
/// large for the 16-bit grid of the serialization is an error.
fn voxelize(f: usize, frame: &FrameCloud, grid_size: f64) -> Result<Voxelized, SonataError> {
    // Float32, as NumPy computes it on a float32 array.
    let mut lo = frame.coord[0];
    let mut hi = frame.coord[0];
    for c in &frame.coord {
        for a in 0..3 {
            lo[a] = lo[a].min(c[a]);
            hi[a] = hi[a].max(c[a]);
        }
    }
    let shift = [(lo[0] + hi[0]) / 2.0, (lo[1] + hi[1]) / 2.0, lo[2]];
    let centered: Vec<[f32; 3]> = frame
        .coord
        .iter()
        .map(|c| [c[0] - shift[0], c[1] - shift[1], c[2] - shift[2]])
        .collect();
    // The division in float64 (float32 array / np.array(grid_size)).
    let raw: Vec<[i64; 3]> = centered
        .iter()
        .map(|c| c.map(|v| (f64::from(v) / grid_size).floor() as i64))
        .collect();
    let mut min = raw[0];
    for g in &raw {
        for a in 0..3 {
            min[a] = min[a].min(g[a]);
        }
    }
    let grid: Vec<[i64; 3]> = raw
        .iter()
        .map(|g| [g[0] - min[0], g[1] - min[1], g[2] - min[2]])
        .collect();
    if let Some(p) = grid.iter().position(|g| g.iter().any(|&v| v >= 1 << 16)) {
        return Err(SonataError::TooLarge {
            frame: f,
            point: p,
            grid_size,
        });
    }
    Ok(Voxelized {
        shift,
        centered,
        min,
        grid,
    })
}

/// Runs the transform on every frame and collates the result.
///
/// Errors name the frame (and point or voxel) of an empty frame, a non-finite coordinate, a
/// cloud too large for the serialization's 16-bit grid, or a given pick that is not a point of
/// its voxel.
pub fn grid_sample(
    frames: &[FrameCloud],
    grid_size: f64,
    pick: VoxelPick<'_>,
) -> Result<GridSampled, SonataError> {
    if !(grid_size.is_finite() && grid_size > 0.0) {
        return Err(SonataError::GridSize(grid_size));
    }
    let mut rng = match pick {
        VoxelPick::Seeded(seed) => Some(ChaCha8Rng::seed_from_u64(seed)),
        VoxelPick::Given(_) => None,
    };
    let mut out = GridSampled::default();
    for (f, frame) in frames.iter().enumerate() {
        check_frame(f, frame)?;
        let n = frame.len();
        let Voxelized {
            shift,
            centered,
            min,
            grid,
        } = voxelize(f, frame, grid_size)?;
        let hash: Vec<u64> = grid.iter().map(|&g| fnv_hash(g)).collect();
        // Voxels in ascending unsigned hash order; members in ascending point index.
        let mut voxels: BTreeMap<u64, Vec<usize>> = BTreeMap::new();
        for (p, &h) in hash.iter().enumerate() {
            voxels.entry(h).or_default().push(p);
        }
        let voxel_offset = out.coord.len();
        let mut inverse = vec![0usize; n];
        for (v, members) in voxels.values().enumerate() {
            for &p in members {
                inverse[p] = v;
            }
        }
        for (v, members) in voxels.values().enumerate() {
            let chosen = match (&mut rng, pick) {
                (Some(rng), _) => members[rng.random_range(0..members.len())],
                (None, VoxelPick::Given(picks)) => {
                    let global = voxel_offset + v;
                    let p = *picks.get(global).ok_or(SonataError::PickCount {
                        given: picks.len(),
                        needed_at_least: global + 1,
                    })?;
                    if p >= n || inverse[p] != v {
                        return Err(SonataError::BadPick {
                            frame: f,
                            voxel: v,
                            pick: p,
                        });
                    }
                    p
                }
                (None, VoxelPick::Seeded(_)) => unreachable!("a seeded pick has its RNG"),
            };
            out.select_local.push(chosen);
            out.coord.push(centered[chosen]);
            out.grid_coord.push(grid[chosen]);
            out.color.push(frame.color[chosen].map(|c| c / 255.0));
            out.normal.push(frame.normal[chosen]);
            out.batch.push(f);
        }
        out.offsets.push(out.coord.len());
        out.inverse_global
            .extend(inverse.iter().map(|&v| v + voxel_offset));
        out.inverse_local.extend(inverse);
        out.shift.push(shift);
        out.centered.extend(centered);
        out.grid_coord_point.extend(grid);
        out.grid_min.push(min);
        out.hash.extend(hash);
        out.point_offsets
            .push(out.point_offsets.last().copied().unwrap_or(0) + n);
    }
    if let VoxelPick::Given(picks) = pick
        && picks.len() != out.coord.len()
    {
        return Err(SonataError::PickCount {
            given: picks.len(),
            needed_at_least: out.coord.len(),
        });
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(coords: &[[f32; 3]]) -> FrameCloud {
        FrameCloud {
            coord: coords.to_vec(),
            color: vec![[0.5, 0.25, 1.0]; coords.len()],
            normal: vec![[0.0, 0.0, 1.0]; coords.len()],
        }
    }

    #[test]
    fn fnv_hash_matches_the_reference_formula() {
        // h = ((((basis·p) ^ x)·p ^ y)·p) ^ z, wrapping.
        let h = fnv_hash([1, 2, 3]);
        let mut want = FNV_OFFSET_BASIS;
        for g in [1u64, 2, 3] {
            want = want.wrapping_mul(FNV_PRIME) ^ g;
        }
        assert_eq!(h, want);
        assert_ne!(fnv_hash([1, 2, 3]), fnv_hash([3, 2, 1]));
    }

    #[test]
    fn shifts_by_the_bounding_box_and_merges_points_of_one_voxel() {
        let f = frame(&[[0.0, 0.0, 1.0], [0.0005, 0.0, 1.0], [0.01, 0.02, 1.1]]);
        let s = grid_sample(&[f], GRID_SIZE, VoxelPick::Seeded(0)).unwrap();
        assert_eq!(s.shift[0], [0.005, 0.01, 1.0]);
        assert_eq!(s.num_voxels(), 2, "the first two points share a voxel");
        assert_eq!(s.inverse_local[0], s.inverse_local[1]);
        assert_ne!(s.inverse_local[0], s.inverse_local[2]);
        assert!(s.grid_coord_point.iter().all(|g| g.iter().all(|&v| v >= 0)));
        assert_eq!(s.color[0], [0.5 / 255.0, 0.25 / 255.0, 1.0 / 255.0]);
        assert_eq!(s.features().len(), 2 * INPUT_CHANNELS);
    }

    #[test]
    fn frames_are_collated_with_offsets_and_local_inverses() {
        let a = frame(&[[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]]);
        let b = frame(&[[0.0, 0.0, 0.0], [0.0, 0.1, 0.0], [0.0, 0.0, 0.1]]);
        let s = grid_sample(&[a, b], GRID_SIZE, VoxelPick::Seeded(1)).unwrap();
        assert_eq!(s.offsets, vec![2, 5]);
        assert_eq!(s.point_offsets, vec![2, 5]);
        assert_eq!(s.batch, vec![0, 0, 1, 1, 1]);
        for p in 2..5 {
            assert_eq!(s.inverse_global[p], s.inverse_local[p] + 2);
        }
    }

    #[test]
    fn bad_input_is_an_error_naming_the_frame() {
        let ok = frame(&[[0.0, 0.0, 0.0]]);
        let nan = frame(&[[0.0, f32::NAN, 0.0]]);
        let e = grid_sample(&[ok.clone(), nan], GRID_SIZE, VoxelPick::Seeded(0)).unwrap_err();
        assert!(e.to_string().contains("frame 1"), "{e}");
        let e = grid_sample(
            &[ok.clone(), FrameCloud::default()],
            GRID_SIZE,
            VoxelPick::Seeded(0),
        )
        .unwrap_err();
        assert!(e.to_string().contains("frame 1"), "{e}");
        let far = frame(&[[0.0, 0.0, 0.0], [1000.0, 0.0, 0.0]]);
        assert!(grid_sample(&[far], GRID_SIZE, VoxelPick::Seeded(0)).is_err());
        let two = frame(&[[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]]);
        // Point 0 is not in the second voxel (whichever hash order they have).
        let e = grid_sample(&[two], GRID_SIZE, VoxelPick::Given(&[0, 0])).unwrap_err();
        assert!(e.to_string().contains("pick"), "{e}");
    }
}
