"""Is L_shape lowest at the true body? A calibration check of the soft part masks; prints JSON.

For the ground-truth bodies of a synthetic split, the weight phenotype is moved by
``dw`` (everything else kept) and L_shape against the dataset's (noisy) annotated masks
is evaluated in the fit's mask crop for several renderer settings, next to the same loss
on hard labels of the full mesh (the annotation's own renderer). An unbiased L_shape has
its minimum where the hard one has it (about dw = 0); one whose minimum sits at dw < 0
pulls fits towards thinner bodies.

    python benchmarks/bench_shape_bias.py [VAL] [--n 24]

Without VAL it makes (or reuses) the 100-item standard validation split of seed 204 in the
cache, as ``everybody benchmark`` does for its splits (``make bench`` runs it that way).
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

SETTINGS = {  # name -> (sigma px^2, merge internal edges, decimated mesh on the full surface)
    "sigma0.2-plain": (0.2, False, False),
    "sigma0.2-merged": (0.2, True, False),
    "sigma0.05-merged": (0.05, True, False),
    "sigma0.05-merged-offsets": (0.05, True, True),
}
SHIFTS = (-0.2, -0.1, -0.05, 0.0, 0.05, 0.1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", nargs="?", default=None, help="synthetic dataset directory (with gt/)")
    ap.add_argument("--n", type=int, default=24, help="items")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    import everybody as eb
    from everybody import losses, render
    from everybody import regressor as reg
    from everybody.body.anny import PHENOTYPES
    from everybody.data import Dataset, load_batch
    from everybody.fit.run import FitConfig, build_targets

    if args.data is None:
        from everybody.benchmark import dataset_dir

        args.data = str(dataset_dir("standard", 100, 204))
    cfg = FitConfig()
    ds = Dataset(args.data)
    idx = list(range(min(args.n, len(ds))))
    targets = build_targets(load_batch(ds, idx), reg.load_default(), cfg.mask_crop, "cpu")
    params = [json.loads(str(np.load(f"{args.data}/gt/{ds.stems[i]}.npz")["params"])) for i in idx]
    pose = torch.tensor([p["pose"] for p in params], dtype=torch.float32)
    shape = torch.tensor([[p["shape"][k] for k in PHENOTYPES] for p in params], dtype=torch.float32)
    transl = torch.tensor([p["transl"] for p in params], dtype=torch.float32)
    coarse = eb.body.load("anny", topology=cfg.loss_topology)
    full = coarse.full()
    size = tuple(targets.masks.shape[-2:])
    rows: dict[str, dict[str, float]] = {name: {} for name in [*SETTINGS, "hard-full-mesh"]}
    with torch.no_grad():
        for dw in SHIFTS:
            s = shape.clone()
            s[:, 3] += dw
            out = coarse(pose, s, transl)
            for name, (sigma, merge, offsets) in SETTINGS.items():
                verts = coarse.render_vertices(out.vertices) if offsets else out.vertices
                pix, depth = render.project_perspective(verts, targets.K_crop)
                rc = render.SoftRenderConfig(sigma=sigma, gamma=cfg.render.gamma, merge_internal_edges=merge)
                soft = render.soft_part_masks(pix, depth, coarse.faces, coarse.face_parts, size, config=rc)
                rows[name][str(dw)] = float(losses.shape_loss(soft, targets.masks, targets.present).mean())
            fo = full(pose, s, transl)
            pix, depth = render.project_perspective(fo.vertices, targets.K_crop)
            lab = render.hard_part_labels(pix, depth, full.faces, full.face_parts, size).long()
            hard = torch.stack([(lab == p + 1) for p in range(6)], 1).float()
            rows["hard-full-mesh"][str(dw)] = float(losses.shape_loss(hard, targets.masks, targets.present).mean())
    result = {
        "benchmark": "shape_bias",
        "data": args.data,
        "n": len(idx),
        "shifted": "weight phenotype",
        "l_shape": {k: {d: round(v, 4) for d, v in r.items()} for k, r in rows.items()},
        "argmin_dw": {k: float(min(r, key=r.get)) for k, r in rows.items()},
    }
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
