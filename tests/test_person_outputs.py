"""Per-person outputs of a photo fit (everybody.viz.person, everybody.measure, everybody.viz.report).

Most tests use a tiny synthetic "box body" (boxes for head, nose, chest, hips, arms and legs in
Anny's rest frame: Z up, facing -Y, subject's left +X) so that nothing loads Anny; one test
measures the real Anny mean body (cached model).
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess

import numpy as np
import pytest
import torch
import trimesh
from PIL import Image, ImageFilter

from everybody import render
from everybody.camera import project
from everybody.data import FitWriter
from everybody.measure import measure_girths, scale_factor, scale_measurements
from everybody.viz.overlays import PART_COLORS, mesh_view_size, render_mesh_view
from everybody.viz.person import PRIOR_SCALE, to_viewer_frame, write_person_outputs
from everybody.viz.quality import PersonBody, fit_quality, person_warnings
from everybody.viz.report import write_report
from everybody.viz.table import COLUMNS, format_measurements_table, write_measurements

H, W = 400, 300
K = np.array([[500.0, 0, 150], [0, 500.0, 200], [0, 0, 1]])
HOSTILE = "<script>alert(1)"
CHEST = 2 * (0.40 + 0.24)  # perimeters of the chest and hip boxes
HIP = 2 * (0.36 + 0.26)
BODY_HEIGHT = 1.66


def _box(extents, centre, part):
    m = trimesh.creation.box(extents=extents, transform=trimesh.transformations.translation_matrix(centre))
    return m.vertices, m.faces, np.full(len(m.vertices), part)


def box_body():
    """(rest vertices (N, 3), faces, face_parts, vertex_parts, joints (17, 3), nose vertex ids)."""
    pieces = [
        _box((0.22, 0.22, 0.22), (0, 0, 1.55), 0),  # head, 1.44 .. 1.66
        _box((0.04, 0.04, 0.04), (0, -0.12, 1.55), 0),  # nose, in front (-Y)
        _box((0.40, 0.24, 0.32), (0, 0, 1.26), 1),  # chest 1.10 .. 1.42
        _box((0.36, 0.26, 0.30), (0, 0, 0.949), 1),  # hips 0.799 .. 1.099
        _box((0.08, 0.08, 0.60), (0.25, 0, 1.05), 2),  # left arm (+X), 0.75 .. 1.35
        _box((0.08, 0.08, 0.60), (-0.25, 0, 1.05), 3),
        _box((0.13, 0.15, 0.80), (0.09, 0, 0.40), 4),  # left leg, 0 .. 0.80
        _box((0.13, 0.15, 0.80), (-0.09, 0, 0.40), 5),
    ]
    verts, faces, vparts, off = [], [], [], 0
    for v, f, p in pieces:
        verts.append(v)
        faces.append(f + off)
        vparts.append(p)
        off += len(v)
    v = np.concatenate(verts)
    f = np.concatenate(faces)
    vp = np.concatenate(vparts)
    fp = vp[f[:, 0]]
    j = np.array([
        [0, -0.13, 1.55], [0.04, -0.11, 1.58], [-0.04, -0.11, 1.58], [0.1, 0, 1.56], [-0.1, 0, 1.56],
        [0.2, 0, 1.38], [-0.2, 0, 1.38], [0.25, 0, 1.05], [-0.25, 0, 1.05], [0.25, 0, 0.78], [-0.25, 0, 0.78],
        [0.09, 0, 0.82], [-0.09, 0, 0.82], [0.09, 0, 0.42], [-0.09, 0, 0.42], [0.09, 0, 0.05], [-0.09, 0, 0.05],
    ])  # fmt: skip
    return v, f, fp, vp, j, np.arange(8, 16)


def to_cam(p):
    """Rest frame (Z up, facing -Y) -> upright in front of the camera (OpenCV), 3 m away."""
    p = np.asarray(p, np.float64)
    return np.stack([p[:, 0], -(p[:, 2] - 0.83), p[:, 1] + 3.0], 1)


def _project(p):
    q = p @ K.T
    return q[:, :2] / q[:, 2:]


def _labels(vcam, faces, fparts):
    pix, z = project(torch.tensor(vcam, dtype=torch.float32)[None], torch.tensor(K).float()[None])
    return render.hard_part_labels(pix, z, torch.tensor(faces), torch.tensor(fparts), (H, W))[0].numpy()


@pytest.fixture(scope="module")
def body():
    v, f, fp, vp, j, nose = box_body()
    return {"rest": v, "faces": f, "fp": fp, "vp": vp, "joints": j, "nose": nose,
            "pb": PersonBody(torch.tensor(f), torch.tensor(fp), torch.tensor(vp))}  # fmt: skip


@pytest.fixture(scope="module")
def fitted(tmp_path_factory, body):
    """A dataset with three images and a fit directory: "alice" (a photo with keypoint scores),
    a hostile stem whose box touches the border and whose ankles are missing, and "bob" (failed)."""
    root = tmp_path_factory.mktemp("photo")
    ds, fd = root / "dataset", root / "fit"
    (ds / "images").mkdir(parents=True)
    (ds / "masks").mkdir()
    vcam = to_cam(body["rest"])
    labels = _labels(vcam, body["faces"], body["fp"])
    kp2d = _project(to_cam(body["joints"]))
    ys, xs = np.nonzero(labels)
    tight = [float(xs.min()), float(ys.min()), float(xs.max() + 1 - xs.min()), float(ys.max() + 1 - ys.min())]
    images, anns = [], []
    for k, stem in enumerate(["alice", HOSTILE, "bob"]):
        Image.fromarray(np.full((H, W, 3), 128, np.uint8)).save(ds / "images" / f"{stem}.png")
        Image.fromarray(labels).save(ds / "masks" / f"{stem}.png")
        kp = np.concatenate([kp2d, np.full((17, 1), 2.0)], 1)
        bbox = list(tight)
        im = {"id": k + 1, "file_name": f"{stem}.png", "width": W, "height": H, "camera": {"K": K.tolist()}}
        ann = {"id": k + 1, "image_id": k + 1, "category_id": 1, "iscrowd": 0, "area": 1.0}
        if stem == "alice":
            im["source"] = "photos/group.jpg"
            ann["keypoint_scores"] = [0.9] * 17
        if stem == HOSTILE:
            kp[15:, 2] = 0
            bbox = [0.0, bbox[1], bbox[0] + bbox[2], bbox[3]]
        ann.update(keypoints=kp.reshape(-1).round(3).tolist(), num_keypoints=int((kp[:, 2] > 0).sum()), bbox=bbox)
        images.append(im)
        anns.append(ann)
    cats = [{"id": 1, "name": "person"}]
    (ds / "annotations.json").write_text(json.dumps({"images": images, "annotations": anns, "categories": cats}))
    anthro = {"height_m": BODY_HEIGHT, "waist_m": 0.9, "mass_kg": 70.0, "bmi": 70.0 / BODY_HEIGHT**2}
    with FitWriter(fd, method="test") as w:
        for stem in ("alice", HOSTILE):
            w.write(stem, to_cam(body["joints"]), vcam, body["rest"], "anny-test/box", {"note": "box"}, K,
                    anthro, seconds=1.5, losses={"keypoints": 3.25, "shape": 0.125})  # fmt: skip
        w.fail("bob", "RuntimeError: fit diverged <b>badly</b>")
    return ds, fd


@pytest.fixture(scope="module")
def outputs(fitted, body, tmp_path_factory):
    ds, fd = fitted
    out = tmp_path_factory.mktemp("out")
    rows = write_person_outputs(ds, fd, out, body=body["pb"], progress=False)
    report = write_report(rows, out)
    return out, rows, report


def test_viewer_frame_axes(body):
    v = to_viewer_frame(to_cam(body["rest"]))
    assert v[:, 1].min() == pytest.approx(0.0, abs=1e-12)  # feet on the floor
    assert v[:, 1].max() == pytest.approx(BODY_HEIGHT, abs=1e-9)
    lo, hi = v.min(0), v.max(0)
    assert (lo[0] + hi[0]) / 2 == pytest.approx(0, abs=1e-12) and (lo[2] + hi[2]) / 2 == pytest.approx(0, abs=1e-12)
    head = v[body["vp"] == 0].mean(0)
    legs = v[np.isin(body["vp"], (4, 5))].mean(0)
    assert head[1] > 1.4 and legs[1] < 0.5  # Y up
    head_box = v[:8].mean(0)
    assert v[body["nose"], 2].mean() > head_box[2] + 0.1  # the nose points to +Z: facing the viewer
    assert v[body["vp"] == 2, 0].mean() > 0  # subject's left arm at +X (a person facing the camera)
    assert np.linalg.det(np.diag([1.0, -1.0, -1.0])) == pytest.approx(1.0)  # a rotation: right-handed


@pytest.mark.parametrize("fmt", ["obj", "ply", "glb"])
def test_mesh_formats_reload(fitted, body, tmp_path, fmt):
    ds, fd = fitted
    rows = write_person_outputs(ds, fd, tmp_path, mesh_format=fmt, body=body["pb"], progress=False, pictures=False)
    ok = [r for r in rows if r["status"] == "ok"]
    assert len(ok) == 2
    for r in ok:
        path = tmp_path / r["mesh"]
        assert path.suffix == f".{fmt}" and path.is_file()
        mesh = trimesh.load(path, force="mesh", process=False)
        assert len(mesh.vertices) == len(body["rest"])
        assert len(mesh.faces) == len(body["faces"])
        assert mesh.vertices[:, 1].min() == pytest.approx(0.0, abs=1e-5)
        assert mesh.vertices[:, 1].max() == pytest.approx(BODY_HEIGHT, abs=1e-5)
        if fmt == "glb":
            data = path.read_bytes()
            assert data[:4] == b"glTF"
            assert int.from_bytes(data[4:8], "little") == 2
            assert int.from_bytes(data[8:12], "little") == len(data)
            js_len = int.from_bytes(data[12:16], "little")
            assert data[16:20] == b"JSON"
            gltf = json.loads(data[20 : 20 + js_len])
            assert gltf["asset"]["version"] == "2.0" and gltf["meshes"]
    assert not list(tmp_path.rglob("*.tmp"))


def test_height_scaling(fitted, body, tmp_path):
    ds, fd = fitted
    base = {r["stem"]: r for r in write_person_outputs(ds, fd, tmp_path / "a", body=body["pb"], progress=False,
                                                      pictures=False)}  # fmt: skip
    rows = write_person_outputs(ds, fd, tmp_path / "b", height_m=1.80, body=body["pb"], progress=False,
                                pictures=False, mesh_format="ply")  # fmt: skip
    s = 1.80 / BODY_HEIGHT
    for r in rows:
        if r["status"] != "ok":
            continue
        b = base[r["stem"]]
        assert r["height_m"] == pytest.approx(1.80, abs=1e-9)
        assert r["scale"] == "--height 1.80 m" and b["scale"] == PRIOR_SCALE
        assert r["scale_factor"] == pytest.approx(s, rel=1e-4)
        assert r["mass_kg"] == pytest.approx(70.0 * s**3, abs=0.006)
        assert r["mass_kg"] / b["mass_kg"] == pytest.approx(s**3, rel=1e-3)
        assert r["chest_m"] == pytest.approx(CHEST * s, abs=2e-4)
        assert r["bmi"] == pytest.approx(70.0 / BODY_HEIGHT**2 * s, abs=0.006)  # BMI x s
        assert r["bmi"] == pytest.approx(r["mass_kg"] / 1.80**2, abs=0.006)
        mesh = trimesh.load(tmp_path / "b" / r["mesh"], process=False)
        assert mesh.vertices[:, 1].max() == pytest.approx(1.80, abs=1e-5)
    with pytest.raises(ValueError, match="height"):
        scale_factor(1.7, 180.0)  # centimetres by mistake
    m = scale_measurements({"height_m": 1.0, "hip_m": 1.0, "mass_kg": 10.0, "bmi": 10.0}, 2.0)
    assert m == {"height_m": 2.0, "hip_m": 2.0, "mass_kg": 80.0, "bmi": 20.0}


def test_box_body_girths(body):
    g = measure_girths(body["rest"], body["faces"], body["vp"])
    assert g.chest_m == pytest.approx(CHEST, abs=1e-9)
    assert g.hip_m == pytest.approx(HIP, abs=1e-9)
    assert g.crotch_m == pytest.approx(0.80, abs=0.01)
    assert g.armpit_m == pytest.approx(1.35, abs=0.01)
    assert g.notes == ()


def test_measurement_files(outputs):
    out, rows, _ = outputs
    assert [r["stem"] for r in rows] == ["alice", HOSTILE, "bob"]
    table = json.loads((out / "measurements.json").read_text())
    assert [list(t) for t in table] == [sorted(COLUMNS)] * 3  # deterministic JSON: sorted keys
    alice = table[0]
    assert alice["status"] == "ok" and alice["source"] == "photos/group.jpg"
    assert alice["height_m"] == pytest.approx(BODY_HEIGHT) and alice["waist_m"] == pytest.approx(0.9)
    assert alice["chest_m"] == pytest.approx(CHEST, abs=1e-4) and alice["hip_m"] == pytest.approx(HIP, abs=1e-4)
    assert alice["mass_kg"] == pytest.approx(70.0) and alice["scale"] == PRIOR_SCALE
    assert alice["silhouette_iou"] == pytest.approx(1.0)
    assert alice["keypoint_error_px"] < 0.01
    assert table[2]["status"] == "failed" and "diverged" in table[2]["error"] and table[2]["height_m"] is None
    with open(out / "measurements.csv", newline="") as fh:
        rd = list(csv.reader(fh))
    assert tuple(rd[0]) == COLUMNS
    assert [r[0] for r in rd[1:]] == ["alice", HOSTILE, "bob"]
    assert float(rd[1][COLUMNS.index("chest_m")]) == pytest.approx(CHEST, abs=1e-4)
    assert "truncated" in rd[2][COLUMNS.index("warnings")]
    text = format_measurements_table(rows)
    assert "alice" in text and "cm" in text and PRIOR_SCALE in text and "Failed" in text and "bob" in text
    for k in ("overlay", "front", "side", "parts"):
        im = Image.open(out / rows[0]["pictures"][k])
        assert im.mode == "RGB"
    assert Image.open(out / rows[0]["pictures"]["overlay"]).size == (W, H)  # full resolution


def test_person_failures_are_recorded(fitted, body, tmp_path):
    ds, fd = fitted
    with pytest.raises(ValueError, match="mesh_format"):
        write_person_outputs(ds, fd, tmp_path, mesh_format="stl", body=body["pb"], progress=False)
    pb = body["pb"]
    wrong = PersonBody(pb.faces[:12], pb.face_parts[:12], pb.vertex_parts[:8])  # another topology
    rows = write_person_outputs(ds, fd, tmp_path, body=wrong, progress=False, pictures=False)
    assert [r["status"] for r in rows] == ["failed"] * 3
    assert "topology" in rows[0]["error"] and rows[0]["height_m"] is None and rows[0]["mesh"] is None
    assert "topology" in (tmp_path / "measurements.csv").read_text()


def test_atomic_measurement_writes(outputs, tmp_path, monkeypatch):
    _, rows, _ = outputs
    write_measurements(rows, tmp_path)
    before = (tmp_path / "measurements.json").read_bytes()

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr("everybody.io_utils.os.replace", boom)
    with pytest.raises(OSError, match="disk full"):
        write_measurements(rows[:1], tmp_path)
    assert (tmp_path / "measurements.json").read_bytes() == before  # the old file is intact
    assert sorted(p.name for p in tmp_path.iterdir()) == ["measurements.csv", "measurements.json"]


def test_warnings(outputs, body):
    _, rows, _ = outputs
    alice, hostile = rows[0], rows[1]
    assert any("clothing" in w for w in alice["warnings"])  # from a photo: the general caveat
    assert not any("truncated" in w or "poor fit" in w or "confidence" in w for w in alice["warnings"])
    ws = " ".join(hostile["warnings"])
    assert "left edge" in ws and "left ankle" in ws and "right ankle" in ws
    # the checks one by one
    kp = np.concatenate([_project(to_cam(body["joints"])), np.full((17, 1), 2.0)], 1)
    vcam = torch.tensor(to_cam(body["rest"])).float()
    jcam = torch.tensor(to_cam(body["joints"])).float()
    labels = _labels(to_cam(body["rest"]), body["faces"], body["fp"])
    fat = np.asarray(Image.fromarray(labels).filter(ImageFilter.MaxFilter(9)))
    bbox = np.array([50.0, 40, 200, 320])
    q = fit_quality(vcam, jcam, torch.tensor(K).float(), body["pb"], (H, W), kp, bbox, fat)
    assert q["mask_area_ratio"] > 1.15 and q["silhouette_iou"] < 1
    w = person_warnings(q, kp, bbox, (H, W), keypoint_scores=[0.3] * 17)
    assert any("loose clothing" in x for x in w) and any("confidence" in x for x in w)
    assert not any("truncated" in x for x in w)
    shifted = kp.copy()
    shifted[:, 0] += 30  # 30 px of 320 px: 9 %
    q2 = fit_quality(vcam, jcam, torch.tensor(K).float(), body["pb"], (H, W), shifted, bbox, np.roll(labels, 120, 1))
    w2 = person_warnings(q2, shifted, bbox, (H, W))
    assert sum("poor fit" in x for x in w2) == 2
    assert q2["keypoint_error_px"] == pytest.approx(30, abs=0.01)


def test_report_html(outputs):
    out, rows, report = outputs
    assert report == out / "report.html"
    text = report.read_text(encoding="utf-8")
    assert "alice" in text and "bob" in text and "diverged &lt;b&gt;badly&lt;/b&gt;" in text
    assert "&lt;script&gt;alert(1)" in text
    assert "<script" not in text.lower() and "<b>" not in text
    assert "http://" not in text and "https://" not in text  # nothing external
    srcs = [s.split('"')[1] for s in text.split("src=")[1:]]
    assert len(srcs) == 8 and all(s.startswith("data:image/") for s in srcs)
    assert PRIOR_SCALE in text and "Figures assume" in text
    assert "3.25" in text and "keypoints" in text  # loss terms
    assert text.count('class="card person"') == 2


def test_mesh_view_keeps_aspect(body):
    v = torch.tensor(to_cam(body["rest"])).float()
    # a tall panel (the old code rendered a square and resized it to (h, w), squeezing the body)
    img = render_mesh_view(v, torch.tensor(body["faces"]), torch.tensor(body["fp"]), size=(400, 120), yaw_deg=0.0)
    assert img.shape == (400, 120, 3)
    fg = np.any(np.abs(img.astype(int) - 245) > 8, -1)
    ys, xs = np.nonzero(fg)
    aspect = (xs.max() - xs.min() + 1) / (ys.max() - ys.min() + 1)
    true = 0.58 / BODY_HEIGHT  # arm to arm / height
    assert aspect == pytest.approx(true, rel=0.05)
    h, w = mesh_view_size(v, 0.0, 500)
    assert h == 500 and w / h == pytest.approx(true * 0.88 + 0.12, rel=0.02)


def test_save_fit_pictures_side_view_not_squeezed(body, tmp_path):
    """``fit --viz`` pictures: the side panel of a tall crop keeps the body's aspect."""
    from types import SimpleNamespace

    from everybody.viz.overlays import save_fit_pictures

    h, w = 400, 150
    v = torch.tensor(to_cam(body["rest"])).float()
    item = SimpleNamespace(height=h, width=w, has_image=False, keypoints=np.zeros((17, 3), np.float32))
    ds = SimpleNamespace(index=lambda stem: 0, item=lambda i: item, load_image=lambda i: None)
    Kt = torch.tensor([[500.0, 0, 75], [0, 500.0, 200], [0, 0, 1]])[None]
    targets = SimpleNamespace(K=Kt, image_K=lambda: Kt)
    model = SimpleNamespace(faces=torch.tensor(body["faces"]), face_parts=torch.tensor(body["fp"]))
    save_fit_pictures(ds, ["tall"], SimpleNamespace(vertices=v[None]), targets, None, model, tmp_path)
    img = np.asarray(Image.open(tmp_path / "tall.png"))
    assert img.shape == (h, 3 * w, 3)
    side = img[:, 2 * w :].astype(int)
    ys, xs = np.nonzero(np.any(np.abs(side - 245) > 8, -1))
    aspect = (xs.max() - xs.min() + 1) / (ys.max() - ys.min() + 1)
    depth = float(v[:, 2].max() - v[:, 2].min())  # seen from the side: depth across, height up
    assert aspect == pytest.approx(depth / BODY_HEIGHT, rel=0.08)


def test_report_in_headless_chromium(outputs, tmp_path):
    out, _, report = outputs
    exe = shutil.which("chromium") or ("/usr/bin/chromium" if os.path.exists("/usr/bin/chromium") else None)
    if exe is None:
        if os.environ.get("EVERYBODY_SKIP_BROWSER") == "1":
            pytest.skip("chromium not installed and EVERYBODY_SKIP_BROWSER=1")
        pytest.fail("chromium not found: install it (apt-get install -y chromium) or set EVERYBODY_SKIP_BROWSER=1")
    shot = tmp_path / "shot.png"
    cmd = [exe, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
           "--disable-background-networking", "--disable-component-update", "--disable-sync", "--hide-scrollbars",
           f"--user-data-dir={tmp_path / 'profile'}", f"--screenshot={shot}", "--window-size=1200,1600",
           report.resolve().as_uri()]  # fmt: skip
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert shot.is_file(), f"no screenshot (rc {proc.returncode}): {proc.stderr[-2000:]}"
    img = np.asarray(Image.open(shot).convert("RGB")).astype(np.int64)
    assert img.shape[:2] == (1600, 1200)
    flat = img.reshape(-1, 3)
    codes = flat[:, 0] * 65536 + flat[:, 1] * 256 + flat[:, 2]
    _, counts = np.unique(codes, return_counts=True)
    assert len(counts) > 200, "the page looks blank"
    assert counts.max() < 0.8 * len(codes)
    # the parts picture: part colours blended 0.6 over the grey (128) test image, as drawn in the page
    for part in (2, 5):  # torso, left leg
        want = 0.4 * 128 + 0.6 * PART_COLORS[part].astype(np.float64)
        near = (np.abs(flat - want).max(1) <= 10).sum()
        assert near > 300, f"part colour {PART_COLORS[part]} not on the screenshot ({near} px)"


def test_anny_mean_body_measurements(anny_full):
    from everybody.measure import measure_body

    shape = anny_full.mean_shape(2)
    shape[1, 3] = 1.0  # heavy
    rest = anny_full.rest_vertices(shape)
    anthro = anny_full.anthropometry(shape)
    rows = []
    for b in range(2):
        a = {k: float(v[b]) for k, v in anthro.items()}
        m = measure_body(rest[b], anny_full.faces, anny_full.vertex_parts, a, body_model=anny_full.id)
        rows.append(m)
        g = m["girths"]
        assert g.notes == ()
        assert 0.44 < g.crotch_m / m["height_m"] < 0.52 and 0.72 < g.armpit_m / m["height_m"] < 0.80
        assert m["height_m"] == pytest.approx(a["height_m"]) and m["mass_kg"] == pytest.approx(a["mass_kg"])
    mean, heavy = rows
    assert 0.9 < mean["hip_m"] < 1.1
    assert 0.85 < mean["chest_m"] < 1.05
    assert 0.65 < mean["girths"].waist_m < 0.9  # narrowest torso girth, next to Anny's own waist
    assert heavy["hip_m"] > mean["hip_m"] + 0.05 and heavy["chest_m"] > mean["chest_m"] + 0.02


def test_rerun_reuses_each_persons_outputs(fitted, body, tmp_path):
    """A rerun (a resumed photo job) loads each person's stored row instead of rendering again;
    other options or a refitted person are redone."""
    ds, fd = fitted
    out = tmp_path / "o"
    first = write_person_outputs(ds, fd, out, body=body["pb"], progress=False)
    pics = sorted(out.glob("pictures/*.png"))
    stamp = {p: p.stat().st_mtime_ns for p in pics}
    again = write_person_outputs(ds, fd, out, body=body["pb"], progress=False)
    assert {p: p.stat().st_mtime_ns for p in pics} == stamp  # nothing re-rendered
    assert [r["stem"] for r in again] == [r["stem"] for r in first]
    for a, b in zip(first, again, strict=True):
        assert a["status"] == b["status"] and a.get("height_m") == b.get("height_m")
        assert a.get("warnings") == b.get("warnings")
    taller = write_person_outputs(ds, fd, out, body=body["pb"], progress=False, height_m=1.9)
    assert all(r["height_m"] == pytest.approx(1.9) for r in taller if r["status"] == "ok")
    (out / first[0]["pictures"]["overlay"]).unlink()  # a missing file: that person is redone
    write_person_outputs(ds, fd, out, body=body["pb"], progress=False, height_m=1.9)
    assert (out / first[0]["pictures"]["overlay"]).is_file()
