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

/// The device for a backend name (`flex`, `ndarray`, `cpu`, `wgpu`, `vulkan`, `cuda`), or the
/// preferred compiled backend when `name` is `None`. A name that is unknown or not compiled in
/// is an error that lists what is available, never a panic.
pub fn select_device(name: Option<&str>) -> Result<Device> {
    let compiled = compiled_backends();
    let Some(name) = name.map(str::to_ascii_lowercase) else {
        return match compiled.first() {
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
    let device = select_device(name)?;
    let chosen = name
        .map(str::to_ascii_lowercase)
        .or_else(|| compiled_backends().first().map(|n| n.to_string()));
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
    let first = select_training_device(name)?;
    if index == 0 {
        return Ok(first);
    }
    let chosen = name
        .map(str::to_ascii_lowercase)
        .or_else(|| compiled_backends().first().map(|n| n.to_string()))
        .unwrap_or_default();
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
