//! Kernel benchmarks: the transformer block (forward + backward) and the matrix product.

use anyhow::{Context, Result, ensure};
use burn::tensor::{Device, Distribution, Tensor};
use clap::Args;
use opt_model::layers::BlockConfig;

use super::median_seconds;

#[derive(Args, Debug)]
pub struct BlockArgs {
    /// Model width.
    #[arg(long, default_value_t = 512)]
    dim: usize,
    /// Attention heads.
    #[arg(long, default_value_t = 8)]
    heads: usize,
    /// Tokens per sequence.
    #[arg(long, default_value_t = 1024)]
    tokens: usize,
    /// Sequences per batch.
    #[arg(long, default_value_t = 1)]
    batch: usize,
    /// Stacked blocks.
    #[arg(long, default_value_t = 2)]
    blocks: usize,
    /// Timed steps (after one warm-up step).
    #[arg(long, default_value_t = 5)]
    steps: usize,
}

#[derive(Args, Debug)]
pub struct MatmulArgs {
    /// Rows of the left operand.
    #[arg(long, default_value_t = 2048)]
    m: usize,
    /// Inner dimension.
    #[arg(long, default_value_t = 2048)]
    k: usize,
    /// Columns of the right operand.
    #[arg(long, default_value_t = 2048)]
    n: usize,
    /// Timed products (after two warm-up products).
    #[arg(long, default_value_t = 5)]
    reps: usize,
}

pub(super) fn block(args: BlockArgs, device: &Device) -> Result<()> {
    ensure!(args.steps > 0, "--steps must be at least 1");
    ensure!(
        args.heads > 0 && args.dim.is_multiple_of(args.heads),
        "--dim {} must be divisible by --heads {}",
        args.dim,
        args.heads
    );
    let device = device.clone().autodiff();
    let config = BlockConfig::new(args.dim, args.heads)
        .with_qk_norm(true)
        .with_init_values(Some(0.01));
    let blocks: Vec<_> = (0..args.blocks).map(|_| config.init(&device)).collect();
    let x = Tensor::<3>::random(
        [args.batch, args.tokens, args.dim],
        Distribution::Normal(0.0, 1.0),
        &device,
    );
    let t = median_seconds(1, args.steps, |_| {
        let y = blocks.iter().fold(x.clone(), |h, b| b.forward(h));
        let grads = y.square().mean().backward();
        let g = blocks[0]
            .attn
            .qkv
            .weight
            .grad(&grads)
            .context("the first block received no gradient")?;
        let checksum = g.abs().sum().into_scalar::<f32>();
        ensure!(checksum.is_finite(), "non-finite gradient in the benchmark");
        Ok(())
    })?;
    // Forward ≈ 2·P·T FLOPs for the linears plus 4·T²·dim for attention; backward ≈ 2× forward.
    let params = 12 * args.dim * args.dim;
    let tokens = args.batch * args.tokens;
    let fwd = 2.0 * params as f64 * tokens as f64
        + 4.0 * args.batch as f64 * (args.tokens * args.tokens * args.dim) as f64;
    let flops = 3.0 * fwd * args.blocks as f64;
    println!(
        "block fwd+bwd: device {device:?}, {} blocks, dim {}, heads {}, batch {} x {} tokens: median {:.1} ms/step, {:.1} GFLOP/s",
        args.blocks,
        args.dim,
        args.heads,
        args.batch,
        args.tokens,
        t * 1e3,
        flops / t / 1e9
    );
    Ok(())
}

pub(super) fn matmul(args: MatmulArgs, device: &Device) -> Result<()> {
    ensure!(args.reps > 0, "--reps must be at least 1");
    let a = Tensor::<2>::random([args.m, args.k], Distribution::Normal(0.0, 1.0), device);
    let b = Tensor::<2>::random([args.k, args.n], Distribution::Normal(0.0, 1.0), device);
    let t = median_seconds(2, args.reps, |_| {
        let c = a.clone().matmul(b.clone());
        // Reading one element waits for the product on asynchronous devices.
        let _ = c.slice([0..1, 0..1]).into_scalar::<f32>();
        Ok(())
    })?;
    let flops = 2.0 * (args.m * args.k * args.n) as f64;
    println!(
        "matmul {}x{}x{} fp32: device {device:?}: median {:.1} ms, {:.1} GFLOP/s",
        args.m,
        args.k,
        args.n,
        t * 1e3,
        flops / t / 1e9
    );
    Ok(())
}
