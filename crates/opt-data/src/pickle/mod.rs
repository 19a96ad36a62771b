//! A Python pickle reader (protocols 0–5) for the ground-truth files of the datasets: plain
//! Python values and numpy arrays/scalars into a [`PickleValue`] tree, **executing nothing**.
//!
//! The only globals accepted are the constructors numpy and CPython use to pickle arrays,
//! dtypes, scalars and bytes (`numpy.core.multiarray._reconstruct` and numpy 2's
//! `numpy._core.multiarray._reconstruct`, `numpy.ndarray`, `numpy.dtype`, `…multiarray.scalar`,
//! `numpy._core.numeric._frombuffer`, `_codecs.encode` with latin-1, `bytes`/`bytearray`); any
//! other global is an error naming it. Arrays of every numeric dtype, both byte orders and
//! Fortran order are decoded into C-order values.

mod machine;
mod numpy;

use std::path::Path;

use thiserror::Error;

pub use machine::{MAX_NESTING, parse_pickle};
pub use numpy::Constructor;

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

impl PickleValue {
    /// The value under the text key `key` of a dict; `None` for a missing key or a non-dict.
    pub fn get(&self, key: &str) -> Option<&PickleValue> {
        match self {
            PickleValue::Dict(pairs) => pairs
                .iter()
                .find(|(k, _)| matches!(k, PickleValue::Str(s) if s == key))
                .map(|(_, v)| v),
            _ => None,
        }
    }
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

#[cfg(test)]
mod tests {
    use super::machine::long_from_le;
    use super::numpy::{f16_to_f64, fortran_to_c};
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
