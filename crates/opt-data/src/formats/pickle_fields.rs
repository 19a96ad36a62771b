//! The fields of the NOCS pickles (labels, `results_*.pkl`): typed reads that name the file and
//! the field, and the sRT split the results' poses need.

use std::path::Path;

use nalgebra::{Matrix3, Vector3};

use super::error::{DataError, inconsistent};
use crate::pickle::{ArrayData, PickleValue};

/// [`ints`] of exactly `expected` values.
pub(super) fn ints_exactly(
    v: &PickleValue,
    path: &Path,
    what: &str,
    expected: usize,
) -> Result<Vec<i64>, DataError> {
    let values = ints(v, path, what)?;
    if values.len() != expected {
        return Err(inconsistent(
            path,
            format!("'{what}' has {} values, expected {expected}", values.len()),
        ));
    }
    Ok(values)
}

pub(super) fn ints(v: &PickleValue, path: &Path, what: &str) -> Result<Vec<i64>, DataError> {
    let bad = || inconsistent(path, format!("'{what}' is not a list or array of integers"));
    match v {
        PickleValue::Array(a) => match &a.data {
            ArrayData::Int(x) => Ok(x.clone()),
            ArrayData::UInt(x) => Ok(x.iter().map(|v| *v as i64).collect()),
            _ => Err(bad()),
        },
        PickleValue::List(items) | PickleValue::Tuple(items) => items
            .iter()
            .map(|i| match i {
                PickleValue::Int(x) => Ok(*x as i64),
                PickleValue::Scalar(_, ArrayData::Int(x)) if x.len() == 1 => Ok(x[0]),
                _ => Err(bad()),
            })
            .collect(),
        _ => Err(bad()),
    }
}

pub(super) fn floats(
    v: &PickleValue,
    path: &Path,
    what: &str,
    expected: usize,
) -> Result<Vec<f64>, DataError> {
    let values = match v {
        PickleValue::Array(a) => a.to_f64(),
        _ => None,
    }
    .ok_or_else(|| inconsistent(path, format!("'{what}' is not a numeric array")))?;
    if values.len() != expected {
        return Err(inconsistent(
            path,
            format!("'{what}' has {} values, expected {expected}", values.len()),
        ));
    }
    Ok(values)
}

/// sRT → (R, t, s) with `s = ∛det(sR)`.
pub(super) fn split_srt(m: &[f64]) -> (Matrix3<f64>, Vector3<f64>, f64) {
    let sr = Matrix3::new(m[0], m[1], m[2], m[4], m[5], m[6], m[8], m[9], m[10]);
    let s = sr.determinant().cbrt();
    (sr / s, Vector3::new(m[3], m[7], m[11]), s)
}
