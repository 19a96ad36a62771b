//! The test pickle writer, and hostile NOCS labels, results and pickles.

use super::*;

/// The Python values the test pickles are made of.
pub(crate) enum Py {
    Int(i128),
    List(Vec<Py>),
    /// A numpy array via `numpy._core.numeric._frombuffer(bytes, dtype, shape, order)`.
    Array {
        dtype: &'static str,
        shape: Vec<i128>,
        bytes: Vec<u8>,
        order: &'static str,
    },
    Dict(Vec<(&'static str, Py)>),
}

pub(crate) fn f64_array(values: &[f64], shape: &[i128]) -> Py {
    Py::Array {
        dtype: "<f8",
        shape: shape.to_vec(),
        bytes: values.iter().flat_map(|v| v.to_le_bytes()).collect(),
        order: "C",
    }
}

pub(crate) fn i64_array(values: &[i64]) -> Py {
    Py::Array {
        dtype: "<i8",
        shape: vec![values.len() as i128],
        bytes: values.iter().flat_map(|v| v.to_le_bytes()).collect(),
        order: "C",
    }
}

pub(crate) fn emit(v: &Py, out: &mut Vec<u8>) {
    let text = |s: &str, out: &mut Vec<u8>| {
        out.push(b'X');
        out.extend((s.len() as u32).to_le_bytes());
        out.extend(s.as_bytes());
    };
    match v {
        Py::Int(i) => {
            // LONG1: little-endian two's complement.
            let bytes = i.to_le_bytes();
            out.extend([0x8a, 16]);
            out.extend(bytes);
        }
        Py::List(items) => {
            out.extend(b"](");
            for i in items {
                emit(i, out);
            }
            out.push(b'e');
        }
        Py::Array {
            dtype,
            shape,
            bytes,
            order,
        } => {
            out.extend(b"cnumpy._core.numeric\n_frombuffer\n(");
            out.push(b'B');
            out.extend((bytes.len() as u32).to_le_bytes());
            out.extend(bytes);
            out.extend(b"cnumpy\ndtype\n(");
            text(dtype, out);
            out.extend(b"tR(");
            for d in shape {
                emit(&Py::Int(*d), out);
            }
            out.push(b't');
            text(order, out);
            out.extend(b"tR");
        }
        Py::Dict(pairs) => {
            out.extend(b"}(");
            for (k, v) in pairs {
                text(k, out);
                emit(v, out);
            }
            out.push(b'u');
        }
    }
}

pub(crate) fn pickle(v: &Py) -> Vec<u8> {
    let mut out = vec![0x80, 2];
    emit(v, &mut out);
    out.push(b'.');
    out
}

// ------------------------------------------------------------------ NOCS fixtures

/// A NOCS label of the fixture's frame 0 (three objects, instance ids 1–3 of its meta file),
/// with `edit` applied to the fields.
pub(crate) fn nocs_label(edit: impl FnOnce(&mut Vec<(&'static str, Py)>)) -> Vec<u8> {
    let eye: Vec<f64> = (0..3)
        .flat_map(|_| [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0])
        .collect();
    let mut fields = vec![
        ("class_ids", i64_array(&[4, 3, 5])),
        (
            "instance_ids",
            Py::List(vec![Py::Int(1), Py::Int(2), Py::Int(3)]),
        ),
        ("rotations", f64_array(&eye, &[3, 3, 3])),
        (
            "translations",
            f64_array(&[0.0, 0.0, 0.6, 0.1, 0.0, 0.7, -0.1, 0.0, 0.8], &[3, 3]),
        ),
        ("scales", f64_array(&[0.2, 0.2, 0.3], &[3])),
        ("size", f64_array(&[0.5; 9], &[3, 3])),
        (
            "bboxes",
            i64_array(&[10, 10, 50, 50, 20, 20, 60, 60, 5, 5, 40, 40]),
        ),
        ("handle_visibility", i64_array(&[1, 1, 1])),
    ];
    edit(&mut fields);
    pickle(&Py::Dict(fields))
}

pub(crate) fn set(fields: &mut [(&'static str, Py)], key: &str, value: Py) {
    fields.iter_mut().find(|(k, _)| *k == key).unwrap().1 = value;
}

pub(crate) fn load_frame_0(root: &Path) -> Result<FrameRecord, DataError> {
    let ds = NocsDataset::open(root, NocsSource::Real, "test").unwrap();
    let id = ds.frames()[0].clone();
    ds.load(&id)
}

pub(crate) fn label_path(root: &Path) -> PathBuf {
    root.join("Real/test/scene_1/0000_label.pkl")
}

#[test]
fn the_pickle_writer_makes_a_label_the_reader_accepts() {
    let dir = nocs_copy();
    std::fs::write(label_path(dir.path()), nocs_label(|_| {})).unwrap();
    let frame = load_frame_0(dir.path()).unwrap();
    assert_eq!(frame.objects.len(), 3);
    assert_eq!(frame.objects[1].bbox, Some([20, 20, 60, 60]));
}

#[test]
fn nocs_label_with_short_bboxes_is_named_in_data_check() {
    let dir = nocs_copy();
    let label = nocs_label(|f| set(f, "bboxes", i64_array(&[10, 10, 20, 20, 5, 5])));
    std::fs::write(label_path(dir.path()), label).unwrap();
    let out = opt(&[
        "data",
        "check",
        "--format",
        "nocs-real",
        "--root",
        dir.path().to_str().unwrap(),
        "--split",
        "test",
    ]);
    assert_clear_failure(
        &out,
        &["0000_label.pkl", "'bboxes' has 6 values, expected 12"],
    );
}

#[test]
fn nocs_labels_with_unusable_poses_or_ids_are_refused() {
    let dir = nocs_copy();
    let cases: Vec<(Vec<u8>, &str)> = vec![
        (
            nocs_label(|f| {
                let mut t = vec![0.0, 0.0, 0.6, 0.1, 0.0, 0.7, -0.1, 0.0, 0.8];
                t[2] = 1e300;
                set(f, "translations", f64_array(&t, &[3, 3]));
            }),
            "translation",
        ),
        (
            nocs_label(|f| set(f, "rotations", f64_array(&[0.0; 27], &[3, 3, 3]))),
            "not a rotation matrix",
        ),
        (
            nocs_label(|f| {
                let mut r: Vec<f64> = (0..3)
                    .flat_map(|_| [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0])
                    .collect();
                r[0] = f64::NAN;
                set(f, "rotations", f64_array(&r, &[3, 3, 3]));
            }),
            "non-finite",
        ),
        (
            nocs_label(|f| set(f, "scales", f64_array(&[0.2, -0.2, 0.3], &[3]))),
            "size",
        ),
        (
            nocs_label(|f| {
                set(
                    f,
                    "instance_ids",
                    Py::List(vec![Py::Int(1), Py::Int((1 << 32) + 2), Py::Int(3)]),
                )
            }),
            "not an id in 0..2³²",
        ),
        (
            nocs_label(|f| set(f, "handle_visibility", i64_array(&[]))),
            "'handle_visibility' has 0 values, expected 3",
        ),
        (
            nocs_label(|f| set(f, "class_ids", i64_array(&[1, 99, 3]))),
            "'class_ids' value 99 is not a NOCS category",
        ),
    ];
    for (bytes, needle) in cases {
        std::fs::write(label_path(dir.path()), bytes).unwrap();
        let err = load_frame_0(dir.path()).expect_err(needle).to_string();
        assert!(
            err.contains("0000_label.pkl") && err.contains(needle),
            "{needle}: {err}"
        );
    }
}

#[test]
fn nocs_results_pickle_with_empty_handle_visibility_is_named() {
    let dir = nocs_copy();
    std::fs::remove_file(label_path(dir.path())).unwrap();
    let mut rts = Vec::new();
    for z in [0.6, 0.7, 0.8] {
        rts.extend([
            0.2, 0.0, 0.0, 0.0, 0.0, 0.2, 0.0, 0.0, 0.0, 0.0, 0.2, z, 0.0, 0.0, 0.0, 1.0,
        ]);
    }
    let results = pickle(&Py::Dict(vec![
        ("gt_class_ids", i64_array(&[4, 3, 5])),
        ("gt_RTs", f64_array(&rts, &[3, 4, 4])),
        ("gt_scales", f64_array(&[0.5; 9], &[3, 3])),
        ("gt_bboxes", i64_array(&[0; 12])),
        ("gt_handle_visibility", i64_array(&[])),
    ]));
    let path = dir
        .path()
        .join("gts/real_test/results_real_test_scene_1_0000.pkl");
    std::fs::write(&path, results).unwrap();
    let err = load_frame_0(dir.path()).unwrap_err().to_string();
    assert!(
        err.contains("results_real_test_scene_1_0000.pkl")
            && err.contains("'gt_handle_visibility' has 0 values, expected 3"),
        "{err}"
    );
}

// ------------------------------------------------------------------ pickles

#[test]
fn hostile_pickles_are_errors_not_crashes() {
    let cases: Vec<(&str, Vec<u8>)> = vec![
        // BINUNICODE8 announcing ~2⁶⁴ bytes.
        ("huge length", {
            let mut p = vec![0x80, 4, 0x8d];
            p.extend(u64::MAX.to_le_bytes());
            p
        }),
        // A dtype whose kind is a multi-byte character.
        (
            "non-ASCII dtype",
            pickle(&Py::Array {
                dtype: "é8",
                shape: vec![1],
                bytes: vec![0; 8],
                order: "C",
            }),
        ),
        // A Fortran-order array whose element count overflows.
        (
            "overflowing shape",
            pickle(&Py::Array {
                dtype: "<f8",
                shape: vec![(1 << 63) + 1, 2],
                bytes: vec![0; 16],
                order: "F",
            }),
        ),
        // 100 bytes that double a list 40 times through DUP + APPEND.
        ("DUP bomb", {
            let mut p = vec![0x80, 2, b']'];
            for _ in 0..40 {
                p.extend(b"2a");
            }
            p.push(b'.');
            p
        }),
        // A million nested lists.
        ("deep nesting", {
            let mut p = vec![0x80, 2];
            p.extend(std::iter::repeat_n(b']', 1_000_000));
            p.extend(std::iter::repeat_n(b'a', 999_999));
            p.push(b'.');
            p
        }),
    ];
    for (what, bytes) in cases {
        let started = std::time::Instant::now();
        let result = parse_pickle(&bytes);
        assert!(result.is_err(), "{what}: accepted");
        assert!(
            started.elapsed().as_secs_f64() < 10.0,
            "{what}: took {:?}",
            started.elapsed()
        );
    }
}

#[test]
fn a_hostile_pickle_inside_a_dataset_names_its_file() {
    let dir = nocs_copy();
    let mut p = vec![0x80, 2];
    p.extend(std::iter::repeat_n(b']', 200_000));
    p.extend(std::iter::repeat_n(b'a', 199_999));
    p.push(b'.');
    std::fs::write(label_path(dir.path()), p).unwrap();
    let err = load_frame_0(dir.path()).unwrap_err().to_string();
    assert!(
        err.contains("0000_label.pkl") && err.contains("nested deeper"),
        "{err}"
    );
}
