"""Body-model speed: forward + backward through the adapter and directly on anny.

Prints one JSON object. The adapter's overhead is the ratio adapter / direct in the same run;
``lean_speedup`` is the adapter with Anny's own forward (``lean_forward = False``) over the
adapter's lean forward (``body.anny_lean``, the default), timed in the same turns. B = 64 on both
meshes, and B = 1 on the fit's coarse mesh (one photo's fit, where the operation count rules).
"""

from __future__ import annotations

import json
import platform
import sys
from pathlib import Path

import roma
import torch

sys.path.insert(0, str(Path(__file__).parent))
import everybody as eb  # noqa: E402
from _timing import best_of  # noqa: E402


def bench(topology: str, b: int = 64) -> dict:
    model = eb.body.load("anny", topology=topology)
    raw = model.raw
    g = torch.Generator().manual_seed(0)
    pose0 = torch.randn(b, 22, 3, generator=g) * 0.3
    shape0 = torch.rand(b, 6, generator=g)

    def adapter():
        pose = pose0.clone().requires_grad_()
        shape = shape0.clone().requires_grad_()
        out = model(pose, shape)
        (out.vertices.square().sum() + out.joints.sum()).backward()

    def direct():
        pose = pose0.clone().requires_grad_()
        shape = shape0.clone().requires_grad_()
        rot = roma.rotvec_to_rotmat(pose)
        deltas = {
            name: roma.Rigid(rot[:, i], None).to_homogeneous() for i, name in enumerate(model.joint_names)
        }
        out = raw(deltas, phenotype_kwargs=shape)
        joints = torch.einsum("kn,bnc->bkc", model.coco_regressor, out["vertices"])
        (out["vertices"].square().sum() + joints.sum()).backward()

    def reference():
        model.lean_forward = False
        try:
            adapter()
        finally:
            model.lean_forward = True

    reps = 5 if b > 8 else 41  # milliseconds per call at B = 1: the median of more of them
    t_adapter, t_direct, t_ref = (best_of(f, repeats=reps, warmup=3) for f in (adapter, direct, reference))
    return {
        "topology": topology,
        "vertices": model.num_vertices,
        "batch": b,
        "adapter_fwd_bwd_ms": round(t_adapter * 1e3, 2),
        "adapter_anny_forward_fwd_bwd_ms": round(t_ref * 1e3, 2),
        "lean_speedup": round(t_ref / t_adapter, 2),
        "direct_anny_fwd_bwd_ms": round(t_direct * 1e3, 2),
        "overhead_ratio": round(t_adapter / t_direct, 3),
    }


def main() -> None:
    torch.set_num_threads(2)
    res = {
        "benchmark": "body",
        "machine": f"{platform.machine()} cpu, {torch.get_num_threads()} threads",
        "results": [bench("anny"), bench("notoes_collapse10pc"), bench("notoes_collapse10pc", b=1)],
    }
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
