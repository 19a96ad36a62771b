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

/// `dst [m×n] = alpha·lhs [m×k]·rhs [k×n]`, or `dst += …` when `accumulate`. Strides are
/// `(row, column)` in elements; `dst`'s columns are contiguous, its rows `dst_rs` apart.
///
/// # Panics
/// If a slice does not cover every element its strides address.
#[allow(clippy::too_many_arguments)]
pub(crate) fn gemm(
    m: usize,
    n: usize,
    k: usize,
    dst: &mut [f32],
    dst_rs: usize,
    accumulate: bool,
    lhs: &[f32],
    (lhs_rs, lhs_cs): (usize, usize),
    rhs: &[f32],
    (rhs_rs, rhs_cs): (usize, usize),
    alpha: f32,
    parallelism: Parallelism,
) {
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
