"""PyTorch side of `opt bench sonata`: the reference Sonata encoder (facebookresearch/sonata at
18c09ff, in $SONATA_SRC) run as OPT-Pose runs it — per-frame transform (CenterShift, GridSample
0.004, NormalizeColor), collate, PointTransformerV3 (enc_mode, no flash attention), the 2-level
up-cast to the points — on the same kind of clouds: K points on the faces of a 12 x 8 x 10 cm box
0.6 m away, F frames. Forward (eval) and forward+backward (loss = mean of the point features
squared), median of R runs after one warm-up, float32 on the CPU with TORCH_THREADS threads.

Needs torch, numpy, spconv (the PyPI CPU build), addict, timm, huggingface_hub. torch_scatter is
replaced by a pure-PyTorch segment_csr. spconv's CPU SubMConv3d cannot fuse its bias in eval
mode, so those modules run in training mode (nothing stochastic in them). Note: with more than one
thread spconv 2.3.8's CPU convolution returns wrong values (fixtures/sonata-tiny/README.md); the
timing is still of the same work. spconv's CPU build has no backward (it asks for a CUDA stream),
so only the forward can be compared on a CPU-only machine.
"""

import argparse
import os
import sys
import time
import types

import numpy as np
import torch

torch.set_num_threads(int(os.environ.get("TORCH_THREADS", "2")))
sys.path.insert(0, os.environ.get("SONATA_SRC", "./sonata-src"))


def segment_csr(src, indptr, reduce="sum"):
    counts = indptr[1:] - indptr[:-1]
    index = torch.repeat_interleave(torch.arange(len(counts)), counts)
    out = torch.zeros((len(counts),) + tuple(src.shape[1:]), dtype=src.dtype)
    op = {"max": "amax", "min": "amin", "mean": "mean", "sum": "sum"}[reduce]
    index = index.view(-1, *([1] * (src.dim() - 1))).expand_as(src)
    return out.scatter_reduce(0, index, src, reduce=op, include_self=False)


shim = types.ModuleType("torch_scatter")
shim.segment_csr = segment_csr
sys.modules["torch_scatter"] = shim

import spconv.pytorch as spconv  # noqa: E402
from sonata import transform as T  # noqa: E402
from sonata.data import collate_fn  # noqa: E402
from sonata.model import PointTransformerV3  # noqa: E402

ORDERS = ("z", "z-trans", "hilbert", "hilbert-trans")
SIZES = {
    "base": dict(
        stride=(2, 2, 2, 2),
        enc_depths=(3, 3, 3, 12, 3),
        enc_channels=(48, 96, 192, 384, 512),
        enc_num_head=(3, 6, 12, 24, 32),
        enc_patch_size=(1024,) * 5,
    ),
    "tiny": dict(
        stride=(2, 2),
        enc_depths=(1, 1, 1),
        enc_channels=(16, 24, 32),
        enc_num_head=(2, 2, 4),
        enc_patch_size=(64,) * 3,
    ),
}


def object_cloud(k, rng):
    half = np.array([0.06, 0.04, 0.05], dtype=np.float32)
    face = rng.integers(0, 6, k)
    axis, sign = face // 2, np.where(face % 2 == 0, -1.0, 1.0).astype(np.float32)
    p = rng.uniform(-half, half, (k, 3)).astype(np.float32)
    n = np.zeros((k, 3), np.float32)
    p[np.arange(k), axis] = sign * half[axis]
    n[np.arange(k), axis] = sign
    p[:, 2] += 0.6
    return dict(coord=p, color=rng.random((k, 3), dtype=np.float32), normal=n)


def pipeline():
    return T.Compose(
        [
            dict(type="CenterShift", apply_z=True),
            dict(type="GridSample", grid_size=0.004, hash_type="fnv", mode="train",
                 return_grid_coord=True, return_inverse=True),
            dict(type="NormalizeColor"),
            dict(type="ToTensor"),
            dict(type="Collect", keys=("coord", "grid_coord", "color", "inverse"),
                 feat_keys=("coord", "color", "normal")),
        ]
    )


def upcast(point):
    for _ in range(2):
        if "pooling_parent" not in point.keys():
            break
        parent = point.pop("pooling_parent")
        inverse = point.pop("pooling_inverse")
        parent.feat = torch.cat([parent.feat, point.feat[inverse]], dim=-1)
        point = parent
    while "pooling_parent" in point.keys():
        parent = point.pop("pooling_parent")
        inverse = point.pop("pooling_inverse")
        parent.feat = point.feat[inverse]
        point = parent
    return point.feat


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", default="base", choices=sorted(SIZES))
    ap.add_argument("--frames", type=int, default=4)
    ap.add_argument("--points", type=int, default=1024)
    ap.add_argument("--runs", type=int, default=3)
    a = ap.parse_args()
    model = PointTransformerV3(
        in_channels=9, order=ORDERS, mlp_ratio=4, qkv_bias=True, drop_path=0.0,
        enable_flash=False, enc_mode=True, mask_token=True, traceable=True,
        upcast_attention=False, upcast_softmax=False, **SIZES[a.size],
    )
    rng = np.random.default_rng(0)
    frames = [object_cloud(a.points, rng) for _ in range(a.frames)]
    transform = pipeline()

    def step(backward):
        start = time.perf_counter()
        batch = collate_fn([transform({k: v.copy() for k, v in f.items()}) for f in frames])
        inverse = batch.pop("inverse")
        if backward:
            feat = upcast(model(batch))[inverse]
            (feat * feat).mean().backward()
        else:
            with torch.inference_mode():
                feat = upcast(model(batch))[inverse]
                assert torch.isfinite(feat).all()
        return time.perf_counter() - start, len(batch["coord"])

    for backward in (False, True):
        model.train(backward)
        for m in model.modules():
            if isinstance(m, spconv.SubMConv3d):
                m.train()
        times = []
        label = "forward+backward" if backward else "forward"
        try:
            for run in range(a.runs + 1):
                model.zero_grad(set_to_none=True)
                t, voxels = step(backward)
                if run > 0:
                    times.append(t)
        except RuntimeError as e:
            # spconv's CPU build runs its convolution backward through CUDA streams.
            print(f"sonata ({a.size}) torch: {label} not available on this machine: {e}")
            continue
        print(f"sonata ({a.size}) torch {torch.__version__}, {torch.get_num_threads()} threads: "
              f"{a.frames} frames x K = {a.points} -> {voxels} voxels: {label} "
              f"{sorted(times)[len(times) // 2]:.3f} s (median of {a.runs})")


if __name__ == "__main__":
    main()
