//! Point serialization (`sonata/serialization`, `Point.serialization`): space-filling-curve
//! codes of the grid coordinates — z-order and Hilbert, each also with x and y swapped — with
//! the batch index in the high bits, and the orders that sort them.
//!
//! The curve depth is the bit length of `max(grid_coord) + 1` over the whole batch (all three
//! axes); a code is `batch << 3·depth | curve code`.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use super::SonataError;

/// Largest curve depth (bits per axis) the reference allows (`assert depth <= 16`).
pub const MAX_DEPTH: u32 = 16;

/// One space-filling curve of the serialization.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum SerializationOrder {
    /// Z-order (Morton) of (x, y, z).
    #[serde(rename = "z")]
    Z,
    /// Z-order of (y, x, z).
    #[serde(rename = "z-trans")]
    ZTrans,
    /// Hilbert curve of (x, y, z) (Skilling's construction).
    #[serde(rename = "hilbert")]
    Hilbert,
    /// Hilbert curve of (y, x, z).
    #[serde(rename = "hilbert-trans")]
    HilbertTrans,
}

impl SerializationOrder {
    /// Sonata's four orders, in its configuration's order.
    pub const ALL: [SerializationOrder; 4] = [
        SerializationOrder::Z,
        SerializationOrder::ZTrans,
        SerializationOrder::Hilbert,
        SerializationOrder::HilbertTrans,
    ];

    /// The reference's name (`"z"`, `"z-trans"`, `"hilbert"`, `"hilbert-trans"`).
    pub fn name(self) -> &'static str {
        match self {
            SerializationOrder::Z => "z",
            SerializationOrder::ZTrans => "z-trans",
            SerializationOrder::Hilbert => "hilbert",
            SerializationOrder::HilbertTrans => "hilbert-trans",
        }
    }

    /// The curve code of one grid coordinate (no batch bits).
    pub fn code(self, [x, y, z]: [u64; 3], depth: u32) -> u64 {
        match self {
            SerializationOrder::Z => z_order_code([x, y, z], depth),
            SerializationOrder::ZTrans => z_order_code([y, x, z], depth),
            SerializationOrder::Hilbert => hilbert_code([x, y, z], depth),
            SerializationOrder::HilbertTrans => hilbert_code([y, x, z], depth),
        }
    }
}

impl fmt::Display for SerializationOrder {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for SerializationOrder {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        Self::ALL
            .into_iter()
            .find(|o| o.name() == s)
            .ok_or_else(|| {
                format!("unknown serialization order '{s}' (z, z-trans, hilbert, hilbert-trans)")
            })
    }
}

/// Morton code: bit `i` of x, y, z goes to bit `3i+2`, `3i+1`, `3i` (OCNN's `xyz2key`).
pub fn z_order_code([x, y, z]: [u64; 3], depth: u32) -> u64 {
    let mut key = 0u64;
    for i in 0..depth {
        let bit = |v: u64| (v >> i) & 1;
        key |= (bit(x) << (3 * i + 2)) | (bit(y) << (3 * i + 1)) | (bit(z) << (3 * i));
    }
    key
}

/// Hilbert index of a point of the `2^depth` cube (Skilling 2004, "Programming the Hilbert
/// curve", as `sonata/serialization/hilbert.py :: encode` runs it): the axes' bits, most
/// significant first, are untransposed in place, interleaved bit-major with axis 0 most
/// significant, and Gray-decoded (prefix XOR).
pub fn hilbert_code(locs: [u64; 3], depth: u32) -> u64 {
    let nb = depth as usize;
    if nb == 0 {
        return 0;
    }
    // bits[d][j]: bit (nb-1-j) of axis d.
    let mut bits = [[false; MAX_DEPTH as usize]; 3];
    for (axis, loc) in bits.iter_mut().zip(locs) {
        for (j, b) in axis[..nb].iter_mut().enumerate() {
            *b = (loc >> (nb - 1 - j)) & 1 == 1;
        }
    }
    for bit in 0..nb {
        for dim in 0..3 {
            let [first, rest @ ..] = &mut bits;
            if dim == 0 {
                if first[bit] {
                    // Invert axis 0's lower bits.
                    first[bit + 1..nb].iter_mut().for_each(|b| *b = !*b);
                }
                // Otherwise the exchange with itself is a no-op.
            } else {
                let other = &mut rest[dim - 1];
                if other[bit] {
                    first[bit + 1..nb].iter_mut().for_each(|b| *b = !*b);
                } else {
                    // Exchange axis 0's lower bits with this axis'.
                    first[bit + 1..nb].swap_with_slice(&mut other[bit + 1..nb]);
                }
            }
        }
    }
    let mut code = 0u64;
    let mut acc = false;
    for j in 0..nb {
        for axis in &bits {
            acc ^= axis[j];
            code = (code << 1) | u64::from(acc);
        }
    }
    code
}

/// `int(max(grid_coord) + 1).bit_length()` over every axis of every point.
pub fn serialized_depth(grid: &[[i64; 3]]) -> u32 {
    let max = grid.iter().flatten().copied().max().unwrap_or(0).max(0) as u64;
    u64::BITS - (max + 1).leading_zeros()
}

/// The codes of every order type and the sorting permutations, rows permuted.
#[derive(Debug, Clone, PartialEq)]
pub struct Serialization {
    /// Curve depth (bits per axis).
    pub depth: u32,
    /// Codes per order type, in the configured order (not permuted) `[orders][N]`.
    pub codes: Vec<Vec<i64>>,
    /// The permutation of the order types (`torch.randperm` in the reference): row `r` of the
    /// `serialized_*` arrays is order type `perm[r]`.
    pub perm: Vec<usize>,
    /// Permuted codes `[orders][N]`.
    pub serialized_code: Vec<Vec<i64>>,
    /// `argsort` of each row of `serialized_code` `[orders][N]`.
    pub serialized_order: Vec<Vec<usize>>,
    /// Inverse of each `serialized_order` row `[orders][N]`.
    pub serialized_inverse: Vec<Vec<usize>>,
}

/// Serializes points with grid coordinates `grid` and frame indices `batch` along `orders`,
/// permuting the rows by `perm` (a permutation of `0..orders.len()`).
pub fn serialize(
    grid: &[[i64; 3]],
    batch: &[usize],
    orders: &[SerializationOrder],
    perm: &[usize],
) -> Result<Serialization, SonataError> {
    let depth = serialized_depth(grid);
    let frames = batch.iter().copied().max().map_or(0, |b| b + 1);
    let batch_bits = usize::BITS - frames.leading_zeros();
    if depth > MAX_DEPTH || 3 * depth + batch_bits > 63 {
        return Err(SonataError::Depth { depth, frames });
    }
    let mut sorted_perm = perm.to_vec();
    sorted_perm.sort_unstable();
    if sorted_perm != (0..orders.len()).collect::<Vec<_>>() {
        return Err(SonataError::Permutation {
            perm: perm.to_vec(),
            orders: orders.len(),
        });
    }
    let codes: Vec<Vec<i64>> = orders
        .iter()
        .map(|&o| {
            grid.iter()
                .zip(batch)
                .map(|(g, &b)| {
                    let c = o.code(g.map(|v| v as u64), depth);
                    (((b as u64) << (3 * depth)) | c) as i64
                })
                .collect()
        })
        .collect();
    let mut serialized_code = Vec::new();
    let mut serialized_order = Vec::new();
    let mut serialized_inverse = Vec::new();
    for &row in perm {
        let code = codes[row].clone();
        let mut order: Vec<usize> = (0..code.len()).collect();
        // Codes are distinct within a batch (the grid coordinates are), so any sort agrees
        // with the reference's argsort.
        order.sort_by_key(|&i| code[i]);
        let mut inverse = vec![0usize; order.len()];
        for (rank, &i) in order.iter().enumerate() {
            inverse[i] = rank;
        }
        serialized_code.push(code);
        serialized_order.push(order);
        serialized_inverse.push(inverse);
    }
    Ok(Serialization {
        depth,
        codes,
        perm: perm.to_vec(),
        serialized_code,
        serialized_order,
        serialized_inverse,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashSet;

    #[test]
    fn depth_is_the_bit_length_of_max_plus_one() {
        assert_eq!(serialized_depth(&[[0, 0, 0]]), 1);
        assert_eq!(serialized_depth(&[[0, 1, 0]]), 2);
        assert_eq!(serialized_depth(&[[0, 2, 0]]), 2);
        assert_eq!(serialized_depth(&[[3, 0, 0]]), 3);
        assert_eq!(serialized_depth(&[[0, 0, 15]]), 5);
    }

    #[test]
    fn z_order_puts_x_in_the_high_bit_of_each_triple() {
        assert_eq!(z_order_code([1, 0, 0], 1), 0b100);
        assert_eq!(z_order_code([0, 1, 0], 1), 0b010);
        assert_eq!(z_order_code([0, 0, 1], 1), 0b001);
        assert_eq!(z_order_code([2, 0, 1], 2), 0b100_001);
    }

    #[test]
    fn hilbert_is_a_bijection_whose_neighbours_are_adjacent_cells() {
        for depth in 1..=4u32 {
            let side = 1u64 << depth;
            let mut by_code = vec![[0u64; 3]; (side * side * side) as usize];
            let mut seen = HashSet::new();
            for x in 0..side {
                for y in 0..side {
                    for z in 0..side {
                        let c = hilbert_code([x, y, z], depth);
                        assert!(seen.insert(c), "code {c} twice at depth {depth}");
                        by_code[c as usize] = [x, y, z];
                    }
                }
            }
            for w in by_code.windows(2) {
                let dist: u64 = (0..3).map(|a| w[0][a].abs_diff(w[1][a])).sum();
                assert_eq!(dist, 1, "{:?} → {:?} at depth {depth}", w[0], w[1]);
            }
        }
    }

    #[test]
    fn orders_sort_codes_and_inverses_undo_them() {
        let grid = [[0, 0, 0], [3, 1, 2], [1, 1, 1], [2, 0, 3]];
        let batch = [0, 0, 1, 1];
        let s = serialize(&grid, &batch, &SerializationOrder::ALL, &[2, 0, 3, 1]).unwrap();
        assert_eq!(s.depth, 3);
        for r in 0..4 {
            assert_eq!(s.serialized_code[r], s.codes[s.perm[r]]);
            let sorted: Vec<i64> = s.serialized_order[r]
                .iter()
                .map(|&i| s.serialized_code[r][i])
                .collect();
            assert!(sorted.windows(2).all(|w| w[0] < w[1]));
            for i in 0..4 {
                assert_eq!(s.serialized_order[r][s.serialized_inverse[r][i]], i);
            }
        }
        // Frame 1's codes come after frame 0's in every order.
        assert!(s.codes.iter().all(|c| c[2] > c[0] && c[3] > c[1]));
        assert!(serialize(&grid, &batch, &SerializationOrder::ALL, &[0, 0, 1, 2]).is_err());
    }
}
