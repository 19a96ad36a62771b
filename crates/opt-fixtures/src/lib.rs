//! Test support for the parity tests: where the fixtures are, which cases a folder holds, and
//! their tensors as plain vectors or Burn tensors.
//!
//! The fixture root is `$OPT_FIXTURES`, or the repository's own `fixtures/` (so a fresh clone
//! runs its tests with nothing beside it). Parity tests discover every case in a folder and take
//! every size from the fixture files, so they run unchanged on other cases of the same layout
//! (fixtures/README.md). A missing fixture is a test failure with the path in the message, never
//! a silent skip.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use burn::tensor::{Bool, Device, Int, Tensor, TensorData};
use safetensors::{Dtype, SafeTensors};

/// The backend a test runs on: `$OPT_DEVICE` (`flex`, the default; `wgpu`, `vulkan`, `cuda` when
/// the test build has the feature of that name). An unknown or absent backend fails the test.
pub fn backend() -> &'static str {
    static NAME: OnceLock<String> = OnceLock::new();
    NAME.get_or_init(|| {
        let name = std::env::var("OPT_DEVICE").unwrap_or_else(|_| "flex".into());
        let name = name.to_ascii_lowercase();
        let compiled = ["flex", "wgpu", "vulkan", "cuda"];
        assert!(
            compiled.contains(&name.as_str()),
            "OPT_DEVICE={name}: the tests run on one of {compiled:?}"
        );
        name
    })
}

/// The device of [`backend`], without autodiff.
pub fn device() -> Device {
    match backend() {
        #[cfg(feature = "wgpu")]
        "wgpu" => Device::wgpu(Default::default()),
        #[cfg(feature = "vulkan")]
        "vulkan" => Device::vulkan(Default::default()),
        #[cfg(feature = "cuda")]
        "cuda" => Device::cuda(0),
        "flex" => Device::flex(),
        other => panic!(
            "OPT_DEVICE={other}: this test build lacks that backend (build the tests with \
             `--features {other}`)"
        ),
    }
}

/// How much looser than on flex a comparison with the reference may be on [`backend`].
///
/// Flex sums in the reference's order closely enough that the tests' own tolerances hold. The
/// CubeCL backends tile reductions and matrix products differently and evaluate `exp`/`erf`
/// with the device's own approximations, so the f32 round-off of a deep forward is about an
/// order of magnitude larger (measured on the software Vulkan device: docs/architecture.md).
pub fn tolerance_factor() -> f32 {
    match backend() {
        "flex" => 1.0,
        _ => 20.0,
    }
}

/// The fixture root: `$OPT_FIXTURES`, or the `fixtures/` of the repository the test runs in.
///
/// The repository is found at run time, from the package folder cargo runs the test in
/// (`CARGO_MANIFEST_DIR` of the test's package, else the working directory) upwards: a path
/// compiled into this crate would name whichever checkout built it first when several checkouts
/// share one target directory.
pub fn root() -> PathBuf {
    if let Some(dir) = std::env::var_os("OPT_FIXTURES") {
        return PathBuf::from(dir);
    }
    let start = std::env::var_os("CARGO_MANIFEST_DIR")
        .map(PathBuf::from)
        .or_else(|| std::env::current_dir().ok());
    start
        .iter()
        .flat_map(|dir| dir.ancestors())
        .map(|dir| dir.join("fixtures"))
        .find(|dir| dir.join("README.md").is_file())
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fixtures"))
}

/// A folder under the root, which must exist.
pub fn folder(name: &str) -> PathBuf {
    let dir = root().join(name);
    assert!(
        dir.is_dir(),
        "fixture folder {} does not exist (set OPT_FIXTURES to the fixture root)",
        dir.display()
    );
    dir
}

/// Every case folder of the root whose name starts with `prefix` (e.g. `sonata-`) and that holds
/// an `io.safetensors`, sorted; fails when there is none.
pub fn case_folders(prefix: &str) -> Vec<PathBuf> {
    let root = root();
    let mut found: Vec<PathBuf> = std::fs::read_dir(&root)
        .unwrap_or_else(|e| panic!("cannot list {}: {e}", root.display()))
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.is_dir()
                && p.file_name()
                    .and_then(|n| n.to_str())
                    .is_some_and(|n| n.starts_with(prefix))
                && p.join("io.safetensors").is_file()
        })
        .collect();
    found.sort();
    assert!(
        !found.is_empty(),
        "no {prefix}* case folder in {}",
        root.display()
    );
    found
}

/// Every case `<name><suffix>` in a fixture folder, sorted by name; fails when there is none.
pub fn cases(folder_name: &str, suffix: &str) -> Vec<(String, PathBuf)> {
    let dir = folder(folder_name);
    let mut found: Vec<(String, PathBuf)> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("cannot list {}: {e}", dir.display()))
        .filter_map(|entry| {
            let path = entry.ok()?.path();
            let name = path
                .file_name()?
                .to_str()?
                .strip_suffix(suffix)?
                .to_string();
            Some((name, path))
        })
        .collect();
    found.sort();
    assert!(
        !found.is_empty(),
        "no '*{suffix}' case in {}",
        dir.display()
    );
    found
}

/// Element data of one stored tensor.
#[derive(Debug, Clone, PartialEq)]
pub enum Values {
    F32(Vec<f32>),
    F64(Vec<f64>),
    I64(Vec<i64>),
    I32(Vec<i32>),
    U8(Vec<u8>),
    Bool(Vec<bool>),
}

/// One stored tensor.
#[derive(Debug, Clone, PartialEq)]
pub struct Stored {
    pub shape: Vec<usize>,
    pub values: Values,
}

/// The tensors of one `.safetensors` file, by key.
#[derive(Debug, Clone)]
pub struct TensorFile {
    pub path: PathBuf,
    pub tensors: BTreeMap<String, Stored>,
}

impl TensorFile {
    /// Reads every tensor of a safetensors file (f32, i64, i32, bool).
    pub fn open(path: &Path) -> Self {
        let bytes = std::fs::read(path)
            .unwrap_or_else(|e| panic!("cannot read fixture {}: {e}", path.display()));
        let st = SafeTensors::deserialize(&bytes)
            .unwrap_or_else(|e| panic!("{} is not safetensors: {e}", path.display()));
        let mut tensors = BTreeMap::new();
        for (name, view) in st.tensors() {
            let data = view.data();
            let values = match view.dtype() {
                Dtype::F32 => Values::F32(
                    data.chunks_exact(4)
                        .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
                        .collect(),
                ),
                Dtype::F64 => Values::F64(
                    data.chunks_exact(8)
                        .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
                        .collect(),
                ),
                Dtype::I64 => Values::I64(
                    data.chunks_exact(8)
                        .map(|c| i64::from_le_bytes(c.try_into().unwrap()))
                        .collect(),
                ),
                Dtype::I32 => Values::I32(
                    data.chunks_exact(4)
                        .map(|c| i32::from_le_bytes(c.try_into().unwrap()))
                        .collect(),
                ),
                Dtype::U8 => Values::U8(data.to_vec()),
                Dtype::BOOL => Values::Bool(data.iter().map(|b| *b != 0).collect()),
                other => panic!(
                    "{}: tensor {name} has unsupported dtype {other:?}",
                    path.display()
                ),
            };
            tensors.insert(
                name,
                Stored {
                    shape: view.shape().to_vec(),
                    values,
                },
            );
        }
        Self {
            path: path.to_path_buf(),
            tensors,
        }
    }

    fn get(&self, key: &str) -> &Stored {
        self.tensors
            .get(key)
            .unwrap_or_else(|| panic!("{} has no tensor '{key}'", self.path.display()))
    }

    /// Whether a key exists.
    pub fn has(&self, key: &str) -> bool {
        self.tensors.contains_key(key)
    }

    /// Shape of a tensor.
    pub fn shape(&self, key: &str) -> Vec<usize> {
        self.get(key).shape.clone()
    }

    /// A float tensor's values.
    pub fn f32(&self, key: &str) -> Vec<f32> {
        match &self.get(key).values {
            Values::F32(v) => v.clone(),
            other => panic!(
                "{}: '{key}' is not float32 ({other:?})",
                self.path.display()
            ),
        }
    }

    /// A float tensor's values (f64 or f32) as f64.
    pub fn f64(&self, key: &str) -> Vec<f64> {
        match &self.get(key).values {
            Values::F64(v) => v.clone(),
            Values::F32(v) => v.iter().map(|x| f64::from(*x)).collect(),
            other => panic!(
                "{}: '{key}' is not a float tensor ({other:?})",
                self.path.display()
            ),
        }
    }

    /// An integer tensor's values (i64 or i32) as i64.
    pub fn i64(&self, key: &str) -> Vec<i64> {
        match &self.get(key).values {
            Values::I64(v) => v.clone(),
            Values::I32(v) => v.iter().map(|x| *x as i64).collect(),
            Values::U8(v) => v.iter().map(|x| i64::from(*x)).collect(),
            other => panic!(
                "{}: '{key}' is not an integer tensor ({other:?})",
                self.path.display()
            ),
        }
    }

    /// Shape of a tensor whose rank must be `D`.
    fn shape_of_rank<const D: usize>(&self, key: &str) -> Vec<usize> {
        let shape = self.shape(key);
        assert_eq!(
            shape.len(),
            D,
            "{}: '{key}' has rank {}, expected {D}",
            self.path.display(),
            shape.len()
        );
        shape
    }

    /// A float tensor on a device; its rank must be `D`.
    pub fn tensor<const D: usize>(&self, key: &str, device: &Device) -> Tensor<D> {
        let shape = self.shape_of_rank::<D>(key);
        Tensor::from_data(TensorData::new(self.f32(key), shape), device)
    }

    /// An integer tensor on a device; its rank must be `D`.
    pub fn int_tensor<const D: usize>(&self, key: &str, device: &Device) -> Tensor<D, Int> {
        let shape = self.shape_of_rank::<D>(key);
        Tensor::from_data(TensorData::new(self.i64(key), shape), device)
    }

    /// A bool tensor on a device.
    pub fn bool_tensor<const D: usize>(&self, key: &str, device: &Device) -> Tensor<D, Bool> {
        let stored = self.get(key);
        let Values::Bool(v) = &stored.values else {
            panic!("{}: '{key}' is not bool", self.path.display())
        };
        Tensor::from_data(TensorData::new(v.clone(), stored.shape.clone()), device)
    }
}

/// The JSON description beside a case.
pub fn json(path: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(path)
        .unwrap_or_else(|e| panic!("cannot read {}: {e}", path.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{} is not JSON: {e}", path.display()))
}

/// The `name → shape` map of a key listing's JSON object (`{"name": [d0, d1, …], …}`, as the
/// `*-state-dict-keys.json` fixtures store it).
pub fn shape_map(listing: &serde_json::Value) -> BTreeMap<String, Vec<usize>> {
    listing
        .as_object()
        .expect("a JSON object of tensor shapes")
        .iter()
        .map(|(k, v)| {
            let shape = v
                .as_array()
                .unwrap_or_else(|| panic!("'{k}': not a shape list"))
                .iter()
                .map(|d| d.as_u64().expect("a dimension") as usize)
                .collect();
            (k.clone(), shape)
        })
        .collect()
}

/// Float values of a tensor, for comparisons.
pub fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data()
        .convert::<f32>()
        .try_to_vec::<f32>()
        .expect("float tensor data")
}

/// Asserts `|got − want| ≤ atol + rtol·|want|` elementwise, naming the case and the worst entry.
/// Both tolerances are scaled by [`tolerance_factor`] for the backend under test.
pub fn assert_close(what: &str, got: &[f32], want: &[f32], atol: f32, rtol: f32) {
    let (atol, rtol) = (atol * tolerance_factor(), rtol * tolerance_factor());
    assert_eq!(
        got.len(),
        want.len(),
        "{what}: {} values, expected {}",
        got.len(),
        want.len()
    );
    let mut worst: Option<(usize, f32)> = None;
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        let excess = (g - w).abs() - (atol + rtol * w.abs());
        if (excess > 0.0 || excess.is_nan())
            && worst.is_none_or(|(_, e)| excess > e || excess.is_nan())
        {
            worst = Some((i, excess));
        }
    }
    if let Some((i, _)) = worst {
        panic!(
            "{what}: entry {i} is {} but the reference has {} (atol {atol}, rtol {rtol})",
            got[i], want[i]
        );
    }
}

/// One fixture case: its name, its JSON description and its tensors.
pub struct Case {
    pub name: String,
    pub meta: serde_json::Value,
    pub io: TensorFile,
}

/// Every `<name>.json` + `<name>.io.safetensors` case of a folder whose name starts with
/// `prefix`; fails when there is none.
pub fn cases_with_prefix(folder_name: &str, prefix: &str) -> Vec<Case> {
    let found: Vec<Case> = cases(folder_name, ".json")
        .into_iter()
        .filter(|(name, _)| name.starts_with(prefix))
        .map(|(name, path)| {
            let io = TensorFile::open(&path.with_file_name(format!("{name}.io.safetensors")));
            Case {
                meta: json(&path),
                io,
                name,
            }
        })
        .collect();
    assert!(
        !found.is_empty(),
        "no '{prefix}*' case in fixture folder {folder_name}"
    );
    found
}

/// The gradient rule of the loss fixtures: `|got − want| ≤ 1e-4 · max|want|` (floor 1e-8).
/// `got = None` (no gradient reached the input) counts as zeros.
pub fn assert_grad_close(what: &str, got: Option<Vec<f32>>, want: &[f32]) {
    let got = got.unwrap_or_else(|| vec![0.0; want.len()]);
    let scale = want.iter().fold(0.0f32, |m, v| m.max(v.abs())).max(1e-8);
    assert_close(what, &got, want, 1e-4 * scale, 0.0);
}

/// Maximum of `|got − want|` divided by `max(1, max|want|)`: the figure the model parity tests
/// print and bound (outputs in pixels or scene units are compared relative to their size).
pub fn max_rel_diff(got: &[f32], want: &[f32]) -> f32 {
    assert_eq!(
        got.len(),
        want.len(),
        "{} values, expected {}",
        got.len(),
        want.len()
    );
    let scale = want.iter().fold(1.0f32, |m, v| m.max(v.abs()));
    got.iter()
        .zip(want)
        .fold(0.0f32, |m, (a, b)| m.max((a - b).abs()))
        / scale
}
