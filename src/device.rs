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
            "backend 'ndarray' cannot train OPT-Pose: Burn 0.22.1's ndarray backend has no backward \
             pass for bilinear interpolation (the DPT heads); train with --device flex (or a GPU backend)"
        );
    }
    Ok(device)
}

/// `count` training devices of one backend (`count` = 1: [`select_training_device`]). GPU
/// backends give their devices 0..count; the CPU backends have a single device.
#[allow(unreachable_code)]
pub fn select_training_devices(name: Option<&str>, count: usize) -> Result<Vec<Device>> {
    let first = select_training_device(name)?;
    if count <= 1 {
        return Ok(vec![first]);
    }
    let chosen = name
        .map(str::to_ascii_lowercase)
        .or_else(|| compiled_backends().first().map(|n| n.to_string()))
        .unwrap_or_default();
    Ok(match chosen.as_str() {
        #[cfg(feature = "cuda")]
        "cuda" => (0..count).map(Device::cuda).collect(),
        #[cfg(feature = "wgpu")]
        "wgpu" => (0..count)
            .map(|i| Device::wgpu(burn::tensor::DeviceKind::DiscreteGpu(i)))
            .collect(),
        #[cfg(feature = "vulkan")]
        "vulkan" => (0..count)
            .map(|i| Device::vulkan(burn::tensor::DeviceKind::DiscreteGpu(i)))
            .collect(),
        other => bail!(
            "--devices {count}: backend '{other}' has a single device; data-parallel training \
             needs a GPU backend (cuda, wgpu, vulkan)"
        ),
    })
}
