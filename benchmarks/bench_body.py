"""Body-model speed: forward + backward at B = 64 through the adapter and directly on anny.

Prints one JSON object. The adapter's overhead is the ratio adapter / direct in the same run.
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

    t_adapter = best_of(adapter)
    t_direct = best_of(direct)
    return {
        "topology": topology,
        "vertices": model.num_vertices,
        "batch": b,
        "adapter_fwd_bwd_ms": round(t_adapter * 1e3, 2),
        "direct_anny_fwd_bwd_ms": round(t_direct * 1e3, 2),
        "overhead_ratio": round(t_adapter / t_direct, 3),
    }


def main() -> None:
    torch.set_num_threads(2)
    res = {
        "benchmark": "body",
        "machine": f"{platform.machine()} cpu, {torch.get_num_threads()} threads",
        "results": [bench("anny"), bench("notoes_collapse10pc")],
    }
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
