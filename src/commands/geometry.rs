//! `opt geometry`: runs VGGT (cameras, depth, point maps) on images and writes every output.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail, ensure};
use burn::tensor::{Device, Tensor, TensorData};
use clap::Args;
use opt_data::vggt_input::load_vggt_images;
use opt_model::checkpoint::LoadMode;
use opt_model::vggt::VggtConfig;
use safetensors::{Dtype, SafeTensors, tensor::TensorView};

#[derive(Args, Debug)]
pub struct GeometryArgs {
    /// Reference VGGT weights (.safetensors or .pt state dict with the PyTorch key names).
    #[arg(long)]
    weights: PathBuf,
    /// Model sizes (TOML with the fields of configs/models/vggt-1b.toml); VGGT-1B when omitted.
    #[arg(long)]
    model_config: Option<PathBuf>,
    /// A .safetensors file with an `images` tensor [B, S, 3, H, W] in [0, 1], or image files
    /// (one sample of S frames, preprocessed as VGGT's demo: width 518, crop).
    #[arg(long, num_args = 1.., required = true)]
    input: Vec<PathBuf>,
    /// Output .safetensors file.
    #[arg(long)]
    output: PathBuf,
    /// Load weights even if some keys are missing or unexpected (they are reported).
    #[arg(long)]
    lenient: bool,
}

fn read_images(inputs: &[PathBuf], device: &Device) -> Result<Tensor<5>> {
    let is_tensor_file = |p: &Path| p.extension().is_some_and(|e| e == "safetensors");
    if inputs.len() == 1 && is_tensor_file(&inputs[0]) {
        let path = &inputs[0];
        let bytes =
            std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
        let file = SafeTensors::deserialize(&bytes)
            .with_context(|| format!("{} is not a safetensors file", path.display()))?;
        let view = file
            .tensor("images")
            .with_context(|| format!("{} has no `images` tensor", path.display()))?;
        ensure!(
            view.dtype() == Dtype::F32,
            "{}: `images` must be float32, got {:?}",
            path.display(),
            view.dtype()
        );
        let shape = view.shape().to_vec();
        ensure!(
            shape.len() == 5 && shape[2] == 3,
            "{}: `images` must be [B, S, 3, H, W], got {shape:?}",
            path.display()
        );
        let data: Vec<f32> = view
            .data()
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        return Ok(Tensor::from_data(TensorData::new(data, shape), device));
    }
    if let Some(p) = inputs.iter().find(|p| is_tensor_file(p)) {
        bail!(
            "{}: give either one .safetensors file or image files, not both",
            p.display()
        );
    }
    let prepared = load_vggt_images(inputs)?;
    Ok(Tensor::from_data(
        TensorData::new(
            prepared.data,
            [1, prepared.frames, 3, prepared.height, prepared.width],
        ),
        device,
    ))
}

pub fn run(args: GeometryArgs, device: &Device) -> Result<()> {
    let config = match &args.model_config {
        Some(path) => VggtConfig::from_toml_file(path)?,
        None => VggtConfig::vggt_1b(),
    };
    let images = read_images(&args.input, device)?;
    let [_, _, _, h, w] = images.dims();
    ensure!(
        h.is_multiple_of(config.patch_size) && w.is_multiple_of(config.patch_size),
        "image size {h}×{w} is not a multiple of the patch size {}",
        config.patch_size
    );
    let mut model = config.init(device);
    let mode = if args.lenient {
        LoadMode::Lenient
    } else {
        LoadMode::Strict
    };
    let report = model.load_reference(&args.weights, mode)?;
    if !report.missing.is_empty() || !report.unexpected.is_empty() {
        eprintln!(
            "warning: {} parameters missing from {} (left at their initial values), {} unexpected tensors ignored",
            report.missing.len(),
            args.weights.display(),
            report.unexpected.len()
        );
    }
    if !report.ignored.is_empty() {
        eprintln!(
            "note: {} track-head tensors in the checkpoint are not used (no track head in this model)",
            report.ignored.len()
        );
    }
    let out = model.forward(images);
    let mut named: Vec<(String, Vec<usize>, Vec<f32>)> = Vec::new();
    let mut push = |name: String, t: TensorData| {
        let shape = t.shape().to_vec();
        named.push((
            name,
            shape,
            t.convert::<f32>()
                .try_into_vec::<f32>()
                .expect("float output"),
        ));
    };
    for (i, t) in out.aggregated_tokens.into_iter().enumerate() {
        push(format!("aggregated_tokens.{i}"), t.into_data());
    }
    for (i, t) in out.pose_enc.into_iter().enumerate() {
        push(format!("pose_enc.{i}"), t.into_data());
    }
    push("depth".into(), out.depth.into_data());
    push("depth_conf".into(), out.depth_conf.into_data());
    push("world_points".into(), out.world_points.into_data());
    push(
        "world_points_conf".into(),
        out.world_points_conf.into_data(),
    );
    push("extrinsics".into(), out.extrinsics.into_data());
    push("intrinsics".into(), out.intrinsics.into_data());
    let bytes: Vec<(String, Vec<usize>, Vec<u8>)> = named
        .into_iter()
        .map(|(n, s, v)| (n, s, v.iter().flat_map(|x| x.to_le_bytes()).collect()))
        .collect();
    let views: HashMap<String, TensorView<'_>> = bytes
        .iter()
        .map(|(n, s, b)| Ok((n.clone(), TensorView::new(Dtype::F32, s.clone(), b)?)))
        .collect::<Result<_, safetensors::SafeTensorError>>()?;
    let tmp = args.output.with_extension("safetensors.tmp");
    safetensors::serialize_to_file(&views, None, &tmp)
        .with_context(|| format!("cannot write {}", tmp.display()))?;
    std::fs::rename(&tmp, &args.output)
        .with_context(|| format!("cannot move {} to {}", tmp.display(), args.output.display()))?;
    println!("wrote {} tensors to {}", views.len(), args.output.display());
    Ok(())
}
