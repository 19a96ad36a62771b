//! A Python pickle reader (protocols 0–5) for the ground-truth files of the datasets: plain
//! Python values and numpy arrays/scalars into a [`PickleValue`] tree, **executing nothing**.
//!
//! The only globals accepted are the constructors numpy and CPython use to pickle arrays,
//! dtypes, scalars and bytes (`numpy.core.multiarray._reconstruct` and numpy 2's
//! `numpy._core.multiarray._reconstruct`, `numpy.ndarray`, `numpy.dtype`, `…multiarray.scalar`,
//! `numpy._core.numeric._frombuffer`, `_codecs.encode` with latin-1, `bytes`/`bytearray`); any
//! other global is an error naming it. Arrays of every numeric dtype, both byte orders and
//! Fortran order are decoded into C-order values.

use std::collections::HashMap;
use std::path::Path;

use thiserror::Error;

/// A decoded pickle.
#[derive(Debug, Clone, PartialEq)]
pub enum PickleValue {
    /// `None`.
    None,
    /// `True` / `False`.
    Bool(bool),
    /// An integer (Python ints beyond ±2¹²⁷ are rejected).
    Int(i128),
    /// A float.
    Float(f64),
    /// Text (`str`; Python 2 byte strings are decoded as latin-1).
    Str(String),
    /// `bytes` / `bytearray`.
    Bytes(Vec<u8>),
    /// A list.
    List(Vec<PickleValue>),
    /// A tuple.
    Tuple(Vec<PickleValue>),
    /// A dict, in insertion order.
    Dict(Vec<(PickleValue, PickleValue)>),
    /// A set or frozenset.
    Set(Vec<PickleValue>),
    /// A numpy array.
    Array(NdArray),
    /// A numpy scalar (`np.float32(1.25)`): its dtype and value.
    Scalar(DType, ArrayData),
    /// A numpy dtype object.
    DType(DType),
    /// One of the allowed constructors, passed as a value (e.g. `numpy.ndarray` as the first
    /// argument of `_reconstruct`).
    Constructor(Constructor),
}

/// A numpy dtype: kind (`f`, `i`, `u`, `b`, `c`, `O`), item size in bytes and byte order.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DType {
    /// Kind character.
    pub kind: char,
    /// Bytes per element.
    pub itemsize: usize,
    /// `'<'` little, `'>'` big, `'|'` not applicable.
    pub byteorder: char,
}

impl DType {
    fn parse(spec: &str) -> Result<Self, PickleError> {
        let bad = || PickleError::Format(format!("unsupported numpy dtype '{spec}'"));
        let (order, rest) = match spec.chars().next() {
            Some(c @ ('<' | '>' | '|' | '=')) => (if c == '=' { '<' } else { c }, &spec[1..]),
            _ => ('<', spec),
        };
        let kind = rest.chars().next().filter(char::is_ascii).ok_or_else(bad)?;
        if kind == 'O' {
            return Ok(DType {
                kind,
                itemsize: 8,
                byteorder: '|',
            });
        }
        let itemsize: usize = rest[1..].parse().map_err(|_| bad())?;
        if !matches!(kind, 'f' | 'i' | 'u' | 'b' | 'c') || itemsize == 0 {
            return Err(bad());
        }
        let byteorder = if itemsize == 1 { '|' } else { order };
        Ok(DType {
            kind,
            itemsize,
            byteorder,
        })
    }

    /// numpy's `dtype.str` (`"<f4"`, `"|u1"`, …).
    pub fn descr(&self) -> String {
        format!("{}{}{}", self.byteorder, self.kind, self.itemsize)
    }
}

/// Element values of an array or scalar.
#[derive(Debug, Clone, PartialEq)]
pub enum ArrayData {
    /// Floats (f2, f4, f8 widened).
    Float(Vec<f64>),
    /// Signed integers.
    Int(Vec<i64>),
    /// Unsigned integers.
    UInt(Vec<u64>),
    /// Booleans.
    Bool(Vec<bool>),
    /// Complex numbers as (re, im).
    Complex(Vec<(f64, f64)>),
    /// Object arrays: the Python values.
    Object(Vec<PickleValue>),
}

impl ArrayData {
    /// Number of elements.
    pub fn len(&self) -> usize {
        match self {
            ArrayData::Float(v) => v.len(),
            ArrayData::Int(v) => v.len(),
            ArrayData::UInt(v) => v.len(),
            ArrayData::Bool(v) => v.len(),
            ArrayData::Complex(v) => v.len(),
            ArrayData::Object(v) => v.len(),
        }
    }

    /// Whether there is no element.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Numeric values as `f64` (booleans as 0/1); `None` for complex or object data.
    pub fn to_f64(&self) -> Option<Vec<f64>> {
        Some(match self {
            ArrayData::Float(v) => v.clone(),
            ArrayData::Int(v) => v.iter().map(|x| *x as f64).collect(),
            ArrayData::UInt(v) => v.iter().map(|x| *x as f64).collect(),
            ArrayData::Bool(v) => v.iter().map(|x| f64::from(u8::from(*x))).collect(),
            ArrayData::Complex(_) | ArrayData::Object(_) => return None,
        })
    }
}

/// A numpy array, values in C order.
#[derive(Debug, Clone, PartialEq)]
pub struct NdArray {
    /// Element type as stored.
    pub dtype: DType,
    /// Shape (empty for a 0-d array).
    pub shape: Vec<usize>,
    /// Values in C (row-major) order.
    pub data: ArrayData,
}

impl NdArray {
    /// Values as `f64` (see [`ArrayData::to_f64`]).
    pub fn to_f64(&self) -> Option<Vec<f64>> {
        self.data.to_f64()
    }
}

/// Why a pickle could not be read.
#[derive(Debug, Error)]
pub enum PickleError {
    /// The file could not be read.
    #[error("{path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    /// A global outside the allowed numpy/bytes constructors.
    #[error(
        "pickle global '{module}.{name}' is not allowed (only numpy arrays, dtypes, scalars and bytes are decoded; nothing is executed)"
    )]
    ForbiddenGlobal { module: String, name: String },
    /// An opcode this reader does not implement (persistent ids, extensions, out-of-band buffers).
    #[error("unsupported pickle opcode 0x{opcode:02x} at byte {offset}")]
    UnsupportedOpcode { opcode: u8, offset: usize },
    /// The stream ended before `STOP`.
    #[error("pickle truncated at byte {0}")]
    Truncated(usize),
    /// Malformed content.
    #[error("malformed pickle: {0}")]
    Format(String),
}

impl PickleError {
    /// The error with the file it came from in front.
    pub fn in_file(self, path: &Path) -> PickleFileError {
        PickleFileError {
            path: path.display().to_string(),
            source: self,
        }
    }
}

/// A pickle error naming its file.
#[derive(Debug, Error)]
#[error("{path}: {source}")]
pub struct PickleFileError {
    /// The file.
    pub path: String,
    /// What is wrong.
    #[source]
    pub source: PickleError,
}

/// Reads and decodes a pickle file.
pub fn read_pickle(path: &Path) -> Result<PickleValue, PickleFileError> {
    let bytes = std::fs::read(path).map_err(|source| PickleFileError {
        path: path.display().to_string(),
        source: PickleError::Io {
            path: path.display().to_string(),
            source,
        },
    })?;
    parse_pickle(&bytes).map_err(|e| e.in_file(path))
}

/// Internal stack items: values plus the intermediate objects of numpy's reconstruction.
#[derive(Debug, Clone)]
enum Item {
    Value(PickleValue),
    Mark,
    Global(Constructor),
    /// `_reconstruct(ndarray, (0,), b'b')`, waiting for its `BUILD` state.
    PendingArray,
}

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

fn resolve_global(module: &str, name: &str) -> Result<Constructor, PickleError> {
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

struct Reader<'a> {
    data: &'a [u8],
    pos: usize,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8], PickleError> {
        if n > self.data.len() - self.pos {
            return Err(PickleError::Truncated(self.data.len()));
        }
        let s = &self.data[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }
    fn u8(&mut self) -> Result<u8, PickleError> {
        Ok(self.take(1)?[0])
    }
    fn le<const N: usize>(&mut self) -> Result<[u8; N], PickleError> {
        let mut a = [0u8; N];
        a.copy_from_slice(self.take(N)?);
        Ok(a)
    }
    fn line_bytes(&mut self) -> Result<&'a [u8], PickleError> {
        let start = self.pos;
        while self.pos < self.data.len() && self.data[self.pos] != b'\n' {
            self.pos += 1;
        }
        if self.pos >= self.data.len() {
            return Err(PickleError::Truncated(self.data.len()));
        }
        let s = &self.data[start..self.pos];
        self.pos += 1;
        Ok(s)
    }

    fn line(&mut self) -> Result<&'a str, PickleError> {
        std::str::from_utf8(self.line_bytes()?)
            .map_err(|_| PickleError::Format("non-UTF-8 text line".into()))
    }
}

fn utf8(bytes: &[u8]) -> Result<String, PickleError> {
    String::from_utf8(bytes.to_vec())
        .map_err(|_| PickleError::Format("invalid UTF-8 in a str".into()))
}

/// Protocol 0's `raw-unicode-escape` text: `\uXXXX`/`\UXXXXXXXX` escapes, other bytes latin-1.
fn raw_unicode_escape(bytes: &[u8]) -> Result<String, PickleError> {
    let mut out = String::new();
    let mut i = 0;
    while i < bytes.len() {
        let escape =
            bytes[i] == b'\\' && i + 1 < bytes.len() && matches!(bytes[i + 1], b'u' | b'U');
        if escape {
            let n = if bytes[i + 1] == b'u' { 4 } else { 8 };
            let hex = bytes
                .get(i + 2..i + 2 + n)
                .and_then(|h| std::str::from_utf8(h).ok())
                .and_then(|h| u32::from_str_radix(h, 16).ok())
                .and_then(char::from_u32)
                .ok_or_else(|| PickleError::Format("bad \\u escape in UNICODE".into()))?;
            out.push(hex);
            i += 2 + n;
        } else {
            out.push(bytes[i] as char);
            i += 1;
        }
    }
    Ok(out)
}

/// Protocol 0's `STRING` argument: a Python 2 `repr` of a byte string, decoded as latin-1.
fn python_string_literal(bytes: &[u8]) -> Result<String, PickleError> {
    let bad = || PickleError::Format("bad STRING literal".into());
    let (first, last) = (
        bytes.first().ok_or_else(bad)?,
        bytes.last().ok_or_else(bad)?,
    );
    if bytes.len() < 2 || first != last || !matches!(first, b'\'' | b'"') {
        return Err(bad());
    }
    let body = &bytes[1..bytes.len() - 1];
    let mut out = String::new();
    let mut i = 0;
    while i < body.len() {
        if body[i] != b'\\' {
            out.push(body[i] as char);
            i += 1;
            continue;
        }
        let c = *body.get(i + 1).ok_or_else(bad)?;
        i += 2;
        match c {
            b'n' => out.push('\n'),
            b't' => out.push('\t'),
            b'r' => out.push('\r'),
            b'0'..=b'7' => {
                let mut v = (c - b'0') as u32;
                for _ in 0..2 {
                    match body.get(i) {
                        Some(d @ b'0'..=b'7') => {
                            v = v * 8 + (d - b'0') as u32;
                            i += 1;
                        }
                        _ => break,
                    }
                }
                out.push(char::from_u32(v).ok_or_else(bad)?);
            }
            b'x' => {
                let h = body
                    .get(i..i + 2)
                    .and_then(|h| std::str::from_utf8(h).ok())
                    .ok_or_else(bad)?;
                out.push(u8::from_str_radix(h, 16).map_err(|_| bad())? as char);
                i += 2;
            }
            other => out.push(other as char),
        }
    }
    Ok(out)
}

fn latin1(bytes: &[u8]) -> String {
    bytes.iter().map(|b| *b as char).collect()
}

/// Two's-complement little-endian integer of any length (LONG1/LONG4).
fn long_from_le(bytes: &[u8]) -> Result<i128, PickleError> {
    if bytes.is_empty() {
        return Ok(0);
    }
    if bytes.len() > 16 {
        let sign_ext = if bytes[bytes.len() - 1] & 0x80 != 0 {
            0xff
        } else {
            0
        };
        if bytes[16..].iter().any(|b| *b != sign_ext) {
            return Err(PickleError::Format(format!(
                "integer of {} bytes exceeds 128 bits",
                bytes.len()
            )));
        }
    }
    let n = bytes.len().min(16);
    let negative = bytes[bytes.len() - 1] & 0x80 != 0;
    let mut buf = if negative { [0xffu8; 16] } else { [0u8; 16] };
    buf[..n].copy_from_slice(&bytes[..n]);
    Ok(i128::from_le_bytes(buf))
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
fn f16_to_f64(h: u16) -> f64 {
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
fn fortran_to_c<T: Clone>(values: Vec<T>, shape: &[usize]) -> Vec<T> {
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

/// Deepest nesting of containers a pickle may have (the datasets' pickles have 3–4 levels):
/// deeper values would overflow the stack when they are copied, compared or dropped.
pub const MAX_NESTING: usize = 100;

/// How many times its own size a pickle may expand through `DUP` and memo `GET`s, which copy
/// here (Python shares them): a small pickle doubling a list with `DUP`/`APPEND` would
/// otherwise exhaust memory.
const MAX_EXPANSION: usize = 16;

/// Size units (values, and 8 bytes of strings or array data) of `v`, counted up to `cap`.
fn weight(v: &PickleValue, cap: usize) -> usize {
    let mut total = 0usize;
    let mut todo = vec![v];
    while let Some(v) = todo.pop() {
        total += 1;
        match v {
            PickleValue::Str(s) => total += s.len() / 8,
            PickleValue::Bytes(b) => total += b.len() / 8,
            PickleValue::List(items) | PickleValue::Tuple(items) | PickleValue::Set(items) => {
                todo.extend(items)
            }
            PickleValue::Dict(pairs) => todo.extend(pairs.iter().flat_map(|(k, v)| [k, v])),
            PickleValue::Array(a) => match &a.data {
                ArrayData::Object(items) => todo.extend(items),
                data => total += data.len() * a.dtype.itemsize / 8,
            },
            _ => {}
        }
        if total > cap {
            break;
        }
    }
    total
}

/// Nesting depth of `v` (a scalar is 1), counted up to `cap + 1`.
fn nesting(v: &PickleValue, cap: usize) -> usize {
    let mut deepest = 0;
    let mut todo = vec![(v, 1usize)];
    while let Some((v, d)) = todo.pop() {
        deepest = deepest.max(d);
        if deepest > cap {
            break;
        }
        match v {
            PickleValue::List(items) | PickleValue::Tuple(items) | PickleValue::Set(items) => {
                todo.extend(items.iter().map(|c| (c, d + 1)))
            }
            PickleValue::Dict(pairs) => {
                todo.extend(pairs.iter().flat_map(|(k, v)| [(k, d + 1), (v, d + 1)]))
            }
            PickleValue::Array(NdArray {
                data: ArrayData::Object(items),
                ..
            }) => todo.extend(items.iter().map(|c| (c, d + 1))),
            _ => {}
        }
    }
    deepest
}

/// Refuses a value about to go into a container when the container would nest deeper than
/// [`MAX_NESTING`].
fn check_nesting(v: &PickleValue) -> Result<(), PickleError> {
    if nesting(v, MAX_NESTING) >= MAX_NESTING {
        return Err(PickleError::Format(format!(
            "containers nested deeper than {MAX_NESTING} levels"
        )));
    }
    Ok(())
}

/// Decodes a pickle held in memory.
///
/// Bounded: containers nest at most [`MAX_NESTING`] levels, and copies made by `DUP` and
/// memo `GET`s total at most 16× the pickle's size (at least 1 Mi values).
pub fn parse_pickle(data: &[u8]) -> Result<PickleValue, PickleError> {
    let mut r = Reader { data, pos: 0 };
    let budget = data.len().saturating_mul(MAX_EXPANSION).max(1 << 20);
    let mut copied = 0usize;
    let mut charge = |item: &Item| -> Result<(), PickleError> {
        if let Item::Value(v) = item {
            copied = copied.saturating_add(weight(v, budget));
            if copied > budget {
                return Err(PickleError::Format(format!(
                    "repeated DUP/GET references expand the pickle past {budget} values \
                     ({MAX_EXPANSION}× its size)"
                )));
            }
        }
        Ok(())
    };
    let mut stack: Vec<Item> = Vec::new();
    let mut memo: HashMap<u32, Item> = HashMap::new();
    let pop = |stack: &mut Vec<Item>| {
        stack
            .pop()
            .ok_or_else(|| PickleError::Format("stack underflow".into()))
    };
    let pop_value = |stack: &mut Vec<Item>| -> Result<PickleValue, PickleError> {
        match stack.pop() {
            Some(Item::Value(v)) => Ok(v),
            Some(Item::Global(c)) => Ok(PickleValue::Constructor(c)),
            Some(other) => Err(PickleError::Format(format!(
                "expected a value, found {other:?}"
            ))),
            None => Err(PickleError::Format("stack underflow".into())),
        }
    };
    let pop_mark = |stack: &mut Vec<Item>| -> Result<Vec<PickleValue>, PickleError> {
        let mut items = Vec::new();
        loop {
            match stack.pop() {
                Some(Item::Mark) => break,
                Some(Item::Value(v)) => items.push(v),
                Some(Item::Global(c)) => items.push(PickleValue::Constructor(c)),
                Some(other) => {
                    return Err(PickleError::Format(format!(
                        "unexpected {other:?} in a marked group"
                    )));
                }
                None => return Err(PickleError::Format("missing MARK".into())),
            }
        }
        items.reverse();
        Ok(items)
    };
    loop {
        let offset = r.pos;
        let op = r.u8()?;
        match op {
            0x80 => {
                let proto = r.u8()?;
                if proto > 5 {
                    return Err(PickleError::Format(format!(
                        "pickle protocol {proto} is newer than 5"
                    )));
                }
            }
            0x95 => {
                r.le::<8>()?; // FRAME: length, framing is transparent here
            }
            b'.' => break,
            b'(' => stack.push(Item::Mark),
            b'0' => {
                pop(&mut stack)?;
            }
            b'1' => {
                pop_mark(&mut stack)?;
            }
            b'2' => {
                let top = stack
                    .last()
                    .ok_or_else(|| PickleError::Format("DUP on empty stack".into()))?;
                charge(top)?;
                stack.push(top.clone());
            }
            b'N' => stack.push(Item::Value(PickleValue::None)),
            0x88 => stack.push(Item::Value(PickleValue::Bool(true))),
            0x89 => stack.push(Item::Value(PickleValue::Bool(false))),
            b'I' => {
                let line = r.line()?;
                let v = match line {
                    "00" => PickleValue::Bool(false),
                    "01" => PickleValue::Bool(true),
                    s => PickleValue::Int(
                        s.parse()
                            .map_err(|_| PickleError::Format(format!("bad INT '{s}'")))?,
                    ),
                };
                stack.push(Item::Value(v));
            }
            b'J' => stack.push(Item::Value(PickleValue::Int(
                i32::from_le_bytes(r.le()?) as i128
            ))),
            b'K' => stack.push(Item::Value(PickleValue::Int(r.u8()? as i128))),
            b'M' => stack.push(Item::Value(PickleValue::Int(
                u16::from_le_bytes(r.le()?) as i128
            ))),
            b'L' => {
                let s = r.line()?.trim_end_matches('L');
                stack
                    .push(Item::Value(PickleValue::Int(s.parse().map_err(|_| {
                        PickleError::Format(format!("bad LONG '{s}'"))
                    })?)));
            }
            0x8a => {
                let n = r.u8()? as usize;
                stack.push(Item::Value(PickleValue::Int(long_from_le(r.take(n)?)?)));
            }
            0x8b => {
                let n = i32::from_le_bytes(r.le()?);
                if n < 0 {
                    return Err(PickleError::Format("negative LONG4 length".into()));
                }
                stack.push(Item::Value(PickleValue::Int(long_from_le(
                    r.take(n as usize)?,
                )?)));
            }
            b'F' => {
                let s = r.line()?;
                stack
                    .push(Item::Value(PickleValue::Float(s.parse().map_err(
                        |_| PickleError::Format(format!("bad FLOAT '{s}'")),
                    )?)));
            }
            b'G' => stack.push(Item::Value(PickleValue::Float(f64::from_be_bytes(r.le()?)))),
            b'S' => {
                let s = python_string_literal(r.line_bytes()?)?;
                stack.push(Item::Value(PickleValue::Str(s)));
            }
            b'T' => {
                let n = u32::from_le_bytes(r.le()?) as usize;
                stack.push(Item::Value(PickleValue::Str(latin1(r.take(n)?))));
            }
            b'U' => {
                let n = r.u8()? as usize;
                stack.push(Item::Value(PickleValue::Str(latin1(r.take(n)?))));
            }
            b'V' => {
                let s = raw_unicode_escape(r.line_bytes()?)?;
                stack.push(Item::Value(PickleValue::Str(s)));
            }
            0x8c => {
                let n = r.u8()? as usize;
                stack.push(Item::Value(PickleValue::Str(utf8(r.take(n)?)?)));
            }
            b'X' => {
                let n = u32::from_le_bytes(r.le()?) as usize;
                stack.push(Item::Value(PickleValue::Str(utf8(r.take(n)?)?)));
            }
            0x8d => {
                let n = u64::from_le_bytes(r.le()?) as usize;
                stack.push(Item::Value(PickleValue::Str(utf8(r.take(n)?)?)));
            }
            b'B' => {
                let n = u32::from_le_bytes(r.le()?) as usize;
                stack.push(Item::Value(PickleValue::Bytes(r.take(n)?.to_vec())));
            }
            b'C' => {
                let n = r.u8()? as usize;
                stack.push(Item::Value(PickleValue::Bytes(r.take(n)?.to_vec())));
            }
            0x8e | 0x96 => {
                let n = u64::from_le_bytes(r.le()?) as usize;
                stack.push(Item::Value(PickleValue::Bytes(r.take(n)?.to_vec())));
            }
            b']' => stack.push(Item::Value(PickleValue::List(Vec::new()))),
            b')' => stack.push(Item::Value(PickleValue::Tuple(Vec::new()))),
            b'}' => stack.push(Item::Value(PickleValue::Dict(Vec::new()))),
            0x8f => stack.push(Item::Value(PickleValue::Set(Vec::new()))),
            b'l' => {
                let items = pop_mark(&mut stack)?;
                items.iter().try_for_each(check_nesting)?;
                stack.push(Item::Value(PickleValue::List(items)));
            }
            b't' => {
                let items = pop_mark(&mut stack)?;
                items.iter().try_for_each(check_nesting)?;
                stack.push(Item::Value(PickleValue::Tuple(items)));
            }
            0x85..=0x87 => {
                let n = (op - 0x84) as usize;
                let mut items = Vec::with_capacity(n);
                for _ in 0..n {
                    items.push(pop_value(&mut stack)?);
                }
                items.reverse();
                items.iter().try_for_each(check_nesting)?;
                stack.push(Item::Value(PickleValue::Tuple(items)));
            }
            0x91 => {
                let items = pop_mark(&mut stack)?;
                items.iter().try_for_each(check_nesting)?;
                stack.push(Item::Value(PickleValue::Set(items)));
            }
            b'd' => {
                let items = pop_mark(&mut stack)?;
                items.iter().try_for_each(check_nesting)?;
                if items.len() % 2 != 0 {
                    return Err(PickleError::Format("odd number of dict items".into()));
                }
                let mut pairs = Vec::new();
                let mut it = items.into_iter();
                while let (Some(k), Some(v)) = (it.next(), it.next()) {
                    pairs.push((k, v));
                }
                stack.push(Item::Value(PickleValue::Dict(pairs)));
            }
            b'a' => {
                let v = pop_value(&mut stack)?;
                check_nesting(&v)?;
                match stack.last_mut() {
                    Some(Item::Value(PickleValue::List(l))) => l.push(v),
                    _ => return Err(PickleError::Format("APPEND to a non-list".into())),
                }
            }
            b'e' => {
                let items = pop_mark(&mut stack)?;
                items.iter().try_for_each(check_nesting)?;
                match stack.last_mut() {
                    Some(Item::Value(PickleValue::List(l))) => l.extend(items),
                    _ => return Err(PickleError::Format("APPENDS to a non-list".into())),
                }
            }
            0x90 => {
                let items = pop_mark(&mut stack)?;
                items.iter().try_for_each(check_nesting)?;
                match stack.last_mut() {
                    Some(Item::Value(PickleValue::Set(s))) => s.extend(items),
                    _ => return Err(PickleError::Format("ADDITEMS to a non-set".into())),
                }
            }
            b's' => {
                let v = pop_value(&mut stack)?;
                let k = pop_value(&mut stack)?;
                check_nesting(&k)?;
                check_nesting(&v)?;
                match stack.last_mut() {
                    Some(Item::Value(PickleValue::Dict(d))) => d.push((k, v)),
                    _ => return Err(PickleError::Format("SETITEM on a non-dict".into())),
                }
            }
            b'u' => {
                let items = pop_mark(&mut stack)?;
                items.iter().try_for_each(check_nesting)?;
                if items.len() % 2 != 0 {
                    return Err(PickleError::Format("odd number of SETITEMS values".into()));
                }
                match stack.last_mut() {
                    Some(Item::Value(PickleValue::Dict(d))) => {
                        let mut it = items.into_iter();
                        while let (Some(k), Some(v)) = (it.next(), it.next()) {
                            d.push((k, v));
                        }
                    }
                    _ => return Err(PickleError::Format("SETITEMS on a non-dict".into())),
                }
            }
            b'p' => {
                let key: u32 = r
                    .line()?
                    .parse()
                    .map_err(|_| PickleError::Format("bad PUT index".into()))?;
                let top = stack
                    .last()
                    .ok_or_else(|| PickleError::Format("PUT on empty stack".into()))?;
                charge(top)?;
                memo.insert(key, top.clone());
            }
            b'q' => {
                let key = r.u8()? as u32;
                let top = stack
                    .last()
                    .ok_or_else(|| PickleError::Format("BINPUT on empty stack".into()))?;
                charge(top)?;
                memo.insert(key, top.clone());
            }
            b'r' => {
                let key = u32::from_le_bytes(r.le()?);
                let top = stack
                    .last()
                    .ok_or_else(|| PickleError::Format("LONG_BINPUT on empty stack".into()))?;
                charge(top)?;
                memo.insert(key, top.clone());
            }
            0x94 => {
                let key = memo.len() as u32;
                let top = stack
                    .last()
                    .ok_or_else(|| PickleError::Format("MEMOIZE on empty stack".into()))?;
                charge(top)?;
                memo.insert(key, top.clone());
            }
            b'g' | b'h' | b'j' => {
                let key: u32 = match op {
                    b'g' => r
                        .line()?
                        .parse()
                        .map_err(|_| PickleError::Format("bad GET index".into()))?,
                    b'h' => r.u8()? as u32,
                    _ => u32::from_le_bytes(r.le()?),
                };
                let item = memo
                    .get(&key)
                    .ok_or_else(|| PickleError::Format(format!("memo key {key} missing")))?;
                charge(item)?;
                stack.push(item.clone());
            }
            b'c' => {
                let module = r.line()?.to_string();
                let name = r.line()?.to_string();
                stack.push(Item::Global(resolve_global(&module, &name)?));
            }
            0x93 => {
                let name = pop_value(&mut stack)?;
                let module = pop_value(&mut stack)?;
                match (module, name) {
                    (PickleValue::Str(m), PickleValue::Str(n)) => {
                        stack.push(Item::Global(resolve_global(&m, &n)?))
                    }
                    _ => return Err(PickleError::Format("STACK_GLOBAL needs two strings".into())),
                }
            }
            b'R' => {
                let args = pop_value(&mut stack)?;
                check_nesting(&args)?;
                let callable = match pop(&mut stack)? {
                    Item::Global(c) | Item::Value(PickleValue::Constructor(c)) => c,
                    other => return Err(PickleError::Format(format!("REDUCE on {other:?}"))),
                };
                let args = match args {
                    PickleValue::Tuple(a) => a,
                    other => {
                        return Err(PickleError::Format(format!("REDUCE arguments {other:?}")));
                    }
                };
                stack.push(reduce(callable, args)?);
            }
            0x81 => {
                let _args = pop_value(&mut stack)?;
                let cls = pop(&mut stack)?;
                return Err(PickleError::Format(format!(
                    "NEWOBJ of {cls:?} is not supported"
                )));
            }
            b'b' => {
                let state = pop_value(&mut stack)?;
                check_nesting(&state)?;
                let target = pop(&mut stack)?;
                stack.push(build(target, state)?);
            }
            _ => return Err(PickleError::UnsupportedOpcode { opcode: op, offset }),
        }
    }
    match stack.pop() {
        Some(Item::Value(v)) => Ok(v),
        Some(other) => Err(PickleError::Format(format!(
            "pickle ends with an unfinished {other:?}"
        ))),
        None => Err(PickleError::Format("empty pickle".into())),
    }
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

fn reduce(callable: Constructor, args: Vec<PickleValue>) -> Result<Item, PickleError> {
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

fn build(target: Item, state: PickleValue) -> Result<Item, PickleError> {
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

#[cfg(test)]
mod tests {
    use super::*;

    fn hex(s: &str) -> Vec<u8> {
        (0..s.len())
            .step_by(2)
            .map(|i| u8::from_str_radix(&s[i..i + 2], 16).unwrap())
            .collect()
    }

    /// `pickle.dumps({'a': [1, 2.5, 'xü', None, True, -7, 2**70], 'b': (3,),
    /// 'arr': np.arange(6, dtype='<i4').reshape(2, 3), 's': 'q"t'}, protocol=p)` for p = 0, 1.
    const PROTOCOL_0: &str = "286470300a56610a70310a286c70320a49310a6146322e350a615678fc0a70330a614e614930310a61492d370a614c313138303539313632303731373431313330333432344c0a617356620a70340a2849330a7470350a73566172720a70360a636e756d70792e5f636f72652e6d756c746961727261790a5f7265636f6e7374727563740a70370a28636e756d70790a6e6461727261790a70380a2849300a7470390a635f636f646563730a656e636f64650a7031300a2856620a7031310a566c6174696e310a7031320a747031330a527031340a747031350a527031360a2849310a2849320a49330a747031370a636e756d70790a64747970650a7031380a285669340a7031390a4930300a4930310a747032300a527032310a2849330a563c0a7032320a4e4e4e492d310a492d310a49300a747032330a624930300a6731300a28565c75303030305c75303030305c75303030305c7530303030015c75303030305c75303030305c7530303030025c75303030305c75303030305c7530303030035c75303030305c75303030305c7530303030045c75303030305c75303030305c7530303030055c75303030305c75303030305c75303030300a7032340a6731320a747032350a527032360a747032370a627356730a7032380a567122740a7032390a732e";
    const PROTOCOL_1: &str = "7d71002858010000006171015d7102284b01474004000000000000580300000078c3bc71034e4930310a4af9ffffff4c313138303539313632303731373431313330333432344c0a655801000000627104284b0374710558030000006172727106636e756d70792e5f636f72652e6d756c746961727261790a5f7265636f6e7374727563740a710728636e756d70790a6e6461727261790a7108284b00747109635f636f646563730a656e636f64650a710a28580100000062710b58060000006c6174696e31710c74710d52710e74710f527110284b01284b024b03747111636e756d70790a64747970650a7112285802000000693471134930300a4930310a747114527115284b0358010000003c71164e4e4e4affffffff4affffffff4b00747117624930300a680a2858180000000000000001000000020000000300000004000000050000007118680c74711952711a74711b62580100000073711c5803000000712274711d752e";

    #[test]
    fn text_and_binary_protocols_0_and_1() {
        for data in [PROTOCOL_0, PROTOCOL_1] {
            let v = parse_pickle(&hex(data)).unwrap();
            let PickleValue::Dict(pairs) = v else {
                panic!("dict")
            };
            let get = |k: &str| {
                &pairs
                    .iter()
                    .find(|(key, _)| *key == PickleValue::Str(k.into()))
                    .unwrap()
                    .1
            };
            assert_eq!(
                get("a"),
                &PickleValue::List(vec![
                    PickleValue::Int(1),
                    PickleValue::Float(2.5),
                    PickleValue::Str("xü".into()),
                    PickleValue::None,
                    PickleValue::Bool(true),
                    PickleValue::Int(-7),
                    PickleValue::Int(1 << 70),
                ])
            );
            assert_eq!(get("b"), &PickleValue::Tuple(vec![PickleValue::Int(3)]));
            assert_eq!(get("s"), &PickleValue::Str("q\"t".into()));
            let PickleValue::Array(a) = get("arr") else {
                panic!("array")
            };
            assert_eq!(a.shape, vec![2, 3]);
            assert_eq!(a.data, ArrayData::Int(vec![0, 1, 2, 3, 4, 5]));
        }
    }

    #[test]
    fn fortran_order_and_half_floats() {
        assert_eq!(
            fortran_to_c(vec![0, 3, 1, 4, 2, 5], &[2, 3]),
            vec![0, 1, 2, 3, 4, 5]
        );
        assert_eq!(f16_to_f64(0x3c00), 1.0);
        assert_eq!(f16_to_f64(0xc000), -2.0);
        assert_eq!(long_from_le(&[0xff]).unwrap(), -1);
        assert_eq!(long_from_le(&[0x00, 0x01]).unwrap(), 256);
    }
}
