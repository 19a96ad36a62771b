//! numpy's side of a pickle: the globals a pickle may name, dtypes, the element decoding of
//! arrays (every numeric dtype, both byte orders, Fortran order) and the `REDUCE`/`BUILD` steps
//! that reconstruct arrays, dtypes, scalars and bytes.

use super::machine::Item;
use super::{ArrayData, DType, NdArray, PickleError, PickleValue};

/// The globals a pickle may reference (nothing else is resolved).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Constructor {
    /// `numpy.(_)core.multiarray._reconstruct`.
    Reconstruct,
    /// `numpy.ndarray`.
    NdarrayType,
    /// `numpy.dtype`.
    DTypeType,
    /// `numpy.(_)core.multiarray.scalar`.
    Scalar,
    /// `numpy.(_)core.numeric._frombuffer`.
    FromBuffer,
    /// `_codecs.encode` (latin-1 only).
    CodecsEncode,
    /// `bytes`.
    BytesType,
    /// `bytearray`.
    ByteArrayType,
}

pub(super) fn resolve_global(module: &str, name: &str) -> Result<Constructor, PickleError> {
    let numpy_core = |m: &str| matches!(m, "numpy.core.multiarray" | "numpy._core.multiarray");
    Ok(match (module, name) {
        (m, "_reconstruct") if numpy_core(m) => Constructor::Reconstruct,
        (m, "scalar") if numpy_core(m) => Constructor::Scalar,
        ("numpy", "ndarray") => Constructor::NdarrayType,
        ("numpy", "dtype") => Constructor::DTypeType,
        ("numpy.core.numeric" | "numpy._core.numeric", "_frombuffer") => Constructor::FromBuffer,
        ("_codecs", "encode") => Constructor::CodecsEncode,
        ("__builtin__" | "builtins", "bytes") => Constructor::BytesType,
        ("__builtin__" | "builtins", "bytearray") => Constructor::ByteArrayType,
        _ => {
            return Err(PickleError::ForbiddenGlobal {
                module: module.to_string(),
                name: name.to_string(),
            });
        }
    })
}

/// Decodes raw element bytes of `dtype` (count elements) into values, in storage order.
fn decode_elements(dtype: &DType, raw: &[u8], count: usize) -> Result<ArrayData, PickleError> {
    let size = dtype.itemsize;
    if count.checked_mul(size) != Some(raw.len()) {
        return Err(PickleError::Format(format!(
            "array data has {} bytes, expected {count} × {}",
            raw.len(),
            dtype.descr()
        )));
    }
    let big = dtype.byteorder == '>';
    let word = |chunk: &[u8]| -> [u8; 8] {
        let mut b = [0u8; 8];
        if big {
            for (i, v) in chunk.iter().rev().enumerate() {
                b[i] = *v;
            }
        } else {
            b[..chunk.len()].copy_from_slice(chunk);
        }
        b
    };
    let chunks = raw.chunks(size.max(1));
    Ok(match (dtype.kind, size) {
        ('f', 2) => ArrayData::Float(
            chunks
                .map(|c| {
                    let w = word(c);
                    f16_to_f64(u16::from_le_bytes([w[0], w[1]]))
                })
                .collect(),
        ),
        ('f', 4) => ArrayData::Float(
            chunks
                .map(|c| {
                    let w = word(c);
                    f32::from_le_bytes([w[0], w[1], w[2], w[3]]) as f64
                })
                .collect(),
        ),
        ('f', 8) => ArrayData::Float(chunks.map(|c| f64::from_le_bytes(word(c))).collect()),
        ('i', 1 | 2 | 4 | 8) => ArrayData::Int(
            chunks
                .map(|c| {
                    let w = word(c);
                    let shift = 64 - 8 * size as u32;
                    (i64::from_le_bytes(w) << shift) >> shift
                })
                .collect(),
        ),
        ('u', 1 | 2 | 4 | 8) => {
            ArrayData::UInt(chunks.map(|c| u64::from_le_bytes(word(c))).collect())
        }
        ('b', 1) => ArrayData::Bool(raw.iter().map(|b| *b != 0).collect()),
        ('c', 8) => ArrayData::Complex(
            chunks
                .map(|c| {
                    let re = DType {
                        kind: 'f',
                        itemsize: 4,
                        byteorder: dtype.byteorder,
                    };
                    let v = decode_elements(&re, c, 2)
                        .ok()
                        .and_then(|d| d.to_f64())
                        .unwrap_or_default();
                    (v[0], v[1])
                })
                .collect(),
        ),
        ('c', 16) => ArrayData::Complex(
            chunks
                .map(|c| {
                    let re = DType {
                        kind: 'f',
                        itemsize: 8,
                        byteorder: dtype.byteorder,
                    };
                    let v = decode_elements(&re, c, 2)
                        .ok()
                        .and_then(|d| d.to_f64())
                        .unwrap_or_default();
                    (v[0], v[1])
                })
                .collect(),
        ),
        _ => {
            return Err(PickleError::Format(format!(
                "unsupported numpy dtype '{}'",
                dtype.descr()
            )));
        }
    })
}

/// IEEE half → f64.
pub(super) fn f16_to_f64(h: u16) -> f64 {
    let sign = if h & 0x8000 != 0 { -1.0 } else { 1.0 };
    let exp = ((h >> 10) & 0x1f) as i32;
    let frac = (h & 0x3ff) as f64;
    sign * match exp {
        0 => frac * 2f64.powi(-24),
        31 => {
            if frac == 0.0 {
                f64::INFINITY
            } else {
                f64::NAN
            }
        }
        e => (1.0 + frac / 1024.0) * 2f64.powi(e - 15),
    }
}

/// Reorders Fortran-order values to C order.
pub(super) fn fortran_to_c<T: Clone>(values: Vec<T>, shape: &[usize]) -> Vec<T> {
    let n = values.len();
    if shape.len() < 2 || n == 0 {
        return values;
    }
    let mut out = Vec::with_capacity(n);
    let mut idx = vec![0usize; shape.len()];
    for _ in 0..n {
        // Fortran offset of the C-order multi-index `idx`.
        let mut off = 0;
        let mut stride = 1;
        for (d, &i) in idx.iter().enumerate() {
            off += i * stride;
            stride *= shape[d];
        }
        out.push(values[off].clone());
        for d in (0..shape.len()).rev() {
            idx[d] += 1;
            if idx[d] < shape[d] {
                break;
            }
            idx[d] = 0;
        }
    }
    out
}

fn reorder(data: ArrayData, shape: &[usize]) -> ArrayData {
    match data {
        ArrayData::Float(v) => ArrayData::Float(fortran_to_c(v, shape)),
        ArrayData::Int(v) => ArrayData::Int(fortran_to_c(v, shape)),
        ArrayData::UInt(v) => ArrayData::UInt(fortran_to_c(v, shape)),
        ArrayData::Bool(v) => ArrayData::Bool(fortran_to_c(v, shape)),
        ArrayData::Complex(v) => ArrayData::Complex(fortran_to_c(v, shape)),
        ArrayData::Object(v) => ArrayData::Object(fortran_to_c(v, shape)),
    }
}

fn as_usize(v: &PickleValue) -> Result<usize, PickleError> {
    match v {
        PickleValue::Int(i) if *i >= 0 => Ok(*i as usize),
        other => Err(PickleError::Format(format!(
            "expected a size, got {other:?}"
        ))),
    }
}

fn shape_of(v: &PickleValue) -> Result<Vec<usize>, PickleError> {
    match v {
        PickleValue::Tuple(items) | PickleValue::List(items) => {
            items.iter().map(as_usize).collect()
        }
        PickleValue::Int(_) => Ok(vec![as_usize(v)?]),
        other => Err(PickleError::Format(format!(
            "expected a shape, got {other:?}"
        ))),
    }
}

fn raw_bytes(v: &PickleValue) -> Result<Vec<u8>, PickleError> {
    match v {
        PickleValue::Bytes(b) => Ok(b.clone()),
        // Python 2 pickles carry array data as (latin-1 decoded) byte strings.
        PickleValue::Str(s) => s
            .chars()
            .map(|c| {
                u8::try_from(c as u32)
                    .map_err(|_| PickleError::Format("array data is not a byte string".into()))
            })
            .collect(),
        other => Err(PickleError::Format(format!(
            "expected array bytes, got {other:?}"
        ))),
    }
}

fn build_array(
    dtype: DType,
    shape: Vec<usize>,
    fortran: bool,
    data: &PickleValue,
) -> Result<NdArray, PickleError> {
    let count = shape
        .iter()
        .try_fold(1usize, |n, &d| n.checked_mul(d))
        .ok_or_else(|| PickleError::Format(format!("array shape {shape:?} is too large")))?;
    let values = if dtype.kind == 'O' {
        match data {
            PickleValue::List(items) if items.len() == count => ArrayData::Object(items.clone()),
            other => return Err(PickleError::Format(format!("object array data {other:?}"))),
        }
    } else {
        decode_elements(&dtype, &raw_bytes(data)?, count)?
    };
    let values = if fortran {
        reorder(values, &shape)
    } else {
        values
    };
    Ok(NdArray {
        dtype,
        shape,
        data: values,
    })
}

fn dtype_from_value(v: &PickleValue) -> Result<DType, PickleError> {
    match v {
        PickleValue::Str(s) => DType::parse(s),
        other => Err(PickleError::Format(format!(
            "expected a dtype, got {other:?}"
        ))),
    }
}

fn dtype_marker(dtype: &DType) -> PickleValue {
    PickleValue::DType(dtype.clone())
}

pub(super) fn reduce(callable: Constructor, args: Vec<PickleValue>) -> Result<Item, PickleError> {
    let arg = |i: usize| {
        args.get(i)
            .ok_or_else(|| PickleError::Format(format!("{callable:?} needs argument {i}")))
    };
    Ok(match callable {
        // `_reconstruct(ndarray, (0,), b'b')`: the real content comes with BUILD.
        Constructor::Reconstruct => Item::PendingArray,
        Constructor::DTypeType => Item::Value(dtype_marker(&dtype_from_value(arg(0)?)?)),
        Constructor::Scalar => {
            let dtype = dtype_of_marker(arg(0)?)?;
            let data = decode_elements(&dtype, &raw_bytes(arg(1)?)?, 1)?;
            Item::Value(PickleValue::Scalar(dtype, data))
        }
        Constructor::FromBuffer => {
            let buffer = PickleValue::Bytes(raw_bytes(arg(0)?)?);
            let dtype = dtype_of_marker(arg(1)?)?;
            let shape = shape_of(arg(2)?)?;
            let fortran = matches!(args.get(3), Some(PickleValue::Str(o)) if o == "F");
            Item::Value(PickleValue::Array(build_array(
                dtype, shape, fortran, &buffer,
            )?))
        }
        Constructor::CodecsEncode => match (arg(0)?, args.get(1)) {
            (PickleValue::Str(s), Some(PickleValue::Str(enc)))
                if enc == "latin1" || enc == "latin-1" =>
            {
                Item::Value(PickleValue::Bytes(raw_bytes(&PickleValue::Str(s.clone()))?))
            }
            other => return Err(PickleError::Format(format!("_codecs.encode{other:?}"))),
        },
        Constructor::BytesType | Constructor::ByteArrayType => match args.first() {
            None => Item::Value(PickleValue::Bytes(Vec::new())),
            Some(PickleValue::Bytes(b)) => Item::Value(PickleValue::Bytes(b.clone())),
            Some(PickleValue::List(items)) => Item::Value(PickleValue::Bytes(
                items
                    .iter()
                    .map(|v| as_usize(v).map(|x| x as u8))
                    .collect::<Result<_, _>>()?,
            )),
            Some(other) => return Err(PickleError::Format(format!("bytes({other:?})"))),
        },
        Constructor::NdarrayType => {
            return Err(PickleError::Format("numpy.ndarray called directly".into()));
        }
    })
}

pub(super) fn build(target: Item, state: PickleValue) -> Result<Item, PickleError> {
    match target {
        Item::PendingArray => {
            let items = match state {
                PickleValue::Tuple(items) if items.len() == 5 => items,
                other => return Err(PickleError::Format(format!("ndarray state {other:?}"))),
            };
            let shape = shape_of(&items[1])?;
            let dtype = dtype_of_marker(&items[2])?;
            let fortran = matches!(items[3], PickleValue::Bool(true) | PickleValue::Int(1));
            let mut array = build_array(dtype, shape, fortran, &items[4])?;
            // numpy's `ndarray.__setstate__` byte-swaps non-native data read from bytes into the
            // native (little-endian) order, so such arrays load as `<`; `_frombuffer` (protocol
            // 5) keeps the stored order.
            if array.dtype.byteorder == '>' {
                array.dtype.byteorder = '<';
            }
            Ok(Item::Value(PickleValue::Array(array)))
        }
        // A dtype's state: `(version, byteorder, …)`.
        Item::Value(marker) if dtype_of_marker(&marker).is_ok() => {
            let mut dtype = dtype_of_marker(&marker)?;
            if let PickleValue::Tuple(items) = &state
                && let Some(PickleValue::Str(order)) = items.get(1)
                && dtype.itemsize > 1
                && dtype.kind != 'O'
            {
                dtype.byteorder = match order.as_str() {
                    ">" => '>',
                    "<" | "=" => '<',
                    _ => dtype.byteorder,
                };
            }
            Ok(Item::Value(dtype_marker(&dtype)))
        }
        Item::Value(v) => Err(PickleError::Format(format!("BUILD on a plain value {v:?}"))),
        other => Err(PickleError::Format(format!("BUILD on {other:?}"))),
    }
}

fn dtype_of_marker(v: &PickleValue) -> Result<DType, PickleError> {
    match v {
        PickleValue::DType(d) => Ok(d.clone()),
        other => Err(PickleError::Format(format!(
            "expected a dtype, got {other:?}"
        ))),
    }
}
