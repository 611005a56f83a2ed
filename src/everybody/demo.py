"""``everybody demo`` (what ``make demo`` runs): a small, honest end-to-end run.

1. Builds Anny, renders a slim and an obese body side by side and prints their anthropometry.
2. Makes small synthetic ``obese`` and ``standard`` test splits (seeds 1 and 2), runs every
   method from the shipped regressor, evaluates against the exact ground truth and prints
   both tables (the analogue of the paper's Table 1).
3. Writes pictures under the output directory: bodies.png, per-item fit overlays and side
   views (viz/), a PVE-T bar chart (pve_t.png) and the tables as JSON.
4. Real photos (the ``photo`` extra): the sample photos of people that ship inside packages
   (matplotlib's Grace Hopper portrait, scikit-image's astronaut), detected and fitted with
   ``everybody fit PHOTOS`` into ``photos/`` (meshes, measurements, pictures, report.html).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from everybody import body
from everybody.benchmark import dataset_dir, format_benchmark, run_benchmark, save_json
from everybody.detect import load_mediapipe
from everybody.fit.config import FitConfig
from everybody.fit.run import fit_dataset
from everybody.io_utils import save_png_atomic
from everybody.pipeline import fit_photos
from everybody.viz import render_mesh_view


def bodies_picture(out: Path) -> list[dict]:
    """Slim vs obese body (front and side), with their anthropometry; returns the anthropometry rows."""
    m = body.load("anny")
    shapes = torch.tensor([[0.0, 0.8, 0.5, 0.1, 0.5, 0.5], [0.0, 0.8, 0.0, 1.0, 0.5, 0.5]])
    pose = m.zero_pose(2)
    pose[:, 0] = m.upright_orient
    with torch.no_grad():
        verts = m(pose, shapes).vertices
        anthro = m.anthropometry(shapes)
    tiles = []
    for b in range(2):
        for yaw in (0.0, 90.0):
            tiles.append(render_mesh_view(verts[b], m.faces, m.face_parts, size=320, yaw_deg=yaw))
    save_png_atomic(out / "bodies.png", np.concatenate(tiles, 1))
    rows = []
    for b, name in enumerate(("slim", "obese")):
        rows.append({"body": name, **{k: round(float(v[b]), 3) for k, v in anthro.items()}})
    return rows


def pve_t_plot(results: dict[str, dict], path: Path) -> bool:
    """Bar chart of PVE-T per method and split (needs matplotlib, the ``viz`` extra)."""
    try:
        import matplotlib  # the viz extra (optional)

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    fig, ax = plt.subplots(figsize=(8, 3.5), dpi=110)
    splits = list(results)
    methods = list(next(iter(results.values()))["methods"])
    x = np.arange(len(methods))
    for k, split in enumerate(splits):
        vals = [results[split]["methods"][mth].get("pve_t") or 0.0 for mth in methods]
        ax.bar(x + (k - 0.5) * 0.38, vals, 0.38, label=split)
    ax.set_xticks(x, methods, rotation=20)
    ax.set_ylabel("PVE-T (mm)")
    ax.set_title("Shape error in the rest pose (lower is better)")
    ax.legend()
    fig.tight_layout()
    tmp = path.with_name(path.name + ".tmp.png")
    fig.savefig(tmp)
    plt.close(fig)
    tmp.replace(path)
    return True


def sample_photos() -> list[Path]:
    """Photos of real people shipped inside installed packages (none when those are missing)."""
    found = []
    try:
        import matplotlib.cbook  # optional: the viz / photo extras

        found.append(Path(matplotlib.cbook.get_sample_data("grace_hopper.jpg", asfileobj=False)))
    except (ImportError, OSError, ValueError):
        pass
    try:
        import skimage  # optional: the photo extra

        found.append(Path(skimage.__file__).parent / "data" / "astronaut.png")
    except ImportError:
        pass
    return [p for p in found if p.is_file()]


def photo_demo(out: Path) -> dict | None:
    """Fit the sample photos into ``out`` with the default photo pipeline; None without the extra."""
    photos = sample_photos()
    try:
        load_mediapipe()
    except ImportError as e:
        print(f"(photos skipped: {e})")
        return None
    if not photos:
        print("(photos skipped: no sample photo found in the installed packages)")
        return None
    staged = out / "input"
    staged.mkdir(parents=True, exist_ok=True)
    for p in photos:  # one folder, so the stems are the photos' names
        dst = staged / p.name
        if not dst.exists():
            dst.write_bytes(p.read_bytes())
    res = fit_photos([staged], out, progress=True)
    print(res["table"])
    print(f"report: {res['report']}")
    return res


def run_demo(out: Path, n: int = 16) -> dict:
    """Run the demo into ``out``; prints the tables; returns the results."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    print("== bodies: slim vs obese (Anny, full mesh) -> bodies.png")
    for row in bodies_picture(out):
        print(f"  {row['body']:<6} height {row['height_m']:.2f} m  waist {row['waist_m']:.2f} m  "
              f"mass {row['mass_kg']:.1f} kg  BMI {row['bmi']:.1f}")  # fmt: skip
    results = {}
    for split, seed in (("obese", 1), ("standard", 2)):
        print(f"\n== {split}: {n} synthetic items, all methods from the shipped regressor")
        res = run_benchmark(split, n, seed, root=out / "data")
        results[split] = res
        print(format_benchmark(res))
    save_json(results, out / "tables.json")
    data = dataset_dir("obese", n, 1, out / "data")
    fit_dataset(data, out / "fits-omr-obese", FitConfig(), batch_size=8, viz=True, limit=8, progress=True)
    if pve_t_plot(results, out / "pve_t.png"):
        print(f"\nPVE-T chart: {out / 'pve_t.png'}")
    print(f"pictures: {out / 'bodies.png'}, {out / 'fits-omr-obese' / 'viz'}/*.png; tables: {out / 'tables.json'}")
    print("\n== real photos shipped in packages -> photos/ (everybody fit PHOTOS)")
    photo_demo(out / "photos")
    return results
