//! The one place that names Burn backends: which were compiled in, and which `Device` a run uses.

use anyhow::{Result, bail};
use burn::tensor::Device;

/// Backends compiled into this binary, in the order a run prefers them (GPUs first).
pub fn compiled_backends() -> Vec<&'static str> {
    let mut names = Vec::new();
    if cfg!(feature = "cuda") {
        names.push("cuda");
    }
    if cfg!(feature = "vulkan") {
        names.push("vulkan");
    }
    if cfg!(feature = "wgpu") {
        names.push("wgpu");
    }
    if cfg!(feature = "cpu") {
        names.push("cpu");
    }
    if cfg!(feature = "flex") {
        names.push("flex");
    }
    if cfg!(feature = "ndarray") {
        names.push("ndarray");
    }
    names
}

/// The backend a run uses when none is named: the first of [`compiled_backends`], except that
/// a wgpu/Vulkan backend whose device is no card — a software rasterizer such as Mesa's
/// llvmpipe, which runs the shaders on the CPU 10–20× slower than flex — gives way to flex, with
/// a note on stderr. `None` when no backend was compiled in.
pub fn default_backend() -> Option<&'static str> {
    let compiled = compiled_backends();
    let first = *compiled.first()?;
    #[cfg(any(feature = "wgpu", feature = "vulkan"))]
    if matches!(first, "wgpu" | "vulkan")
        && compiled.contains(&"flex")
        && let Some(identity) = device_for(first).identity()
        && identity.physical.is_none()
    {
        eprintln!(
            "note: {first}'s device is {}, a software device that runs on the CPU, not a \
             GPU: using flex (--device {first} runs there anyway)",
            identity.name
        );
        return Some("flex");
    }
    Some(first)
}

/// The device for a backend name (`flex`, `ndarray`, `cpu`, `wgpu`, `vulkan`, `cuda`), or the
/// [`default_backend`] when `name` is `None`. A name that is unknown or not compiled in is an
/// error that lists what is available, never a panic.
pub fn select_device(name: Option<&str>) -> Result<Device> {
    let compiled = compiled_backends();
    let Some(name) = name.map(str::to_ascii_lowercase) else {
        return match default_backend() {
            Some(first) => select_device(Some(first)),
            None => bail!(
                "this binary was built without any backend; rebuild with --features flex (or wgpu, cuda, ...)"
            ),
        };
    };
    if !compiled.contains(&name.as_str()) {
        let known = ["flex", "ndarray", "cpu", "wgpu", "vulkan", "cuda"];
        if known.contains(&name.as_str()) {
            bail!(
                "backend '{name}' is not compiled into this binary (compiled: {}); rebuild with `--features {name}`",
                compiled.join(", ")
            );
        }
        bail!(
            "unknown backend '{name}' (known: {}; compiled: {})",
            known.join(", "),
            compiled.join(", ")
        );
    }
    Ok(device_for(&name))
}

#[allow(unreachable_code, unused_variables)]
fn device_for(name: &str) -> Device {
    match name {
        #[cfg(feature = "flex")]
        "flex" => Device::flex(),
        #[cfg(feature = "ndarray")]
        "ndarray" => Device::ndarray(),
        #[cfg(feature = "cpu")]
        "cpu" => Device::cpu(),
        #[cfg(feature = "wgpu")]
        "wgpu" => Device::wgpu(Default::default()),
        #[cfg(feature = "vulkan")]
        "vulkan" => Device::vulkan(Default::default()),
        #[cfg(feature = "cuda")]
        "cuda" => Device::cuda(0),
        other => unreachable!("select_device checked that '{other}' is compiled in"),
    }
}

/// The device for training: as [`select_device`], but refusing backends that cannot
/// differentiate OPT-Pose.
pub fn select_training_device(name: Option<&str>) -> Result<Device> {
    let chosen = name
        .map(str::to_ascii_lowercase)
        .or_else(|| default_backend().map(str::to_string));
    let device = select_device(chosen.as_deref())?;
    if chosen.as_deref() == Some("ndarray") {
        bail!(
            "backend 'ndarray' is not a training backend here (deprecated in Burn 0.22, and no \
             training test runs on it); train with --device flex (or a GPU backend)"
        );
    }
    Ok(device)
}

/// The training device of a rank that drives local device `index` (the rank's place on its
/// node): GPU backends give their device `index`; the CPU backends have one device, which
/// every rank of a node shares (each rank then wants its own cores: `RAYON_NUM_THREADS`).
#[allow(unreachable_code, unused_variables)]
pub fn select_training_device_at(name: Option<&str>, index: usize) -> Result<Device> {
    let chosen = name
        .map(str::to_ascii_lowercase)
        .or_else(|| default_backend().map(str::to_string))
        .unwrap_or_default();
    let first = select_training_device((!chosen.is_empty()).then_some(chosen.as_str()))?;
    if index == 0 {
        return Ok(first);
    }
    Ok(match chosen.as_str() {
        #[cfg(feature = "cuda")]
        "cuda" => Device::cuda(index),
        #[cfg(feature = "wgpu")]
        "wgpu" => Device::wgpu(burn::tensor::DeviceKind::DiscreteGpu(index)),
        #[cfg(feature = "vulkan")]
        "vulkan" => Device::vulkan(burn::tensor::DeviceKind::DiscreteGpu(index)),
        _ => first,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_default_backend_is_a_gpu_only_when_the_device_is_a_card() {
        let compiled = compiled_backends();
        let chosen = default_backend().expect("a backend");
        #[cfg(any(feature = "wgpu", feature = "vulkan"))]
        if let first @ ("wgpu" | "vulkan") = compiled[0] {
            let card = device_for(first)
                .identity()
                .is_none_or(|identity| identity.physical.is_some());
            assert_eq!(chosen, if card { first } else { "flex" });
            return;
        }
        assert_eq!(chosen, compiled[0]);
    }

    #[test]
    fn an_unknown_or_missing_backend_is_an_error_naming_what_is_compiled() {
        let e = select_device(Some("tpu")).unwrap_err().to_string();
        assert!(
            e.contains("unknown backend 'tpu'") && e.contains("flex"),
            "{e}"
        );
        if !cfg!(feature = "cuda") {
            let e = select_device(Some("cuda")).unwrap_err().to_string();
            assert!(e.contains("--features cuda"), "{e}");
        }
    }
}
