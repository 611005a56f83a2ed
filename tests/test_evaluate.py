"""End-to-end tests of everybody.evaluate on tiny hand-built dataset and fit directories."""

from __future__ import annotations

import csv
import importlib
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from everybody import evaluate as E
from everybody import metrics as M
from everybody.data import DataFileNotFound, read_fits
from everybody.data.layout import resolve_fits_dir

HW = (96, 80)
K = np.array([[220.0, 0.0, 40.0], [0.0, 220.0, 48.0], [0.0, 0.0, 1.0]])
STEMS = ("a", "b", "c")



def _has_render() -> bool:
    try:
        render = importlib.import_module("everybody.render")
    except ImportError:
        return False
    return all(hasattr(render, f) for f in ("hard_part_labels",))


HAS_RENDER = _has_render()
needs_render = pytest.mark.skipif(not HAS_RENDER, reason="everybody.render (hard_part_labels) missing")


@pytest.fixture(scope="module")
def bodies() -> dict:
    """Three coarse Anny bodies, upright, 3 m in front of the camera, with distinct shapes."""
    from everybody.body import load

    model = load("anny", topology="notoes_collapse10pc")
    g = torch.Generator().manual_seed(0)
    shape = (model.mean_shape(3) + 0.25 * (torch.rand(3, model.num_shape, generator=g) - 0.5)).clamp(0, 1)
    pose = model.zero_pose(3)
    pose[:, 0] = model.upright_orient
    with torch.no_grad():
        out = model(pose, shape, transl=torch.tensor([[0.0, 0.1, 3.0]]).expand(3, 3))
    return {
        "model": model,
        "joints": out.joints.double().numpy(),
        "vertices": out.vertices.double().numpy(),
        "rest": out.rest_vertices.double().numpy(),
    }


def _write_npz(path: Path, joints, vertices, rest, body_model: str, anthropometry: dict | None = None) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    d = {
        "joints3d": np.asarray(joints, np.float32),
        "vertices": np.asarray(vertices, np.float32),
        "rest_vertices": np.asarray(rest, np.float32),
        "body_model": np.array(body_model),
        "params": np.array(json.dumps({"note": "test"})),
        "K": K.astype(np.float32),
    }
    if anthropometry is not None:
        d["anthropometry"] = np.array(json.dumps(anthropometry))
    np.savez(path, **d)


def _render(bodies: dict, vertices: np.ndarray) -> np.ndarray:
    from everybody.camera import project
    from everybody.render import hard_part_labels

    model = bodies["model"]
    v = torch.as_tensor(vertices, dtype=torch.float32)
    pix, depth = project(v, torch.as_tensor(K, dtype=torch.float32).expand(v.shape[0], 3, 3))
    return hard_part_labels(pix, depth, model.faces, model.face_parts, HW).numpy().astype(np.uint8)


def _dataset(root: Path, bodies: dict, *, masks: bool, anthropometry: bool = False) -> Path:
    ds = root / "dataset"
    images = [{"id": i, "file_name": f"{s}.png", "width": HW[1], "height": HW[0]} for i, s in enumerate(STEMS)]
    ds.mkdir(parents=True)
    (ds / "annotations.json").write_text(json.dumps({"images": images, "annotations": [], "categories": []}))
    mid = bodies["model"].id
    for i, s in enumerate(STEMS):
        anth = {"height_m": 1.70 + 0.01 * i, "waist_m": 0.9, "mass_kg": 70.0, "bmi": 24.0} if anthropometry else None
        _write_npz(ds / "gt" / f"{s}.npz", bodies["joints"][i], bodies["vertices"][i], bodies["rest"][i], mid, anth)
    if masks:
        (ds / "masks").mkdir()
        for s, lab in zip(STEMS, _render(bodies, bodies["vertices"]), strict=True):
            Image.fromarray(lab, mode="L").save(ds / "masks" / f"{s}.png")
    return ds


def _fits(root: Path, bodies: dict, *, shift=(0.0, 0.0, 0.0), skip=(), failed=(), anthropometry: bool = False,
          rest=None) -> Path:
    fd = root / "run"
    mid = bodies["model"].id
    t = np.asarray(shift)
    items = []
    for i, s in enumerate(STEMS):
        if s in failed:
            items.append({"stem": s, "status": "failed", "error": "diverged", "seconds": 0.1, "losses": {}})
            continue
        items.append({"stem": s, "status": "ok", "seconds": 0.1, "losses": {}})
        if s in skip:
            continue
        anth = {"height_m": 1.75, "waist_m": 1.0, "mass_kg": 72.5} if anthropometry else None
        r = bodies["rest"][i] if rest is None else rest[i]
        _write_npz(fd / "fits" / f"{s}.npz", bodies["joints"][i] + t, bodies["vertices"][i] + t, r, mid, anth)
    (fd / "fits" / "summary.json").write_text(json.dumps({"method": "omr", "settings": {}, "items": items}))
    return fd


def _no_nan_json(result: dict) -> dict:
    return json.loads(json.dumps(result, allow_nan=False))


# ----------------------------------------------------------------------------- 3D only (no render needed)


def test_identical_fits_give_zero_3d_errors(tmp_path: Path, bodies: dict) -> None:
    ds = _dataset(tmp_path, bodies, masks=False)
    res = E.evaluate(_fits(tmp_path, bodies), ds, progress=False, batch_size=2)
    assert res["n"] == 3 and res["n_gt"] == 3 and res["failures"] == []
    assert set(res["mean"]) == set(E.METRIC_KEYS) == set(res["median"])
    for k in E.METRIC_KEYS[:9]:
        assert res["mean"][k] == pytest.approx(0.0, abs=1e-3), k
    for k in E.METRIC_KEYS[9:]:  # no masks: undefined, reported as None
        assert res["mean"][k] is None
    assert [it["stem"] for it in res["items"]] == list(STEMS)
    assert res["method"] == "omr"
    _no_nan_json(res)


def test_translated_fit_has_zero_mpjpe_and_fits_dir_forms(tmp_path: Path, bodies: dict) -> None:
    ds = _dataset(tmp_path, bodies, masks=False)
    fd = _fits(tmp_path, bodies, shift=(0.2, -0.1, 0.5))
    for d in (fd, fd / "fits"):
        res = E.evaluate(d, ds, progress=False)
        assert res["mean"]["mpjpe"] == pytest.approx(0.0, abs=1e-3)
        assert res["mean"]["pa_mpjpe"] == pytest.approx(0.0, abs=1e-3)
        assert res["mean"]["pve"] == pytest.approx(0.0, abs=1e-3)


def test_shape_error_matches_metrics(tmp_path: Path, bodies: dict) -> None:
    ds = _dataset(tmp_path, bodies, masks=False)
    other = bodies["rest"][[1, 2, 0]]  # each fit carries another body's shape
    res = E.evaluate(_fits(tmp_path, bodies, rest=other), ds, progress=False)
    want = M.pve_t(torch.as_tensor(other, dtype=torch.float32).double(), torch.as_tensor(bodies["rest"], dtype=torch.float32).double())
    got = [it["pve_t"] for it in res["items"]]
    assert got == pytest.approx(want.tolist(), rel=1e-5)
    assert min(got) > 1.0
    assert res["mean"]["pve_t"] == pytest.approx(float(want.mean()), rel=1e-5)
    assert res["median"]["pve_t"] == pytest.approx(float(want.median()), rel=1e-5)
    parts = [res["mean"][f"pve_t_{p}"] for p in ("torso", "legs", "arms", "head")]
    assert all(p is not None and p > 0 for p in parts)


def test_missing_and_failed_fits_are_failures(tmp_path: Path, bodies: dict) -> None:
    ds = _dataset(tmp_path, bodies, masks=False)
    res = E.evaluate(_fits(tmp_path, bodies, skip=("c",), failed=("b",)), ds, progress=False)
    assert res["n"] == 1 and res["n_gt"] == 3
    reasons = {f["stem"]: f["reason"] for f in res["failures"]}
    assert set(reasons) == {"b", "c"}
    assert "diverged" in reasons["b"] and "missing" in reasons["c"] and "c.npz" in reasons["c"]
    assert [it["stem"] for it in res["items"]] == ["a"]
    table = E.format_table(res)
    assert "1 of 3" in table and "2 failures" in table


def test_corrupt_fit_and_bad_gt_are_item_failures(tmp_path: Path, bodies: dict) -> None:
    ds = _dataset(tmp_path, bodies, masks=False)
    fd = _fits(tmp_path, bodies)
    np.savez(fd / "fits" / "a.npz", joints3d=np.zeros((17, 3), np.float32))
    res = E.evaluate(fd, ds, progress=False)
    assert res["n"] == 2
    assert res["failures"][0]["stem"] == "a" and res["failures"][0]["reason"].endswith("a.npz: vertices: missing")
    np.savez(ds / "gt" / "b.npz", joints3d=np.zeros((16, 3), np.float32))  # one bad gt file: only b fails
    res = E.evaluate(fd, ds, progress=False)
    assert res["n"] == 1 and res["n_gt"] == 3 and [it["stem"] for it in res["items"]] == ["c"]
    assert any(f["stem"] == "b" and "b.npz" in f["reason"] for f in res["failures"])
    with pytest.raises(FileNotFoundError, match="annotations.json"):
        E.evaluate(fd, tmp_path / "run", progress=False)


def test_vertex_count_mismatch_gives_undefined_mesh_errors(tmp_path: Path, bodies: dict) -> None:
    ds = _dataset(tmp_path, bodies, masks=False)
    fd = _fits(tmp_path, bodies)
    _write_npz(fd / "fits" / "b.npz", bodies["joints"][1], bodies["vertices"][1][:-5], bodies["rest"][1][:-5], "smpl/neutral")
    res = E.evaluate(fd, ds, progress=False)
    item = res["items"][1]
    assert item["mpjpe"] == pytest.approx(0.0, abs=1e-3)
    assert item["pve"] is None and item["pve_t"] is None and item["pve_t_head"] is None
    assert res["items"][0]["pve"] == pytest.approx(0.0, abs=1e-3)
    assert any("differ in vertex count" in w for w in res["warnings"])
    _no_nan_json(res)


def test_anthropometry_errors(tmp_path: Path, bodies: dict) -> None:
    ds = _dataset(tmp_path, bodies, masks=False, anthropometry=True)
    res = E.evaluate(_fits(tmp_path, bodies, anthropometry=True), ds, progress=False)
    assert [it["height_err_mm"] for it in res["items"]] == pytest.approx([50.0, 40.0, 30.0])
    assert res["mean"]["waist_err_mm"] == pytest.approx(100.0)
    assert res["mean"]["mass_err_kg"] == pytest.approx(2.5)
    assert res["mean"]["bmi_err"] is None  # the fit carries no BMI
    assert "height_err_mm" in E.format_table(res)
    _no_nan_json(res)


def test_csv_and_table(tmp_path: Path, bodies: dict) -> None:
    ds = _dataset(tmp_path, bodies, masks=False)
    res = E.evaluate(_fits(tmp_path, bodies, skip=("b",)), ds, progress=False)
    out = tmp_path / "out" / "items.csv"
    E.write_per_item_csv(res, out)
    rows = list(csv.DictReader(out.open()))
    assert [r["stem"] for r in rows] == ["a", "c", "b"]
    assert float(rows[0]["mpjpe"]) == pytest.approx(0.0, abs=1e-3)
    assert rows[0]["miou"] == "" and rows[2]["failure"].startswith("missing")
    lines = E.format_table(res).splitlines()
    assert lines[0].split()[:4] == ["metric", "unit", "mean", "median"]
    assert any(line.startswith("pve_t_sc") and " mm " in line for line in lines)
    assert len({len(line) for line in lines[2:-1] if line.startswith("pve")}) == 1  # aligned columns


# ----------------------------------------------------------------------------- segmentation (needs render)


@needs_render
def test_identical_fit_gives_perfect_segmentation(tmp_path: Path, bodies: dict) -> None:
    ds = _dataset(tmp_path, bodies, masks=True)
    lab = np.asarray(Image.open(ds / "masks" / "a.png"))
    assert {1, 2, 5, 6} <= set(np.unique(lab).tolist())  # the body is visible with its parts
    res = E.evaluate(_fits(tmp_path, bodies), ds, progress=False)
    for k in ("miou", "fb_acc", "fb_f1", "part_acc", "part_f1"):
        assert res["mean"][k] == pytest.approx(1.0), k
        assert res["pooled"].get(k, 1.0) == pytest.approx(1.0), k
    _no_nan_json(res)


@needs_render
def test_moved_fit_lowers_segmentation(tmp_path: Path, bodies: dict) -> None:
    ds = _dataset(tmp_path, bodies, masks=True)
    res = E.evaluate(_fits(tmp_path, bodies, shift=(0.15, 0.0, 0.0)), ds, progress=False)
    assert res["mean"]["mpjpe"] == pytest.approx(0.0, abs=1e-3)
    assert 0.0 < res["mean"]["miou"] < 0.9
    assert res["mean"]["part_acc"] < 1.0 and res["mean"]["fb_f1"] < 1.0
    # the evaluator's numbers are those of the metric functions on the rendered label maps
    moved = _render(bodies, bodies["vertices"] + np.array([0.15, 0.0, 0.0]))
    gt = torch.as_tensor(np.stack([np.asarray(Image.open(ds / "masks" / f"{s}.png")) for s in STEMS]))
    want = M.miou(torch.as_tensor(moved), gt)
    assert [it["miou"] for it in res["items"]] == pytest.approx(want.tolist(), rel=1e-4)


@needs_render
def test_silhouette_masks_give_fb_only(tmp_path: Path, bodies: dict) -> None:
    ds = _dataset(tmp_path, bodies, masks=True)
    for s in STEMS:
        p = ds / "masks" / f"{s}.png"
        lab = np.asarray(Image.open(p))
        Image.fromarray(np.where(lab > 0, 255, 0).astype(np.uint8), mode="L").save(p)
    res = E.evaluate(_fits(tmp_path, bodies), ds, progress=False)
    assert res["mean"]["fb_acc"] == pytest.approx(1.0) and res["mean"]["fb_f1"] == pytest.approx(1.0)
    assert res["mean"]["miou"] is None and res["pooled"]["part_f1"] is None
    assert math.isclose(res["pooled"]["fb_acc"], 1.0)


# ----------------------------------------------------------------------------- one rule each (format layer)


@needs_render
def test_subfolder_stems_and_mode_1_masks_follow_the_dataset_reader(tmp_path: Path, bodies: dict) -> None:
    """Stems keep subfolders ("sub/a.png" -> gt/sub/a.npz, masks/sub/a.png, fits/sub/a.npz) and a
    bilevel (mode "1") mask PNG is read as a 0/255 silhouette: the rules of ``everybody.data``."""
    ds = _dataset(tmp_path, bodies, masks=True)
    ann = json.loads((ds / "annotations.json").read_text())
    ann["images"][0]["file_name"] = "sub/a.png"
    (ds / "annotations.json").write_text(json.dumps(ann))
    for folder, ext in (("gt", ".npz"), ("masks", ".png")):
        (ds / folder / "sub").mkdir()
        (ds / folder / f"a{ext}").rename(ds / folder / "sub" / f"a{ext}")
    p = ds / "masks" / "b.png"
    Image.fromarray(np.asarray(Image.open(p)) > 0).save(p)  # bool array -> a mode "1" PNG
    assert Image.open(p).mode == "1"
    fd = _fits(tmp_path, bodies)
    (fd / "fits" / "sub").mkdir()
    (fd / "fits" / "a.npz").rename(fd / "fits" / "sub" / "a.npz")
    summary = json.loads((fd / "fits" / "summary.json").read_text())
    summary["items"][0]["stem"] = "sub/a"
    (fd / "fits" / "summary.json").write_text(json.dumps(summary))

    view, failures = E.eval_view(ds)
    assert view.stems == ["sub/a", "b", "c"] and not failures
    assert view.load_mask(1)[1] == "silhouette" and view.load_mask(0)[1] == "parts"
    res = E.evaluate(fd, ds, progress=False)
    assert res["failures"] == [] and res["n"] == 3
    items = {it["stem"]: it for it in res["items"]}
    assert set(items) == {"sub/a", "b", "c"}
    assert items["sub/a"]["mpjpe"] == pytest.approx(0.0, abs=1e-3)
    assert items["sub/a"]["miou"] == pytest.approx(1.0)
    assert items["b"]["fb_acc"] == pytest.approx(1.0) and items["b"]["miou"] is None


def test_images_entries_follow_the_reader_rule_one_by_one(tmp_path: Path, bodies: dict) -> None:
    """An ``images`` entry that breaks the dataset reader's rule (here: no id, a duplicate stem)
    is a failure of that item only; the others are scored."""
    ds = _dataset(tmp_path, bodies, masks=False)
    ann = json.loads((ds / "annotations.json").read_text())
    del ann["images"][1]["id"]
    ann["images"].append({"id": 7, "file_name": "c.jpg", "width": HW[1], "height": HW[0]})  # stem "c" again
    (ds / "annotations.json").write_text(json.dumps(ann))
    res = E.evaluate(_fits(tmp_path, bodies), ds, progress=False)
    assert [it["stem"] for it in res["items"]] == ["a"]
    reasons = {f["stem"]: f["reason"] for f in res["failures"]}
    assert set(reasons) == {"b.png", "c"} and "images[1].id: missing" in reasons["b.png"]
    assert res["n_gt"] == 4 and "stem 'c'" in reasons["c"]


def test_fit_directory_rule_is_shared_with_read_fits(tmp_path: Path, bodies: dict) -> None:
    """``FITS/fits`` if it exists, else ``FITS``: evaluate and read_fits resolve alike."""
    ds = _dataset(tmp_path, bodies, masks=False)
    fd = _fits(tmp_path, bodies)
    assert resolve_fits_dir(fd) == resolve_fits_dir(fd / "fits") == fd / "fits"
    assert read_fits(fd).dir == read_fits(fd / "fits").dir == fd / "fits"
    bare = tmp_path / "bare"  # npz files without a summary: eval scores them and warns
    bare.mkdir()
    for s in STEMS:
        (fd / "fits" / f"{s}.npz").rename(bare / f"{s}.npz")
    res = E.evaluate(bare, ds, progress=False)
    assert res["n"] == 3 and res["method"] is None and any("summary.json" in w for w in res["warnings"])
    with pytest.raises(DataFileNotFound, match=str(bare / "summary.json")):
        read_fits(bare)
