"""The paper's comparison (Table 1 / Table 3 analogues) on synthetic splits with exact ground truth.

Every method starts from the same shipped regressor. Datasets are made once and reused from
``$EVERYBODY_CACHE/data/<split>-n<N>-s<seed>``; fits go next to them, one directory per method.
"""

from __future__ import annotations

import shutil
import time
from dataclasses import replace
from pathlib import Path

from everybody.fit.run import FitConfig, fit_dataset

# (label, method, shape loss, overrides)
TABLE1: tuple[tuple[str, str, bool, dict], ...] = (
    ("regressor", "regressor", False, {}),
    ("smplify", "smplify", False, {}),
    ("smplify+shape", "smplify", True, {}),
    ("eft", "eft", False, {}),
    ("eft+shape", "eft", True, {}),
    ("omr", "omr", False, {}),
    ("omr+shape", "omr", True, {}),
)
TABLE3: tuple[tuple[str, str, bool, dict], ...] = (
    ("regressor", "regressor", False, {}),
    ("smplify-20", "smplify", True, {"q_iters": 20}),
    ("smplify-100", "smplify", True, {"q_iters": 100}),
    ("eft-20", "eft", True, {"p_iters": 20}),
    ("eft-100", "eft", True, {"p_iters": 100}),
    ("omr-1P1Q", "omr", True, {"schedule": "1P1Q"}),
    ("omr-5P4Q", "omr", True, {"schedule": "5P4Q"}),
)
TABLE_KEYS = ("mpjpe", "pa_mpjpe", "pve_t", "pve_t_torso", "pve_t_legs", "pve_t_arms", "pve_t_head", "miou")


def dataset_dir(split: str, n: int, seed: int, root: Path | None = None, clean: bool = False) -> Path:
    """Make (or reuse) a synthetic split; returns its directory."""
    from everybody.body.anny import cache_dir
    from everybody.data.synth import SynthConfig, generate

    root = root or cache_dir() / "data"
    out = root / f"{split}-n{n}-s{seed}{'-clean' if clean else ''}"
    generate(out, split=split, n=n, seed=seed, config=SynthConfig(clean=clean), progress=True)
    return out


def _config(base: FitConfig, method: str, shape: bool, over: dict) -> FitConfig:
    cfg = replace(base, method=method, shape_loss=shape)
    if "q_iters" in over:
        cfg = replace(cfg, q_step=replace(cfg.q_step, iters=over["q_iters"]))
    if "p_iters" in over:
        cfg = replace(cfg, p_step=replace(cfg.p_step, iters=over["p_iters"]))
    if "schedule" in over:
        cfg = replace(cfg, schedule=over["schedule"])
    return cfg


def run_benchmark(
    split: str,
    n: int,
    seed: int = 1,
    study: str = "methods",
    batch_size: int = 32,
    device: str = "cpu",
    base: FitConfig | None = None,
    root: Path | None = None,
    progress: bool = True,
    methods: list[str] | None = None,
) -> dict:
    """Run every method of Table 1 (``study="methods"``) or Table 3 (``"iterations"``) and evaluate."""
    from everybody import regressor as reg
    from everybody.evaluate import evaluate

    rows = TABLE1 if study == "methods" else TABLE3
    if methods:
        rows = tuple(r for r in rows if r[0] in methods)
    data = dataset_dir(split, n, seed, root)
    net = reg.load_default(device=device)
    base = base or FitConfig()
    results: dict[str, dict] = {}
    for label, method, shape, over in rows:
        cfg = _config(base, method, shape, over)
        fits = data.parent / f"{data.name}-fits" / label
        if fits.exists():  # benchmark runs are recomputed, never mixed with stale fits
            shutil.rmtree(fits)
        t0 = time.perf_counter()
        fit_dataset(data, fits, cfg, regressor=net, batch_size=batch_size, device=device, progress=progress)
        wall = time.perf_counter() - t0
        ev = evaluate(fits, data, device=device, progress=False)
        row = {k: ev["mean"].get(k) for k in ev["mean"]}
        row["sec_per_item"] = wall / max(n, 1)
        row["failures"] = len(ev["failures"])
        results[label] = row
    return {"split": split, "n": n, "seed": seed, "study": study, "methods": results}


def format_benchmark(res: dict) -> str:
    """Paper-style table: one row per method, metrics in mm (mIoU in [0, 1]) and seconds per image."""
    keys = (*TABLE_KEYS, "sec_per_item")
    head = f"{'method':<15}" + "".join(f"{k:>13}" for k in keys)
    lines = [f"split={res['split']} n={res['n']} seed={res['seed']}", head, "-" * len(head)]
    for label, row in res["methods"].items():
        cells = []
        for k in keys:
            v = row.get(k)
            cells.append(f"{'-':>13}" if v is None else f"{v:>13.3f}" if k in ("miou", "sec_per_item") else f"{v:>13.1f}")
        lines.append(f"{label:<15}" + "".join(cells))
    return "\n".join(lines)


def save_json(res: dict, path: Path) -> None:
    from everybody.io_utils import atomic_write_json

    atomic_write_json(path, res)
