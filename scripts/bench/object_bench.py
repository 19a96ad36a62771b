"""PyTorch side of `opt bench object-heads`: the reference OPT-Pose object branch at the paper's
widths (M = 128 keypoints, D = 256), wired as `OPT.forward` wires it — keypoint detector, the
heat-map pooling of points and fused features, visual-geometric fusion (K_list 8/16/32),
cross-frame attention, object embedding pooled over the views, NOCS predictor, the multi-view
pose head and the reconstructor — from the projected visual and point features
`[B·S, 128, K]` and the centred points `[B·S, K, 3]`. Without the pose augmentation (as
evaluation; the forward+backward runs the modules in training mode: BatchNorm's batch statistics,
the cross-frame layer's dropout). Forward (eval, no_grad) and forward+backward (loss = the sum
of the outputs' mean squares), median of R runs after one warm-up, float32 on the CPU with
TORCH_THREADS threads.

The modules come from the reference code (colin-de/OPT-Pose at ede4e21, in $OPT_SRC):
`opt/models/vggt.py` (KeyPointDetector, VisualGeoFeatureFusion, CrossFrameAttention,
ObjectEmbeddingHead), `opt/heads/nocs_head.py` (NOCSPredictor, with `self_attn.py`),
`opt/heads/posenet_head.py` and `opt/heads/reconstructor_head.py`. What those files import and
the object branch does not use (the aggregator, the DPT and camera heads, Sonata, PointNet++'s
CUDA extension, the scale heads, the Hugging Face mixin) is replaced by empty stand-ins, so only
torch is needed. Before timing, every module's state-dict names and shapes are checked against
the paper model's (fixtures/opt-pose-paper-state-dict-keys.json): the modules are the paper's.

Not compared: the absolute-scale head (PointNet++ runs on CUDA ops only) and Sonata's backward
(spconv's CPU build has none; its forward is `sonata_bench.py`).
"""

import argparse
import importlib
import json
import os
import sys
import time
import types

import torch

torch.set_num_threads(int(os.environ.get("TORCH_THREADS", "2")))

# Modules imported by the reference files that the object branch never calls.
STAND_INS = [
    "sonata",
    "opt.models.aggregator",
    "opt.heads.camera_head",
    "opt.heads.dpt_head",
    "opt.heads.head_act",
    "opt.heads.pose_head",
    "opt.heads.absolute_scale_head",
    "opt.heads.rel_scale_head",
    "geo_models",
    "geo_models.modules",
]

# Each module's key prefix in the reference `OPT` (and so in the paper's state dict).
PREFIXES = {
    "detector": "keypoint_detector.",
    "fusion": "visual_geo_fusion.",
    "cross_frame": "cross_frame_attn.",
    "obj_encoder": "obj_encoder.",
    "nocs": "nocs_head.nocs_predictor.",
    "pose": "pose_head.",
    "reconstructor": "reconstructor.",
}


class _Unused:
    """Stands in for a class or function the object branch never calls."""

    def __init__(self, *args, **kwargs):
        raise RuntimeError("a stand-in of object_bench.py was called: the reference changed")


def _stand_in(name):
    module = types.ModuleType(name)
    module.__getattr__ = lambda attr: _Unused
    module.__path__ = []
    return module


def load_reference(src):
    """The reference's object-branch classes from the checkout `src`."""
    if not os.path.isfile(os.path.join(src, "opt", "models", "vggt.py")):
        sys.exit(f"OPT_SRC={src} has no opt/models/vggt.py (a checkout of colin-de/OPT-Pose)")
    # The packages without their __init__ (which imports every head and Sonata).
    for package in ("opt", "opt.models", "opt.heads"):
        module = types.ModuleType(package)
        module.__path__ = [os.path.join(src, *package.split("."))]
        sys.modules[package] = module
    for name in STAND_INS:
        sys.modules[name] = _stand_in(name)
    try:
        import huggingface_hub  # noqa: F401
    except ImportError:
        hub = types.ModuleType("huggingface_hub")
        hub.PyTorchModelHubMixin = type("PyTorchModelHubMixin", (), {})
        sys.modules["huggingface_hub"] = hub
    vggt = importlib.import_module("opt.models.vggt")
    nocs = importlib.import_module("opt.heads.nocs_head")
    pose = importlib.import_module("opt.heads.posenet_head")
    recon = importlib.import_module("opt.heads.reconstructor_head")
    return vggt, nocs, pose, recon


def build(src, kpt_num):
    """The object branch as `OPT.__init__` builds it (its literal arguments)."""
    vggt, nocs, pose, recon = load_reference(src)
    return torch.nn.ModuleDict(
        {
            "detector": vggt.KeyPointDetector(kpt_num=kpt_num, query_dim=256, input_dim=256),
            "fusion": vggt.VisualGeoFeatureFusion(K_list=[8, 16, 32], d_model=256),
            "cross_frame": vggt.CrossFrameAttention(dim=256, num_heads=4, num_layers=1),
            "obj_encoder": vggt.ObjectEmbeddingHead(dim=256, num_heads=4),
            "nocs": nocs.NOCSPredictor(
                features=256, bins_num=64, use_self_attn=True, d_obj=256,
                use_film_conditioning=True,
            ),
            "pose": pose.PoseNetHead(
                features=256, sqrt_weight=True, rotation_only=False, multi_view_aggregation=True
            ),
            "reconstructor": recon.ReconstructorHead(pts_per_kpt=8, ndim=256),
        }
    )


def check_against_paper(modules, keys_path):
    """Every module's tensors (names and shapes) equal the paper model's under its prefix."""
    with open(keys_path) as f:
        paper = json.load(f)["tensors"]
    for name, module in modules.items():
        prefix = PREFIXES[name]
        ours = {prefix + k: list(v.shape) for k, v in module.state_dict().items()}
        theirs = {k: list(v) for k, v in paper.items() if k.startswith(prefix)}
        if ours != theirs:
            missing = sorted(set(theirs) - set(ours))[:5]
            extra = sorted(set(ours) - set(theirs))[:5]
            shapes = [k for k in ours if k in theirs and ours[k] != theirs[k]][:5]
            sys.exit(f"{name} is not the paper's {prefix}*: missing {missing}, extra {extra}, "
                     f"other shapes {shapes} ({keys_path})")


def branch(m, rgb_local, pts_local, pts, center, b, s, kpt_num):
    """`OPT.forward` from the projected features to the pose and reconstruction."""
    bs = b * s
    fused_local = torch.cat((pts_local, rgb_local), dim=1).transpose(1, 2)
    _, heat_map = m["detector"](rgb_local, pts_local)
    kpt_3d_flat = torch.bmm(heat_map, pts)
    kpt_feature_flat = torch.bmm(heat_map, fused_local)
    kpt_feature_flat = m["fusion"](kpt_feature_flat, kpt_3d_flat.detach(), fused_local, pts)
    kpt_feature_flat = m["cross_frame"](kpt_feature_flat, b, s, kpt_num)
    z_obj_flat = m["obj_encoder"](kpt_feature_flat)
    z_obj_flat = z_obj_flat.view(b, s, -1).mean(dim=1, keepdim=True).expand(b, s, -1).reshape(bs, -1)
    kpt_nocs = m["nocs"](kpt_feature_flat, z_obj_flat).view(b, s, kpt_num, 3)
    kpt_3d = kpt_3d_flat.view(b, s, kpt_num, 3)
    kpt_feature = kpt_feature_flat.view(b, s, kpt_num, -1)
    z_obj = z_obj_flat.view(b, s, 256)
    pose = m["pose"](kpt_nocs, kpt_3d, kpt_feature, center=center, z_obj=z_obj)
    recon_model, recon_delta = m["reconstructor"](
        kpt_3d.view(bs, kpt_num, 3).transpose(1, 2),
        kpt_feature.view(bs, kpt_num, -1).transpose(1, 2),
    )
    recon_model = (recon_model.transpose(1, 2) + center.reshape(bs, 1, 3)).transpose(1, 2)
    return [kpt_nocs, z_obj, pose["rotation"], pose["translation"], pose["size"], recon_model,
            recon_delta]


def median_seconds(runs, step):
    times = []
    for i in range(runs + 1):
        start = time.perf_counter()
        step()
        if i > 0:
            times.append(time.perf_counter() - start)
    return sorted(times)[len(times) // 2]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--batch", type=int, default=2)
    ap.add_argument("--frames", type=int, default=2)
    ap.add_argument("--points", type=int, default=1024)
    ap.add_argument("--keypoints", type=int, default=128)
    ap.add_argument("--runs", type=int, default=3)
    here = os.path.dirname(os.path.abspath(__file__))
    ap.add_argument("--paper-keys", default=os.path.join(
        here, "..", "..", "fixtures", "opt-pose-paper-state-dict-keys.json"))
    a = ap.parse_args()
    b, s, k, kpt_num = a.batch, a.frames, a.points, a.keypoints
    torch.manual_seed(0)
    modules = build(os.environ.get("OPT_SRC", "./opt-pose-src"), kpt_num)
    if kpt_num == 128:
        check_against_paper(modules, a.paper_keys)
    bs = b * s
    rgb_local = torch.randn(bs, 128, k)
    pts_local = torch.randn(bs, 128, k)
    pts = (torch.rand(bs, k, 3) - 0.5) * 0.12
    center = torch.tensor([0.0, 0.0, 0.6]).expand(b, s, 1, 3).contiguous()

    modules.eval()

    def forward():
        with torch.no_grad():
            outs = branch(modules, rgb_local, pts_local, pts, center, b, s, kpt_num)
        assert all(torch.isfinite(o).all() for o in outs), "non-finite output"

    fwd = median_seconds(a.runs, forward)
    print(f"torch object heads forward: B {b} x S {s}, K {k}, M {kpt_num}, D 256: "
          f"median {fwd:.3f} s/forward")

    modules.train()
    leaves = [t.clone().requires_grad_() for t in (rgb_local, pts_local)]

    def step():
        modules.zero_grad(set_to_none=True)
        outs = branch(modules, leaves[0], leaves[1], pts, center, b, s, kpt_num)
        loss = sum(o.square().mean() for o in outs)
        loss.backward()
        g = modules["pose"].translation_estimator[4].weight.grad
        assert g is not None and torch.isfinite(g).all(), "no finite gradient at the pose head"

    fb = median_seconds(a.runs, step)
    print(f"torch object heads forward+backward (train mode): B {b} x S {s}, K {k}, "
          f"M {kpt_num}, D 256: median {fb:.3f} s/step")


if __name__ == "__main__":
    main()
