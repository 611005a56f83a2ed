"""Is L_shape lowest at the true body? A calibration check of the soft part masks; prints JSON.

For the ground-truth bodies of a synthetic split, the weight phenotype is moved by
``dw`` (everything else kept) and L_shape against the dataset's (noisy) annotated masks
is evaluated in the fit's mask crop for several renderer settings, next to the same loss
on hard labels of the full mesh (the annotation's own renderer). An unbiased L_shape has
its minimum where the hard one has it (about dw = 0); one whose minimum sits at dw < 0
pulls fits towards thinner bodies. At the true bodies it also prints the mean soft coverage
inside the (eroded) hard silhouette of the same mesh, and the coarse mesh's hard silhouette
area relative to the full mesh's, with and without the surface offsets.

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
    from everybody.body.anny import ANNY_BODY_JOINTS, PHENOTYPES
    from everybody.camera import project
    from everybody.data import Dataset, load_batch
    from everybody.data.records import parse_params
    from everybody.fit import FitConfig, build_targets

    if args.data is None:
        from everybody.benchmark import dataset_dir

        args.data = str(dataset_dir("standard", 100, 204))
    cfg = FitConfig()
    ds = Dataset(args.data)
    idx = list(range(min(args.n, len(ds))))
    targets = build_targets(load_batch(ds, idx), reg.load_default(), cfg.mask_crop, "cpu")
    rows_gt = [parse_params(ds.load_gt(i)["params"], PHENOTYPES, len(ANNY_BODY_JOINTS), str(ds.gt_path(i))) for i in idx]
    pose, shape, transl = (torch.from_numpy(np.stack(x)) for x in zip(*rows_gt, strict=True))
    coarse = eb.body.load("anny", topology=cfg.loss_topology)
    full = coarse.full()
    size = tuple(targets.masks.shape[-2:])
    rows: dict[str, dict[str, float]] = {name: {} for name in [*SETTINGS, "hard-full-mesh"]}
    interior: dict[str, float] = {}  # at the true bodies: mean soft silhouette inside the eroded hard one
    area: dict[str, float] = {}  # at the true bodies: hard silhouette area of the coarse mesh / the full one

    def hard_fg(verts: torch.Tensor, model) -> torch.Tensor:
        pix, depth = project(verts, targets.K_crop)
        return (render.hard_part_labels(pix, depth, model.faces, model.face_parts, size) > 0).float()

    with torch.no_grad():
        for dw in SHIFTS:
            s = shape.clone()
            s[:, 3] += dw
            out = coarse(pose, s, transl)
            for name, (sigma, merge, offsets) in SETTINGS.items():
                verts = coarse.render_vertices(out.vertices) if offsets else out.vertices
                pix, depth = project(verts, targets.K_crop)
                rc = render.SoftRenderConfig(sigma=sigma, gamma=cfg.render.soft.gamma, merge_internal_edges=merge)
                soft = render.soft_part_masks(pix, depth, coarse.faces, coarse.face_parts, size, config=rc)
                rows[name][str(dw)] = float(losses.shape_loss(soft, targets.masks, targets.present).mean())
                if dw == 0.0:
                    inner = -torch.nn.functional.max_pool2d(-hard_fg(verts, coarse)[:, None], 3, 1, 1)[:, 0]
                    interior[name] = float(soft.sum(1)[inner > 0].mean())
            fo = full(pose, s, transl)
            pix, depth = project(fo.vertices, targets.K_crop)
            lab = render.hard_part_labels(pix, depth, full.faces, full.face_parts, size).long()
            hard = torch.stack([(lab == p + 1) for p in range(6)], 1).float()
            rows["hard-full-mesh"][str(dw)] = float(losses.shape_loss(hard, targets.masks, targets.present).mean())
            if dw == 0.0:
                ref = hard.sum((1, 2, 3))
                area["coarse"] = float((hard_fg(out.vertices, coarse).sum((1, 2)) / ref).mean())
                area["coarse-offsets"] = float((hard_fg(coarse.render_vertices(out.vertices), coarse).sum((1, 2)) / ref).mean())
    result = {
        "benchmark": "shape_bias",
        "data": args.data,
        "n": len(idx),
        "shifted": "weight phenotype",
        "l_shape": {k: {d: round(v, 4) for d, v in r.items()} for k, r in rows.items()},
        "argmin_dw": {k: float(min(r, key=r.get)) for k, r in rows.items()},
        "interior_coverage_at_truth": {k: round(v, 4) for k, v in interior.items()},
        "silhouette_area_over_full_mesh_at_truth": {k: round(v, 4) for k, v in area.items()},
    }
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
