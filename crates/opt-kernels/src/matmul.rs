//! The one safe entry to the `gemm` crate for the kernels: a strided float32 matrix product on
//! slices, bounds checked before the raw-pointer call.

pub(crate) use gemm::Parallelism;

/// Products at least this large (m·n·k) are worth splitting over the cores.
const PARALLEL_MIN: usize = 1 << 21;

/// Both cores for a large product, one for a small one.
pub(crate) fn parallelism_for(m: usize, n: usize, k: usize) -> Parallelism {
    if m.saturating_mul(n).saturating_mul(k) >= PARALLEL_MIN {
        Parallelism::Rayon(0)
    } else {
        Parallelism::None
    }
}

/// A strided read-only matrix: element `(i, j)` at `data[i·rs + j·cs]`.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Mat<'a> {
    data: &'a [f32],
    rs: usize,
    cs: usize,
}

impl<'a> Mat<'a> {
    /// `data` with strides `(row, column)` in elements.
    pub(crate) fn new(data: &'a [f32], (rs, cs): (usize, usize)) -> Self {
        Mat { data, rs, cs }
    }
}

/// A product's destination: columns contiguous, rows `rs` apart; the product overwrites it, or
/// is added to it when `accumulate`.
#[derive(Debug)]
pub(crate) struct Out<'a> {
    data: &'a mut [f32],
    rs: usize,
    accumulate: bool,
}

impl<'a> Out<'a> {
    /// `data` with rows `rs` apart.
    pub(crate) fn new(data: &'a mut [f32], rs: usize, accumulate: bool) -> Self {
        Out {
            data,
            rs,
            accumulate,
        }
    }
}

/// `dst [m×n] = alpha·lhs [m×k]·rhs [k×n]`, or `dst += …` when `dst` accumulates.
///
/// # Panics
/// If a slice does not cover every element its strides address.
pub(crate) fn gemm(
    [m, n, k]: [usize; 3],
    dst: Out<'_>,
    lhs: Mat<'_>,
    rhs: Mat<'_>,
    alpha: f32,
    parallelism: Parallelism,
) {
    let Out {
        data: dst,
        rs: dst_rs,
        accumulate,
    } = dst;
    let Mat {
        data: lhs,
        rs: lhs_rs,
        cs: lhs_cs,
    } = lhs;
    let Mat {
        data: rhs,
        rs: rhs_rs,
        cs: rhs_cs,
    } = rhs;
    if m == 0 || n == 0 {
        return;
    }
    assert!(
        dst.len() >= (m - 1) * dst_rs + n,
        "product destination too short"
    );
    if k > 0 {
        assert!(
            lhs.len() > (m - 1) * lhs_rs + (k - 1) * lhs_cs,
            "left operand too short"
        );
        assert!(
            rhs.len() > (k - 1) * rhs_rs + (n - 1) * rhs_cs,
            "right operand too short"
        );
    }
    // SAFETY: the slices cover every element the strides address (checked above), `dst` is
    // exclusively borrowed, and gemm reads `dst` only when `accumulate`.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            dst_rs as isize,
            accumulate,
            lhs.as_ptr(),
            lhs_cs as isize,
            lhs_rs as isize,
            rhs.as_ptr(),
            rhs_cs as isize,
            rhs_rs as isize,
            1.0,
            alpha,
            false,
            false,
            false,
            parallelism,
        );
    }
}
