//! Per-axis rotational symmetry codes of an object's canonical frame, as OPT-Pose's losses and
//! data loaders encode them (`sym_codes` `[x, y, z]`), and the discrete symmetry groups they
//! span.
//!
//! Codes: `0` none, `1` continuous, `2` four-fold (90°), `3` two-fold (180°). A bottle is
//! `[0, 1, 0]`; a box symmetric under half turns about x and z is `[3, 0, 3]`.

use crate::error::{GeometryError, Result};

/// The symmetry of the canonical frame about one axis.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum AxisSymmetry {
    /// Code 0: no symmetry about this axis.
    None,
    /// Code 1: any rotation about this axis leaves the object unchanged.
    Continuous,
    /// Code 2: quarter turns.
    FourFold,
    /// Code 3: half turns.
    TwoFold,
}

impl AxisSymmetry {
    /// The reference's integer code.
    pub fn code(self) -> i64 {
        match self {
            AxisSymmetry::None => 0,
            AxisSymmetry::Continuous => 1,
            AxisSymmetry::FourFold => 2,
            AxisSymmetry::TwoFold => 3,
        }
    }

    /// From the reference's integer code; anything but 0–3 is an error.
    pub fn from_code(code: i64) -> Result<Self> {
        Ok(match code {
            0 => AxisSymmetry::None,
            1 => AxisSymmetry::Continuous,
            2 => AxisSymmetry::FourFold,
            3 => AxisSymmetry::TwoFold,
            other => {
                return Err(GeometryError::InvalidSymmetry {
                    reason: format!(
                        "symmetry code {other} (expected 0 none, 1 continuous, 2 four-fold, 3 two-fold)"
                    ),
                });
            }
        })
    }

    /// Number of discrete rotations this axis contributes to the group (1 for none/continuous).
    pub fn discrete_order(self) -> usize {
        match self {
            AxisSymmetry::FourFold => 4,
            AxisSymmetry::TwoFold => 2,
            AxisSymmetry::None | AxisSymmetry::Continuous => 1,
        }
    }
}

/// The symmetry codes of one object, for the x, y and z axes of its canonical frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct SymmetryCodes(pub [AxisSymmetry; 3]);

impl SymmetryCodes {
    /// No symmetry about any axis.
    pub const NONE: SymmetryCodes = SymmetryCodes([AxisSymmetry::None; 3]);
    /// Continuous symmetry about y (bottle, bowl, can, glass, mug without visible handle).
    pub const CONTINUOUS_Y: SymmetryCodes = SymmetryCodes([
        AxisSymmetry::None,
        AxisSymmetry::Continuous,
        AxisSymmetry::None,
    ]);

    /// From `[x, y, z]` integer codes.
    pub fn from_codes(codes: [i64; 3]) -> Result<Self> {
        Ok(SymmetryCodes([
            AxisSymmetry::from_code(codes[0])?,
            AxisSymmetry::from_code(codes[1])?,
            AxisSymmetry::from_code(codes[2])?,
        ]))
    }

    /// `[x, y, z]` integer codes.
    pub fn codes(&self) -> [i64; 3] {
        self.0.map(AxisSymmetry::code)
    }

    /// Axes (0 = x, 1 = y, 2 = z) with continuous symmetry, in order.
    pub fn continuous_axes(&self) -> Vec<usize> {
        (0..3)
            .filter(|&a| self.0[a] == AxisSymmetry::Continuous)
            .collect()
    }

    /// Whether any axis is four- or two-fold.
    pub fn has_discrete(&self) -> bool {
        self.0.iter().any(|a| a.discrete_order() > 1)
    }

    /// Whether the object has no symmetry at all.
    pub fn is_asymmetric(&self) -> bool {
        *self == Self::NONE
    }

    /// The discrete group, row-major `3 × 3` rotations computed in `f32` as the reference does
    /// (angles `k·2π/n` in `f32`): the Cartesian product of the per-axis groups in x, y, z
    /// order, element `(i, j, k)` = `Rx(i)·Ry(j)·Rz(k)` with `k` fastest. Continuous and
    /// asymmetric axes contribute the identity only.
    pub fn discrete_group_f32(&self) -> Vec<[[f32; 3]; 3]> {
        let mut group = vec![IDENTITY];
        for (axis, sym) in self.0.iter().enumerate() {
            let n = sym.discrete_order();
            let step = (2.0 * std::f64::consts::PI / n as f64) as f32;
            let per_axis: Vec<[[f32; 3]; 3]> = (0..n)
                .map(|k| axis_rotation_f32(axis, k as f32 * step))
                .collect();
            group = group
                .iter()
                .flat_map(|g| per_axis.iter().map(move |r| matmul3(g, r)))
                .collect();
        }
        group
    }
}

const IDENTITY: [[f32; 3]; 3] = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];

/// Rotation by `angle` (radians) about axis 0 = x, 1 = y, 2 = z (right-handed).
fn axis_rotation_f32(axis: usize, angle: f32) -> [[f32; 3]; 3] {
    let (s, c) = angle.sin_cos();
    match axis {
        0 => [[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]],
        1 => [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]],
        _ => [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]],
    }
}

fn matmul3(a: &[[f32; 3]; 3], b: &[[f32; 3]; 3]) -> [[f32; 3]; 3] {
    let mut out = [[0.0f32; 3]; 3];
    for (i, row) in out.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = (0..3).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn codes_round_trip_and_reject_unknown() {
        for codes in [[0, 0, 0], [0, 1, 0], [3, 0, 3], [1, 1, 0], [2, 3, 1]] {
            assert_eq!(SymmetryCodes::from_codes(codes).unwrap().codes(), codes);
        }
        assert!(SymmetryCodes::from_codes([0, 4, 0]).is_err());
        assert!(SymmetryCodes::from_codes([-1, 0, 0]).is_err());
        assert_eq!(
            SymmetryCodes::from_codes([0, 1, 0]).unwrap(),
            SymmetryCodes::CONTINUOUS_Y
        );
    }

    #[test]
    fn group_sizes_and_membership() {
        let size = |c: [i64; 3]| {
            SymmetryCodes::from_codes(c)
                .unwrap()
                .discrete_group_f32()
                .len()
        };
        assert_eq!(size([0, 0, 0]), 1);
        assert_eq!(size([0, 1, 0]), 1);
        assert_eq!(size([0, 2, 0]), 4);
        assert_eq!(size([3, 0, 3]), 4);
        assert_eq!(size([2, 2, 3]), 32);
        // Every element is a rotation, and the two-fold y group is {I, diag(-1, 1, -1)}.
        let g = SymmetryCodes::from_codes([0, 3, 0])
            .unwrap()
            .discrete_group_f32();
        let want = [[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]];
        for (got, want) in g[1].iter().flatten().zip(want.iter().flatten()) {
            assert!((got - want).abs() < 1e-6);
        }
        for r in SymmetryCodes::from_codes([2, 3, 2])
            .unwrap()
            .discrete_group_f32()
        {
            let rtr = matmul3(&transpose(&r), &r);
            for (i, row) in rtr.iter().enumerate() {
                for (j, v) in row.iter().enumerate() {
                    let id = if i == j { 1.0 } else { 0.0 };
                    assert!((v - id).abs() < 1e-5);
                }
            }
        }
    }

    fn transpose(a: &[[f32; 3]; 3]) -> [[f32; 3]; 3] {
        let mut t = [[0.0; 3]; 3];
        for i in 0..3 {
            for j in 0..3 {
                t[i][j] = a[j][i];
            }
        }
        t
    }
}
