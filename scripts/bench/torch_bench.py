#!/usr/bin/env python3
"""PyTorch equivalents of `opt bench block` and `opt bench vggt` (opt-pose), driven by
scripts/bench-vs-pytorch.sh.

Uses the reference VGGT code (facebookresearch/vggt @ d3434b3, July 2025 release) from $VGGT_SRC (default ./vggt-src).
Float32, torch.set_num_threads(2), CPU.

  torch_bench.py block --dim 512 --heads 8 --tokens 1024 --batch 1 --blocks 2 --steps 5
  torch_bench.py vggt --model-config C.toml --size 518 --frames 2 --runs 1 [--backward] [--ckpt on|off]
  torch_bench.py matmul --n 2048
  torch_bench.py verify-tiny      # loads the vggt-tiny fixture weights strictly, compares outputs
"""
import argparse
import os
import sys
import time
import tomllib
from functools import partial

sys.path.insert(0, os.environ.get("VGGT_SRC", "vggt-src"))
import torch  # noqa: E402

THREADS = int(os.environ.get("TORCH_THREADS", "2"))
torch.set_num_threads(THREADS)
torch.set_default_dtype(torch.float32)

import vggt.models.aggregator as agg_mod  # noqa: E402
import vggt.layers.vision_transformer as vit_mod  # noqa: E402
from vggt.models.aggregator import Aggregator  # noqa: E402
from vggt.layers.block import Block, NestedTensorBlock  # noqa: E402
from vggt.layers.attention import MemEffAttention  # noqa: E402
from vggt.layers.vision_transformer import DinoVisionTransformer  # noqa: E402
from vggt.heads.camera_head import CameraHead  # noqa: E402
from vggt.heads.dpt_head import DPTHead  # noqa: E402

_REAL_CKPT = agg_mod.checkpoint


def _vm(key):
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(key + ":"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, cpu capability "
      f"{torch.backends.cpu.get_cpu_capability()}; RSS after imports {_vm('VmRSS'):.0f} MiB", flush=True)


def set_checkpointing(on: bool):
    """The reference wraps every aggregator block and every DINOv2 block in
    torch.utils.checkpoint when module.training is True. `off` replaces that call by a plain call."""
    if on:
        agg_mod.checkpoint = _REAL_CKPT
        vit_mod.checkpoint = _REAL_CKPT
    else:
        plain = lambda f, *a, use_reentrant=None, **k: f(*a, **k)  # noqa: E731
        agg_mod.checkpoint = plain
        vit_mod.checkpoint = plain


def peak_mib():
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def median(xs):
    xs = sorted(xs)
    return xs[len(xs) // 2]


# ---------------------------------------------------------------- block
def bench_block(a):
    torch.manual_seed(0)
    blocks = [
        Block(dim=a.dim, num_heads=a.heads, mlp_ratio=4.0, qkv_bias=True, proj_bias=True, ffn_bias=True,
              init_values=0.01, qk_norm=True)  # nn.LayerNorm eps 1e-5, exact GELU, fused_attn=True (SDPA)
        for _ in range(a.blocks)
    ]
    for b in blocks:
        b.train()
    params = [p for b in blocks for p in b.parameters()]
    x = torch.randn(a.batch, a.tokens, a.dim)
    times = []
    for step in range(a.steps + 1):
        for p in params:
            p.grad = None
        t0 = time.perf_counter()
        y = x
        for b in blocks:
            y = b(y)
        loss = y.square().mean()
        loss.backward()
        checksum = blocks[0].attn.qkv.weight.grad.abs().sum().item()
        assert checksum == checksum
        if step > 0:
            times.append(time.perf_counter() - t0)
    p = 12 * a.dim * a.dim
    tok = a.batch * a.tokens
    fwd = 2.0 * p * tok + 4.0 * a.batch * a.tokens * a.tokens * a.dim
    flops = 3.0 * fwd * a.blocks
    t = median(times)
    print(f"torch block fwd+bwd: {a.blocks} blocks, dim {a.dim}, heads {a.heads}, batch {a.batch} x {a.tokens} tokens: "
          f"median {t*1e3:.1f} ms/step, {flops/t/1e9:.1f} GFLOP/s, all {[round(v*1e3,1) for v in times]}, "
          f"peak memory {peak_mib():.0f} MiB", flush=True)


# ---------------------------------------------------------------- vggt
class RefVggt(torch.nn.Module):
    """VGGT (aggregator + camera head + depth/point DPT heads) at the sizes of a model-config TOML,
    built from the reference classes. The reference VGGT class only takes embed_dim, so it is
    assembled here exactly as vggt/models/vggt.py does, with the other sizes passed through."""

    def __init__(self, c):
        super().__init__()
        C = c["embed_dim"]
        is_1b = (C == 1024 and c["dino_depth"] == 24 and c["dino_num_heads"] == 16)
        self.aggregator = Aggregator(
            img_size=c["img_size"], patch_size=c["patch_size"], embed_dim=C, depth=c["depth"],
            num_heads=c["num_heads"], mlp_ratio=4.0, num_register_tokens=c["num_register_tokens"],
            patch_embed="dinov2_vitl14_reg" if is_1b else "conv",
        )
        if not is_1b:
            # Same arguments as Aggregator.__build_patch_embed__ -> vit_large(...), other sizes.
            self.aggregator.patch_embed = DinoVisionTransformer(
                img_size=c["img_size"], patch_size=c["patch_size"], embed_dim=C, depth=c["dino_depth"],
                num_heads=c["dino_num_heads"], mlp_ratio=4,
                block_fn=partial(NestedTensorBlock, attn_class=MemEffAttention),
                num_register_tokens=c["num_register_tokens"], interpolate_antialias=True,
                interpolate_offset=0.0, block_chunks=0, init_values=1.0,
            )
            self.aggregator.patch_embed.mask_token.requires_grad_(False)
        self.camera_head = CameraHead(dim_in=2 * C, trunk_depth=c["camera_trunk_depth"],
                                      num_heads=c["camera_num_heads"])
        dpt = dict(dim_in=2 * C, patch_size=c["patch_size"], features=c["dpt_features"],
                   out_channels=list(c["dpt_out_channels"]), intermediate_layer_idx=list(c["dpt_layer_idx"]))
        self.point_head = DPTHead(output_dim=4, activation="inv_log", conf_activation="expp1", **dpt)
        self.depth_head = DPTHead(output_dim=2, activation="exp", conf_activation="expp1", **dpt)
        self.camera_iterations = c["camera_iterations"]

    def forward(self, images):
        tokens, psi = self.aggregator(images)
        pose_enc_list = self.camera_head(tokens, num_iterations=self.camera_iterations)
        depth, depth_conf = self.depth_head(tokens, images=images, patch_start_idx=psi)
        pts, pts_conf = self.point_head(tokens, images=images, patch_start_idx=psi)
        return dict(pose_enc_list=pose_enc_list, depth=depth, depth_conf=depth_conf,
                    world_points=pts, world_points_conf=pts_conf, tokens=tokens)


VGGT_1B = dict(img_size=518, patch_size=14, embed_dim=1024, depth=24, num_heads=16, num_register_tokens=4,
               dino_depth=24, dino_num_heads=16, camera_trunk_depth=4, camera_num_heads=16, camera_iterations=4,
               dpt_features=256, dpt_out_channels=[256, 512, 1024, 1024], dpt_layer_idx=[4, 11, 17, 23])


def load_config(path):
    if path is None:
        return dict(VGGT_1B)
    with open(path, "rb") as f:
        return tomllib.load(f)


def bench_vggt(a):
    c = load_config(a.model_config)
    torch.manual_seed(0)
    t0 = time.perf_counter()
    model = RefVggt(c).eval()
    init_s = time.perf_counter() - t0
    shape = (1, a.frames, 3, a.size, a.size)
    images = torch.rand(shape)
    if not a.skip_forward:
        times = []
        with torch.no_grad():
            for run in range(a.runs + 1):
                t0 = time.perf_counter()
                out = model(images)
                checksum = out["depth"].sum().item() + out["world_points"].sum().item()
                assert checksum == checksum, "non-finite output"
                if run > 0:
                    times.append(time.perf_counter() - t0)
                del out
        print(f"torch vggt forward: embed {c['embed_dim']} depth {c['depth']}, {a.frames} frames of {a.size}x{a.size}: "
              f"median {median(times):.3f} s/forward, all {[round(v,3) for v in times]} (model init {init_s:.1f} s), "
              f"peak memory {peak_mib():.0f} MiB", flush=True)
    if a.backward:
        # the Burn bench keeps its forward model alive during the backward section; so does this
        set_checkpointing(a.ckpt == "on")
        torch.manual_seed(1)
        aggregator = RefVggt(c).aggregator  # heads dropped: the Burn bench builds the aggregator alone
        aggregator.train()
        images = torch.rand(shape)
        times = []
        for run in range(a.runs + 1):
            for p in aggregator.parameters():
                p.grad = None
            t0 = time.perf_counter()
            layers, _ = aggregator(images)
            loss = layers[-1].square().mean()
            loss.backward()
            g = aggregator.camera_token.grad.abs().sum().item()
            assert g == g
            if run > 0:
                times.append(time.perf_counter() - t0)
            del layers, loss
        print(f"torch aggregator forward+backward (train mode, checkpointing {a.ckpt}): {a.frames} frames of "
              f"{a.size}x{a.size}: median {median(times):.3f} s/step, all {[round(v,3) for v in times]}, "
              f"peak memory {peak_mib():.0f} MiB", flush=True)


# ---------------------------------------------------------------- matmul
def bench_matmul(a):
    m, k, n = a.m or a.n, a.k or a.n, a.n
    x = torch.randn(m, k)
    y = torch.randn(k, n)
    for _ in range(2):
        x @ y
    times = []
    for _ in range(a.reps):
        t0 = time.perf_counter()
        x @ y
        times.append(time.perf_counter() - t0)
    t = median(times)
    flops = 2 * m * k * n
    print(f"torch matmul {m}x{k}x{n} fp32, {torch.get_num_threads()} threads: median {t*1e3:.1f} ms, "
          f"{flops/t/1e9:.1f} GFLOP/s (best {flops/min(times)/1e9:.1f})", flush=True)


# ---------------------------------------------------------------- verify
def verify_tiny(a):
    from safetensors.torch import load_file
    d = os.environ.get("VGGT_TINY", os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "fixtures", "vggt-tiny"))
    c = load_config(f"{d}/config.toml")
    model = RefVggt(c).eval()
    sd = load_file(f"{d}/weights.safetensors")
    missing, unexpected = model.load_state_dict(sd, strict=False)
    print("missing:", missing)
    print("unexpected:", unexpected)
    io = load_file(f"{d}/io.safetensors")
    with torch.no_grad():
        out = model(io["images"])
    for k in ["depth", "depth_conf", "world_points", "world_points_conf"]:
        print(k, "max abs diff", (out[k] - io[k]).abs().max().item())
    for i, t in enumerate(out["tokens"]):
        print(f"aggregated_tokens.{i} max abs diff", (t - io[f"aggregated_tokens.{i}"]).abs().max().item())
    print("pose_enc.3 max abs diff", (out["pose_enc_list"][-1] - io["pose_enc.3"]).abs().max().item())


def main():
    ap = argparse.ArgumentParser()
    sub = ap.add_subparsers(dest="cmd", required=True)
    b = sub.add_parser("block")
    b.add_argument("--dim", type=int, default=512)
    b.add_argument("--heads", type=int, default=8)
    b.add_argument("--tokens", type=int, default=1024)
    b.add_argument("--batch", type=int, default=1)
    b.add_argument("--blocks", type=int, default=2)
    b.add_argument("--steps", type=int, default=5)
    v = sub.add_parser("vggt")
    v.add_argument("--model-config", default=None)
    v.add_argument("--frames", type=int, default=2)
    v.add_argument("--size", type=int, default=518)
    v.add_argument("--runs", type=int, default=1)
    v.add_argument("--backward", action="store_true")
    v.add_argument("--skip-forward", action="store_true")
    v.add_argument("--ckpt", choices=["on", "off"], default="off")
    m = sub.add_parser("matmul")
    m.add_argument("--n", type=int, default=2048)
    m.add_argument("--m", type=int, default=None, help="rows of the left operand (default --n)")
    m.add_argument("--k", type=int, default=None, help="inner dimension (default --n)")
    m.add_argument("--reps", type=int, default=5)
    sub.add_parser("verify-tiny")
    a = ap.parse_args()
    {"block": bench_block, "vggt": bench_vggt, "matmul": bench_matmul, "verify-tiny": verify_tiny}[a.cmd](a)


if __name__ == "__main__":
    main()
