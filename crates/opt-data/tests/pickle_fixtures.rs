//! The pickle reader against every file of fixtures/pickle: each decodes to exactly its
//! `.expected.json` (README there: arrays, dicts, tuples, lists, bytes, numpy scalars), and
//! pickles that would run code or are cut short fail with an error naming the problem.

use opt_data::pickle::{ArrayData, PickleError, PickleValue, parse_pickle, read_pickle};
use serde_json::{Value, json};

/// The fixture's JSON form of a decoded value.
fn to_json(v: &PickleValue) -> Value {
    match v {
        PickleValue::None => Value::Null,
        PickleValue::Bool(b) => json!(b),
        PickleValue::Int(i) => match i64::try_from(*i) {
            Ok(x) => json!(x),
            Err(_) => json!(*i as f64),
        },
        PickleValue::Float(f) => json!(f),
        PickleValue::Str(s) => json!(s),
        PickleValue::Bytes(b) => json!({ "bytes": b }),
        PickleValue::List(items) => {
            json!({ "list": items.iter().map(to_json).collect::<Vec<_>>() })
        }
        PickleValue::Tuple(items) => {
            json!({ "tuple": items.iter().map(to_json).collect::<Vec<_>>() })
        }
        PickleValue::Set(items) => json!({ "set": items.iter().map(to_json).collect::<Vec<_>>() }),
        PickleValue::Dict(pairs) => json!({
            "dict": pairs.iter().map(|(k, v)| json!([to_json(k), to_json(v)])).collect::<Vec<_>>()
        }),
        PickleValue::Array(a) => json!({
            "ndarray": true,
            "dtype": a.dtype.descr(),
            "shape": a.shape,
            "data": data_json(&a.data),
        }),
        PickleValue::Scalar(dtype, data) => json!({
            "scalar": data_json(data).as_array().and_then(|v| v.first().cloned()).unwrap_or(Value::Null),
            "dtype": dtype.descr(),
        }),
        PickleValue::DType(d) => json!({ "dtype": d.descr() }),
        PickleValue::Constructor(c) => json!({ "constructor": format!("{c:?}") }),
    }
}

fn data_json(d: &ArrayData) -> Value {
    match d {
        ArrayData::Float(v) => json!(v),
        ArrayData::Int(v) => json!(v),
        ArrayData::UInt(v) => json!(v),
        ArrayData::Bool(v) => json!(v),
        ArrayData::Complex(v) => json!(v.iter().map(|(a, b)| json!([a, b])).collect::<Vec<_>>()),
        ArrayData::Object(v) => json!(v.iter().map(to_json).collect::<Vec<_>>()),
    }
}

/// Structural equality with numbers compared by value (integers may be stored as floats).
fn same(got: &Value, want: &Value, path: &str) {
    match (got, want) {
        (Value::Number(a), Value::Number(b)) => {
            let (x, y) = (a.as_f64().unwrap(), b.as_f64().unwrap());
            assert!(x == y || (x.is_nan() && y.is_nan()), "{path}: {x} vs {y}");
        }
        (Value::Array(a), Value::Array(b)) => {
            assert_eq!(a.len(), b.len(), "{path}: length");
            for (i, (x, y)) in a.iter().zip(b).enumerate() {
                same(x, y, &format!("{path}[{i}]"));
            }
        }
        (Value::Object(a), Value::Object(b)) => {
            let mut ka: Vec<_> = a.keys().collect();
            let mut kb: Vec<_> = b.keys().collect();
            ka.sort();
            kb.sort();
            assert_eq!(ka, kb, "{path}: keys");
            for k in ka {
                same(&a[k], &b[k], &format!("{path}.{k}"));
            }
        }
        (a, b) => assert_eq!(a, b, "{path}"),
    }
}

#[test]
fn every_fixture_pickle_decodes_to_its_expected_json() {
    let cases = opt_fixtures::cases("pickle", ".pkl");
    assert!(cases.len() >= 5);
    for (name, path) in cases {
        let value = read_pickle(&path).unwrap_or_else(|e| panic!("{e}"));
        let expected = opt_fixtures::json(&path.with_file_name(format!("{name}.expected.json")));
        same(&to_json(&value), &expected, &name);
    }
}

#[test]
fn code_running_and_broken_pickles_are_errors() {
    // pickle.dumps(os.system) at protocol 2: a global outside the numpy constructors.
    let evil = b"\x80\x02cposix\nsystem\nq\x00.";
    match parse_pickle(evil) {
        Err(PickleError::ForbiddenGlobal { module, name }) => {
            assert_eq!((module.as_str(), name.as_str()), ("posix", "system"))
        }
        other => panic!("{other:?}"),
    }
    let (_, path) = opt_fixtures::cases("pickle", ".pkl").remove(0);
    let bytes = std::fs::read(&path).unwrap();
    let cut = &bytes[..bytes.len() / 2];
    assert!(matches!(
        parse_pickle(cut),
        Err(PickleError::Truncated(_)) | Err(PickleError::Format(_))
    ));
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("label.pkl");
    std::fs::write(&bad, cut).unwrap();
    let message = read_pickle(&bad).unwrap_err().to_string();
    assert!(message.contains("label.pkl"), "{message}");
}
