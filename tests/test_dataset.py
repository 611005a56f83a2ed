"""Tests of dataset / fit directory I/O (FORMAT.md), the torch wrapper and atomic writes."""

from __future__ import annotations

import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from PIL import Image

from everybody.body.keypoints import COCO17_NAMES
from everybody.data import (
    DataError,
    DataFileNotFound,
    Dataset,
    DatasetWriter,
    FitWriter,
    TorchDataset,
    iter_batches,
    read_fits,
    read_gt,
    write_gt,
)
from everybody.data.annotations import parse_image_entries
from everybody.data.layout import check_stem, resolve_fits_dir, stem_of
from everybody.data.records import parse_params
from everybody.io_utils import atomic_write_json, save_npz_atomic

HYP = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])


# ----------------------------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------------------------


def _kps(rng: np.random.Generator, W: int, H: int) -> np.ndarray:
    k = np.zeros((17, 3), np.float32)
    k[:, 0] = rng.uniform(0, W, 17)
    k[:, 1] = rng.uniform(0, H, 17)
    k[:, 2] = rng.integers(0, 3, 17)
    return k


def _K(W: int, H: int) -> np.ndarray:
    return np.array([[500.0, 0, W / 2], [0, 510.0, H / 2], [0, 0, 1]], np.float32)


def _gt(n: int = 6, seed: int = 0) -> dict[str, Any]:
    rng = np.random.default_rng(seed)
    return {
        "joints3d": rng.normal(size=(17, 3)).astype(np.float32),
        "vertices": rng.normal(size=(n, 3)).astype(np.float32),
        "rest_vertices": rng.normal(size=(n, 3)).astype(np.float32),
        "body_model": "anny-0.6.2/anny",
        "params": {"pose": [[0.0, 0.1, 0.2]], "shape": {"height": 0.5}},
        "K": _K(64, 48),
        "anthropometry": {"height_m": 1.7, "mass_kg": 70.0},
    }


def _parts_mask(rng: np.random.Generator, W: int, H: int) -> np.ndarray:
    return rng.integers(0, 7, size=(H, W)).astype(np.uint8)


def _records(n: int = 3, W: int = 16, H: int = 12, seed: int = 0, gt: bool = True) -> list[dict[str, Any]]:
    """Keyword arguments of ``DatasetWriter.add`` for n items: item 0 has a part mask, item 1 a
    silhouette, item 2 no mask; even items have K."""
    rng = np.random.default_rng(seed)
    recs = []
    for i in range(n):
        kps = _kps(rng, W, H)
        kps[0, 2] = 2
        image = rng.integers(0, 256, size=(H, W, 3)).astype(np.uint8)
        if i == 0:
            mask = _parts_mask(rng, W, H)
        elif i == 1:
            mask = (rng.random((H, W)) > 0.5) * np.uint8(255)
        else:
            mask = None
        recs.append(
            {
                "stem": f"img_{i:03d}",
                "keypoints": kps,
                "bbox": [1.0, 2.0, 10.0, 8.0],
                "width": W,
                "height": H,
                "K": _K(W, H) if i % 2 == 0 else None,
                "image": image,
                "mask": mask,
                "gt": _gt(seed=i) if gt else None,
            }
        )
    return recs


def _write_small(root: Path, **kw: Any) -> list[dict[str, Any]]:
    """Write ``_records(**kw)`` as a dataset; returns them."""
    recs = _records(**kw)
    with DatasetWriter(root) as w:
        for rec in recs:
            w.add(**rec)
    return recs


def _annotations(root: Path) -> dict[str, Any]:
    return json.loads((root / "annotations.json").read_text())


def _rewrite(root: Path, obj: dict[str, Any]) -> None:
    (root / "annotations.json").write_text(json.dumps(obj))


# ----------------------------------------------------------------------------------------------
# round trips
# ----------------------------------------------------------------------------------------------

_coord = st.floats(-2000, 2000, allow_nan=False, allow_infinity=False, width=32)
_item = st.fixed_dictionaries(
    {
        "width": st.integers(1, 12),
        "height": st.integers(1, 12),
        "kps": st.lists(st.tuples(_coord, _coord, st.sampled_from([0, 1, 2])), min_size=17, max_size=17),
        "bbox": st.tuples(_coord, _coord, st.floats(0, 1000, width=32), st.floats(0, 1000, width=32)),
        "has_K": st.booleans(),
        "mask": st.sampled_from(["none", "parts", "silhouette"]),
        "image": st.booleans(),
        "gt": st.booleans(),
    }
)


@HYP
@given(items=st.lists(_item, min_size=1, max_size=4), seed=st.integers(0, 2**16))
def test_write_read_round_trip(items: list[dict[str, Any]], seed: int) -> None:
    with tempfile.TemporaryDirectory() as d1, tempfile.TemporaryDirectory() as d2:
        written = []
        for d in (d1, d2):  # the same content twice -> byte-identical annotations.json
            rng = np.random.default_rng(seed)
            w = DatasetWriter(d)
            for i, it in enumerate(items):
                W, H = it["width"], it["height"]
                mask = None
                if it["mask"] == "parts":
                    mask = np.random.default_rng(seed + i).integers(0, 7, (H, W)).astype(np.uint8)
                elif it["mask"] == "silhouette":
                    mask = np.zeros((H, W), np.uint8)
                    mask[: max(1, H // 2)] = 255
                image = (
                    np.random.default_rng(seed + i).integers(0, 256, (H, W, 3)).astype(np.uint8)
                    if it["image"]
                    else None
                )
                kps = np.array(it["kps"], np.float32)
                K = (
                    np.array([[rng.uniform(10, 1000), 0, W / 2], [0, 400.0, H / 2], [0, 0, 1]])
                    if it["has_K"]
                    else None
                )
                w.add(
                    f"s{i}",
                    kps,
                    list(it["bbox"]),
                    W,
                    H,
                    K=K,
                    image=image,
                    mask=mask,
                    gt=_gt(3, i) if it["gt"] else None,
                )
                if d == d1:
                    written.append((kps, K, image, mask))
            w.close()
        assert (Path(d1) / "annotations.json").read_bytes() == (Path(d2) / "annotations.json").read_bytes()

        ds = Dataset(d1)
        assert len(ds) == len(items) and ds.stems == [f"s{i}" for i in range(len(items))]
        for i, (it, (kps, K, image, mask)) in enumerate(zip(items, written, strict=True)):
            item = ds.item(i)
            assert item.stem == f"s{i}" and item.file_name == f"s{i}.png"
            assert (item.width, item.height) == (it["width"], it["height"])
            assert item.keypoints.dtype == np.float32 and item.keypoints.shape == (17, 3)
            np.testing.assert_array_equal(item.keypoints[:, 2], kps[:, 2])
            lab = kps[:, 2] > 0
            np.testing.assert_allclose(item.keypoints[lab, :2], kps[lab, :2], atol=2e-3)
            assert (item.keypoints[~lab] == 0).all()  # v = 0 rows are written as zeros
            np.testing.assert_allclose(item.bbox, np.array(it["bbox"], np.float32), atol=2e-3)
            assert (item.K is None) == (K is None)
            if K is not None:
                np.testing.assert_allclose(item.K, K, rtol=1e-5, atol=1e-5)
            assert item.has_image == it["image"] and item.has_gt == it["gt"]
            assert item.has_mask == (it["mask"] != "none")
            if image is not None:
                np.testing.assert_array_equal(ds.load_image(i), image)
            if mask is not None:
                labels, kind = ds.load_mask(i)
                assert kind == it["mask"]
                np.testing.assert_array_equal(labels, mask)
            if it["gt"]:
                gt, ref = ds.load_gt(i), _gt(3, i)
                for key in ("joints3d", "vertices", "rest_vertices", "K"):
                    np.testing.assert_array_equal(gt[key], ref[key])
                    assert gt[key].dtype == np.float32
                assert gt["body_model"] == ref["body_model"] and gt["params"] == ref["params"]
                assert gt["anthropometry"] == ref["anthropometry"]


def test_annotations_are_coco(tmp_path: Path) -> None:
    _write_small(tmp_path)
    obj = _annotations(tmp_path)
    assert [im["id"] for im in obj["images"]] == [1, 2, 3]
    assert [a["image_id"] for a in obj["annotations"]] == [1, 2, 3]
    cat = obj["categories"][0]
    assert cat["id"] == 1 and cat["name"] == "person" and cat["keypoints"] == list(COCO17_NAMES)
    assert len(cat["skeleton"]) == 19
    a = obj["annotations"][0]
    assert a["category_id"] == 1 and a["iscrowd"] == 0 and len(a["keypoints"]) == 51
    assert a["num_keypoints"] == sum(1 for v in a["keypoints"][2::3] if v > 0)
    assert "camera" in obj["images"][0] and "camera" not in obj["images"][1]
    # keys sorted, so output is deterministic
    text = (tmp_path / "annotations.json").read_text()
    assert text.index('"annotations"') < text.index('"categories"') < text.index('"images"')
    assert not list(tmp_path.rglob("*.tmp"))  # no temporary files left


def test_silhouette_is_recognised(tmp_path: Path) -> None:
    _write_small(tmp_path)
    ds = Dataset(tmp_path)
    labels, kind = ds.load_mask(1)
    assert kind == "silhouette" and set(np.unique(labels).tolist()) <= {0, 255}
    _, kind0 = ds.load_mask(0)
    assert kind0 == "parts"
    # a silhouette written by another tool (mode L PNG, values 0/255) is recognised too
    sil = np.zeros((12, 16), np.uint8)
    sil[3:9, 4:12] = 255
    Image.fromarray(sil, mode="L").save(tmp_path / "masks" / "img_000.png")
    labels, kind = ds.load_mask(0)
    assert kind == "silhouette"
    np.testing.assert_array_equal(labels, sil)


# ----------------------------------------------------------------------------------------------
# malformed inputs
# ----------------------------------------------------------------------------------------------


def _err(root: Path) -> str:
    with pytest.raises(DataError) as info:
        Dataset(root)
    msg = str(info.value)
    assert "\n" not in msg and "annotations.json" in msg
    return msg


def test_errors_are_one_line_and_picklable() -> None:
    import pickle

    for err in (DataError("a.json", "x[1]", "bad\nvalue"), DataFileNotFound("b.png", None)):
        back = pickle.loads(pickle.dumps(err))
        assert type(back) is type(err) and str(back) == str(err) and "\n" not in str(err)
    assert str(DataError("a.json", "x[1]", "bad")) == "a.json: x[1]: bad"
    assert isinstance(DataFileNotFound("b.png", None), FileNotFoundError)


def test_missing_annotations(tmp_path: Path) -> None:
    with pytest.raises(DataFileNotFound, match="annotations.json: file not found"):
        Dataset(tmp_path)
    with pytest.raises(FileNotFoundError):
        Dataset(tmp_path)
    with pytest.raises(FileNotFoundError, match="dataset directory not found"):
        Dataset(tmp_path / "nope")
    (tmp_path / "annotations.json").write_text("{not json")
    assert "invalid JSON at line 1" in _err(tmp_path)


@pytest.mark.parametrize(
    ("mutate", "expected"),
    [
        (lambda o: o.pop("images"), "images: missing"),
        (lambda o: o.pop("annotations"), "annotations: missing"),
        (lambda o: o.pop("categories"), "categories: missing"),
        (lambda o: o.update(categories=[]), "categories: no category with id 1"),
        (lambda o: o["categories"][0].update(keypoints=["a"] * 17), "categories[id=1].keypoints"),
        (lambda o: o["images"][1].pop("width"), "images[1].width: missing"),
        (lambda o: o["images"][1].update(width=0), "images[1].width: expected a positive integer, got 0"),
        (lambda o: o["images"][1].update(height=12.5), "images[1].height: expected a positive integer"),
        (lambda o: o["images"][2].update(id=1), "images[2].id: duplicate image id 1"),
        (lambda o: o["images"][2].update(file_name="../x.png"), "images[2].file_name"),
        (lambda o: o["images"][2].update(file_name="img_000.jpg"), "stem 'img_000' also used by images[0]"),
        (
            lambda o: o["images"][0].update(camera={"K": [[1, 0, 0], [0, 1, 0]]}),
            "images[0].camera.K: expected a 3x3",
        ),
        (
            lambda o: o["images"][0].update(camera={"K": [[1, 0, 0], [0, 1, 0], [0, 0, 2]]}),
            "images[0].camera.K",
        ),
        (lambda o: o["images"][0].update(camera={"K": [[-1, 0, 0], [0, 1, 0], [0, 0, 1]]}), "focal lengths"),
        (lambda o: o["annotations"][1].pop("keypoints"), "annotations[1].keypoints: missing"),
        (lambda o: o["annotations"][1].pop("bbox"), "annotations[1].bbox: missing"),
        (
            lambda o: o["annotations"][2].update(keypoints=[0.0] * 48),
            "annotations[2].keypoints: expected 51 numbers, got 48",
        ),
        (
            lambda o: o["annotations"][0]["keypoints"].__setitem__(3, "x"),
            "annotations[0].keypoints[3]: expected a number",
        ),
        (
            lambda o: o["annotations"][0]["keypoints"].__setitem__(4, True),
            "annotations[0].keypoints[4]: expected a number",
        ),
        (lambda o: o["annotations"][0]["keypoints"].__setitem__(5, 3), "keypoint 1 (left_eye) has v=3"),
        (
            lambda o: o["annotations"][0].update(bbox=[0, 0, 1]),
            "annotations[0].bbox: expected 4 numbers, got 3",
        ),
        (lambda o: o["annotations"][0].update(bbox=[0, 0, -1, 1]), "annotations[0].bbox: width and height"),
        (lambda o: o["annotations"][0].update(category_id=2), "annotations[0].category_id"),
        (lambda o: o["annotations"][0].update(image_id=99), "annotations[0].image_id: 99 is not the id"),
        (lambda o: o["annotations"][1].update(image_id=1), "image 1 already has annotations[0]"),
        (lambda o: o["annotations"].pop(2), "images[2]: image id 3 (img_002.png) has no annotation"),
    ],
)
def test_malformed_annotations(tmp_path: Path, mutate: Any, expected: str) -> None:
    _write_small(tmp_path, gt=False)
    obj = _annotations(tmp_path)
    mutate(obj)
    _rewrite(tmp_path, obj)
    msg = _err(tmp_path)
    assert expected in msg, msg


def test_nan_keypoints(tmp_path: Path) -> None:
    _write_small(tmp_path, gt=False)
    text = (tmp_path / "annotations.json").read_text()
    obj = _annotations(tmp_path)
    obj["annotations"][1]["keypoints"][6] = float("nan")  # json.dumps writes NaN; json.load accepts it
    _rewrite(tmp_path, obj)
    assert "annotations[1].keypoints[6]: expected a finite number, got nan" in _err(tmp_path)
    (tmp_path / "annotations.json").write_text(text)
    Dataset(tmp_path)
    with pytest.raises(DataError, match=r"add\(stem='z'\).keypoints: contains NaN"):
        kps = np.zeros((17, 3))
        kps[3, 0] = np.nan
        DatasetWriter(tmp_path).add("z", kps, None, 4, 4)


def test_bad_masks_and_missing_files(tmp_path: Path) -> None:
    _write_small(tmp_path, gt=False)
    ds = Dataset(tmp_path)
    # wrong size
    Image.fromarray(np.zeros((12, 15), np.uint8)).save(tmp_path / "masks" / "img_000.png")
    with pytest.raises(
        DataError, match=r"img_000.png: mask is 15x12 \(WxH\) but annotations.json images\[0\] says 16x12"
    ):
        ds.load_mask(0)
    # labels above 6 (and not a pure silhouette)
    m = np.zeros((12, 16), np.uint8)
    m[0, 0], m[1, 1], m[2, 2] = 7, 3, 255
    Image.fromarray(m).save(tmp_path / "masks" / "img_000.png")
    with pytest.raises(DataError, match=r"labels \[7, 255\] outside 0..6"):
        ds.load_mask(0)
    # RGB mask
    Image.fromarray(np.zeros((12, 16, 3), np.uint8)).save(tmp_path / "masks" / "img_000.png")
    with pytest.raises(DataError, match="one-channel PNG"):
        ds.load_mask(0)
    # referenced files that are missing
    with pytest.raises(DataFileNotFound, match=r"masks/img_002.png: mask of item 'img_002' not found"):
        ds.load_mask(2)
    os.remove(tmp_path / "images" / "img_001.png")
    with pytest.raises(DataFileNotFound, match=r"img_001.png: image of item 'img_001'"):
        ds.load_image(1)
    with pytest.raises(FileNotFoundError):
        ds.load_gt(0)
    # wrong image size
    Image.fromarray(np.zeros((5, 5, 3), np.uint8)).save(tmp_path / "images" / "img_000.png")
    with pytest.raises(DataError, match="image is 5x5"):
        ds.load_image(0)
    assert not Dataset(tmp_path).has_image[1]


def test_bad_gt(tmp_path: Path) -> None:
    good = _gt()
    write_gt(tmp_path / "a.npz", **good)
    out = read_gt(tmp_path / "a.npz")
    assert out["params"] == good["params"] and out["anthropometry"] == good["anthropometry"]
    z = dict(np.load(tmp_path / "a.npz", allow_pickle=False))
    assert z["body_model"].shape == () and z["body_model"].dtype.kind == "U"

    def broken(**change: Any) -> str:
        arrays = dict(z)
        for k, v in change.items():
            if v is None:
                arrays.pop(k)
            else:
                arrays[k] = v
        save_npz_atomic(tmp_path / "b.npz", arrays)
        with pytest.raises(DataError) as info:
            read_gt(tmp_path / "b.npz")
        return str(info.value)

    nan = z["joints3d"].copy()
    nan[2, 1] = np.nan
    assert "b.npz: joints3d: contains 1 NaN/inf values" in broken(joints3d=nan)
    assert "b.npz: vertices: missing" in broken(vertices=None)
    assert "joints3d: expected shape (17, 3), got (16, 3)" in broken(joints3d=np.zeros((16, 3), np.float32))
    assert "rest_vertices: shape (5, 3) != vertices (6, 3)" in broken(
        rest_vertices=np.zeros((5, 3), np.float32)
    )
    assert "body_model: expected a unicode string" in broken(body_model=np.zeros(2))
    assert "params: invalid JSON text" in broken(params=np.array("{oops"))
    assert "K: expected [[fx, s, cx]" in broken(K=np.ones((3, 3), np.float32))
    (tmp_path / "c.npz").write_bytes(b"not a zip")
    with pytest.raises(DataError, match="c.npz: not a valid npz"):
        read_gt(tmp_path / "c.npz")
    with pytest.raises(DataError, match="vertices: contains"):
        write_gt(tmp_path / "d.npz", **{**good, "vertices": np.full((6, 3), np.inf)})
    with pytest.raises(DataError, match="params: not JSON-serialisable"):
        write_gt(tmp_path / "d.npz", **{**good, "params": {"x": float("nan")}})
    assert not (tmp_path / "d.npz").exists()


def test_writer_rejects_bad_items(tmp_path: Path) -> None:
    w = DatasetWriter(tmp_path)
    k = np.zeros((17, 3), np.float32)
    with pytest.raises(DataError, match=r"keypoints: expected shape \(17, 3\)"):
        w.add("a", np.zeros((16, 3)), None, 4, 4)
    with pytest.raises(DataError, match="v must be 0, 1 or 2"):
        w.add("a", np.full((17, 3), 3.0), None, 4, 4)
    with pytest.raises(DataError, match=r"mask: expected shape \(4, 4\)"):
        w.add("a", k, None, 4, 4, mask=np.zeros((4, 5), np.uint8))
    with pytest.raises(DataError, match=r"labels \[9\] outside"):
        w.add("a", k, None, 4, 4, mask=np.full((4, 4), 9, np.uint8))
    with pytest.raises(DataError, match="image: expected uint8"):
        w.add("a", k, None, 4, 4, image=np.zeros((4, 4), np.uint8))
    with pytest.raises(DataError, match="width: expected a positive integer"):
        w.add("a", k, None, 0, 4)
    with pytest.raises(DataError, match="stem"):
        w.add("../a", k, None, 4, 4)
    assert not (tmp_path / "images").exists() and not (tmp_path / "masks").exists()
    w.add("a", k, None, 4, 4)
    with pytest.raises(DataError, match="already in the dataset"):
        w.add("a", k, None, 4, 4)
    w.close()
    assert Dataset(tmp_path).item(0).bbox.tolist() == [0, 0, 4, 4]  # no labelled keypoint -> whole image


def test_writer_encoded_jpeg(tmp_path: Path) -> None:
    import io

    buf = io.BytesIO()
    Image.fromarray(np.full((6, 8, 3), 128, np.uint8)).save(buf, format="JPEG")
    with DatasetWriter(tmp_path) as w:
        w.add("j", np.zeros((17, 3)), None, 8, 6, image=buf.getvalue())
        with pytest.raises(DataError, match="image is 8x6 but width/height say 9x6"):
            w.add("k", np.zeros((17, 3)), None, 9, 6, image=buf.getvalue())
    ds = Dataset(tmp_path)
    assert ds.file_names == ["j.jpg"] and ds.load_image(0).shape == (6, 8, 3)


# ----------------------------------------------------------------------------------------------
# resuming
# ----------------------------------------------------------------------------------------------


def test_dataset_writer_resume_in_chunks(tmp_path: Path) -> None:
    ref = tmp_path / "ref"
    _write_small(ref, n=3)
    # the same items in two chunks, reopening the writer in between
    out = tmp_path / "out"
    recs = _records(n=3)
    w = DatasetWriter(out)
    w.add(**recs[0])
    w.add(**recs[1])
    w.flush()
    assert len(Dataset(out)) == 2
    w.add(**recs[2])  # "crash" before the flush: item 2's files exist, annotations.json lacks it
    del w
    w2 = DatasetWriter(out)
    assert w2.done_stems() == {"img_000", "img_001"}
    w2.add(**recs[2])
    w2.close()
    assert (out / "annotations.json").read_bytes() == (ref / "annotations.json").read_bytes()
    for sub in ("images", "masks", "gt"):
        for p in sorted((ref / sub).iterdir()):
            assert (out / sub / p.name).read_bytes() == p.read_bytes(), p
    with pytest.raises(DataError, match="writer is closed"):
        w2.add(**recs[0])


# ----------------------------------------------------------------------------------------------
# torch access
# ----------------------------------------------------------------------------------------------


def test_torch_dataset_and_batches(tmp_path: Path) -> None:
    added = _write_small(tmp_path, n=3)
    ds = Dataset(tmp_path)
    tds = TorchDataset(ds, masks="onehot", images=True)
    assert isinstance(tds, torch.utils.data.Dataset) and len(tds) == 3
    s = tds[0]
    assert s["keypoints"].shape == (17, 3) and s["keypoints"].dtype == torch.float32
    assert s["mask"].shape == (7, 12, 16) and s["image"].shape == (3, 12, 16)
    torch.testing.assert_close(s["mask"].argmax(0).to(torch.uint8), torch.from_numpy(added[0]["mask"]))
    torch.testing.assert_close(s["image"], torch.from_numpy(added[0]["image"]).permute(2, 0, 1).float() / 255)
    torch.testing.assert_close(s["box"], torch.tensor([6.0, 6.0, 12.0]))  # bbox (1, 2, 10, 8), scale 1.2
    assert bool(s["has_K"]) and s["stem"] == "img_000"

    batches = list(iter_batches(tds, 2))
    assert [len(b["stem"]) for b in batches] == [2, 1]
    b = batches[0]
    assert (
        b["keypoints"].shape == (2, 17, 3) and b["mask"].shape == (2, 7, 12, 16) and b["K"].shape == (2, 3, 3)
    )
    assert b["mask_kind"].tolist() == [1, 2] and b["has_K"].tolist() == [True, False]
    assert torch.isnan(b["K"][1]).all() and torch.isfinite(b["K"][0]).all()
    # silhouette item: background channel = ~foreground, no part channels
    sil = torch.from_numpy(added[1]["mask"]) > 0
    torch.testing.assert_close(b["mask"][1, 0], (~sil).float())
    assert b["mask"][1, 1:].sum() == 0
    torch.testing.assert_close(b["silhouette"][1], sil.float())
    # item without a mask: all-zero one-hot, kind 0
    last = batches[1]
    assert last["mask_kind"].tolist() == [0] and last["mask"].sum() == 0
    # label mode, shuffled, deterministic order by seed
    lab = list(iter_batches(ds, 3, shuffle=True, seed=1))
    assert lab[0]["mask"].dtype == torch.uint8 and sorted(lab[0]["index"].tolist()) == [0, 1, 2]
    assert lab[0]["index"].tolist() == next(iter_batches(ds, 3, shuffle=True, seed=1))["index"].tolist()
    # and via torch's DataLoader with default collation
    dl = torch.utils.data.DataLoader(TorchDataset(ds, masks="labels"), batch_size=3)
    got = next(iter(dl))
    torch.testing.assert_close(got["keypoints"], lab[0]["keypoints"][lab[0]["index"].argsort()])


def test_batches_of_different_sizes_fail_clearly(tmp_path: Path) -> None:
    with DatasetWriter(tmp_path) as w:
        w.add("a", np.zeros((17, 3)), None, 4, 4, mask=np.zeros((4, 4), np.uint8))
        w.add("b", np.zeros((17, 3)), None, 5, 4, mask=np.zeros((4, 5), np.uint8))
    with pytest.raises(DataError, match="different sizes"):
        next(iter_batches(Dataset(tmp_path), 2))
    assert len(list(iter_batches(Dataset(tmp_path), 1))) == 2


# ----------------------------------------------------------------------------------------------
# fits
# ----------------------------------------------------------------------------------------------


def test_fit_writer_and_reader(tmp_path: Path) -> None:
    g = _gt()
    with FitWriter(tmp_path, "omr", {"schedule": "5P4Q", "lr": 1e-4}) as w:
        w.write("a", **g, seconds=1.5, losses={"total": torch.tensor(0.25), "bad": float("nan")})
        w.fail("b", RuntimeError("did not\nconverge"), seconds=2.0)
        summary = json.loads((tmp_path / "fits" / "summary.json").read_text())  # already on disk
        assert [it["stem"] for it in summary["items"]] == ["a", "b"]
    assert summary["method"] == "omr" and summary["settings"] == {"lr": 1e-4, "schedule": "5P4Q"}
    assert summary["items"][0] == {
        "stem": "a",
        "status": "ok",
        "seconds": 1.5,
        "losses": {"bad": None, "total": 0.25},
    }
    assert summary["items"][1]["error"] == "RuntimeError: did not converge"

    fr = read_fits(tmp_path)
    assert read_fits(tmp_path / "fits").stems == fr.stems == ["a", "b"]
    assert (
        fr.method == "omr" and fr.ok_stems == ["a"] and fr.failed == {"b": "RuntimeError: did not converge"}
    )
    np.testing.assert_array_equal(fr.load("a")["vertices"], g["vertices"])
    assert fr.status("b") == "failed" and fr.status("zz") is None

    # resume: entries kept; an ok entry whose npz vanished is redone
    w2 = FitWriter(tmp_path, "omr", {"lr": 1e-4, "schedule": "5P4Q"})
    assert w2.done_stems() == {"a", "b"} and w2.done_stems(include_failed=False) == {"a"}
    w2.write("b", **g, seconds=0.5)  # retry of a failed item replaces its entry
    w2.close()
    assert read_fits(tmp_path).failed == {} and read_fits(tmp_path).ok_stems == ["a", "b"]
    os.remove(tmp_path / "fits" / "a.npz")
    with pytest.raises(DataFileNotFound, match="a.npz: summary.json items\\[0\\] has status ok"):
        read_fits(tmp_path)
    assert FitWriter(tmp_path, "omr", {"lr": 1e-4, "schedule": "5P4Q"}).done_stems() == {"b"}
    # a failure removes a stale npz of the same stem
    w3 = FitWriter(tmp_path, "omr", {"lr": 1e-4, "schedule": "5P4Q"})
    w3.fail("b", "oops")
    assert not (tmp_path / "fits" / "b.npz").exists()
    w3.close()  # an open writer holds the directory's lock
    with pytest.raises(DataError, match="holds fits of 'omr', not 'eft'"):
        FitWriter(tmp_path, "eft", {})
    with pytest.raises(DataError, match="settings: differ"):
        FitWriter(tmp_path, "omr", {"lr": 1.0})
    assert FitWriter(tmp_path, "omr", {"lr": 1.0}, strict_settings=False).settings == {"lr": 1.0}


def test_fit_writer_batched_flush_and_bad_summary(tmp_path: Path) -> None:
    w = FitWriter(tmp_path, "smplify", {}, flush_every=3)
    w.write("a", **_gt(), seconds=1.0)
    w.write("b", **_gt(), seconds=1.0)
    assert not (tmp_path / "fits" / "summary.json").exists()
    w.write("c", **_gt(), seconds=1.0)
    assert len(read_fits(tmp_path)) == 3
    with pytest.raises(DataError, match="joints3d: contains"):
        w.write("d", **{**_gt(), "joints3d": np.full((17, 3), np.nan)}, seconds=1.0)
    assert not (tmp_path / "fits" / "d.npz").exists()
    with pytest.raises(FileNotFoundError, match="fit summary not found"):
        read_fits(tmp_path / "nothing")
    s = tmp_path / "fits" / "summary.json"
    for obj, msg in [
        ({"items": []}, "method: missing"),
        ({"method": "x", "items": [{"stem": "a"}]}, r"items\[0\].status: missing"),
        ({"method": "x", "items": [{"stem": "a", "status": "done"}]}, "expected 'ok' or 'failed'"),
        ({"method": "x", "items": [{"stem": "a", "status": "failed"}] * 2}, "duplicate stem 'a'"),
    ]:
        atomic_write_json(s, obj)
        with pytest.raises(DataError, match=msg):
            read_fits(tmp_path)


def test_npz_is_deterministic_and_pickle_free(tmp_path: Path) -> None:
    a = {"x": np.arange(6, dtype=np.float32).reshape(2, 3).T, "s": np.array("héllo")}
    save_npz_atomic(tmp_path / "1.npz", a)
    save_npz_atomic(tmp_path / "2.npz", a)
    assert (tmp_path / "1.npz").read_bytes() == (tmp_path / "2.npz").read_bytes()
    with np.load(tmp_path / "1.npz", allow_pickle=False) as z:
        np.testing.assert_array_equal(z["x"], a["x"])
        assert z["s"].shape == () and str(z["s"]) == "héllo"
    with pytest.raises(ValueError, match="object arrays"):
        save_npz_atomic(tmp_path / "3.npz", {"o": np.array([{}], dtype=object)})
    assert not (tmp_path / "3.npz").exists() and not list(tmp_path.glob(".*tmp"))
    assert math.isfinite(float(np.load(tmp_path / "1.npz")["x"].sum()))


# ----------------------------------------------------------------------------------------------
# one rule each: stems, masks, fit directories, params
# ----------------------------------------------------------------------------------------------


def test_subfolder_stems_and_mode_1_masks(tmp_path: Path) -> None:
    """``file_name`` "sub/x.png" has the stem "sub/x" (masks/sub/x.png, gt/sub/x.npz); a bilevel
    (mode "1") mask PNG is a 0/255 silhouette."""
    rec = _records(1)[0]
    with DatasetWriter(tmp_path) as w:
        w.add(**{**rec, "stem": "sub/x", "mask": None})
    assert stem_of("sub/x.png") == "sub/x" and (tmp_path / "images" / "sub" / "x.png").is_file()
    sil = np.zeros((12, 16), bool)
    sil[3:9, 4:12] = True
    (tmp_path / "masks" / "sub").mkdir(parents=True)
    Image.fromarray(sil).save(tmp_path / "masks" / "sub" / "x.png")
    assert Image.open(tmp_path / "masks" / "sub" / "x.png").mode == "1"
    ds = Dataset(tmp_path)
    assert ds.stems == ["sub/x"] and ds.has_mask.tolist() == [True] and ds.has_gt.tolist() == [True]
    labels, kind = ds.load_mask(0)
    assert kind == "silhouette"
    np.testing.assert_array_equal(labels, sil.astype(np.uint8) * 255)
    for bad in ("/abs.png", "a/../b.png", "a\\b.png", "a//b.png"):
        with pytest.raises(DataError):
            check_stem(bad, "f", "file_name")


def test_image_entries_one_by_one_and_the_eval_view(tmp_path: Path) -> None:
    """``parse_image_entries`` applies the reader's rule per entry: broken entries and every entry
    of a duplicate stem or id are reported, the rest form a Dataset (``Dataset.from_images``)."""
    _write_small(tmp_path)
    obj = _annotations(tmp_path)
    obj["images"].append({"id": 1, "file_name": "other.png", "width": 16, "height": 12})  # id of img_000
    obj["images"].append({"id": 9, "file_name": "img_002.jpg", "width": 16, "height": 12})  # stem of img_002
    obj["images"].append({"id": 10, "file_name": "bad.png", "width": 0, "height": 12})
    entries, failures = parse_image_entries(obj, "annotations.json")
    assert [e.stem for e in entries] == ["img_001"]
    assert sorted(f["stem"] for f in failures) == ["bad.png", "img_000", "img_002", "img_002", "other"]
    assert all("\n" not in f["reason"] and f["reason"].startswith("annotations.json: images[") for f in failures)
    ds = Dataset.from_images(tmp_path, entries)
    assert ds.stems == ["img_001"] and ds.has_mask.tolist() == [True] and not ds.has_K[0]
    assert ds.load_mask(0)[1] == "silhouette" and ds.load_gt(0)["body_model"] == "anny-0.6.2/anny"
    with pytest.raises(DataError, match="images: expected a list"):
        parse_image_entries({"images": {}}, "annotations.json")


def test_fit_directory_rule(tmp_path: Path) -> None:
    """``FITS/fits`` if it is a directory, else ``FITS``; read_fits and FitWriter agree."""
    assert resolve_fits_dir(tmp_path) == tmp_path
    with FitWriter(tmp_path, "omr") as w:
        w.write("a", **_gt(), seconds=1.0)
    assert resolve_fits_dir(tmp_path) == tmp_path / "fits" == resolve_fits_dir(tmp_path / "fits")
    assert read_fits(tmp_path).dir == read_fits(tmp_path / "fits").dir == tmp_path / "fits"
    with pytest.raises(DataFileNotFound, match="fit summary not found"):
        read_fits(tmp_path / "fits" / "missing")


def test_parse_params() -> None:
    """The Anny parameters of a record's ``params`` JSON (used by regressor training)."""
    params = {"pose": [[0.1, 0.2, 0.3]] * 2, "shape": {"b": 0.25, "a": 0.5}, "transl": [0.0, 0.1, 3.0]}
    pose, shape, transl = parse_params(params, ["a", "b"], 2, "gt/x.npz")
    assert pose.dtype == shape.dtype == transl.dtype == np.float32 and pose.shape == (2, 3)
    np.testing.assert_array_equal(shape, np.float32([0.5, 0.25]))
    assert np.isnan(parse_params({k: v for k, v in params.items() if k != "transl"}, ["a"], 2, "f")[2]).all()
    for bad, match in (
        ({**params, "pose": [[0.0, 0.0, 0.0]]}, r"params\.pose: expected \(2, 3\)"),
        ({**params, "shape": {"a": 0.5}}, r"params\.shape: missing \['b'\]"),
        ({k: v for k, v in params.items() if k != "pose"}, r"params\.pose: missing"),
        ({**params, "shape": {"a": float("nan"), "b": 0.0}}, "params: contains NaN"),
    ):
        with pytest.raises(DataError, match=match):
            parse_params(bad, ["a", "b"], 2, "gt/x.npz")
