"""The paper's comparison (Table 1 / Table 2 analogues) on synthetic splits with exact ground truth.

Every method starts from the same base network: the protocol's shipped one (``PROTOCOLS``: the
mask-seeing ``default`` with masks, ``nomask`` without). Datasets are made once and reused from
``$EVERYBODY_CACHE/data/<split>-n<N>-s<seed>`` (``<split>-wide-n<N>-s<seed>`` for the wide pose and
camera distribution, ``poses="wide"``); fits go next to them, one directory per method. Seeds:
test 1 (obese) and 2 (standard), for both distributions; tune on validation seeds only (201 / 205
obese, 202 / 204 standard).
"""

from __future__ import annotations

import io
import shutil
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from everybody import metrics as M
from everybody import regressor as reg
from everybody.body.anny import cache_dir
from everybody.convert import ConvertConfig, convert
from everybody.data import Dataset, read_fits
from everybody.evaluate import evaluate
from everybody.fit.config import FitConfig, override
from everybody.fit.run import fit_dataset
from everybody.fit.setup import load_fit_models
from everybody.io_utils import atomic_write_bytes, atomic_write_json
from everybody.synth import POSE_DISTRIBUTIONS, SynthConfig, generate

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
TABLE2_SHAPE: tuple[tuple[str, str, bool, dict], ...] = (  # Table 2's iterations, with L_shape (the masks variant)
    ("regressor", "regressor", False, {}),
    ("smplify-20", "smplify", True, {"q_iters": 20}),
    ("smplify-100", "smplify", True, {"q_iters": 100}),
    ("eft-20", "eft", True, {"p_iters": 20}),
    ("eft-100", "eft", True, {"p_iters": 100}),
    ("omr-1P1Q", "omr", True, {"schedule": "1P1Q"}),
    ("omr-5P4Q", "omr", True, {"schedule": "5P4Q"}),
)
# the paper's Table 2 protocol (Human3.6M: no part masks): the same rows without L_shape
TABLE2: tuple[tuple[str, str, bool, dict], ...] = tuple((lab, m, False, over) for lab, m, _, over in TABLE2_SHAPE)
TABLE_KEYS = ("mpjpe", "pa_mpjpe", "pve_t", "pve_t_sc", "pve_t_torso", "pve_t_legs", "pve_t_arms", "pve_t_head",
              "miou")  # fmt: skip
# per-item percentiles reported beside the means (benchmark rows: "<key>_median", "<key>_p90")
PERCENTILE_KEYS = ("pa_mpjpe", "pve_t", "pve_t_sc")

# Two protocols: "masks" (the SSP-3D analogue: part masks exist, L_shape where a row asks for it, the
# base network sees the masks) and "no-masks" (the Human3.6M analogue: no L_shape anywhere, a base
# network whose input has no masks). Each has its preset, tuned on validation seeds only, and its
# shipped base network (``regressor.SHIPPED``).
# The nomask preset's P-step lr (1e-5) is OMR's best on validation; it leaves EFT's 20 iterations
# short, so Table 1 without masks also runs EFT at its own best lr there (1e-4 over both splits,
# docs/results.md), and no baseline is handicapped by OMR's tuning
EFT_OWN_LR_ROW: tuple[str, str, bool, dict] = ("eft-lr1e-4", "eft", False, {"p_lr": 1e-4})
PROTOCOLS: dict[str, dict[str, str]] = {
    "masks": {"preset": "anny", "network": "default"},
    "no-masks": {"preset": "nomask", "network": "nomask"},
}


def default_protocol(study: str) -> str:
    """The paper's protocol of each study: Table 1 (SSP-3D) has masks, Table 2 (Human3.6M) has none."""
    return "no-masks" if study == "iterations" else "masks"


def table_rows(study: str, protocol: str) -> tuple[tuple[str, str, bool, dict], ...]:
    """The rows (label, method, shape loss, overrides) of a study under a protocol."""
    if study not in ("methods", "iterations"):
        raise ValueError(f"study {study!r}: expected 'methods' or 'iterations'")
    if protocol not in PROTOCOLS:
        raise ValueError(f"protocol {protocol!r}: expected one of {', '.join(PROTOCOLS)}")
    if study == "iterations":
        return TABLE2_SHAPE if protocol == "masks" else TABLE2
    if protocol == "masks":
        return TABLE1
    rows = [r for r in TABLE1 if not r[2]]
    rows.insert([r[0] for r in rows].index("eft") + 1, EFT_OWN_LR_ROW)
    return tuple(rows)


def dataset_dir(
    split: str, n: int, seed: int, root: Path | None = None, clean: bool = False, poses: str = "standard"
) -> Path:
    """Make (or reuse) a synthetic split; returns its directory. ``poses``: "standard" (today's
    splits, ``<split>-n<N>-s<seed>``) or "wide" (``<split>-wide-n<N>-s<seed>``)."""
    if poses not in POSE_DISTRIBUTIONS:
        raise ValueError(f"poses: expected one of {', '.join(POSE_DISTRIBUTIONS)}, got {poses!r}")
    root = root or cache_dir() / "data"
    tag = "" if poses == "standard" else f"-{poses}"
    out = root / f"{split}{tag}-n{n}-s{seed}{'-clean' if clean else ''}"
    generate(out, split=split, n=n, seed=seed, config=SynthConfig(clean=clean, poses=poses), progress=True)
    return out


def _config(base: FitConfig, method: str, shape: bool, over: dict) -> FitConfig:
    """A row's settings: ``base`` with its method, L_shape switch and overrides (``fit.config.override``)."""
    cfg = replace(base, method=method, shape_loss=shape)
    for key, value in over.items():
        cfg = override(cfg, key, value)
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
    poses: str = "standard",
    protocol: str | None = None,
    checkpoint: str | Path | None = None,
    preset: str | None = None,
) -> dict:
    """Run every method of Table 1 (``study="methods"``) or Table 2 (``"iterations"``) and evaluate on a
    ``poses`` ("standard" | "wide") split, every method from the same base network.

    ``protocol`` (None: the study's own, ``default_protocol``): "masks" or "no-masks" (``PROTOCOLS``).
    Under "no-masks" no row uses L_shape (Table 1 keeps its rows without it) and the base network sees
    no masks (``RegressorConfig.use_masks=False``: the checkpoint's own setting when it is a no-mask
    network, else its mask channels are hidden). ``checkpoint`` (None: the protocol's shipped network)
    and ``preset`` (a ``PRESETS`` name; None: the protocol's) override the protocol's defaults;
    ``base``, a whole ``FitConfig``, overrides the preset (recorded as "custom")."""
    protocol = protocol or default_protocol(study)
    rows = table_rows(study, protocol)
    if methods:
        rows = tuple(r for r in rows if r[0] in methods)
    spec = PROTOCOLS[protocol]
    if checkpoint is not None:
        net = reg.load(checkpoint, device=device)
    else:
        net = reg.load_default(device=device, name=spec["network"])
    data = dataset_dir(split, n, seed, root, poses=poses)
    base_masks = net.config.use_masks
    if protocol == "no-masks":
        net.config = replace(net.config, use_masks=False)
    preset = "custom" if base is not None else preset or spec["preset"]
    base = base or FitConfig.preset(preset)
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
        row.update(_percentiles(ev["items"]))
        row["sec_per_item"] = wall / max(n, 1)
        row["failures"] = len(ev["failures"])
        results[label] = row
    shipped = f"shipped {spec['network']}"
    return {"split": split, "poses": poses, "n": n, "seed": seed, "study": study, "protocol": protocol,
            "preset": preset,
            "base": {"checkpoint": str(checkpoint) if checkpoint is not None else shipped,
                     "sees_masks": net.config.use_masks, "trained_with_masks": base_masks},
            "methods": results}  # fmt: skip


def _percentiles(items: list[dict]) -> dict[str, float | None]:
    """Median and 90th percentile over items of each ``PERCENTILE_KEYS`` metric (None if undefined)."""
    out: dict[str, float | None] = {}
    for k in PERCENTILE_KEYS:
        v = np.asarray([it[k] for it in items if it.get(k) is not None], dtype=float)
        out[f"{k}_median"] = float(np.median(v)) if v.size else None
        out[f"{k}_p90"] = float(np.percentile(v, 90)) if v.size else None
    return out


def format_benchmark(res: dict) -> str:
    """Paper-style table: one row per method, metrics in mm (mIoU in [0, 1]) and seconds per image;
    PA-MPJPE, PVE-T and PVE-T-SC also as median and 90th percentile over items."""
    keys = (*TABLE_KEYS, *(f"{k}_{q}" for k in PERCENTILE_KEYS for q in ("median", "p90")), "sec_per_item")
    width = {k: max(13, len(k) + 2) for k in keys}
    head = f"{'method':<15}" + "".join(f"{k:>{width[k]}}" for k in keys)
    poses = res.get("poses", "standard")
    title = f"split={res['split']} poses={poses} n={res['n']} seed={res['seed']}"
    title += f" protocol={res.get('protocol', 'masks')}"
    if res.get("preset"):
        title += f" preset={res['preset']}"
    lines = [title, head, "-" * len(head)]
    for label, row in res["methods"].items():
        cells = []
        for k in keys:
            v, w = row.get(k), width[k]
            cells.append(f"{'-':>{w}}" if v is None else f"{v:>{w}.3f}" if k in ("miou", "sec_per_item") else f"{v:>{w}.1f}")
        lines.append(f"{label:<15}" + "".join(cells))
    return "\n".join(lines)


def plot_figure4(results: list[dict], path: Path) -> Path:
    """The paper's Figure 4 analogue: MPJPE (x) against PVE-T (y), mm, one point per method and
    split, from ``run_benchmark`` results (``study="methods"``); written as a PNG (matplotlib)."""
    import matplotlib  # the viz / photo extra: only for the figure

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.8), dpi=120)
    markers = {"obese": "o", "standard": "s"}
    labels = [label for res in results for label in res["methods"]]
    colours = {lab: plt.cm.tab10(i % 10) for i, lab in enumerate(dict.fromkeys(labels))}
    for res in results:
        for label, row in res["methods"].items():
            if row.get("mpjpe") is None or row.get("pve_t") is None:
                continue
            ax.scatter(row["mpjpe"], row["pve_t"], marker=markers.get(res["split"], "^"), s=60,
                       color=colours[label], edgecolor="black", linewidth=0.5, zorder=3)  # fmt: skip
            ax.annotate(label, (row["mpjpe"], row["pve_t"]), textcoords="offset points", xytext=(5, 4), fontsize=7)
    for split, m in markers.items():
        if any(r["split"] == split for r in results):
            ax.scatter([], [], marker=m, color="white", edgecolor="black", label=f"{split} split")
    ax.set_xlabel("MPJPE (mm)")
    ax.set_ylabel("PVE-T (mm)")
    ax.set_title("Pose error against shape error (the paper's Figure 4)")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return atomic_write_bytes(path, buf.getvalue())


def save_json(res: dict, path: Path) -> None:
    atomic_write_json(path, res)


# ------------------------------------------------------------------------------------------ real data

# Table 2 of the paper (Human3.6M, no part masks: no L_shape): iterations per step 20 vs 100.
REAL_TABLES: dict[str, tuple[tuple[str, str, bool, dict], ...]] = {"ssp3d": TABLE1, "h36m": TABLE2}
REAL_KEYS: dict[str, tuple[str, ...]] = {
    "ssp3d": ("pve_t", "pve_t_torso", "pve_t_legs", "pve_t_arms", "pve_t_head", "pa_mpjpe", "mpjpe", "fb_acc"),
    "h36m": ("mpjpe", "pa_mpjpe"),
}


def keypoints3d_errors(fits_dir: Path, data_dir: Path) -> dict:
    """MPJPE / PA-MPJPE (mm) of the fits' ``joints3d`` against the dataset's 3D keypoints annotation
    extra (``keypoints3d``: 17 rows [x, y, z, v] COCO-17 metres, camera frame, as the Human3.6M reader
    writes it); only labelled joints (v > 0) count, MPJPE after mid-hip alignment (items with both hips).
    Returns {"n", "mean": {"mpjpe", "pa_mpjpe"}, "failures": [{"stem", "reason"}]}."""
    ds = Dataset(data_dir)
    status = {it["stem"]: it for it in read_fits(fits_dir / "fits", check_files=False).items}
    rows: dict[str, list[float]] = {"mpjpe": [], "pa_mpjpe": []}
    failures = []
    for i, stem in enumerate(ds.stems):
        k3 = ds.extras(i)["annotation"].get("keypoints3d")
        if k3 is None:
            continue
        entry = status.get(stem)
        path = fits_dir / "fits" / f"{stem}.npz"
        if entry is None or entry["status"] != "ok" or not path.is_file():
            failures.append({"stem": stem, "reason": (entry or {}).get("error") or "no fit"})
            continue
        gt = np.asarray(k3, np.float64).reshape(17, 4)
        with np.load(path) as z:
            pred = np.asarray(z["joints3d"], np.float64)
        vis = gt[:, 3] > 0
        if vis.sum() < 3:
            continue
        p, g = torch.as_tensor(pred[vis])[None], torch.as_tensor(gt[vis, :3])[None]
        rows["pa_mpjpe"].append(float(M.pa_mpjpe(p, g)[0]))
        if vis[11] and vis[12]:
            ph, gh = pred[11:13].mean(0), gt[11:13, :3].mean(0)
            rows["mpjpe"].append(float(np.linalg.norm((pred[vis] - ph) - (gt[vis, :3] - gh), axis=1).mean() * 1000))
    mean = {k: (float(np.mean(v)) if v else None) for k, v in rows.items()}
    return {"n": len(rows["pa_mpjpe"]), "mean": mean, "failures": failures}


def run_real_benchmark(
    dataset: str,
    root: Path,
    work: Path,
    base: FitConfig,
    *,
    convert_config=None,
    batch_size: int = 32,
    device: str = "cpu",
    limit: int | None = None,
    progress: bool = True,
    methods: list[str] | None = None,
) -> dict:
    """The paper's table on real data: convert ``root`` (``everybody.convert``) into ``work/data``, fit
    every row of Table 1 (``dataset="ssp3d"``) or Table 2 (``"h36m"``) from ``base``'s network and body
    model into ``work/fits/<row>``, and evaluate (``evaluate`` on the gt npz for SSP-3D; the 3D keypoints
    of the annotations for Human3.6M, whose SPIN npz has no camera). The conversion resumes; fits are
    recomputed. ``convert_config``: a ``ConvertConfig`` (default: ``base``'s SMPL file for gt and, for
    SSP-3D, the paper's PVE-T >= 22.5 mm subset)."""
    if dataset not in REAL_TABLES:
        raise ValueError(f"dataset {dataset!r}: the real-data tables are {', '.join(REAL_TABLES)}")
    work = Path(work)
    if convert_config is None:
        smpl = Path(base.model_path) if base.model_path else None
        convert_config = ConvertConfig(smpl_path=smpl, pvet_subset=dataset == "ssp3d" and smpl is not None)
    data = work / "data"
    report = convert(dataset, root, data, convert_config)
    models = load_fit_models(base, device)  # loaded once, shared by every row
    rows = REAL_TABLES[dataset]
    if methods:
        rows = tuple(r for r in rows if r[0] in methods)
    results: dict[str, dict] = {}
    n = None
    for label, method, shape, over in rows:
        cfg = _config(base, method, shape, over)
        fits = work / "fits" / label
        if fits.exists():
            shutil.rmtree(fits)
        t0 = time.perf_counter()
        summary = fit_dataset(data, fits, cfg, models=models, batch_size=batch_size, device=device,
                              progress=progress, limit=limit)  # fmt: skip
        wall = time.perf_counter() - t0
        n = len(summary["items"])
        if dataset == "h36m":
            ev = keypoints3d_errors(fits, data)
            row = dict(ev["mean"])
        else:
            ev = evaluate(fits, data, device=device, progress=False)
            row = {k: ev["mean"].get(k) for k in ev["mean"]}
        if "items" in ev:  # per-item figures (the 3D-keypoint scoring of h36m has none)
            row.update(_percentiles(ev["items"]))
        row["sec_per_item"] = wall / max(n, 1)
        row["failures"] = len(ev["failures"])
        results[label] = row
    return {"dataset": dataset, "root": str(root), "n": n or 0, "body_model": base.body_model,
            "pose_prior": base.pose_prior, "converted": report.written + report.kept, "methods": results}  # fmt: skip


def format_real_benchmark(res: dict) -> str:
    """Table 1 (SSP-3D: PVE-T and its parts, PA-MPJPE, MPJPE, FB acc) or Table 2 (Human3.6M: MPJPE,
    PA-MPJPE) layout, mm, one row per method, with seconds per image and failures."""
    keys = (*REAL_KEYS[res["dataset"]], "sec_per_item", "failures")
    head = f"{'method':<15}" + "".join(f"{k:>13}" for k in keys)
    title = {"ssp3d": "Table 1 (SSP-3D)", "h36m": "Table 2 (Human3.6M)"}[res["dataset"]]
    lines = [f"{title}: n={res['n']} body={res['body_model']} pose_prior={res['pose_prior']}", head, "-" * len(head)]
    for label, row in res["methods"].items():
        cells = []
        for k in keys:
            v = row.get(k)
            if v is None:
                cells.append(f"{'-':>13}")
            elif k == "failures":
                cells.append(f"{int(v):>13d}")
            else:
                cells.append(f"{v:>13.3f}" if k in ("fb_acc", "sec_per_item") else f"{v:>13.2f}")
        lines.append(f"{label:<15}" + "".join(cells))
    return "\n".join(lines)
