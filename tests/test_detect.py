"""Person detection on real photos (BlazePose inside the mediapipe wheel) and `everybody detect`."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

pytest.importorskip("mediapipe", reason="the photo extra (make test installs it)")

from everybody.data import Dataset  # noqa: E402
from everybody.detect import PersonDetector, detect_people  # noqa: E402
from everybody.photos import PhotoConfig, detect_photos  # noqa: E402


def _grace() -> np.ndarray:
    import matplotlib.cbook

    path = matplotlib.cbook.get_sample_data("grace_hopper.jpg", asfileobj=False)
    return np.asarray(Image.open(path).convert("RGB"))


def _astronaut() -> np.ndarray:
    import skimage

    return np.asarray(Image.open(Path(skimage.__file__).parent / "data" / "astronaut.png").convert("RGB"))


@pytest.fixture(scope="module")
def detector():
    with PersonDetector() as d:
        yield d


def test_portrait_has_upper_body_only(detector):
    img = _grace()
    people = detector.detect(img)
    assert len(people) == 1
    p = people[0]
    v = p.keypoints[:, 2]
    assert (v[:7] > 0).all()  # face and shoulders
    assert (v[11:] == 0).all()  # hips, knees, ankles are below the frame: no invented legs
    assert p.mask.shape == img.shape[:2] and p.mask.mean() > 0.3
    x, y, w, h = p.bbox
    assert 0 <= x and 0 <= y and x + w <= img.shape[1] + 1e-3 and y + h <= img.shape[0] + 1e-3
    # the nose lies inside the silhouette
    nx, ny = p.keypoints[0, :2].astype(int)
    assert p.mask[ny, nx]


def test_two_people_side_by_side(detector):
    a = _grace()
    a = np.asarray(Image.fromarray(a).resize((a.shape[1] * 512 // a.shape[0], 512)))
    both = np.concatenate([a, _astronaut()], 1)
    people = detector.detect(both)
    assert len(people) == 2
    centres = sorted(float(p.bbox[0] + p.bbox[2] / 2) for p in people)
    assert centres[0] < a.shape[1] < centres[1]
    # masks do not overlap much: each person is separate
    inter = (people[0].mask & people[1].mask).sum()
    assert inter < 0.05 * min(people[0].mask.sum(), people[1].mask.sum())


def test_no_person(detector):
    rng = np.random.default_rng(0)
    img = (rng.random((200, 300, 3)) * 40 + 100).astype(np.uint8)
    assert detector.detect(img) == []
    with pytest.raises(ValueError, match="uint8 RGB"):
        detect_people(np.zeros((10, 10), np.uint8), detector)


def test_detect_photos_folder_and_resume(tmp_path):
    src = tmp_path / "photos"
    (src / "sub").mkdir(parents=True)
    Image.fromarray(_grace()).save(src / "grace.jpg", quality=92)
    Image.fromarray(_astronaut()).save(src / "sub" / "astro.png")
    Image.fromarray(np.full((120, 160, 3), 128, np.uint8)).save(src / "empty.png")
    (src / "notes.jpg").write_text("not an image")
    (src / "zero.png").write_bytes(b"")
    out = tmp_path / "ds"
    stats = detect_photos([src], out, PhotoConfig(), progress=False)
    assert stats["photos"] == 5 and stats["people"] == 2 and stats["no_person"] == 1
    assert len(stats["failed"]) == 2
    for f in stats["failed"]:
        assert "\n" not in f["error"] and ("notes.jpg" in f["error"] or "zero.png" in f["error"])
    ds = Dataset(out)
    assert sorted(ds.stems) == ["grace_p1", "sub/astro_p1"]
    i = ds.index("grace_p1")
    extras = ds.extras(i)
    assert extras["image"]["source"].endswith("grace.jpg")
    assert extras["image"]["camera_source"] == "default"
    assert len(extras["annotation"]["keypoint_scores"]) == 17
    assert ds.has_mask[i] and ds.load_mask(i)[1] == "silhouette"
    K = ds.K[i]
    assert K[0, 0] == pytest.approx(max(ds.widths[i], ds.heights[i])) and K[0, 2] == pytest.approx(ds.widths[i] / 2)
    log = json.loads((out / "photos.json").read_text())
    assert {r["status"] for r in log["photos"]} == {"ok", "no_person", "failed"}

    # a rerun does nothing; a changed photo is redone and its old person replaced
    again = detect_photos([src], out, PhotoConfig(), progress=False)
    assert again["skipped"] == 3 and again["people"] == 2 and len(again["failed"]) == 2  # each photo counted once
    Image.fromarray(np.full((120, 160, 3), 90, np.uint8)).save(src / "grace.jpg")
    os.utime(src / "grace.jpg", ns=(1, 10**18))
    third = detect_photos([src], out, PhotoConfig(), progress=False)
    assert third["skipped"] == 2 and third["no_person"] == 1 + 1
    assert Dataset(out).stems == ["sub/astro_p1"]
    assert not (out / "images" / "grace_p1.jpg").exists()


def test_focal_override(tmp_path):
    src = tmp_path / "grace.jpg"
    Image.fromarray(_grace()).save(src)
    out = tmp_path / "ds"
    detect_photos([src], out, PhotoConfig(focal_px=1234.0), progress=False)
    ds = Dataset(out)
    assert ds.K[0][0, 0] == pytest.approx(1234.0)
    assert ds.extras(0)["image"]["camera_source"] == "--focal"


def test_detect_resumes_after_kill_9(tmp_path):
    """A folder streamed by `everybody detect`, killed with SIGKILL midway, then rerun: every photo
    is in the dataset exactly once and nothing is lost."""
    import signal
    import subprocess
    import sys
    import time

    src = tmp_path / "many"
    src.mkdir()
    small = Image.fromarray(_grace()).resize((192, 225))
    for k in range(40):
        small.save(src / f"p{k:03d}.jpg", quality=90)
    out = tmp_path / "ds"
    cmd = [sys.executable, "-m", "everybody.cli", "detect", str(src), "--out", str(out)]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while not (out / "photos.json").exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    first = json.loads((out / "photos.json").read_text())["photos"] if (out / "photos.json").exists() else []
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    log = json.loads((out / "photos.json").read_text())["photos"]
    sources = [rec["source"] for rec in log]
    assert len(sources) == len(set(sources)) == 40
    assert all(rec["status"] == "ok" for rec in log)
    ds = Dataset(out)
    assert sorted(ds.stems) == [f"p{k:03d}_p1" for k in range(40)]
    assert len(first) < 40 or proc.returncode == 0  # the kill landed midway (or the run was faster)
    assert not list(out.rglob("*.tmp"))


def test_cli_detect_bad_file_among_good(tmp_path):
    from typer.testing import CliRunner

    from everybody.cli import app

    good = tmp_path / "good.jpg"
    Image.fromarray(_grace()).save(good)
    txt = tmp_path / "notes.txt"
    txt.write_text("hello")
    trunc = tmp_path / "cut.jpg"
    trunc.write_bytes(good.read_bytes()[:2000])
    r = CliRunner().invoke(app, ["detect", str(good), str(txt), str(trunc), "--out", str(tmp_path / "ds")])
    assert r.exit_code == 0, r.output
    assert "1 people in 1 photos" in r.output and "2 unreadable" in r.output
    assert "notes.txt" in r.output and "cut.jpg" in r.output
    r = CliRunner().invoke(app, ["detect", str(tmp_path / "nope"), "--out", str(tmp_path / "ds2")])
    assert r.exit_code == 2 and "nope" in r.output


def test_other_settings_redo_the_photos(tmp_path):
    src = tmp_path / "grace.jpg"
    Image.fromarray(_grace()).save(src)
    out = tmp_path / "ds"
    detect_photos([src], out, PhotoConfig(), progress=False)
    again = detect_photos([src], out, PhotoConfig(), progress=False)
    assert again["skipped"] == 1
    other = detect_photos([src], out, PhotoConfig(focal_px=900.0), progress=False)
    assert other["skipped"] == 0 and other["people"] == 1
    ds = Dataset(out)
    assert ds.stems == ["grace_p1"] and ds.K[0][0, 0] == pytest.approx(900.0)
    log = json.loads((out / "photos.json").read_text())["photos"]
    assert len(log) == 1
